"""Wrench allocation: desired wrench at the CoG -> rotor thrusts (paper Eq. 5, 8-9). numpy + DAQP.

Wrench layout everywhere: [f_x, f_y, f_z, tau_x, tau_y, tau_z] in N and N m, body (base-link)
axes, about the CoG; ``Q`` is the model's (6, n) allocation matrix, thrusts are in N, link order.

Two methods:
- ``pseudo_inverse``: the paper's u = Q# w, Q# = Q^T (Q Q^T)^-1 (Eq. 8-9). It ignores the thrust
  range; the thrusts are clipped to it before use and the clipping shows up as unallocated wrench.
- ``bounded`` (default): thrusts always inside [thrust_min, thrust_max]. When Q# w is inside the
  range it is the answer (identical to the paper's). Otherwise a lexicographic hierarchy, each level
  a convex QP solved by DAQP (dual active-set, Arnström et al. 2022) with the thrust bounds as hard
  constraints and the results of the levels above as equality constraints:
  0. the whole wrench: min ||u||^2 s.t. Q u = w; when it is feasible this is the answer;
  1. otherwise f_z, tau_x, tau_y: minimise their residual ||A u - b||^2 over the box;
  2. then f_x, f_y, keeping the level-1 result exactly;
  3. then tau_z (yaw is given up first), keeping levels 1-2;
  4. finally the minimum-norm thrusts among those achieving the result.
  Levels 0 and 4 are strictly convex; levels 1-3 are semidefinite and solved with DAQP's
  proximal-point iterations (unbiased). After an infeasible wrench the next call starts at
  level 1 (levels 1-4 also find feasible wrenches exactly). Should DAQP not reach optimality at a
  level (a degenerate equality level), the same hierarchy is solved by an exact primal
  active-set method (:func:`active_set_qp`, pure numpy, its degenerate-point check by
  :func:`nnls`). The result reports the unallocated wrench (w - Q u) and the saturated rotors.
  Every buffer, and every solver path once, is set up at construction: the first saturated
  control cycle imports, compiles and allocates nothing beyond a few small arrays.

Near-singular forms: :class:`Allocator` keeps the last allocation matrix whose manipulability
w = sqrt(det(Q Q^T)) was at least ``min_manipulability`` and flags ``singular``; it never divides
by a near-zero determinant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import daqp
import numpy as np

#: Priority levels, highest first: (f_z, tau_x, tau_y), (f_x, f_y), (tau_z).
PRIORITIES: tuple[tuple[int, ...], ...] = ((2, 3, 4), (0, 1), (5,))
METHODS = ("bounded", "pseudo_inverse")
#: DAQP primal tolerance of the strictly convex (minimum-norm) QPs and of the proximal levels.
PTOL, PTOL_PROX = 1e-9, 1e-6
#: min / max of a vector (NaN propagates) and all() of a bool vector: the ufunc reductions
#: without the Python wrappers of ndarray.min / max / all
_MIN, _MAX, _ALL = np.minimum.reduce, np.maximum.reduce, np.logical_and.reduce


@dataclass
class AllocationResult:
    """Thrusts for one requested wrench and what could not be allocated."""

    thrusts: np.ndarray  # (n,) N, inside the thrust range
    requested: np.ndarray  # (6,) the wrench asked for
    achieved: np.ndarray  # (6,) Q @ thrusts
    unallocated: np.ndarray  # (6,) requested - achieved
    saturated: np.ndarray  # (n,) bool: rotor at thrust_min or thrust_max
    method: str
    iterations: int = 0  # active-set iterations (0 on the pseudo-inverse fast path)
    raw: np.ndarray | None = None  # pseudo-inverse thrusts before clipping (pseudo_inverse only)
    singular: bool = False  # the allocation matrix is the last good one, not the current form's
    manipulability: float = float("nan")  # w of the current form
    #: :attr:`feasible` as its caller computed it from these same values (None: not yet)
    _feasible: bool | None = field(default=None, repr=False, compare=False)

    @property
    def feasible(self) -> bool:
        """True when the whole wrench was allocated (to 1e-6 relative)."""
        if self._feasible is not None:
            return self._feasible
        req = np.asarray(self.requested, dtype=float).reshape(-1).tolist()
        m = math.nan if any(map(math.isnan, req)) else max(map(abs, req))  # np.max(np.abs())
        scale = max(1.0, m)
        tol = 1e-6 * scale
        return all(abs(x) <= tol  # NaN: not allocated
                   for x in np.asarray(self.unallocated, dtype=float).reshape(-1).tolist())

    @property
    def saturated_indices(self) -> list[int]:
        """0-based indices of the saturated rotors."""
        return [int(i) for i in np.flatnonzero(self.saturated)]


def pseudo_inverse(Q: np.ndarray) -> np.ndarray:
    """Q# = Q^T (Q Q^T)^-1 (Eq. 8) of a full-row-rank Q."""
    return np.linalg.solve(Q @ Q.T, Q).T


def allocate_pseudo_inverse(Q: np.ndarray, Q_pinv: np.ndarray, wrench: np.ndarray,
                            lo: float, hi: float) -> AllocationResult:
    """Paper's allocation u = Q# w (Eq. 9), clipped to [lo, hi] for output."""
    w = np.asarray(wrench, dtype=float)
    raw = Q_pinv @ w
    u = np.clip(raw, lo, hi)
    achieved = Q @ u
    return AllocationResult(thrusts=u, requested=w, achieved=achieved, unallocated=w - achieved,
                            saturated=(raw <= lo) | (raw >= hi), method="pseudo_inverse",
                            raw=raw)


@dataclass
class ActiveSetResult:
    """Solution of one box + equality constrained QP."""

    u: np.ndarray
    state: np.ndarray  # (n,) int: -1 at lower bound, +1 at upper bound, 0 free (working set)
    iterations: int
    converged: bool


def active_set_qp(H: np.ndarray, g: np.ndarray, C: np.ndarray, d: np.ndarray, lo: np.ndarray,
                  hi: np.ndarray, u0: np.ndarray, state0: np.ndarray | None = None,
                  max_iter: int = 60, tol: float = 1e-11, prox: float = 0.0,
                  prox_rows: np.ndarray | None = None, prox_iter: int = 40
                  ) -> ActiveSetResult:
    """min 1/2 u^T H u + g^T u  s.t.  C u = d, lo <= u <= hi (H positive definite).

    Primal active-set method (Nocedal & Wright, Alg. 16.3) from a point ``u0`` inside the box
    with C u0 = d; ``state0`` is an initial working set of bounds (kept only where u0 sits on
    that bound and C stays full rank on the free variables). Blocking bounds are linearly
    independent of the working set, so every KKT system is nonsingular when C has full row rank;
    at degenerate points (more bounds touching u than the working set holds) optimality is
    decided with multipliers for all touching bounds (NNLS) and ties follow Bland's rule.

    Proximal-point mode (``prox`` > 0): H already contains ``prox * I`` and the linear term is
    ``g - prox * c`` with the centre c moved to each optimum until ``prox_rows @ u`` stops
    changing; this solves the merely semidefinite problem (H - prox I) exactly, without bias.
    """
    n = len(u0)
    u = np.clip(np.asarray(u0, dtype=float), lo, hi)
    state = np.zeros(n, dtype=int)
    if state0 is not None:
        state[(state0 < 0) & (u <= lo + tol)] = -1
        state[(state0 > 0) & (u >= hi - tol)] = 1
    m = C.shape[0]
    if m and np.any(state):  # a warm working set must leave C's free columns full row rank
        F = state == 0
        if F.sum() < m or np.linalg.matrix_rank(C[:, F]) < m:
            state[:] = 0
    u[state < 0] = lo[state < 0]
    u[state > 0] = hi[state > 0]
    centre = u.copy()
    g_eff = g - prox * centre
    ptol = 1e-9 * max(1.0, float(np.max(np.abs(lo))), float(np.max(np.abs(hi))))
    gscale = max(1.0, float(np.max(np.abs(g))) + float(np.max(np.abs(H))) * ptol * 1e9
                 + prox * ptol * 1e9)
    mtol = 1e-10 * gscale
    move_tol = 1e-10 * ptol * 1e9
    cache: dict[bytes, tuple] = {}  # per working set: indices, KKT inverse, sub-blocks
    prox_count = 0
    for it in range(1, max_iter + 1):
        free = state == 0
        key = free.tobytes()
        entry = cache.get(key)
        if entry is None:
            F = np.flatnonzero(free)
            Wb = np.flatnonzero(~free)
            nf = len(F)
            if nf < m:  # cannot happen for an independent working set; release a bound
                state[Wb[0]] = 0
                continue
            K = np.zeros((nf + m, nf + m))
            K[:nf, :nf] = H[np.ix_(F, F)]
            if m:
                K[:nf, nf:] = C[:, F].T
                K[nf:, :nf] = C[:, F]
            try:
                Kinv = np.linalg.inv(K)
            except np.linalg.LinAlgError:
                Kinv = np.linalg.pinv(K)
            entry = (F, Wb, nf, Kinv, H[np.ix_(F, Wb)], C[:, Wb], H[Wb], C[:, Wb].T, lo[F],
                     hi[F])
            cache[key] = entry
        F, Wb, nf, Kinv, H_FW, C_W, H_W, C_WT, loF, hiF = entry
        uW = u[Wb]
        rhs = np.concatenate([-(g_eff[F] + H_FW @ uW), d - C_W @ uW]) if m else \
            -(g_eff[F] + H_FW @ uW)
        sol = Kinv @ rhs
        uF = u[F]
        p = sol[:nf] - uF
        # ratio test against the bounds of the free variables
        with np.errstate(divide="ignore", invalid="ignore"):
            a = np.where(p < -ptol, (loF - uF) / p, np.where(p > ptol, (hiF - uF) / p, np.inf))
        amin = float(a.min()) if nf else np.inf
        if amin < 1.0:
            # Bland's rule against cycling at degenerate points: ties go to the smallest index
            k = int(np.flatnonzero(a <= amin + 1e-14)[0])
            # (a bound blocking a step larger than round-off is independent of the working set;
            # only the count can run out, when p is round-off at a degenerate point)
            if nf - 1 >= m:
                u[F] = uF + max(amin, 0.0) * p
                i = F[k]
                state[i] = -1 if p[k] < 0 else 1
                u[i] = lo[i] if state[i] < 0 else hi[i]
                continue
            sol[:nf] = uF  # the blocking bound depends on the working set: u is stationary
        u[F] = np.minimum(np.maximum(sol[:nf], loF), hiF)
        # multipliers of the bounds in the working set
        if len(Wb):
            grad_W = H_W @ u + g_eff[Wb]
            if m:
                grad_W = grad_W + C_WT @ sol[nf:]
            viol = np.where(state[Wb] < 0, -grad_W, grad_W)
            wrong = np.flatnonzero(viol > mtol)
            if len(wrong):
                grad = H @ u + g_eff
                if not _kkt_holds(grad, C, u, lo, hi, free, tol, gscale):
                    state[Wb[wrong[0]]] = 0  # Bland: release the smallest wrong-sign index
                    continue
        if prox > 0.0 and prox_count < prox_iter:
            moved = prox_rows @ (u - centre) if prox_rows is not None else u - centre
            if len(moved) and float(np.max(np.abs(moved))) > move_tol:
                centre = u.copy()
                g_eff = g - prox * centre
                prox_count += 1
                continue
        return ActiveSetResult(u, state, it, True)
    return ActiveSetResult(u, state, max_iter, False)


def _kkt_holds(grad: np.ndarray, C: np.ndarray, u: np.ndarray, lo: np.ndarray, hi: np.ndarray,
               free: np.ndarray, tol: float, scale: float) -> bool:
    """Optimality at a degenerate point: multipliers for *all* bounds touching u (not only the
    working set) with the right signs, found by NNLS. False when no bound outside the working
    set touches u (the working-set multipliers were already conclusive).

    -grad = C^T lam + D mu with lam free and mu >= 0 (D: +-unit columns of the touching
    bounds); lam is eliminated by projecting onto the null space of C, leaving an NNLS in mu."""
    at_lo = u <= lo + tol
    at_hi = u >= hi - tol
    if not np.any((at_lo | at_hi) & free):
        return False
    idx = np.flatnonzero(at_lo | at_hi)
    D = np.zeros((len(u), len(idx)))
    D[idx, np.arange(len(idx))] = np.where(at_lo[idx], 1.0, -1.0)
    r = -grad
    if C.shape[0]:
        Qc = np.linalg.qr(C.T)[0]  # orthonormal basis of range(C^T)
        D = D - Qc @ (Qc.T @ D)
        r = r - Qc @ (Qc.T @ r)
    _, resid = nnls(D, r)
    return bool(resid <= 1e-9 * scale)


def nnls(A: np.ndarray, b: np.ndarray, max_iter: int | None = None) -> tuple[np.ndarray, float]:
    """min ||A x - b|| s.t. x >= 0 (Lawson & Hanson 1974, Alg. NNLS): (x, residual norm).

    Finite active-set method; each passive-set subproblem is a least-squares solve (minimum
    norm for dependent columns). ``max_iter`` defaults to 3 times the number of columns."""
    m, n = A.shape
    x = np.zeros(n)
    passive = np.zeros(n, dtype=bool)
    tol = 10.0 * np.finfo(float).eps * max(m, n) * max(1.0, float(np.abs(A).sum(axis=0).max(
        initial=0.0)))
    limit = 3 * n if max_iter is None else max_iter
    w = A.T @ b
    for _ in range(limit):
        cand = np.flatnonzero(~passive & (w > tol))
        if not len(cand):
            break
        passive[cand[np.argmax(w[cand])]] = True
        for _ in range(limit):
            z = np.zeros(n)
            P = np.flatnonzero(passive)
            z[P] = np.linalg.lstsq(A[:, P], b, rcond=None)[0]
            neg = P[z[P] <= tol]
            if not len(neg):
                break
            step = x[neg] - z[neg]  # > 0 but for round-off
            alpha = float(np.min(np.where(step > 0.0, x[neg] / np.maximum(step, 1e-300), 0.0)))
            x = x + alpha * (z - x)
            passive &= x > tol
            x[~passive] = 0.0
        else:
            z = x
        x = z
        w = A.T @ (b - A @ x)
    return x, float(np.linalg.norm(A @ x - b))


@dataclass
class BoundedAllocator:
    """Prioritised allocation inside [lo, hi] (module doc). ``prox``: DAQP's proximal weight on
    the least-squares levels; ``eps``, ``prox_iter``, ``max_iter``: the active-set fallback's."""

    lo: float
    hi: float
    priorities: tuple[tuple[int, ...], ...] = PRIORITIES
    eps: float = 1e-5
    prox_iter: int = 40
    max_iter: int = 200
    prox: float = 1e-6
    _was_infeasible: bool = field(default=False, repr=False)
    _warm: tuple[np.ndarray, ...] | None = field(default=None, repr=False)
    _n: int = field(default=0, repr=False)
    _level_cache: tuple | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.lo, self.hi = float(self.lo), float(self.hi)
        self._setup(8)
        self.warm_up()

    def warm_up(self, n: int = 8) -> None:
        """Run every solver path once on a synthetic ring of ``n`` tilted rotors (saturated,
        infeasible, degenerate KKT check), so that the first saturated control cycle finds
        numpy's linear-algebra routines initialised; the allocator's state is left as new."""
        Q = _synthetic_q(n)
        mid = 0.5 * (self.lo + self.hi)
        span = self.hi - self.lo
        u = np.full(n, mid)
        u[0], u[1] = self.lo, self.hi
        w_sat = Q @ u
        w_inf = w_sat + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 10.0 * span])
        for w in (w_sat, w_inf, w_inf * 1.001, w_sat):
            self.solve(Q, w)
        lo, hi = np.full(n, self.lo), np.full(n, self.hi)
        active_set_qp(np.eye(n), -u, Q[:2], Q[:2] @ u, lo, hi, u, max_iter=5)
        _kkt_holds(np.ones(n), Q[:2], np.where(np.arange(n) % 2, hi, lo), lo, hi,
                   np.ones(n, dtype=bool), 1e-9, 1.0)
        self._was_infeasible = False
        self._warm = None

    def solve(self, Q: np.ndarray, wrench: np.ndarray, Q_pinv: np.ndarray | None = None
              ) -> AllocationResult:
        """Thrusts (n,) within the bounds for ``wrench`` (6,) with allocation matrix ``Q``."""
        w = np.asarray(wrench, dtype=float)
        pinv = pseudo_inverse(Q) if Q_pinv is None else Q_pinv
        u_p = pinv.dot(w)  # (pinv @ w: the same BLAS product, without matmul's dispatch)
        lo, hi = self.lo, self.hi
        ul = u_p.tolist()
        # all(lo <= x <= hi for x in ul): a NaN makes the sum NaN (and an inf fails a bound)
        if lo <= min(ul, default=lo) and max(ul, default=hi) <= hi and not math.isnan(sum(ul)):
            self._was_infeasible = False
            self._warm = None
            return self._result(Q, w, u_p, 0, ul)
        got = self._solve_daqp(Q, w) if np.isfinite(w).all() else None
        if got is None:
            return self._solve_active_set(Q, w, u_p)
        u, iters = got
        self._warm = None
        return self._result(Q, w, u, iters)

    def _qp(self, level: int, H: np.ndarray, f: np.ndarray, C: np.ndarray, d: np.ndarray,
            eps_prox: float) -> tuple[np.ndarray, int] | None:
        """min 1/2 u^T H u + f^T u s.t. C u = d, lo <= u <= hi with DAQP on the level's
        preallocated buffers: (u clipped to the box, iterations), None unless optimal."""
        A, bu, bl, sense = self._buf[level]
        m = len(d)
        A[:] = C
        bu[self._n:] = d
        bl[self._n:] = d
        x, _, flag, info = daqp.solve(H, f, A, bu, bl, sense, eps_prox=eps_prox,
                                      primal_tol=PTOL if eps_prox == 0.0 else PTOL_PROX)
        if flag != 1 or m and not _ALL(np.isfinite(x)):
            return None
        return np.minimum(np.maximum(x, self.lo), self.hi), int(info["iterations"])

    def _solve_daqp(self, Q: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, int] | None:
        """Levels 0-4 (module doc) with DAQP; None when a level is not solved to optimality
        (the caller then uses the exact active-set method)."""
        n = Q.shape[1]
        if n != self._n:
            self._setup(n)
        iters = 0
        if not self._was_infeasible:  # level 0: the whole wrench, minimum-norm thrusts
            got = self._qp(0, self._eye, self._zero, Q, w, 0.0)
            if got is not None:
                return got
        u = None
        for k, (idx, AkT, H, C) in enumerate(self._levels(Q), start=1):
            got = self._qp(k, H, -(AkT @ w[idx]), C,
                           C @ u if u is not None else self._zero[:0], self.prox)
            if got is None:
                return None
            u, it = got
            iters += it
        target = Q @ u
        scale = max(1.0, float(_MAX(np.abs(w))))
        self._was_infeasible = not bool(_MAX(np.abs(target - w)) <= 1e-9 * scale)
        got = self._qp(len(self.priorities) + 1, self._eye, self._zero, Q, target, 0.0)
        if got is not None and float(_MAX(np.abs(Q @ got[0] - target))) <= 1e-7 * scale:
            u, it = got
            iters += it
        return u, iters

    def _levels(self, Q: np.ndarray) -> list[tuple[list[int], np.ndarray, np.ndarray,
                                                     np.ndarray]]:
        """Per priority level: (its rows, A_k^T, A_k^T A_k, the rows of the levels above) of
        ``Q`` (A_k = Q[rows]); kept for a read-only ``Q`` (a form's matrix: the same while the
        form holds)."""
        c = self._level_cache
        if c is not None and c[0] is Q:
            return c[1]
        levels = []
        rows: list[int] = []
        for level in self.priorities:
            idx = list(level)
            Ak = Q[idx]
            levels.append((idx, Ak.T, Ak.T @ Ak, Q[rows]))
            rows = rows + idx
        self._level_cache = None if Q.flags.writeable else (Q, levels)
        return levels

    def _setup(self, n: int) -> None:
        """DAQP buffers per level (constraint matrix, bounds, sense; the first n entries are
        the thrust bounds, the rest equality rows): made once, filled in place per call."""
        self._n = n
        self._eye = np.eye(n)
        self._zero = np.zeros(n)
        sizes = [6, *np.cumsum([0, *map(len, self.priorities)])[:-1].tolist(), 6]
        self._buf = []
        for m in sizes:
            sense = np.zeros(n + m, dtype=np.intc)
            sense[n:] = 5  # equality
            bu = np.full(n + m, self.hi)
            bl = np.full(n + m, self.lo)
            self._buf.append((np.zeros((m, n)), bu, bl, sense))

    def _solve_active_set(self, Q: np.ndarray, w: np.ndarray, u_p: np.ndarray
                          ) -> AllocationResult:
        """Levels 0-4 with the exact primal active-set method (fallback of the DAQP path)."""
        n = Q.shape[1]
        lo, hi = np.full(n, self.lo), np.full(n, self.hi)
        iters = 0
        if self._warm is not None and self._similar(Q, w):
            # warm start from the previous call (consecutive control cycles are alike)
            u, state = self._warm[0].copy(), self._warm[1].copy()
        else:  # the clipped pseudo-inverse and the bounds it violates
            u = np.clip(u_p, lo, hi)
            state = np.where(u_p < self.lo, -1, np.where(u_p > self.hi, 1, 0))
        scale = max(1.0, float(np.max(np.abs(w))))
        feasible = False
        if not self._was_infeasible:  # level 0: is the whole wrench feasible?
            u, state, it = self._min_residual(Q, w, np.zeros((0, n)), np.zeros(0), u, state,
                                              lo, hi)
            iters += it
            feasible = bool(np.max(np.abs(Q @ u - w)) <= 1e-9 * scale)
        if not feasible:
            rows: list[int] = []
            for level in self.priorities:
                C = Q[rows]
                d = C @ u
                A = Q[list(level)]
                u, state, it = self._min_residual(A, w[list(level)], C, d, u, state, lo, hi)
                iters += it
                rows.extend(level)
            target = Q @ u
            feasible = bool(np.max(np.abs(target - w)) <= 1e-9 * scale)
        else:
            target = w
        # after an infeasible wrench, go straight to the hierarchy next time (it also finds
        # feasible wrenches, with more levels)
        self._was_infeasible = not feasible
        # level 4: minimum-norm thrusts achieving the result
        res = active_set_qp(np.eye(n), np.zeros(n), Q, target, lo, hi, u, state,
                            max_iter=self.max_iter)
        iters += res.iterations
        if res.converged and np.max(np.abs(Q @ res.u - target)) <= 1e-9 * scale:
            u, state = res.u, res.state
        u = np.clip(u, lo, hi)
        self._warm = (u.copy(), state.copy(), Q.copy(), w.copy())
        return self._result(Q, w, u, iters)

    def _similar(self, Q: np.ndarray, w: np.ndarray) -> bool:
        """The previous call's Q and wrench are close to these (warm start helps)."""
        _, _, Q0, w0 = self._warm  # type: ignore[misc]
        return (Q0.shape == Q.shape and float(np.max(np.abs(Q - Q0))) <= 0.05
                and float(np.linalg.norm(w - w0)) <= 0.1 * max(1.0, float(np.linalg.norm(w))))

    def _min_residual(self, A: np.ndarray, b: np.ndarray, C: np.ndarray, d: np.ndarray,
                      u: np.ndarray, state: np.ndarray | None, lo: np.ndarray, hi: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, int]:
        """min ||A u - b||^2 s.t. C u = d and the box (proximal-point active-set QP)."""
        n = len(u)
        AtA = A.T @ A
        eps = self.eps * max(1.0, float(np.trace(AtA)) / n)
        res = active_set_qp(AtA + eps * np.eye(n), -(A.T @ b), C, d, lo, hi, u, state,
                            max_iter=self.max_iter, prox=eps, prox_rows=A,
                            prox_iter=self.prox_iter)
        return res.u, res.state, res.iterations

    def _result(self, Q: np.ndarray, w: np.ndarray, u: np.ndarray, iters: int,
                u_list: list[float] | None = None) -> AllocationResult:
        """The result for thrusts ``u`` (``u_list``: their values as floats, if known, none
        NaN)."""
        achieved = Q.dot(u)  # (Q @ u, as in solve)
        tol = 1e-9 * max(1.0, abs(self.hi))
        a, b = self.lo + tol, self.hi - tol
        if u_list is not None and a < min(u_list, default=b) and max(u_list, default=a) < b:
            # (the in-range thrusts of the fast path, no NaN: none saturated, as in most cycles)
            saturated = np.zeros(len(u_list), dtype=bool)
        else:
            saturated = np.array([x <= a or x >= b for x in (u.tolist() if u_list is None
                                                               else u_list)], dtype=bool)
        return AllocationResult(thrusts=u, requested=w, achieved=achieved,
                                unallocated=w - achieved, saturated=saturated,
                                method="bounded", iterations=iters)


def _synthetic_q(n: int, radius: float = 0.3, tilt: float = 0.3, kappa: float = 0.02
                 ) -> np.ndarray:
    """(6, n) allocation matrix of n rotors on a circle, tilted alternately about the radius
    (a full-rank stand-in for a ring form, used by :meth:`BoundedAllocator.warm_up`)."""
    a = 2.0 * np.pi * np.arange(n) / n
    s = np.where(np.arange(n) % 2, 1.0, -1.0)
    p = np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros(n)])
    t = np.stack([-np.sin(a), np.cos(a), np.zeros(n)])  # tangent
    d = np.cos(tilt) * np.array([[0.0], [0.0], [1.0]]) + np.sin(tilt) * s * t
    return np.vstack([d, np.cross(p.T, d.T).T + kappa * s * d])


class Allocator:
    """Per-cycle allocation with a singularity guard: ``update(Q)`` then ``allocate(w)``."""

    def __init__(self, thrust_min: float, thrust_max: float, method: str = "bounded",
                 min_manipulability: float = 0.1) -> None:
        if method not in METHODS:
            raise ValueError(f"allocation method must be one of {METHODS}, got {method!r}")
        if not (min_manipulability >= 0.0):
            raise ValueError(f"min_manipulability must be >= 0, got {min_manipulability}")
        self.lo, self.hi = float(thrust_min), float(thrust_max)
        self.method = method
        self.min_manipulability = float(min_manipulability)
        self.bounded = BoundedAllocator(self.lo, self.hi)
        self.Q: np.ndarray | None = None  # last good allocation matrix
        self.Q_pinv: np.ndarray | None = None
        self.manipulability = float("nan")  # of the latest form given to update()
        self.singular = True  # the latest form was rejected (or none was given yet)
        # (Q, Q_pinv, w offered, manipulability, accepted, min_manipulability) of the last offer
        self._last_offer: tuple | None = None

    @property
    def ready(self) -> bool:
        """True once a good allocation matrix has been seen."""
        return self.Q is not None

    def update(self, Q: np.ndarray, Q_pinv: np.ndarray | None = None,
               manipulability: float | None = None) -> bool:
        """Offer the current form's Q; keep it when w >= min_manipulability. Returns accepted."""
        last = self._last_offer
        if (last is not None and Q is last[0] and Q_pinv is last[1] and manipulability == last[2]
                and self.min_manipulability == last[5] and not Q.flags.writeable
                and (Q_pinv is None or not Q_pinv.flags.writeable)):
            # the same read-only (cached) form and threshold as last time: the same decision
            self.manipulability = last[3]
            self.singular = not last[4]
            return last[4]
        ok = self._update(Q, Q_pinv, manipulability)
        self._last_offer = (Q, Q_pinv, manipulability, self.manipulability, ok,
                            self.min_manipulability)
        return ok

    def _update(self, Q: np.ndarray, Q_pinv: np.ndarray | None,
                manipulability: float | None) -> bool:
        w = manipulability
        if w is None:
            d = float(np.linalg.det(Q @ Q.T))
            w = float(np.sqrt(d)) if d > 0.0 else 0.0
        self.manipulability = float(w)
        ok = bool(np.isfinite(Q).all()) and w >= self.min_manipulability and w > 0.0
        if ok:  # own read-only copies (the bounded allocator keeps what it derives from Q)
            pinv = Q_pinv if Q_pinv is not None and np.isfinite(Q_pinv).all() else None
            self.Q = np.array(Q, dtype=float)
            self.Q_pinv = pseudo_inverse(self.Q) if pinv is None else np.array(pinv)
            self.Q.flags.writeable = False
            self.Q_pinv.flags.writeable = False
        self.singular = not ok
        return ok

    def allocate(self, wrench: np.ndarray) -> AllocationResult:
        """Thrusts for ``wrench`` with the last good Q (zeros, all unallocated, if none yet)."""
        w = np.asarray(wrench, dtype=float)
        if self.Q is None or self.Q_pinv is None:
            raise RuntimeError("no valid allocation matrix yet (call update with a good form)")
        if self.method == "pseudo_inverse":
            res = allocate_pseudo_inverse(self.Q, self.Q_pinv, w, self.lo, self.hi)
        else:
            res = self.bounded.solve(self.Q, w, self.Q_pinv)
        res.singular = self.singular
        res.manipulability = self.manipulability
        return res
