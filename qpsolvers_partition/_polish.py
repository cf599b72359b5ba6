"""The exact KKT solution of the original problem on a partition (the *polish*).

Both iterations for a semidefinite P (``_alm`` and ``_proximal``) only
identify a partition; the answer they return is the solution of the original
problem's KKT system on it, found here, and accepted only when its relative
residuals (``_residuals.partition_residual``) meet ``Settings.tol``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as spa
import scipy.sparse.linalg as spla
from scipy.linalg import lapack

from ._box import Partition
from ._kkt import (
    SPARSE_MIN_ROWS,
    clip_to_box,
    partition_system,
    refine,
    refined_solve,
    solve_augmented,
    weighted_gram,
)
from ._sparse_products import times, times_transpose
from ._validation import SINGULAR_TOL, BoxQP

# Residual of a row, relative to the largest row term, that rounding explains.
ROW_ROUNDING = 1e-12
# Residual below which polish is tried on the snapped partition, and the
# distance to a bound (relative to max |x|) that counts as at the bound.
POLISH_BELOW = 1e-6
NEAR_BOUND = 1e-9


def polish(
    qp: BoxQP, x: np.ndarray, part: Partition, y: np.ndarray | None = None, augmented=False
) -> tuple | None:
    """KKT solution of the original problem on a partition, or None.

    The solution of :func:`solve_on_partition`, when it lies in the box (to
    rounding, then clipped).
    """
    solved = solve_on_partition(qp, x, part, y, augmented)
    if solved is None:
        return None
    x = clip_to_box(solved[0], qp.lb, qp.ub)
    return None if x is None else (x, solved[1])


def refine_on_partition(
    qp: BoxQP, x: np.ndarray, part: Partition, y: np.ndarray, approximate_inverse
) -> tuple | None:
    """:func:`solve_on_partition` by iterative refinement from (x, y), without a factorisation.

    ``approximate_inverse`` maps a residual of the whole KKT system (n + m,
    zero on the fixed variables) to a correction; the interior point
    method's factorisation with the partition's weights is one
    (``_interior._partition_inverse``: a factorisation in the order and
    analysis it already has, its own rounding, not the fresh factor's of
    :func:`solve_on_partition`). The answer passes the same refinement test
    as that function's; None otherwise. The free variables may leave the box.
    """
    free = part.free
    index = np.flatnonzero(free)
    k, n = index.size, qp.n
    if k == 0:
        return None
    x = x.copy()
    x[~free] = np.where(part.lower, qp.lb, qp.ub)[~free]
    K = _PartitionMatrix(qp.diag, qp.P, qp.A, index, n)
    top, bottom = K.right_hand_side(qp.q, qp.b, np.where(free, 0.0, x))

    def solve(r: np.ndarray) -> np.ndarray:
        full = np.zeros(n + r.size - k)
        full[index], full[n:] = r[:k], r[k:]
        c = approximate_inverse(full)
        return np.concatenate([c[index], c[n:]])

    rhs = np.concatenate([top, bottom])
    sol = refine(K, K.absolute(), solve, rhs, np.concatenate([x[index], y]))
    if sol is None:
        return None
    x[index], y = sol[:k], sol[k:]
    slacks = _free_slacks(qp, free)
    if slacks is not None:
        # As in :func:`solve_on_partition`: a free slack's row multiplier
        # from its stationarity, and the slack from its row, each by one
        # division (QGROW7, QGROW22: the absolute gap of the terms of 1e8).
        cols, rows, a = slacks
        y[rows] = -qp.q[cols] / a
        _slacks_from_their_rows(x, qp.A[rows], qp.b[rows], cols, a)
    return x, y


class _PartitionMatrix:
    """[[P_FF, A_F'], [A_F, 0]] as products with P and A: no submatrix is formed."""

    def __init__(self, diag, P, A, index: np.ndarray, n: int):
        self.diag, self.P, self.A, self.index, self.n = diag, P, A, index, n
        # A refinement takes a few products a step: closures without scipy's dispatch.
        self._P = None if P is None else times(P)
        self._A, self._A_T = times(A), times_transpose(A)

    def _curvature(self, v: np.ndarray) -> np.ndarray:
        return self.diag * v if self.diag is not None else self._P(v)

    def right_hand_side(self, q, b, x_fixed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(-q_F - P_FB x_B, b - A_B x_B), x_fixed being x_B beside zeros."""
        return (-q - self._curvature(x_fixed))[self.index], b - self._A(x_fixed)

    def __matmul__(self, s: np.ndarray) -> np.ndarray:
        k = self.index.size
        v = np.zeros(self.n)
        v[self.index] = s[:k]
        top = (self._curvature(v) + self._A_T(s[k:]))[self.index]
        return np.concatenate([top, self._A(v)])

    def absolute(self) -> _PartitionMatrix:
        diag = None if self.diag is None else np.abs(self.diag)
        P = None if self.P is None else abs(self.P)
        return _PartitionMatrix(diag, P, abs(self.A), self.index, self.n)


def solve_on_partition(
    qp: BoxQP, x: np.ndarray, part: Partition, y: np.ndarray | None = None, augmented=False
) -> tuple | None:
    """KKT solution of the original problem on a partition, box aside, or None.

    Solves [[P_FF, A_F'], [A_F, 0]] [x_F; y] = [-q_F - P_FB x_B; b - A_B x_B].
    A row with no free variable (common at a degenerate vertex) makes that
    system singular; it is left out when x_B already satisfies it to
    rounding, and its multiplier is kept from ``y`` (the iterate's). None
    when the system is singular otherwise (the solution is not unique on the
    partition). The free variables may leave the box. With ``augmented``
    (and no ``y``), a diagonal P too goes through the augmented system's LU
    rather than the elimination of its curved variables, which loses digits
    to cancellation when their curvatures are far apart.
    """
    free = part.free
    if not free.any():
        return None
    slacks = _free_slacks(qp, free)
    if slacks is not None:
        return _without_free_slacks(qp, x, part, y, augmented, *slacks)
    return _solve_on_partition(qp, x, part, y, augmented)


def _solve_on_partition(qp: BoxQP, x: np.ndarray, part: Partition, y, augmented: bool):
    # Once: the rows left after an elimination can hold new free slacks (a
    # staircase, GOULDQP2: 500 levels), whose overhead outgrows the solve.
    free = part.free
    x = x.copy()
    x[~free] = np.where(part.lower, qp.lb, qp.ub)[~free]
    A, b, absA = qp.A, qp.b, qp.abs_A
    live = np.asarray(absA[:, free].sum(axis=1)).ravel() > 0.0
    if not live.all():
        if y is None:
            return None
        # Measured like the final primal residual: against the largest row term.
        dead = ~live
        size = max(1.0, float((absA @ np.abs(x) + np.abs(b)).max(initial=0.0)))
        if (np.abs(A[dead] @ x - b[dead]) > ROW_ROUNDING * size).any():
            return None
        A, b, absA = A[live], b[live], absA[live]
    rows = _row_scale(absA)
    if rows is not None:
        A, b = (spa.diags(rows) @ A if spa.issparse(A) else rows[:, None] * A), rows * b
    blocks = partition_system(qp.diag, qp.P, qp.q, A, b, x, free)
    solved = None
    if y is not None:
        # Nearest the iterate first: where y is not unique on the partition
        # (degenerate vertex), a least-squares y can flip the signs of z.
        y_start = y[live] if not live.all() else y
        start = np.concatenate([x[free], y_start if rows is None else y_start / rows])
        solved = refined_solve(*blocks, start)
    # Without an iterate, or for a diagonal P (the elimination is cheap), the
    # direct solve; after a failed refinement, its dense least squares would
    # cost far more and could only find a y less trustworthy.
    if solved is None and (y is None or qp.diag is not None):
        try:
            if qp.diag is not None and not augmented:
                solved = _solve_diagonal(qp.diag, A, free, -qp.q, blocks[3])
            else:
                solved = solve_augmented(*blocks)
        except (ValueError, np.linalg.LinAlgError):
            solved = None
    if solved is None:
        return None
    x[free], y_live = solved
    if rows is not None:
        y_live = rows * y_live
    if live.all():
        y = y_live
    else:
        y = y.copy()
        y[live] = y_live
    return x, y


def _free_slacks(qp: BoxQP, free: np.ndarray) -> tuple | None:
    """(columns, rows, entries) of the free slacks, or None when there are none.

    A free slack is a free variable without curvature whose column of A holds
    one entry, the only such in its row (the lifted s of G x + s = h off its
    bound). Its stationarity fixes the row's multiplier, y_r = -q_j / a_j,
    and the row then only defines it: both leave the system (2000 sparse
    inequalities: a KKT matrix of order 1000 + active rows instead of
    3000 + 2000).
    """
    lone_rows, lone_values = qp.lone_entries
    candidate = free & qp.flat & (lone_rows >= 0)
    if not candidate.any():
        return None
    cols = np.flatnonzero(candidate)
    rows, entries = lone_rows[cols], lone_values[cols]
    # One per row: a row with two free slacks is left as it is.
    alone = np.bincount(rows, minlength=qp.m)[rows] == 1
    if not alone.any():
        return None
    return cols[alone], rows[alone], entries[alone]


def _without_free_slacks(qp: BoxQP, x, part: Partition, y, augmented: bool, cols, rows, a):
    """:func:`solve_on_partition` with the free slacks and their rows eliminated."""
    y_rows = -qp.q[cols] / a
    keep = np.ones(qp.m, dtype=bool)
    keep[rows] = False
    A_rows = qp.A[rows]
    q = qp.q + np.asarray(A_rows.T @ y_rows).ravel()
    q[cols] = 0.0
    # The slacks, now in no row and with no cost, sit pinned at 0 meanwhile.
    lb, ub = qp.lb.copy(), qp.ub.copy()
    lb[cols] = ub[cols] = 0.0
    lower = part.lower.copy()
    lower[cols] = True
    if (lower | part.upper).all():  # nothing else free: the system as it is
        return _solve_on_partition(qp, x, part, y, augmented)
    reduced = dataclasses.replace(qp, q=q, A=qp.A[keep], b=qp.b[keep], lb=lb, ub=ub)
    solved = _solve_on_partition(
        reduced, x, Partition(lower, part.upper), None if y is None else y[keep], augmented
    )
    if solved is None:
        return None
    x, y_kept = solved
    _slacks_from_their_rows(x, A_rows, qp.b[rows], cols, a)
    y = np.empty(qp.m)
    y[keep], y[rows] = y_kept, y_rows
    return x, y


def _slacks_from_their_rows(x: np.ndarray, A_rows, b_rows: np.ndarray, cols, a) -> None:
    """Each free slack x_j = (b_r - the rest of row r at x) / a_j, in place."""
    x[cols] = 0.0
    x[cols] = (b_rows - np.asarray(A_rows @ x).ravel()) / a


def _row_scale(absA) -> np.ndarray | None:
    """Powers of 2 that bring each row's max-norm within a factor 2 of the largest's.

    The regularisations and refinement tests of ``_kkt`` are relative to
    max |K|: beside a row in other units (1e6 times the rest) they were
    coarse for every other row (seen: a sparse staircase whose exact solve on
    the right partition left residuals of 1e-4, solved to 1e-16 with its
    rows balanced). Powers of 2 scale exactly, and the largest rows keep
    their scale, so max |K| does not change. None when no row changes.
    """
    top = absA.max(axis=1)
    top = top.toarray().ravel() if spa.issparse(top) else np.asarray(top).ravel()
    exponent = np.frexp(top)[1]  # 0 for a zero row
    live = top > 0.0
    if not live.any():
        return None
    # At most 2^1000: a subnormal row beside large ones must not overflow.
    shift = np.where(live, np.minimum(exponent[live].max() - exponent, 1000), 0)
    return np.ldexp(1.0, shift) if shift.any() else None


def candidate_partitions(
    qp: BoxQP, x: np.ndarray, part: Partition, repeated: bool, res: float
) -> list[Partition]:
    """Partitions on which to try the exact KKT solve of the original problem.

    The iterate's own partition once it repeats; and, once the residual is
    small, the partition with every free variable within rounding of a bound
    (relative to max |x|) fixed there. At a degenerate vertex the free set
    flips between such variables from one subproblem to the next and never
    repeats; fixing them also makes the KKT system square. A wrong guess
    costs one solve: the answer must still meet ``tol``.
    """
    candidates = [part] if repeated else []
    if res > POLISH_BELOW:
        return candidates
    near = NEAR_BOUND * max(1.0, float(np.abs(x).max(initial=0.0)))
    lower = part.lower | (part.free & (x <= qp.lb + near))
    upper = (part.upper | (part.free & (x >= qp.ub - near))) & ~lower
    snapped = Partition(lower, upper)
    if not repeated or not np.array_equal(snapped.free, part.free):
        candidates.append(snapped)
    return candidates


def _solve_diagonal(p: np.ndarray, A, free: np.ndarray, top: np.ndarray, bottom: np.ndarray):
    """The augmented system of a diagonal P, with the curved variables eliminated.

    Free variables with p_i > 0 (C) are eliminated exactly; those without
    curvature (Z) stay, with y: [[0, A_Z'], [A_Z, -S_C]] [x_Z; y] = [t_Z; r],
    S_C = A_C diag(1/p_C) A_C'. The system is (|Z| + m) square and singular
    unless |Z| <= m. It is dense, at a cost of O(nnz(A) + m^3), except for a
    sparse A with ``SPARSE_MIN_ROWS`` rows or more (SuperLU, O(nnz(factor))).
    """
    flat = p <= SINGULAR_TOL * max(float(np.max(p, initial=0.0)), np.finfo(float).tiny)
    Z, C = np.flatnonzero(free & flat), np.flatnonzero(free & ~flat)
    m = A.shape[0]
    if Z.size > m:
        return None
    A_C = A[:, C]
    inv = 1.0 / p[C]
    rhs = np.concatenate([top[Z], bottom - A_C @ (inv * top[C])])
    if rhs.size == 0:  # no equality rows and nothing free without curvature
        return inv * top[C], np.zeros(0)
    if spa.issparse(A) and m >= SPARSE_MIN_ROWS:
        sol = _solve_bordered_sparse(A[:, Z], A_C, inv, rhs)
    else:
        sol = _solve_bordered_dense(A[:, Z], A_C, inv, rhs)
    if sol is None or not np.isfinite(sol).all():
        return None
    x_Z, y = sol[: Z.size], sol[Z.size :]
    x_free = np.empty(p.shape[0])
    x_free[Z] = x_Z
    x_free[C] = inv * (top[C] - A_C.T @ y)
    return x_free[free], y


def _solve_bordered_dense(A_Z, A_C, inv: np.ndarray, rhs: np.ndarray) -> np.ndarray | None:
    """[[0, A_Z'], [A_Z, -A_C diag(inv) A_C']]^-1 rhs by dense LU, or None if singular."""
    A_Z = A_Z.toarray() if spa.issparse(A_Z) else A_Z
    k = A_Z.shape[1]
    K = np.block([[np.zeros((k, k)), A_Z.T], [A_Z, -weighted_gram(A_C, inv)]])
    lu, piv, info = lapack.dgetrf(K)
    return lapack.dgetrs(lu, piv, rhs)[0] if info == 0 else None


def _solve_bordered_sparse(A_Z, A_C, inv: np.ndarray, rhs: np.ndarray) -> np.ndarray | None:
    """The same system by SuperLU (partial pivoting: it is indefinite), or None if singular."""
    A_Z = spa.csc_matrix(A_Z)
    k = A_Z.shape[1]
    S_C = spa.csc_matrix(A_C @ spa.diags(inv) @ A_C.T)
    K = spa.bmat([[spa.csc_matrix((k, k)), A_Z.T], [A_Z, -S_C]], format="csc")
    try:
        return spla.splu(K).solve(rhs)
    except RuntimeError:  # exactly singular
        return None
