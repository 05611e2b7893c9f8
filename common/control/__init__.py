"""The control: the gauge transformation, Riccati, the QPs (piqp), the receding horizon, the
feasibility bounds and their splits, the agents' controllers and the centralized oracles.
Pure: no network, no files."""
