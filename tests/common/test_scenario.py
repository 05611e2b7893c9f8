"""Scenario files: the key contract, validation errors naming the field, the cost conversion."""

from __future__ import annotations

import numpy as np
import pytest

from deepteams.common.errors import ConfigError
from deepteams.common.model.cost import team_cost, team_cost_as_written
from deepteams.common.model.scenario import BUILTIN_SCENARIOS, builtin_names, load, load_text

CONTRACT = """
name = "example"
seed = 0
[team]
n = 4
T = 6
[dynamics]
A = [[1.0, 0.0], [0.0, 1.0]]
B = [[1.0, 0.0], [0.0, 1.0]]
noise_std = 0.0
[cost]
Q = [[5.0, 0.0], [0.0, 50.0]]
R = [[100.0, 0.0], [0.0, 100.0]]
Qbar = [[1.0, 0.0], [0.0, 1.0]]
Rbar = [[0.0, 0.0], [0.0, 0.0]]
s = [2.0, 2.0]
[agents]
alpha = 1.0
gamma = "alpha"
x0 = [[0.0, 0.0], [0.1, 0.0], [0.0, 0.1], [0.1, 0.1]]
r = [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]
[constraints]
x_min = [-5.0, -5.0]
x_max = [5.0, 5.0]
u_min = [-0.2, -0.2]
u_max = [0.2, 0.2]
xbar_min = [-5.0, -5.0]
xbar_max = [5.0, 5.0]
ubar_min = [-1.0, -1.0]
ubar_max = [1.0, 1.0]
[rhc]
H = 10
lambda = 0.5
bounds = "theorem2"
"""


def test_contract_keys_are_accepted() -> None:
    sc = load_text(CONTRACT)
    assert (sc.n, sc.T, sc.d_x, sc.d_u) == (4, 6, 2, 2)
    assert sc.constraints is not None and sc.rhc.H == 10 and sc.rhc.lam == 0.5
    assert sc.s.shape == (6, 2)


def test_builtins_are_all_there() -> None:
    assert set(BUILTIN_SCENARIOS) <= set(builtin_names())
    for name in BUILTIN_SCENARIOS:
        sc = load(name)
        assert (sc.n, sc.T) == (100, 100)
        np.testing.assert_array_equal(sc.s[0], [2.0, 2.0])
    att = load("example1-attacked")
    assert att.alpha[0] == pytest.approx(90.0)
    assert att.alpha.mean() == pytest.approx(1.0)
    assert att.attacked_agents == (0,)


def _with(text: str, old: str, new: str) -> str:
    assert old in text
    return text.replace(old, new)


@pytest.mark.parametrize(
    ("old", "new", "field"),
    [
        ("noise_std = 0.0", "noise_std = 0.0\nbogus = 1", "dynamics.bogus"),
        ('name = "example"', 'name = "example"\ncolour = "red"', "colour"),
        ("R = [[100.0, 0.0], [0.0, 100.0]]", "R = [[100.0, 0.0], [0.0, -1.0]]", "cost.R"),
        ("Q = [[5.0, 0.0], [0.0, 50.0]]", "Q = [[5.0, 1.0], [0.0, 50.0]]", "cost.Q"),
        ("Q = [[5.0, 0.0], [0.0, 50.0]]", "Q = [[5.0, 0.0, 0.0], [0.0, 50.0, 0.0]]", "cost.Q"),
        ("B = [[1.0, 0.0], [0.0, 1.0]]", "B = [[1.0, 0.0]]", "dynamics.B"),
        ('gamma = "alpha"', "gamma = [1.0, 1.0, 0.0, 1.0]", "agents.gamma"),
        ('gamma = "alpha"', "gamma = [1.0, 1.0]", "agents.gamma"),
        ("lambda = 0.5", "lambda = 1.0", "rhc.lambda"),
        ('bounds = "theorem2"', 'bounds = "theorem9"', "rhc.bounds"),
        ("x_max = [5.0, 5.0]", "x_max = [0.05, 5.0]", "agents.x0"),
        ("n = 4", "n = 0", "team.n"),
        ("n = 4", 'n = "four"', "team.n"),
        ("s = [2.0, 2.0]", "s = [2.0, 2.0, 2.0]", "cost.s"),
        ("x0 = [[0.0, 0.0], [0.1, 0.0], [0.0, 0.1], [0.1, 0.1]]", "x0 = { box = 1 }", "agents.x0.box"),
        ("Qbar = [[1.0, 0.0], [0.0, 1.0]]", "Qbar = [[-6.0, 0.0], [0.0, 1.0]]", "cost.Qbar"),
        ("u_min = [-0.2, -0.2]", "u_min = [0.3, -0.2]", "constraints.u_min"),
        ('bounds = "theorem2"', 'bounds = "theorem3"\npenalty = 10.0\n[team.extra]', "team.extra"),
    ],
)
def test_invalid_files_name_the_field(old: str, new: str, field: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_text(_with(CONTRACT, old, new))
    assert info.value.field == field, str(info.value)
    assert str(info.value).startswith(field)


def test_bounds_follow_the_proof_not_the_assumption() -> None:
    # alpha_0 = 90 is outside Assumption 2's (0, 1], but alpha_i / gamma_i = 1 and
    # alphabar = mu = 1, so Theorem 2's proof holds: the scenario loads.
    sc = load("example1-constrained-attacked")
    assert sc.alpha.max() == pytest.approx(90.0)
    # Factors that make the combination leave the box are rejected with the reason.
    # alphabar = mu = 2: the deep state can reach 1.5 x_min = -7.5, below xbar_min = -5.
    text = _with(CONTRACT, "alpha = 1.0", "alpha = 2.0")
    with pytest.raises(ConfigError, match="does not guarantee constraints") as info:
        load_text(text)
    assert info.value.field == "rhc.bounds"
    # Theorem 3 needs the origin strictly inside every box.
    text = _with(CONTRACT, 'bounds = "theorem2"', 'bounds = "theorem3"')
    with pytest.raises(ConfigError, match="theorem3 needs"):
        load_text(_with(text, "u_min = [-0.2, -0.2]", "u_min = [0.1, -0.2]"))


def test_theorem3_accepts_symmetric_boxes() -> None:
    # m_x of Theorem 3 is undefined in the paper when min(b, bbar) + max(a, abar) = 0.
    text = _with(CONTRACT, 'bounds = "theorem2"', 'bounds = "theorem3"')
    sc = load_text(text)
    from deepteams.common.control.bounds import check_guarantee

    boxes = check_guarantee(sc)
    np.testing.assert_allclose(boxes.local_u[1], [0.1, 0.1])
    np.testing.assert_allclose(boxes.global_u[1], [0.1, 0.1])


@pytest.mark.parametrize("seed", range(5))
def test_deep_state_reference_conversion_is_exact_for_any_alphabar(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 7
    alpha = rng.uniform(0.2, 2.0, n)  # alphabar != 1
    k = rng.uniform(0.5, 2.0)
    text = _with(CONTRACT, "n = 4", f"n = {n}")
    text = _with(text, "alpha = 1.0", f"alpha = {alpha.tolist()}")
    text = _with(text, 'gamma = "alpha"', f"gamma = {(k * alpha).tolist()}")
    text = _with(text, "x0 = [[0.0, 0.0], [0.1, 0.0], [0.0, 0.1], [0.1, 0.1]]",
                 f"x0 = {(0.1 * rng.standard_normal((n, 2))).tolist()}")
    text = _with(text, "r = [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]\n", "")
    text = _with(text, "s = [2.0, 2.0]", 's = [2.0, 2.0]\nlocal_reference = "deep_state"')
    text = text.split("[constraints]")[0]
    sc = load_text(text)
    x = rng.standard_normal((sc.T, n, 2))
    u = rng.standard_normal((sc.T, n, 2))
    assert team_cost(sc, x, u) == pytest.approx(team_cost_as_written(sc, x, u), rel=1e-12)


MISSPELT = [
    # (built-in, text of the file, misspelt version, the field the error names)
    ("cohesive", 'cohesive = { graph = "ring", weight = 2.0 }', 'cohesive = { graph = "ring", wieght = 2.0 }',
     "features.cohesive.wieght"),
    ("cohesive", "k = 4", "kk = 4", "features.kk"),
    ("leader-follower", 'name = "leader"', 'nmae = "leader"', "populations[0].nmae"),
    ("leader-follower", "B = [[2.0, 0.0], [0.0, 2.0]]", "Bb = [[2.0, 0.0], [0.0, 2.0]]", "populations[0].Bb"),
    ("structural", "gain = -0.2", "gian = -0.2", "structural.actions.gian"),
    ("structural", 'operator = "laplacian"', 'operater = "laplacian"', "structural.actions.operater"),
    ("example1-attacked", "\nrho = 0.9", "\nroh = 0.9", "attacks[0].roh"),
]


@pytest.mark.parametrize(("name", "old", "new", "field"), MISSPELT)
def test_a_misspelt_key_in_any_table_is_refused_at_load(name: str, old: str, new: str, field: str) -> None:
    """Every table, Section 4's included, is parsed at load: nothing runs on a typo."""
    text = load(name).source
    assert old in text, "the built-in changed: update this test"
    load_text(text)
    with pytest.raises(ConfigError) as exc:
        load_text(text.replace(old, new, 1))
    assert exc.value.field == field
    assert "unknown key" in str(exc.value)


def test_section4_tables_are_typed_frozen_records() -> None:
    import dataclasses

    sc = load("cohesive")
    assert sc.tables.features.cohesive.weight == 2.0 and sc.tables.features.k == 4
    with pytest.raises(dataclasses.FrozenInstanceError):
        sc.tables.features.k = 3  # type: ignore[misc]
    pops = load("leader-follower").tables.populations
    assert [p.name for p in pops] == ["leader", "followers"] and pops[0].agents == (0,)
    assert load("structural").tables.structural.actions.gain == -0.2
