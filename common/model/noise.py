"""Additive plant noise w_t of Section 3C, one independent stream per agent.

Each agent process draws its own stream from (seed, agent id), so a distributed run and the
in-process simulator see the same noise without sharing anything.
"""

from __future__ import annotations

import numpy as np

__all__ = ["agent_noise", "team_noise"]


def agent_noise(seed: int, agent: int, T: int, d_x: int, std: float) -> np.ndarray:
    """w_1..w_{T-1} of one agent, shape (T - 1, d_x); zeros when std = 0."""
    if std == 0.0:
        return np.zeros((max(T - 1, 0), d_x))
    rng = np.random.default_rng([seed, 0x6E6F, agent])
    return std * rng.standard_normal((max(T - 1, 0), d_x))


def team_noise(seed: int, n: int, T: int, d_x: int, std: float) -> np.ndarray:
    """Noise of every agent, shape (T - 1, n, d_x)."""
    return np.stack([agent_noise(seed, i, T, d_x, std) for i in range(n)], axis=1)
