"""Section 5: attacks as perturbed factors, static and time-varying (re-registration)."""

from __future__ import annotations

import numpy as np
import pytest

from deepteams.common.errors import ConfigError
from deepteams.common.model.scenario import load, load_text
from deepteams.common.simulate import simulate

UNCONSTRAINED = load("example1").source

WINDOW = """
[[attacks]]
kind = "{kind}"
agents = [0, 3]
defence = "{defence}"
rho = 0.8
start = 5
end = 12
"""


@pytest.mark.parametrize(("kind", "defence", "gamma"), [
    ("physical", "protected", '"alpha"'), ("dos", "isolated", '"alpha"'), ("dos", "none", "1.0"),
    ("leader", "isolated", '"alpha"'),
])
def test_time_varying_attack_decomposed_equals_centralized_replanning(kind, defence, gamma) -> None:
    text = UNCONSTRAINED.replace('gamma = "alpha"', f"gamma = {gamma}")
    if gamma != '"alpha"':
        text = text.replace('local_reference = "deep_state"\n', "")
    sc = load_text(text + WINDOW.format(kind=kind, defence=defence),
                   overrides={"team.n": 8, "team.T": 20})
    assert sc.phase_starts == (0, 4, 12)
    assert not np.allclose(sc.phases[1].alpha, sc.phases[0].alpha)
    np.testing.assert_allclose(sc.phases[2].alpha, sc.phases[0].alpha)
    dec = simulate(sc, "decomposed")
    cen = simulate(sc, "centralized")  # the joint LQ, re-planned at each switch
    np.testing.assert_allclose(dec.x, cen.x, atol=1e-9)
    assert dec.cost == pytest.approx(cen.cost, rel=1e-9)


@pytest.mark.parametrize("name", ["attack-timevarying", "attack-dos", "attack-leader"])
def test_feasibility_holds_across_the_switch(name: str) -> None:
    sc = load(name, overrides={"team.n": 20})
    assert len(sc.phase_starts) >= 2
    res = simulate(sc)
    assert res.max_slack == 0.0 and res.max_violation == 0.0
    assert np.abs(res.u).max() <= 0.2 + 1e-9


def test_the_deep_state_follows_the_factors_in_force() -> None:
    sc = load("attack-timevarying", overrides={"team.n": 10})
    res = simulate(sc)
    k = 40  # inside the attack window: robot 0 carries 90% of the weight
    alpha = sc.for_phase(sc.phase_index(k)).alpha
    np.testing.assert_allclose(res.xbar[k], alpha @ res.x[k] / 10, atol=1e-12)
    assert alpha[0] == pytest.approx(10 * 0.9)


def test_attack_validation_names_the_field() -> None:
    with pytest.raises(ConfigError) as info:
        load_text(UNCONSTRAINED + WINDOW.format(kind="dos", defence="none"))
    assert info.value.field == "agents.gamma"  # gamma = alpha would become 0
    with pytest.raises(ConfigError) as info:
        load_text(UNCONSTRAINED + WINDOW.format(kind="worm", defence="none"))
    assert info.value.field == "attacks[0].kind"
