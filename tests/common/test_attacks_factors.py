"""The factors each attack and defence of Section 5 puts in force, checked number by number.

gamma is given explicitly (1.0 for every agent), so the factors alpha of a phase are the attack's
own numbers and not also the costs' weights; each expected value is written out from the
README's description of the defences, not computed by the loader's code.
"""

from __future__ import annotations

import numpy as np
import pytest

from deepteams.common.model.scenario import load, load_text

N = 8
BASE = load("example1").source.replace('gamma = "alpha"', "gamma = 1.0").replace(
    'local_reference = "deep_state"\n', "")


def _phase1(table: str):
    sc = load_text(BASE + table, overrides={"team.n": N, "team.T": 20})
    assert sc.phase_starts == (0, 4, 12)  # steps 5..12 (1-based) are the attack's phase
    np.testing.assert_array_equal(sc.phases[0].alpha, np.ones(N))
    np.testing.assert_array_equal(sc.phases[2].alpha, np.ones(N))  # restored after it
    for ph in sc.phases:
        np.testing.assert_array_equal(ph.gamma, np.ones(N))  # gamma stays as given
    return sc.phases[1].alpha


def _table(kind: str, defence: str, extra: str = "") -> str:
    return (f'\n[[attacks]]\nkind = "{kind}"\nagents = [0, 3]\ndefence = "{defence}"\n'
            f"start = 5\nend = 12\n{extra}")


@pytest.mark.parametrize("kind", ["physical", "dos", "factor"])
@pytest.mark.parametrize("epsilon", [0.05, 1e-6])
def test_isolated_agents_get_exactly_epsilon(kind: str, epsilon: float) -> None:
    extra = f"epsilon = {epsilon!r}\n" + ("factor = 7.0\n" if kind == "factor" else "")
    alpha = _phase1(_table(kind, "isolated", extra))
    expected = np.ones(N)
    expected[[0, 3]] = epsilon
    np.testing.assert_array_equal(alpha, expected)


def test_the_default_epsilon_is_one_thousandth() -> None:
    alpha = _phase1(_table("dos", "isolated"))
    expected = np.ones(N)
    expected[[0, 3]] = 1e-3
    np.testing.assert_array_equal(alpha, expected)


def test_undefended_attacks_set_their_own_factors() -> None:
    expected = np.ones(N)
    expected[[0, 3]] = 0.0
    np.testing.assert_array_equal(_phase1(_table("dos", "none")), expected)
    expected[[0, 3]] = 7.0
    np.testing.assert_array_equal(_phase1(_table("factor", "none", "factor = 7.0\n")), expected)


def test_protected_agents_get_n_rho_over_m_and_the_others_the_rest() -> None:
    # m = 2 attacked of n = 8, rho = 0.8: 8 * 0.8 / 2 = 3.2; 8 * 0.2 / 6 = 0.2666...
    alpha = _phase1(_table("physical", "protected", "rho = 0.8\n"))
    expected = np.full(N, 8 * 0.2 / 6)
    expected[[0, 3]] = 3.2
    np.testing.assert_allclose(alpha, expected, rtol=1e-15)
    assert alpha.mean() == pytest.approx(1.0, rel=1e-15)  # the factors still average to 1
