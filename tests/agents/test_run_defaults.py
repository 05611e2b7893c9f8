"""deepteams run's timeouts scale with n unless given: a fixed 5 s step timeout made stragglers
of a slow machine's 10^4-agent steps (2-3 s each here), and 60 s was too short a registration
for 10^4 grouped agents on a busy host (a run failed with all of them unregistered)."""

from __future__ import annotations

import pytest

from deepteams.agents.cli import build_parser
from deepteams.agents.commands import run_register_timeout, run_step_timeout


@pytest.mark.parametrize(("n", "step", "register"), [(6, 5.0, 60.0), (100, 5.0, 60.0), (2500, 5.0, 60.0),
                                                     (10_000, 20.0, 100.0), (100_000, 200.0, 1000.0)])
def test_defaults_grow_with_n(n: int, step: float, register: float) -> None:
    assert run_step_timeout(None, n) == pytest.approx(step)
    assert run_register_timeout(n) == pytest.approx(register)


def test_a_given_step_timeout_is_kept() -> None:
    assert run_step_timeout(0.3, 10_000) == 0.3
    args = build_parser().parse_args(["run", "example1", "--step-timeout", "0.3"])
    assert args.step_timeout == 0.3
    assert build_parser().parse_args(["run", "example1"]).step_timeout is None  # then scaled
