"""Coordination rounds of the tight split: the deep budget the agents' plans leave, shared out
again (docs/split.md, "Coordination rounds").

After a round every agent i has a local plan whose combined trajectory
z_i = (dv_tau + kappa_i vbar_tau, dy_{tau+1} + kappa_i ybar_{tau+1}) lies in its boxes, and the
deep sums S = (1/n) sum_i alpha_i z_i (one per step of the horizon and component) lie in the deep
box D = [lobar, hibar]. The server adds the S up (the agents send alpha_i z_i, as they send
alpha_i x_i for the deep state) and broadcasts what is left of D per unit of deep gain,

    delta_hi = (hibar - S) / g >= 0,     delta_lo = (S - lobar) / g >= 0,

and agent i's next box is its own plan widened by its share of what is left,

    Z_i = [lo, hi] n (z_i + kappa_i [-delta_lo, delta_hi])      (kappa_i [a, b] ordered).

**Lemma R.** If every agent's next plan lies in its Z_i, the deep sums lie in D; each Z_i
contains the agent's previous plan, so no action box is empty and no agent's local cost rises.

*Proof.* alpha_i kappa_i >= 0, so alpha_i Z_i lies in alpha_i z_i + alpha_i kappa_i [-delta_lo,
delta_hi]; summing, (1/n) sum_i alpha_i Z_i lies in S + g [-delta_lo, delta_hi] = D. The previous
plan z_i is in [lo, hi] (it met the previous boxes, inside [lo, hi]) and in the second factor
(delta >= 0). Its local problem has the same objective and data, and its previous answer is
feasible for the new boxes, so its optimum costs no more. ∎

An agent with alpha_i = 0 does not move the deep sums: its box is [lo, hi]. A side whose deep
bound is infinite is not shared: [lo, hi] there. Pure functions over the whole team (the
in-process simulator); one agent's box needs only its own plan and the broadcast deltas.
"""

from __future__ import annotations

import numpy as np

from deepteams.common.control.rhc import FAR

__all__ = ["deep_sums", "leftover", "next_boxes", "local_sides"]


def deep_sums(alpha: np.ndarray, Z: np.ndarray) -> np.ndarray:
    """S = (1/n) sum_i alpha_i Z_i, summed in agent order: Z (n, p) -> (p,)."""
    return (alpha[:, None] * Z).sum(axis=0) / Z.shape[0]


def leftover(S: np.ndarray, lo_bar: np.ndarray, hi_bar: np.ndarray,
             deep_gain: float) -> tuple[np.ndarray, np.ndarray]:
    """(delta_lo, delta_hi) (p,): what the deep box leaves beyond S per unit of deep gain.

    >= 0 (0 where S has reached the bound, or left it through slack); inf where the side is
    infinite; 1e-12 short of the exact value, for the rounding of the sum."""
    with np.errstate(invalid="ignore"):
        up = np.maximum((hi_bar - S) / deep_gain, 0.0)
        down = np.maximum((S - lo_bar) / deep_gain, 0.0)
    margin = 1e-12 * np.maximum(1.0, np.abs(S))
    up = np.where(np.isfinite(hi_bar), np.maximum(up - margin, 0.0), np.inf)
    down = np.where(np.isfinite(lo_bar), np.maximum(down - margin, 0.0), np.inf)
    return down, up


def next_boxes(alpha: np.ndarray, kappa: np.ndarray, Z: np.ndarray, lo: np.ndarray, hi: np.ndarray,
               lo_bar: np.ndarray, hi_bar: np.ndarray, deep_gain: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """The next boxes Z_i (module docstring) of every agent: Z (n, p) -> (lo, hi) (n, p).

    ``Z``: the agents' combined plans, one horizon stacked (step-major, as the QPs stack it);
    ``lo, hi, lo_bar, hi_bar`` (p,): the agent and deep boxes stacked the same way. The plans
    are first clipped to [lo, hi] (a QP answer may leave a hard box by its tolerance), so every
    box contains its own (clipped) plan and lies in [lo, hi].
    """
    Zc = np.minimum(np.maximum(Z, lo[None, :]), hi[None, :])
    down, up = leftover(deep_sums(alpha, Zc), lo_bar, hi_bar, deep_gain)
    k = kappa[:, None]
    with np.errstate(invalid="ignore"):
        a, b = -k * down[None, :], k * up[None, :]
    a = np.where(k == 0, -np.inf, np.nan_to_num(a, nan=0.0, posinf=np.inf, neginf=-np.inf))
    b = np.where(k == 0, np.inf, np.nan_to_num(b, nan=0.0, posinf=np.inf, neginf=-np.inf))
    w_lo, w_hi = np.minimum(a, b), np.maximum(a, b)
    return np.maximum(lo[None, :], Zc + w_lo), np.minimum(hi[None, :], Zc + w_hi)


def local_sides(kappa: np.ndarray, boxes: tuple[np.ndarray, np.ndarray],
                plan: np.ndarray, states: bool) -> tuple[np.ndarray, np.ndarray]:
    """Z_i - kappa_i (global plan) (n, p): the local problem's sides; state sides kept finite."""
    kp = kappa[:, None] * plan[None, :]
    lo, hi = boxes[0] - kp, boxes[1] - kp
    if states:
        lo, hi = np.maximum(lo, -FAR), np.minimum(hi, FAR)
    return lo, hi
