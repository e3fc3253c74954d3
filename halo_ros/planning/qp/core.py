"""One small QP over a joint increment, assembled from tasks and limits, solved with OSQP.

Modelled on mink/pink: each *task* returns weighted least-squares terms ``||A dx - b||^2_W``;
each *limit* returns inequality rows ``lower <= G dx <= upper``; :class:`QPSolver` stacks them
into ``min 1/2 dx^T P dx + c^T dx  s.t. l <= G dx <= u`` and solves it with OSQP, warm-started.

The sparsity pattern is kept dense and fixed (every entry stored, zeros included), so as long as
the number of rows stays the same, consecutive solves only update values (no re-setup). Limits
therefore always return their full row count; an inactive row has bounds (-inf, +inf).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import osqp
import scipy.sparse as sp

INF = np.inf


@dataclass
class Objective:
    """Weighted least-squares term (A dx - b)^T diag(weight) (A dx - b)."""

    A: np.ndarray  # (m, nv)
    b: np.ndarray  # (m,)
    weight: np.ndarray  # (m,) diagonal weights, >= 0

    def hessian_gradient(self) -> tuple[np.ndarray, np.ndarray]:
        """(P, c) of the term as 1/2 dx^T P dx + c^T dx + const: P = 2 A^T W A, c = -2 A^T W b."""
        AW = self.A.T * self.weight
        return 2.0 * AW @ self.A, -2.0 * AW @ self.b


@dataclass
class Constraint:
    """Inequality rows lower <= G dx <= upper (use +/-inf for no bound)."""

    G: np.ndarray  # (m, nv)
    lower: np.ndarray  # (m,)
    upper: np.ndarray  # (m,)
    name: str = ""


class Task(Protocol):
    """Produces an objective term for the current problem state."""

    def objective(self, ctx: object) -> Objective: ...


class Limit(Protocol):
    """Produces inequality rows (always the same number of rows) for the current state."""

    def constraint(self, ctx: object) -> Constraint: ...


@dataclass
class Solution:
    """Result of one QP step."""

    dx: np.ndarray  # (nv,) the increment
    status: str
    ok: bool
    iterations: int
    solve_time: float  # s, build + solve
    constraints: list[Constraint] = field(default_factory=list)
    #: OSQP's last iterate when it stopped at its iteration cap (None otherwise): a caller
    #: that checks the result itself (the form optimizer) may still step along it.
    inexact: np.ndarray | None = None


def stack(nv: int, objectives: Sequence[Objective], constraints: Sequence[Constraint]
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Stack terms into dense (P, c, G, l, u) for ``nv`` variables."""
    P = np.zeros((nv, nv))
    c = np.zeros(nv)
    for obj in objectives:
        H, g = obj.hessian_gradient()
        P += H
        c += g
    if constraints:
        G = np.vstack([con.G for con in constraints])
        lo = np.concatenate([con.lower for con in constraints])
        up = np.concatenate([con.upper for con in constraints])
    else:
        G, lo, up = np.zeros((0, nv)), np.zeros(0), np.zeros(0)
    return P, c, G, lo, up


def _dense_csc(M: np.ndarray, upper: bool = False) -> sp.csc_matrix:
    """CSC with every (upper-triangular if ``upper``) entry stored explicitly, zeros included."""
    rows, cols = M.shape
    data, indices, indptr = [], [], [0]
    for j in range(cols):
        r = np.arange(j + 1 if upper else rows)
        indices.append(r)
        data.append(M[r, j])
        indptr.append(indptr[-1] + len(r))
    return sp.csc_matrix((np.concatenate(data), np.concatenate(indices), np.array(indptr)),
                         shape=(rows, cols))


def _dense_values(M: np.ndarray, upper: bool = False) -> np.ndarray:
    """Values in the column-major order of :func:`_dense_csc`."""
    if upper:
        return M[_upper_column_major(M.shape[0])]
    return M.T.reshape(-1)


@functools.lru_cache(maxsize=8)
def _upper_column_major(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of the upper triangle of an n x n matrix in column-major order (read-only;
    the same for every matrix of that size, so computed once per size)."""
    iu = np.triu_indices(n)
    order = np.lexsort((iu[0], iu[1]))
    rows, cols = iu[0][order], iu[1][order]
    rows.flags.writeable = False
    cols.flags.writeable = False
    return rows, cols


class QPSolver:
    """Warm-started OSQP solver for a stack of tasks and limits over ``nv`` variables."""

    def __init__(self, nv: int, eps: float = 1e-7, max_iter: int = 4000,
                 time_limit: float = 0.0, polish: bool = False,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        # polish=False by default: OSQP 1.x prints "Polishing not needed ..." to stdout (from C,
        # ignoring verbose=False) whenever no constraint is active, i.e. on most steps.
        self.nv = nv
        self.clock = clock  # s, for Solution.solve_time only
        self.settings = {"eps_abs": eps, "eps_rel": eps, "max_iter": max_iter, "polishing": polish,
                         "verbose": False, "warm_starting": True}
        if time_limit > 0.0:
            self.settings["time_limit"] = time_limit
        self._solver: osqp.OSQP | None = None
        self._rows = -1
        self.setups = 0  # how many times OSQP was set up (for tests of in-place updates)

    def solve(self, tasks: Sequence[Task], limits: Sequence[Limit], ctx: object) -> Solution:
        """Build every term for ``ctx`` and solve one step."""
        t0 = self.clock()
        objectives = [t.objective(ctx) for t in tasks]
        constraints = [lim.constraint(ctx) for lim in limits]
        sol = self.solve_terms(objectives, constraints)
        sol.solve_time = self.clock() - t0
        sol.constraints = constraints
        return sol

    def solve_terms(self, objectives: Sequence[Objective], constraints: Sequence[Constraint]
                    ) -> Solution:
        """Solve for already-built terms."""
        t0 = self.clock()
        P, c, G, lo, up = stack(self.nv, objectives, constraints)
        P = 0.5 * (P + P.T)
        lo = np.where(np.isfinite(lo), lo, -INF)
        up = np.where(np.isfinite(up), up, INF)
        if G.shape[0] == 0:  # OSQP needs at least one row: add a free one
            G, lo, up = np.zeros((1, self.nv)), np.array([-INF]), np.array([INF])
        if self._solver is None or G.shape[0] != self._rows:
            self._solver = osqp.OSQP()
            self._solver.setup(P=_dense_csc(P, upper=True), q=c, A=_dense_csc(G), l=lo, u=up,
                               **self.settings)
            self._rows = G.shape[0]
            self.setups += 1
        else:
            self._solver.update(Px=_dense_values(P, upper=True), Ax=_dense_values(G), q=c,
                                l=lo, u=up)
        res = self._solver.solve(raise_error=False)
        status = str(res.info.status)
        ok = res.info.status_val in (1, 2) and res.x is not None and np.all(np.isfinite(res.x))
        dx = np.asarray(res.x, dtype=float) if ok else np.zeros(self.nv)
        inexact = None
        if (not ok and res.info.status_val == 7 and res.x is not None  # OSQP_MAX_ITER_REACHED
                and np.all(np.isfinite(res.x))):
            inexact = np.asarray(res.x, dtype=float).copy()
        return Solution(dx=dx, status=status, ok=bool(ok), iterations=int(res.info.iter),
                        solve_time=self.clock() - t0, inexact=inexact)

    def reset(self) -> None:
        """Forget the warm start and the set-up problem."""
        self._solver = None
        self._rows = -1
