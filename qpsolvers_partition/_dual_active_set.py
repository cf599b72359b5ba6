"""Goldfarb and Idnani's dual active-set method, for small dense QPs with inequalities.

Every other path lifts G x <= h to G x + s = h, s >= 0 (``_inequalities``):
the slacks have no curvature, so P turns singular and the problem goes to the
augmented Lagrangian or the proximal loop, whose sparse machinery costs
milliseconds even on qpsolvers' three-variable README example (5.3 ms, DAQP
0.02 ms). Where P is definite on x and the problem is small and dense, this
module finds the active set instead, as quadprog does: it starts from the
minimiser under the equality rows alone, adds the most violated inequality
(bounds count as rows), and moves x and the multipliers along the direction
that keeps every active row tight and the multipliers of the active
inequalities nonnegative, dropping a row whose multiplier reaches zero first.
Each step raises the dual objective, so no active set repeats and the method
ends (Goldfarb and Idnani, Math. Programming 27, 1983).

The answer is checked, not trusted: the active set becomes a partition of
the lifted problem, whose candidates (the iterate itself, then the exact
solves of ``_polish`` on it) are accepted only if their relative residuals
meet ``tol`` (``_residuals.partition_residual``, as on every path). Anything
else (P not definite, rows dependent, an infeasible-looking step, the step
limit, candidates that miss) returns None and the usual path runs, with its
certificates.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.sparse as spa
from scipy.linalg import lapack

from . import _deadline
from ._active_set import Result
from ._box import Partition
from ._polish import polish
from ._residuals import partition_residual
from ._validation import BoxQP

try:  # the compiled steps (optional, as ``_lean``: numpy's where not built)
    from . import _dual_kernel
except ImportError:  # pragma: no cover - a build without the kernel
    _dual_kernel = None

# Largest number of original variables, and of inequality rows (bounds
# included), on this path: n = 500 with 1000 rows took 1.7 s (806 steps;
# the slack path 22.6 s, PIQP 0.18 s), n = 300 with 200 rows 70 ms (the
# slack path 300 ms).
MAX_N = 500
MAX_ROWS = 1000
# Violation of a row, relative to its terms, treated as rounding.
VIOLATION_TOL = 1e-13
# Diagonal of the pivoted QR of E', relative to its largest, below which a
# row counts as dependent on the others.
RANK_TOL = 1e-12
# New pivot of S, relative to the squared norm of its column, below which
# an active row counts as dependent on the others.
PIVOT_TOL = 1e-14
# Active rows up to which a leaving row's S is refactored rather than updated.
REFACTOR_MAX = 64
# A polish's residual that no other polish is tried to improve on.
EXACT = 1e-14
# Steps allowed, per inequality row: 0.8-1.7 on random problems, 4.3 and
# 4.8 on two of a sweep's with P's condition near 1e6 and rows scaled by
# 1e+-6, where rounding makes the path long (cut at 3 they went to the slack
# path, which stalled).
STEPS_PER_ROW = 6


def solve_dual_active_set(qp: BoxQP, tol: float) -> Result | None:
    """The exact solution of a small dense QP with inequalities, or None (use another path)."""
    ineq = qp.ineq
    if ineq is None or qp.nonconvexity or ineq.n > MAX_N:
        return None
    n, k = ineq.n, ineq.kept.size
    m = qp.m - k
    lb, ub = qp.lb[:n], qp.ub[:n]
    if qp.diag is not None:
        P = np.diag(qp.diag[:n])
    elif spa.issparse(qp.P):
        return None
    else:
        P = qp.P[:n, :n]
    _deadline.check()
    L, info = lapack.dpotrf(P, lower=1, clean=1)
    if info != 0 or L.diagonal().min(initial=1.0) ** 2 <= 1e-12 * P.diagonal().max(initial=1.0):
        return None
    A = qp.A.toarray() if spa.issparse(qp.A) else qp.A
    pinned = lb == ub
    E = np.vstack([A[:m, :n], _unit_rows(np.flatnonzero(pinned), n)])
    keep = _independent_rows(E)
    E, e = E[keep], np.concatenate([qp.b[:m], lb[pinned]])[keep]
    C, c, kind = _inequality_rows(A[m:, :n], qp.b[m:], lb, ub, pinned)
    if C.shape[0] > MAX_ROWS:
        return None
    found = _goldfarb_idnani(L, qp.q[:n], E, e, C, c, STEPS_PER_ROW * C.shape[0] + 10)
    if found is None:
        return None
    x, u, active, steps = found
    part = _partition(qp, n, active, kind, pinned)
    y = _lifted_multipliers(qp.m, m, keep, u, active, kind)
    x = np.clip(np.where(part.lower[:n], lb, np.where(part.upper[:n], ub, x)), lb, ub)
    # The lifted slacks: G x + w s = h (``_inequalities``).
    s = np.where(part.lower[n:], 0.0, np.maximum(qp.b[m:] - A[m:, :n] @ x, 0.0) / ineq.weights)
    best, residual = _best_answer(qp, part, np.concatenate([x, s]), y)
    if not residual <= tol:
        return None
    return Result("optimal", *best, steps, part, ["dual_active_set"], residual=residual)


def _lifted_multipliers(rows: int, m: int, keep, u, active: list, kind) -> np.ndarray:
    """y of the lifted rows: the kept equalities' multipliers, then the active rows of G's."""
    y = np.zeros(rows)
    equalities = keep < m  # the others are pinned variables: their z_box follows
    y[keep[equalities]] = u[: keep.size][equalities]
    for j, multiplier in zip(active, u[keep.size :], strict=True):
        if kind[j] >= 0:
            y[m + kind[j]] = multiplier
    return y


def _best_answer(qp: BoxQP, part: Partition, x: np.ndarray, y: np.ndarray) -> tuple:
    """((x, y), residual): the iterate, else the better polish, on the lifted partition.

    The polish directly first (it rounds best of the two, 1.8e-14 against
    9e-13 seen for the refinement from y), then refined from y, which also
    solves systems made singular by dependent rows. With P's condition near
    1e6 and rows scaled by 1e+-6 the iterate itself met 1e-14 to 1e-11
    where both polishes missed 1e-12.
    """
    best, residual = (x, y), partition_residual(qp, x, y, part)
    for start in (None, y):
        if residual <= EXACT:
            break
        polished = polish(qp, x, part, start)
        if polished is not None:
            found = partition_residual(qp, *polished, part)
            if found < residual:
                best, residual = polished, found
    return best, residual


def _independent_rows(E: np.ndarray) -> np.ndarray:
    """Indices of a largest set of linearly independent rows of E (pivoted QR of E').

    The rows left out are combinations of the kept ones: consistent or not,
    the polish of the whole lifted problem, which has them all, decides.
    """
    if E.shape[0] == 0:
        return np.zeros(0, dtype=int)
    # Well-conditioned rows (pivots of E E' above 1e-12 of its largest
    # diagonal entry: cond(E) below about 1e6; exactly dependent rows leave a
    # pivot at rounding, 1e-16) need no QR: 80 of the README example's 430 us
    # went to it.
    gram = E @ E.T
    factor, info = lapack.dpotrf(gram, lower=1, clean=0)
    if info == 0 and factor.diagonal().min() ** 2 > 1e-12 * gram.diagonal().max():
        return np.arange(E.shape[0])
    _, R, order = scipy.linalg.qr(E.T, mode="economic", pivoting=True)
    diagonal = np.abs(np.diag(R))
    rank = int(np.count_nonzero(diagonal > RANK_TOL * diagonal.max(initial=0.0)))
    return np.sort(order[:rank])


def _inequality_rows(G, h, lb, ub, pinned):
    """Rows C x <= c: G, then x_i <= ub_i and -x_i <= -lb_i; ``kind`` names each row.

    ``kind`` holds the row of G (>= 0), or -1 - i for an upper bound of x_i
    and -1 - n - i for a lower one. Pinned variables are equality rows.
    """
    n = lb.size
    upper = np.flatnonzero(np.isfinite(ub) & ~pinned)
    lower = np.flatnonzero(np.isfinite(lb) & ~pinned)
    C = np.vstack([G, _unit_rows(upper, n), _unit_rows(lower, n, -1.0)])
    c = np.concatenate([h, ub[upper], -lb[lower]])
    kind = np.concatenate([np.arange(G.shape[0]), -1 - upper, -1 - n - lower])
    return C, c, kind


def _unit_rows(columns: np.ndarray, n: int, sign: float = 1.0) -> np.ndarray:
    """The rows sign e_j' of the identity for j in ``columns``, without an n x n identity."""
    rows = np.zeros((columns.size, n))
    rows[np.arange(columns.size), columns] = sign
    return rows


def _partition(qp: BoxQP, n: int, active: list, kind: np.ndarray, pinned) -> Partition:
    """The lifted problem's partition: active bounds of x, and slacks of active rows at 0."""
    lower = np.zeros(qp.n, dtype=bool)
    upper = np.zeros(qp.n, dtype=bool)
    lower[:n] = pinned
    for j in active:
        row = int(kind[j])
        if row >= 0:
            lower[n + row] = True
        elif row >= -n:
            upper[-1 - row] = True
        else:
            lower[-1 - n - row] = True
    return Partition(lower, upper & ~lower)


def _goldfarb_idnani(L, q, E, e, C, c, max_steps: int):
    """(x, u, active rows, steps) of min 1/2 x'LL'x + q'x, E x = e, C x <= c; or None.

    ``u`` holds the multipliers of E's rows, then those of the active rows.

    None when the equality rows look dependent, the problem looks infeasible
    or ``max_steps`` pass: the caller's other paths decide those. The
    compiled kernel's steps where it was built, else numpy's.
    """
    if _dual_kernel is None:
        return _numpy_goldfarb_idnani(L, q, E, e, C, c, max_steps)
    n = L.shape[0]
    J_eq = _lower_solve(L, E.T) if E.shape[0] else np.zeros((n, 0))
    W = _lower_solve(L, C.T) if C.shape[0] else np.zeros((n, 0))
    row_size = np.abs(C) @ np.ones(n)
    return _dual_kernel.goldfarb_idnani(
        L, q, J_eq, E, e, W, C, c, row_size, max_steps,
        VIOLATION_TOL, PIVOT_TOL, REFACTOR_MAX, _deadline.check,
    )  # fmt: skip


def _numpy_goldfarb_idnani(L, q, E, e, C, c, max_steps: int):
    """:func:`_goldfarb_idnani` in numpy (``_dual_kernel.pyx`` takes the same steps)."""
    eq = E.shape[0]
    factor = ActiveFactor(E.shape[1], eq + C.shape[0])
    # Equality rows that look dependent once scaled by P: the usual path.
    J_eq = _lower_solve(L, E.T) if eq else np.zeros((E.shape[1], 0))
    if not all(factor.append(column) for column in J_eq.T):
        return None
    x, u = _constrained_minimiser(L, q, factor, e, E)
    # W holds L^-1 C' for every inequality row: the columns of J that rows
    # bring when they become active.
    active: list = []
    row_size = np.abs(C) @ np.ones(C.shape[1])
    W = _lower_solve(L, C.T) if C.shape[0] else np.zeros((C.shape[1], 0))
    steps = 0
    while True:
        violation = C @ x - c
        scale = row_size * float(np.abs(x).max(initial=0.0)) + np.abs(c) + np.finfo(float).tiny
        relative = violation / scale
        relative[active] = -np.inf
        j = int(np.argmax(relative)) if relative.size else -1
        if j < 0 or relative[j] <= VIOLATION_TOL:
            return x, u, active, steps
        w = W[:, j]
        lam_j = 0.0
        while True:
            steps += 1
            if steps > max_steps:
                return None
            _deadline.check()
            r, Jr = factor.project(w)
            d = _upper_solve(L, Jr - w)
            # C_j d = -(w'w - w'J S^-1 J'w): minus the new pivot of S.
            slope = float(C[j] @ d)
            gap = float(C[j] @ x - c[j])
            full = gap / -slope if slope < -1e-14 * float(w @ w) else np.inf
            ineq_r = r[eq:]
            blocking = np.flatnonzero(ineq_r > 0.0)
            partial, drop = np.inf, -1
            if blocking.size:
                ratios = u[eq:][blocking] / ineq_r[blocking]
                drop = int(blocking[np.argmin(ratios)])
                partial = float(ratios.min())
            t = min(full, partial)
            if not np.isfinite(t):
                return None  # no step restores row j: infeasible, for the usual path to prove
            x = x + t * d
            u = u - t * r
            lam_j += t
            if full <= partial:
                if not factor.append(w):
                    return None
                active.append(j)
                u = np.concatenate([u, [lam_j]])
                break
            if not factor.remove(eq + drop):
                return None
            del active[drop]
            u = np.delete(u, eq + drop)


class ActiveFactor:
    """J = L^-1 N' of the active rows N and the lower Cholesky factor F of S = J'J.

    Rows join and leave one at a time: F gains a row when one joins (O(nk)
    instead of a fresh factor's O(k^2 n + k^3) each step) and is refactored
    or updated when one leaves.
    """

    def __init__(self, n: int, rows: int):
        """Room for ``rows`` columns of length n; no column yet."""
        self.J = np.zeros((n, rows))
        self.F = np.zeros((rows, rows))
        self.k = 0

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """S^-1 rhs."""
        k = self.k
        return lapack.dpotrs(self.F[:k, :k], rhs, lower=1)[0] if k else np.zeros(0)

    def project(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(r, J r) with r = S^-1 J'w."""
        J = self.J[:, : self.k]
        r = self.solve(J.T @ w)
        return r, J @ r

    def append(self, w: np.ndarray) -> bool:
        """Add the column w; False when it depends on the others (to rounding)."""
        k = self.k
        f = _lower_solve(self.F[:k, :k], self.J[:, :k].T @ w) if k else np.zeros(0)
        pivot = float(w @ w) - float(f @ f)
        if not pivot > PIVOT_TOL * float(w @ w):
            return False
        self.J[:, k] = w
        self.F[k, :k] = f
        self.F[k, k] = np.sqrt(pivot)
        self.k = k + 1
        return True

    def remove(self, i: int) -> bool:
        """Drop column i: S loses a row and a column (False if S is then not definite).

        Up to ``REFACTOR_MAX`` columns LAPACK refactors J'J (O(k^2 n) flops);
        beyond, F loses row i and its trailing block takes a rank-one update
        (O(k^2) flops, but k Python steps).
        """
        k = self.k - 1
        J, F = self.J, self.F
        J[:, i:k] = J[:, i + 1 : k + 1]
        self.k = k
        if k <= REFACTOR_MAX:
            F[:] = 0.0
            if k == 0:
                return True
            factor, info = lapack.dpotrf(J[:, :k].T @ J[:, :k], lower=1, clean=1)
            F[:k, :k] = factor
            return info == 0
        tail = F[i + 1 : k + 1, i].copy()
        F[i:k, :] = F[i + 1 : k + 1, :]
        F[:, i:k] = F[:, i + 1 : k + 1]
        F[k, :] = 0.0
        F[:, k] = 0.0
        return _rank_one_update(F[i:k, i:k], tail)


def _rank_one_update(F: np.ndarray, v: np.ndarray) -> bool:
    """Overwrite the lower triangular F (a view) with G, G G' = F F' + v v'."""
    v = v.copy()
    for j in range(v.size):
        if not F[j, j] > 0.0:
            return False
        r = float(np.hypot(F[j, j], v[j]))
        c, s = r / F[j, j], v[j] / F[j, j]
        F[j, j] = r
        F[j + 1 :, j] = (F[j + 1 :, j] + s * v[j + 1 :]) / c
        v[j + 1 :] = c * v[j + 1 :] - s * F[j + 1 :, j]
    return True


def _constrained_minimiser(L, q, factor: ActiveFactor, e, E):
    """x minimising 1/2 x'LL'x + q'x with E x = e, and its multipliers u.

    ``factor`` holds E's rows (J = L^-1 E'): P x + q + E'u = 0 and E x = e
    give S u = E x_0 - e with x_0 = -P^-1 q, the free minimiser.
    """
    x = -_upper_solve(L, _lower_solve(L, q))
    if E.shape[0] == 0:
        return x, np.zeros(0)
    u = factor.solve(E @ x - e)
    return x - _upper_solve(L, factor.J[:, : factor.k] @ u), u


def _lower_solve(L, B):
    return lapack.dtrtrs(L, B, lower=1)[0]


def _upper_solve(L, B):
    return lapack.dtrtrs(L, B, lower=1, trans=1)[0]
