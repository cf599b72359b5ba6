"""Box minimisation with a sparse, non-diagonal, positive definite P.

The pivoting of :class:`~._box.DenseCurvature` is kept as it is; only the
linear algebra changes. P stays CSC, each P_FF is factored by SuperLU in
symmetric mode (diagonal pivots, which an SPD matrix never needs to avoid),
and the fill-reducing order is computed once for the whole of P: eliminating
the free variables in the order they have in it can only fill a subset of the
entries that P's own factor fills, so the order is a good one for every P_FF.

The m x m Schur complement S = A_F P_FF^-1 A_F' is read off the sparse factor
of the bordered matrix [[P_FF, 0], [A_F, I]] (:func:`schur_complement`), and
updated by rank-|changes| corrections while few variables change side.

Only a clearly definite sparse P takes this path (:func:`definite_part`). A
clearly semidefinite one (:func:`semidefinite_part`) stays sparse too, for
the proximal loop and the augmented Lagrangian; any other is analysed dense.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as spa
import scipy.sparse.linalg as spla
from qpsolvers import ProblemError
from scipy.linalg import lapack

from ._box import BoxPoint, DenseCurvature, Partition
from ._sparse_schur import SparseReducedSystem, SymbolicLDL, _triangle, approximate_minimum_degree


@dataclass
class SparseFactor:
    """SuperLU factor of P_FF, rows and columns in ``order`` (positions in F)."""

    lu: spla.SuperLU
    free: np.ndarray
    order: np.ndarray

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """P_FF^-1 rhs for a vector or an (|F|, k) array indexed like F."""
        out = np.empty_like(rhs)
        out[self.order] = self.lu.solve(np.asfortranarray(rhs[self.order]))
        return out


# Largest sum over rows of A of (nonzeros)^2, relative to nnz(P) + n, for
# which the ordering also sees the pattern of A'A (a dense row would make it
# dense and the ordering worthless).
GRAM_PATTERN_MAX = 10


def symmetric_order(P: spa.csc_matrix, A=None) -> np.ndarray:
    """Fill-reducing elimination order of P (minimum degree on its pattern).

    With ``A``, the pattern of A'A is added when it is cheap: the order then
    also keeps the fill of the bordered factor of :func:`schur_complement` low
    (measured: half the factorisation time on STCQP1).
    """
    n = P.shape[0]
    pattern = abs(spa.csc_matrix(P))
    if A is not None:
        A = spa.csr_matrix(A)
        if float(np.sum(np.diff(A.indptr) ** 2.0)) <= GRAM_PATTERN_MAX * (P.nnz + n):
            absA = abs(A)
            pattern = pattern + absA.T @ absA
    pattern = spa.csc_matrix(pattern, dtype=float)
    pattern.data[:] = 1.0
    pattern = pattern + spa.eye(n, format="csc") * n
    lu = spla.splu(
        pattern, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
    )
    order = np.empty(n, dtype=int)
    order[lu.perm_c] = np.arange(n)
    return order


def factor_free(P: spa.csc_matrix, free: np.ndarray, rank: np.ndarray) -> SparseFactor:
    """Factor P_FF in the order that ``rank`` (position of each variable) gives.

    Raises
    ------
    qpsolvers.ProblemError
        When P_FF has a pivot that is not positive: P is not (numerically)
        positive definite on the free variables.
    """
    index = np.flatnonzero(free)
    order = np.argsort(rank[index], kind="stable")
    columns = index[order]
    block = spa.csc_matrix(P[:, columns][columns, :])
    try:
        lu = spla.splu(
            block, permc_spec="NATURAL", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
        )
    except RuntimeError:  # an exactly zero pivot
        lu = None
    if lu is None or not (lu.U.diagonal() > 0.0).all():
        raise ProblemError("P is numerically singular on the free variables")
    return SparseFactor(lu, free, order)


class SparseCurvature(DenseCurvature):
    """Sparse symmetric positive definite P (CSC), never densified."""

    def __init__(self, P, lb: np.ndarray, ub: np.ndarray, A):
        self.P = spa.csc_matrix(P)
        self.A = spa.csc_matrix(A)
        self.lb = lb
        self.ub = ub
        self.pinned = lb == ub
        self.scale = np.maximum(np.abs(self.P.diagonal()), np.finfo(float).tiny)
        self.rank = np.empty(P.shape[0], dtype=int)
        self.rank[symmetric_order(self.P, self.A)] = np.arange(P.shape[0])
        self._factor: SparseFactor | None = None
        self._schur: CachedSchur | None = None

    def on_partition(self, c: np.ndarray, part: Partition) -> BoxPoint:
        """Minimiser with the fixed variables at their bounds and no bounds on the rest."""
        free = part.free
        x = np.where(part.lower, self.lb, np.where(part.upper, self.ub, 0.0))
        factor = None
        if free.any():
            # x is 0 on F, so (P x)_F = P_FB x_B.
            rhs = -(c + self.P @ x)[free]
            factor = self._factored(free)
            x[free] = factor.solve(rhs)
        return BoxPoint(x, part, chol=factor)

    def _factored(self, free: np.ndarray) -> SparseFactor:
        """The factor of P_FF, reused while the free set does not change."""
        if self._factor is None or not np.array_equal(self._factor.free, free):
            self._factor = factor_free(self.P, free, self.rank)
        return self._factor

    def schur(self, point: BoxPoint) -> np.ndarray:
        """S = A_F P_FF^-1 A_F', kept while the free set does not change.

        When few variables change side, S is updated from the previous one
        (rank |changes|) instead of being rebuilt; a periodic rebuild bounds
        the drift, which only slows Newton's method since every residual is
        computed afresh.
        """
        free = point.partition.free
        cached = self._schur
        if cached is not None and np.array_equal(cached.free, free):
            return cached.S
        factor = point.chol
        S = None
        if (
            cached is not None
            and cached.updates < REBUILD_EVERY
            and factor is not None
            and np.array_equal(factor.free, free)
            and np.count_nonzero(cached.free != free) <= UPDATE_FRACTION * self.A.shape[0]
        ):
            S = schur_update(self.A, cached, factor)
        if S is None:
            S = schur_complement(self.P, self.A, free, self.rank)
            self._schur = CachedSchur(free, S, factor, 0)
        else:
            self._schur = CachedSchur(free, S, factor, cached.updates + 1)
        return S


# Free-set changes, relative to m, up to which S is updated rather than
# rebuilt (an update costs one solve and m^2 multiply-adds per change), and
# the updates allowed in a row before a rebuild.
UPDATE_FRACTION = 0.1
REBUILD_EVERY = 4


@dataclass
class CachedSchur:
    """S of the free set ``free``, the factor of that P_FF and the updates since a rebuild."""

    free: np.ndarray
    S: np.ndarray
    factor: SparseFactor | None
    updates: int


def schur_update(A: spa.csc_matrix, old: CachedSchur, new: SparseFactor) -> np.ndarray | None:
    """S of ``new.free`` from the S of ``old.free``, or None if a border is not definite.

    Through the common free set G: removing R from F subtracts the border
    A_F P_FF^-1 E_R (E_R' P_FF^-1 E_R)^-1 E_R' P_FF^-1 A_F' (the inverse of
    P_GG padded with zeros is P_FF^-1 minus that correction), and adding N
    adds the same border of the new factor.
    """
    if old.factor is None or not np.array_equal(old.factor.free, old.free):
        return None
    removed = _border(A, old.factor, old.free & ~new.free)
    added = _border(A, new, new.free & ~old.free)
    if removed is None or added is None:
        return None
    return old.S - removed + added


def _border(A: spa.csc_matrix, factor: SparseFactor, leaving: np.ndarray) -> np.ndarray | None:
    """A_F Y C^-1 Y' A_F' with Y = P_FF^-1 E_R, C = E_R' Y, R = ``leaving`` (inside F)."""
    positions = np.flatnonzero(leaving[factor.free])
    k = positions.size
    if k == 0:
        return 0.0
    units = np.zeros((np.count_nonzero(factor.free), k))
    units[positions, np.arange(k)] = 1.0
    Y = factor.solve(units)
    C = Y[positions]
    chol, info = lapack.dpotrf(0.5 * (C + C.T), lower=1)
    if info != 0:
        return None
    Z = A[:, factor.free] @ Y
    W = lapack.dtrtrs(chol, Z.T, lower=1)[0]
    return W.T @ W


def schur_complement(P: spa.csc_matrix, A: spa.csc_matrix, free: np.ndarray, rank: np.ndarray):
    """S = A_F P_FF^-1 A_F' (dense m x m) from one sparse factorisation.

    The LU factor of [[P_FF, 0], [A_F, I]], pivoting on the diagonal in the
    order ``rank``, is [[L, 0], [A_F L^-T D^-1, I]] [[D L', 0], [0, I]] with
    P_FF = L D L', so S = V D V' with V = A_F L^-T D^-1, the factor's
    bottom-left block. SuperLU computes V column by column from its sparsity
    pattern, which a solve with the m dense columns of A_F' cannot exploit.
    """
    m = A.shape[0]
    S = np.zeros((m, m))
    index = np.flatnonzero(free)
    if index.size == 0 or m == 0:
        return S
    columns = index[np.argsort(rank[index], kind="stable")]
    A_F = A[:, columns]
    # Rows without a free variable have zero rows and columns in S.
    rows = np.flatnonzero(np.diff(A_F.tocsr().indptr))
    k = columns.size
    bordered = spa.bmat(
        [[P[:, columns][columns, :], None], [A_F[rows], spa.eye(rows.size)]], format="csc"
    )
    try:
        lu = spla.splu(
            bordered, permc_spec="NATURAL", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
        )
    except RuntimeError:  # an exactly zero pivot
        lu = None
    pivots = None if lu is None else lu.U.diagonal()[:k]
    if pivots is None or not (pivots > 0.0).all():
        raise ProblemError("P is numerically singular on the free variables")
    if not np.array_equal(lu.perm_r, np.arange(k + rows.size)):
        raise ProblemError("P is numerically singular on the free variables")
    V = spa.csc_matrix(lu.L)[k:, :k] @ spa.diags(np.sqrt(pivots))
    S[np.ix_(rows, rows)] = gram(spa.csc_matrix(V))
    return S


# Cost of one multiply-add of a sparse product relative to one of dense BLAS
# (measured ~100: scipy's sparse product accumulates entry by entry).
SPARSE_FLOP_COST = 100.0


def gram(V: spa.csc_matrix) -> np.ndarray:
    """V V' as a dense array, dense BLAS on the dense columns and sparse on the rest.

    The factor's last columns (the top of the elimination tree) are full,
    the others nearly empty; each column goes where it costs less.
    """
    counts = np.diff(V.indptr)
    by_size = np.argsort(-counts, kind="stable")
    sizes = counts[by_size].astype(float)
    rows = V.shape[0]
    # Taking the j largest columns dense costs rows^2 j; the rest sparse sum(c^2).
    sparse_tail = np.concatenate([np.cumsum((sizes**2)[::-1])[::-1], [0.0]])
    cost = rows**2 * np.arange(sizes.size + 1) + SPARSE_FLOP_COST * sparse_tail
    j = int(np.argmin(cost))
    dense, rest = by_size[:j], by_size[j:]
    out = np.zeros((rows, rows))
    if dense.size:
        W = V[:, dense].toarray()
        out += W @ W.T
    if rest.size:
        W = V[:, rest]
        out += (W @ W.T).toarray()
    return out


def definite_part(P, symmetry_tol: float, singular_tol: float) -> spa.csc_matrix | None:
    """The symmetric part of a sparse P as CSC when P is clearly definite, else None.

    Definite means: symmetric to ``symmetry_tol`` (relative), every pivot of
    its LDL' factor positive, and a reciprocal condition number (1-norm,
    Hager's estimate, as LAPACK's dpocon) above ``singular_tol``. ``None``
    leaves the verdict, and the error messages, to the dense analysis.
    """
    P = _symmetric_part(P, symmetry_tol)
    # A row without entries is a zero pivot: no factorisation to find it
    # (LP-like problems, mostly such rows: QSCSD8 1.2 ms).
    if P is None or (np.diff(P.indptr) == 0).any():
        return None
    solve = _positive_ldl(P)
    if solve is None:
        return None
    n = P.shape[0]

    # P is symmetric: so is its inverse (the operator passes columns, (n, 1)).
    def apply(v: np.ndarray) -> np.ndarray:
        return solve(np.ravel(v))

    inverse = spla.LinearOperator((n, n), matvec=apply, rmatvec=apply, dtype=float)
    anorm = float(abs(P).sum(axis=0).max())
    rcond = 1.0 / (anorm * spla.onenormest(inverse))
    return P if rcond > singular_tol else None


def semidefinite_part(P, symmetry_tol: float, singular_tol: float) -> spa.csc_matrix | None:
    """The symmetric part of a sparse P as CSC when P is clearly semidefinite, else None.

    Semidefinite means: symmetric to ``symmetry_tol`` (relative), and the
    rows that are not zero (zero rows only add zero eigenvalues) form a
    block whose L D L' factor, shifted by ``singular_tol`` times its largest
    diagonal entry, has positive pivots: no eigenvalue is below minus that
    shift, as in the dense analysis of a P whose Cholesky factor fails.
    ``None`` leaves the verdict to the dense analysis.
    """
    P = _symmetric_part(P, symmetry_tol)
    if P is None:
        return None
    P.eliminate_zeros()
    curved = np.flatnonzero(np.diff(P.indptr))
    block = spa.csc_matrix(P[curved][:, curved])
    shift = singular_tol * float(block.diagonal().max(initial=0.0))
    if shift <= 0.0:
        return None
    shifted = spa.csc_matrix(block + shift * spa.eye(curved.size, format="csc"))
    return None if _positive_ldl(shifted) is None else P


def _symmetric_part(P, symmetry_tol: float) -> spa.csc_matrix | None:
    """(P + P') / 2 as CSC, or None when P is not symmetric to ``symmetry_tol`` (relative)."""
    P = spa.csc_matrix(P)
    scale = max(1.0, float(abs(P).max()))
    if abs(P - P.T).max() > symmetry_tol * scale:
        return None
    return spa.csc_matrix(0.5 * (P + P.T))


def _positive_ldl(M: spa.csc_matrix):
    """M^-1 (a function of a vector) when every pivot of M's L D L' is positive, else None.

    The compiled L D L' in an approximate minimum degree order where it is
    built: SuperLU's multiple minimum degree order cost most of the test,
    whose only output is a verdict (STCQP1's P, n = 4097: 27 ms of a 75 ms
    solve, now 7 ms). Else SuperLU's L D L' (diagonal pivots).
    """
    if SymbolicLDL is not None:
        # A definite M has a positive diagonal, which the ordering needs stored.
        if not (M.diagonal() > 0.0).all():
            return None
        order = approximate_minimum_degree(M.indptr, M.indices)
        upper = _triangle(M, order)
        factor = SymbolicLDL(upper.indptr, upper.indices).factor(
            upper.indptr, upper.indices, upper.data
        )
        if factor is None or not factor.smallest > 0.0:
            return None
        return SparseReducedSystem(factor, order).newton_step
    try:
        lu = spla.splu(
            M, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
        )
    except RuntimeError:  # an exactly zero pivot
        return None
    if not np.array_equal(lu.perm_r, lu.perm_c) or not (lu.U.diagonal() > 0.0).all():
        return None
    return lu.solve
