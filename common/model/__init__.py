"""The model: a scenario (its TOML, tables and checks), the team's coupling graphs, noise and
attacks, and each team-structure kind's own math beside it (sub-populations, features, soft
structural constraints). Pure: no network, no files but the scenario's."""
