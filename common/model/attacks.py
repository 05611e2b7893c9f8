"""Cyber-physical attacks of Section 5 and their defences: the ``[[attacks]]`` tables.

An attack changes the influence factors alpha of some agents for steps start..end (1-based,
inclusive): denial of service and the leader attack set them to 0, ``factor`` to a value; the
defences isolate the attacked agents (alpha = epsilon) or protect them (Example 1's
alpha_i = n rho z_i / m + n (1 - rho)(1 - z_i) / (n - m) for m attacked agents). The scenario
loader turns the attacks into phases of constant factors (common/model/scenario.py).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from deepteams.common.errors import ConfigError
from deepteams.common.model.parse import check_keys as _check_keys
from deepteams.common.model.parse import number as _float
from deepteams.common.model.parse import whole as _int

__all__ = ["ATTACK_KINDS", "DEFENCES", "Attack", "parse_attacks", "apply_attacks"]

ATTACK_KINDS = ("physical", "dos", "leader", "factor")
DEFENCES = ("none", "isolated", "protected")
_ATTACK_KEYS = {"kind", "agents", "start", "end", "defence", "rho", "factor", "epsilon"}


@dataclass(frozen=True)
class Attack:
    """A cyber-physical attack of Section 5 with its defence; steps are 1-based, inclusive."""

    kind: str
    agents: tuple[int, ...]
    start: int
    end: int
    defence: str = "none"
    rho: float = 0.9
    factor: float = 0.0
    epsilon: float = 1e-3



def parse_attacks(items: Any, n: int, T: int) -> tuple[Attack, ...]:
    if not isinstance(items, list):
        raise ConfigError("attacks", "expected an array of tables [[attacks]]")
    out = []
    for k, raw in enumerate(items):
        where = f"attacks[{k}]"
        raw = _check_keys(raw, _ATTACK_KEYS, where)
        kind = raw.get("kind", "physical")
        if kind not in ATTACK_KINDS:
            raise ConfigError(f"{where}.kind", f"expected one of {', '.join(ATTACK_KINDS)}")
        agents_raw = raw.get("agents", [] if kind == "leader" else None)
        if agents_raw is None:
            raise ConfigError(f"{where}.agents", "required: the list of attacked agent ids")
        if not isinstance(agents_raw, list) or not all(
            isinstance(i, int) and not isinstance(i, bool) and 0 <= i < n for i in agents_raw
        ):
            raise ConfigError(f"{where}.agents", f"expected a list of agent ids in 0..{n - 1}")
        start = _int(raw.get("start", 1), f"{where}.start", 1)
        if start > T:
            raise ConfigError(f"{where}.start", f"expected a step in 1..{T}, found {start}")
        end = _int(raw.get("end", T), f"{where}.end", start)
        end = min(end, T)
        defence = raw.get("defence", "none")
        if defence not in DEFENCES:
            raise ConfigError(f"{where}.defence", f"expected one of {', '.join(DEFENCES)}")
        rho = _float(raw.get("rho", 0.9), f"{where}.rho")
        if not 0.0 <= rho <= 1.0:
            raise ConfigError(f"{where}.rho", f"expected a level in [0, 1], found {rho}")
        out.append(
            Attack(
                kind=kind, agents=tuple(agents_raw), start=start, end=end, defence=defence,
                rho=rho, factor=_float(raw.get("factor", 0.0), f"{where}.factor"),
                epsilon=_float(raw.get("epsilon", 1e-3), f"{where}.epsilon"),
            )
        )
    return tuple(out)


def apply_attacks(alpha: np.ndarray, attacks: tuple[Attack, ...]) -> tuple[np.ndarray, tuple[Attack, ...]]:
    """Perturbed influence factors of Section 5 (static attacks)."""
    alpha = alpha.copy()
    resolved = []
    n = alpha.size
    for k, atk in enumerate(attacks):
        agents = atk.agents
        if atk.kind == "leader":
            agents = agents or (int(np.argmax(alpha)),)
        atk = dataclasses.replace(atk, agents=tuple(agents))
        idx = np.array(agents, dtype=int)
        z = np.zeros(n, dtype=bool)
        z[idx] = True
        if atk.kind in ("dos", "leader"):
            alpha[z] = 0.0  # denial of service: alpha_i z_i with z_i = 0
        elif atk.kind == "factor":
            alpha[z] = atk.factor
        if atk.defence == "isolated":
            alpha[z] = atk.epsilon
        elif atk.defence == "protected":
            m = int(z.sum())
            if m in (0, n):
                raise ConfigError(f"attacks[{k}].agents", "protection needs 1..n-1 attacked agents")
            # Example 1: alpha_i = n rho z_i + n/(n-1) (1 - rho)(1 - z_i), for m attacked agents.
            alpha[z] = n * atk.rho / m
            alpha[~z] = n * (1.0 - atk.rho) / (n - m)
        resolved.append(atk)
    return alpha, tuple(resolved)
