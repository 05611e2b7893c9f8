"""A small typed layer over piqp: set up once, update vectors, solve.

piqp's ``setup``/``update`` take keyword arguments (positional order changed in 0.6).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import piqp
import scipy.sparse as sp

from deepteams.common.errors import InfeasibleError, SolverError

__all__ = ["QPSettings", "DenseQP", "SparseQP"]


@dataclass(frozen=True)
class QPSettings:
    eps_abs: float = 1e-10
    eps_rel: float = 1e-10
    max_iter: int = 250


def _configure(solver, settings: QPSettings) -> None:
    solver.settings.verbose = False
    solver.settings.eps_abs = settings.eps_abs
    solver.settings.eps_rel = settings.eps_rel
    solver.settings.max_iter = settings.max_iter


def _status_check(status, what: str) -> None:
    if status == piqp.PIQP_SOLVED:
        return
    if status in (piqp.PIQP_PRIMAL_INFEASIBLE, piqp.PIQP_DUAL_INFEASIBLE):
        raise InfeasibleError(f"{what}: piqp reports {status.name}")
    raise SolverError(f"{what}: piqp stopped with {status.name}; check the scaling of Q and R")


class _QP:
    _solver: piqp.DenseSolver | piqp.SparseSolver
    what: str

    def solve(self, *, c: np.ndarray | None = None, b: np.ndarray | None = None,
              h_u: np.ndarray | None = None, x_l: np.ndarray | None = None,
              x_u: np.ndarray | None = None) -> np.ndarray:
        """Update the given vectors (others keep their values) and return the minimizer.

        ``h_u`` must stay finite: piqp drops a row of G for good once its bound is infinite.
        """
        kwargs = {k: v for k, v in (("c", c), ("b", b), ("h_u", h_u), ("x_l", x_l), ("x_u", x_u))
                  if v is not None}
        if kwargs:
            self._solver.update(**kwargs)
        _status_check(self._solver.solve(), self.what)
        return self._solver.result.x


def _vectors(c, h_u, x_l, x_u, has_G: bool) -> dict:
    """The vector arguments of piqp's setup, by keyword (omitted ones stay unbounded)."""
    kwargs = {"c": np.asarray(c, float)}
    if has_G:
        kwargs["h_u"] = np.asarray(h_u, float)
    for name, v in (("x_l", x_l), ("x_u", x_u)):
        if v is not None:
            kwargs[name] = np.asarray(v, float)
    return kwargs


class DenseQP(_QP):
    """min 1/2 z'Pz + c'z  s.t.  Gz <= h_u,  x_l <= z <= x_u  (dense, piqp)."""

    def __init__(self, P: np.ndarray, c: np.ndarray, *, G: np.ndarray | None = None,
                 h_u: np.ndarray | None = None, x_l: np.ndarray | None = None,
                 x_u: np.ndarray | None = None, settings: QPSettings = QPSettings(),
                 what: str = "QP") -> None:
        self.what = what
        self._solver = piqp.DenseSolver()
        _configure(self._solver, settings)
        has_G = G is not None and G.shape[0] > 0
        kwargs = {"P": np.asfortranarray(P), **_vectors(c, h_u, x_l, x_u, has_G)}
        if has_G:
            kwargs["G"] = np.asfortranarray(G)
        self._solver.setup(**kwargs)


class SparseQP(_QP):
    """min 1/2 z'Pz + c'z  s.t.  Az = b,  Gz <= h_u,  x_l <= z <= x_u  (sparse, piqp)."""

    def __init__(self, P: sp.spmatrix, c: np.ndarray, *, A: sp.spmatrix | None = None,
                 b: np.ndarray | None = None, G: sp.spmatrix | None = None,
                 h_u: np.ndarray | None = None, x_l: np.ndarray | None = None,
                 x_u: np.ndarray | None = None, settings: QPSettings = QPSettings(),
                 what: str = "QP") -> None:
        self.what = what
        self._solver = piqp.SparseSolver()
        _configure(self._solver, settings)
        has_G = G is not None and G.shape[0] > 0
        kwargs = {"P": sp.triu(P, format="csc"), **_vectors(c, h_u, x_l, x_u, has_G)}
        if has_G:
            kwargs["G"] = sp.csc_matrix(G)
        if A is not None and A.shape[0] > 0:
            kwargs["A"] = sp.csc_matrix(A)
            kwargs["b"] = np.asarray(b, float)
        self._solver.setup(**kwargs)
