"""A sparse Schur complement S = A diag(w) A' for many sparse equality rows.

With a diagonal P the Newton step of the dual solves S dy = g with
S = A_F diag(1 / p_F) A_F'. For a sparse A with many rows a dense S costs
m^2 memory and m^3 / 3 flops per factorisation, while S itself is often as
sparse as A (grids, staircases, control problems). There S stays CSC and is
factored with diagonal pivots only, which a positive definite matrix never
needs to avoid: by the compiled L D L' (``_sparse_ldl``) where it is built,
else by SuperLU in symmetric mode (``diag_pivot_thresh=0``), whose LU factor
is then L D L' with the pivots D. A pivot at or below
``RANK_TOL`` times the largest diagonal entry of S, a non-positive one, an
off-diagonal pivot or an exactly zero column (a row whose variables are all
fixed) all mean that A_F has lost rank, as the Cholesky test of the dense path.

The fill-reducing order is computed once, by minimum degree on the pattern of
A A' (every variable free): S of any free set has a pattern inside it, so
eliminating in that order fills at most what the full pattern fills. The same
symbolic factor estimates the flops of a sparse factorisation, which decides
whether the sparse S pays at all (:func:`sparse_gram_plan`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import scipy.sparse as spa
import scipy.sparse.linalg as spla

from ._kkt import RANK_TOL, SPARSE_MIN_ROWS, gram_dense_by_a_column

try:
    from ._ordering import approximate_minimum_degree
    from ._sparse_ldl import SupernodalCholesky, SymbolicLDL
except ImportError:  # not built: SuperLU's LU alone
    SupernodalCholesky = SymbolicLDL = approximate_minimum_degree = None

# The switch from the dense S, measured on this machine (one BLAS thread; a
# whole step: build S, factor, solve, 80% of the variables free):
#   rows of a staircase (S banded), m =  100:  dense  0.6 ms, sparse 1.2 ms
#                                    m =  300:  dense  2.6 ms, sparse 1.4 ms
#                                    m =  500:  dense 15.6 ms, sparse 1.6 ms
#   QBANDM   m =  305: dense  1.1 ms, sparse 0.8 ms
#   AUG3D    m = 1000: dense 55 ms,   sparse 9 ms
#   CONT-050 m = 2401: dense 470 ms,  sparse 24 ms (factorisation alone)
# The plan (the ordering below, about one factorisation: 2-9 ms at m ~ 500)
# is paid again by every subproblem of the proximal loop, so the sparse S is
# used from 500 rows (``_kkt.SPARSE_MIN_ROWS``), where it gains 10x, rather
# than from the break-even near 200. Muscle problems (m ~ 30) never take this
# path, whatever the format of A.
#
# Time per flop of SuperLU's factorisation (sum_j |L_j|^2 flops) relative to
# LAPACK's dpotrf (m^3 / 3), measured on random patterns (no good ordering,
# L nearly full) with m = 500, 1000, 2000: 8 to 14, so 10. Sparser factors
# cost more per flop (26 to 150: per-column overhead), but there the sparse
# factorisation wins by far anyway. Random patterns with 2 to 6 nonzeros per
# column of A thereby stay dense (sparse 7-1650 ms against dense 3-235 ms).
SPARSE_FLOP_COST = 10.0

# Flops of a factor per off-diagonal entry of its pattern from which SuperLU's
# minimum degree order is tried beside the approximate one
# (:func:`fill_reducing_order`): its 0.1-0.3 us per entry against about a
# nanosecond per flop of each of the method's ten or more factorisations.
SECOND_OPINION_FLOPS = 200.0
# ... and up to which density of L: denser, MMD works on a near-dense
# elimination graph (a review's random sparse KKT matrix of order 5322, L 9%
# dense: 1.3 s against AMD's 0.03 s, for the same flops); grids' factors,
# where the orders differ, are sparser (CONT-100's A A' 1.5%, CONT-050's 3.4%).
SECOND_OPINION_MAX_DENSITY = 0.05

# Diagonal pivots (L D L'). relax=1, no relaxed supernodes, measured faster:
# 16 ms instead of 26 ms per factorisation of CONT-050's S, 31 instead of 48
# on AUG2DC's, 9 instead of 13 on DTOC3's.
SYMMETRIC = dict(diag_pivot_thresh=0.0, relax=1, options={"SymmetricMode": True})


@dataclass
class SparseGramPlan:
    """The rows of A in the fill-reducing elimination order of A A'."""

    #: ``order[i]`` is the row of A eliminated i-th.
    order: np.ndarray
    #: A with its rows in that order, CSC (free columns are sliced out).
    A: spa.csc_matrix
    #: The compiled L D L's analysis of A A' in that order (None where not built).
    symbolic: object = None


def sparse_gram_plan(A, cache: bool = True) -> SparseGramPlan | None:
    """The plan of a sparse S when it is cheaper than a dense one, else None.

    Sparse when A is scipy.sparse with at least ``SPARSE_MIN_ROWS`` rows and
    the estimated sparse factorisation, ``SPARSE_FLOP_COST`` times
    sum_j |L_j|^2 flops (column counts of the symbolic factor of A A'), costs
    less than the dense Cholesky's m^3 / 3.
    """
    if not spa.issparse(A) or A.shape[0] < SPARSE_MIN_ROWS:
        return None
    A = spa.csc_matrix(A)
    if not cache:
        analysis = _gram_analysis(A)
    else:
        key = _pattern_key(A)
        if key not in _ORDERS:
            if len(_ORDERS) >= ORDERS_KEPT:
                del _ORDERS[next(iter(_ORDERS))]
            _ORDERS[key] = _gram_analysis(A)
        analysis = _ORDERS[key]
    if analysis is None:
        return None
    order, symbolic = analysis
    return SparseGramPlan(order, spa.csc_matrix(A[order]), symbolic)


def _structure(A: spa.csc_matrix) -> spa.csc_matrix:
    """A's stored pattern with ones as values: its products keep every entry.

    abs(A) @ abs(A).T drops what a stored zero (or an underflow) makes 0,
    while the cache keys on the stored pattern, which a later A with the
    same pattern and other values fills (a review's reproducer).
    """
    return spa.csc_matrix((np.ones(A.nnz), A.indices, A.indptr), shape=A.shape)


# A column in more than this fraction of the rows is dense; at most this
# many of them are eliminated last by K's factor rather than fill S.
DENSE_COLUMN = 0.1
DENSE_COLUMNS_MAX = 20


def dense_by_its_columns(A) -> bool:
    """Whether A A' is dense only because of a few dense columns.

    A variable in most rows makes S = A_F W A_F' dense (an m x m Cholesky
    each dual step: 2000 rows, 11 s in all), while the KKT matrix K keeps
    that column sparse and its L D L' eliminates it last. True when A is
    sparse with ``SPARSE_MIN_ROWS`` rows or more, has 1 to
    ``DENSE_COLUMNS_MAX`` columns in more than ``DENSE_COLUMN`` of its rows,
    and without them would have a sparse S (:func:`sparse_gram_plan`).
    """
    if not spa.issparse(A) or A.shape[0] < SPARSE_MIN_ROWS:
        return False
    A = spa.csc_matrix(A)
    dense = np.diff(A.indptr) > DENSE_COLUMN * A.shape[0]
    if not 0 < dense.sum() <= DENSE_COLUMNS_MAX:
        return False
    return sparse_gram_plan(A[:, np.flatnonzero(~dense)]) is not None


# The orders (or dense verdicts) of the last few patterns of A. The proximal
# loop solves each subproblem with the same A, its rows scaled afresh: with
# 2000 sparse inequality rows the symbolic analysis took 0.7 s a subproblem,
# to conclude each time that S is dense (3.5 s of a 7.5 s solve).
_ORDERS: dict = {}
ORDERS_KEPT = 4


def _pattern_key(A: spa.csc_matrix) -> bytes:
    """A digest of A's shape and sparsity pattern (not of its values)."""
    digest = hashlib.blake2b(np.asarray(A.shape, dtype=np.int64).tobytes(), digest_size=16)
    digest.update(A.indptr.tobytes())
    digest.update(A.indices.tobytes())
    return digest.digest()


def _gram_analysis(A: spa.csc_matrix) -> tuple | None:
    """(order, analysis) of A A' when a sparse S pays (see :func:`sparse_gram_plan`), else None.

    Every S = A_F diag(w) A_F' has its pattern inside A A''s.
    """
    m = A.shape[0]
    if gram_dense_by_a_column(A):
        return None
    order, analysis, flops = symmetric_analysis(spa.csc_matrix(_structure(A) @ _structure(A).T))
    if SPARSE_FLOP_COST * flops >= m**3 / 3.0:
        return None
    return order, analysis


def symmetric_analysis(pattern: spa.csc_matrix) -> tuple:
    """(order, analysis, flops) of a symmetric pattern.

    The order is :func:`fill_reducing_order`'s; the analysis that of the
    compiled factorisations in that order (None where they are not built):
    :class:`SymbolicLDL`'s, or :class:`SupernodalCholesky`'s where the
    columns of L are long (``SymbolicLDL.supernodal``); flops sum_j |L_j|^2
    with the diagonal, as SuperLU's L counts it.
    """
    m = pattern.shape[0]
    pattern = spa.csc_matrix(pattern, copy=True)
    pattern.data[:] = 1.0
    # A dominant diagonal: the symbolic factorisation pivots on it.
    pattern = spa.csc_matrix(pattern + m * spa.eye(m))
    if SymbolicLDL is None:
        lu = spla.splu(pattern, permc_spec="MMD_AT_PLUS_A", **SYMMETRIC)
        counts = np.diff(spa.csc_matrix(lu.L).indptr).astype(float)
        order = np.empty(m, dtype=int)
        order[lu.perm_c] = np.arange(m)
        return order, None, float(counts @ counts)
    order, analysis = fill_reducing_order(pattern)
    flops = analysis.flops + 2.0 * analysis.nnz + m
    if analysis.supernodal:
        # The same fill in the tree's postorder, where supernodes merge.
        order = order[analysis.postorder()]
        triangle = _triangle(pattern, order)
        symbolic = SymbolicLDL(triangle.indptr, triangle.indices)
        analysis = SupernodalCholesky(symbolic, triangle.indptr, triangle.indices)
    return order, analysis, flops


def fill_reducing_order(pattern: spa.csc_matrix) -> tuple:
    """(order, SymbolicLDL in that order) of a symmetric pattern (diagonal stored).

    Approximate minimum degree (``_ordering``), and where its factor is heavy
    for the pattern's size, SuperLU's multiple minimum degree as a second
    opinion, the fewer flops kept. Minimum degree orders of grids differ by
    their ties: CONT-100's A A' 1.09e8 flops by the one, 0.78e8 by the
    other, CONT-300's 2.45e9 and 2.54e9. MMD is the slower by 3-7x (STCQP1's
    K: 25 against 3.6 ms), and by 3000x beside dense rows (BOYD1's K: 21 s
    against 7 ms), hence only without them, where a factorisation costs
    ``SECOND_OPINION_FLOPS`` flops per entry of the pattern or more, and
    where L is at most ``SECOND_OPINION_MAX_DENSITY`` dense.
    """
    m = pattern.shape[0]
    offdiagonal = pattern.nnz - m
    order = approximate_minimum_degree(pattern.indptr, pattern.indices)
    analysis = _symbolic(pattern, order)
    degrees = np.diff(pattern.indptr) - 1
    heavy = analysis.flops >= SECOND_OPINION_FLOPS * max(offdiagonal, 1)
    sparse = analysis.nnz <= SECOND_OPINION_MAX_DENSITY * m * m / 2.0
    if heavy and sparse and not (degrees > max(16.0, 10.0 * np.sqrt(m))).any():
        # SuperLU orders before it factors: its incomplete factor with all
        # but the diagonal dropped gives the same order for a tenth of the
        # time (CONT-200: 0.05 against 0.53 s; CONT-300 0.13 against 1.96 s).
        perm = spla.spilu(
            pattern, permc_spec="MMD_AT_PLUS_A", drop_tol=0.5, fill_factor=1.0, **SYMMETRIC
        ).perm_c
        other = np.empty(m, dtype=int)
        other[perm] = np.arange(m)
        alternative = _symbolic(pattern, other)
        if alternative.flops < analysis.flops:
            order, analysis = other, alternative
    return order, analysis


def _symbolic(pattern: spa.csc_matrix, order: np.ndarray):
    triangle = _triangle(pattern, order)
    return SymbolicLDL(triangle.indptr, triangle.indices)


def _triangle(pattern: spa.csc_matrix, order: np.ndarray) -> spa.csc_matrix:
    """The upper triangle of the pattern in ``order``, sorted."""
    triangle = spa.triu(pattern[order][:, order], format="csc")
    triangle.sort_indices()
    return triangle


def factor_in_order(M: spa.csc_matrix, order: np.ndarray, analysis):
    """The compiled L D L' of a quasi-definite M (symmetric CSC) in ``order``, or None.

    None at a zero pivot, and where M leaves the analysed pattern. Its
    ``solve`` takes and returns vectors in M's own order.
    """
    try:
        factor = _compiled_factor(analysis, spa.csc_matrix(M[order][:, order]), ldl=True)
    except ValueError:
        return None
    if factor is None:
        return None

    def solve(r: np.ndarray) -> np.ndarray:
        out = np.empty_like(r)
        out[order] = factor.solve(r[order])
        return out

    return solve


def _compiled_factor(analysis, M: spa.csc_matrix, ldl: bool):
    """M's factor on ``analysis`` (M symmetric CSC in its order), or None at a zero pivot.

    :class:`SupernodalCholesky` reads M's lower triangle (its L D L' with
    ``ldl``, else its Cholesky: None at a pivot that is not positive);
    :class:`SymbolicLDL` the upper one. ValueError where M leaves the
    analysed pattern.
    """
    if isinstance(analysis, SupernodalCholesky):
        return analysis.factor(M.indptr, M.indices, M.data, ldl)
    upper = spa.triu(M, format="csc")
    return analysis.factor(upper.indptr, upper.indices, upper.data)


@dataclass
class SparseGram:
    """S = A diag(w) A' as CSC, rows and columns in the plan's order."""

    matrix: spa.csc_matrix
    order: np.ndarray
    symbolic: object = None

    @property
    def shape(self) -> tuple:
        return self.matrix.shape

    def diagonal(self) -> np.ndarray:
        return self.matrix.diagonal()

    def factor(self) -> SparseReducedSystem | None:
        """L D L' of S, or None when S is (numerically) singular."""
        diagonal = self.diagonal()
        # A zero diagonal entry is a row without free variables: singular
        # without a factorisation.
        if diagonal.min() <= 0.0:
            return None
        top = float(diagonal.max())
        lu = ldl(self.matrix, RANK_TOL * top, self.symbolic)
        return None if lu is None else SparseReducedSystem(lu, self.order)

    def shifted(self, mu: float) -> SparseReducedSystem | None:
        """L D L' of S + mu I, or None when it fails (``_kkt.factor_shifted`` raises mu)."""
        shifted = spa.csc_matrix(self.matrix + mu * spa.eye(self.shape[0], format="csc"))
        lu = ldl(shifted, 0.0, self.symbolic)
        return None if lu is None else SparseReducedSystem(lu, self.order, mu)


def sparse_gram(plan: SparseGramPlan, w: np.ndarray) -> SparseGram:
    """A diag(w) A' over the columns with w > 0, in the plan's order."""
    keep = np.flatnonzero(w > 0.0)
    A_F = plan.A[:, keep]
    S = spa.csc_matrix(A_F @ spa.diags(w[keep]) @ A_F.T)
    return SparseGram(S, plan.order, plan.symbolic)


def ldl(S: spa.csc_matrix, floor: float, symbolic=None):
    """L D L' of S with pivots all above ``floor`` (a ``.solve``), or None.

    By the compiled L D L' on the plan's analysis where it is built (CONT-050's
    S, m = 2401: 3.8 ms with its upper triangle's extraction, SuperLU's LU
    7.2 ms; AUG3DQP's 1.4 and 2.3 ms), else by SuperLU: it takes an
    off-diagonal pivot only where the diagonal one is exactly zero, and stops
    at an exactly zero column: both mean S is not definite.
    """
    if symbolic is not None:
        try:
            factor = _compiled_factor(symbolic, S, ldl=False)
        except ValueError:  # outside the analysed pattern (a bug): SuperLU's factor below
            pass
        else:
            return factor if factor is not None and factor.smallest > floor else None
    try:
        lu = spla.splu(S, permc_spec="NATURAL", **SYMMETRIC)
    except RuntimeError:  # an exactly zero pivot column
        return None
    if not np.array_equal(lu.perm_r, lu.perm_c):
        return None
    pivots = lu.U.diagonal()
    return lu if pivots.min(initial=np.inf) > floor else None


@dataclass
class SparseReducedSystem:
    """L D L' of S, or of S + shift I, rows in ``order`` (as ``_kkt.ReducedSystem``)."""

    lu: object  # spla.SuperLU or _sparse_ldl.LDLFactor
    order: np.ndarray
    shift: float = 0.0

    @property
    def singular(self) -> bool:
        return self.shift > 0.0

    def newton_step(self, g: np.ndarray) -> np.ndarray:
        """S^-1 g (or (S + shift I)^-1 g)."""
        out = np.empty_like(g)
        out[self.order] = self.lu.solve(g[self.order])
        return out


class SparseDiagonalSchur:
    """S = A diag(free / p) A' (sparse), rebuilt when the free set changes.

    The counterpart of ``_kkt.DiagonalSchur`` on a :class:`SparseGramPlan`:
    no rank updates, since a sparse rebuild costs O(sum of squared column
    counts of A_F), far less than the factorisation that follows it.
    """

    def __init__(self, plan: SparseGramPlan, inv_p: np.ndarray):
        self.plan = plan
        self.inv_p = inv_p
        self.free: np.ndarray | None = None
        self.S: SparseGram | None = None

    def __call__(self, free: np.ndarray) -> SparseGram:
        if self.free is None or not np.array_equal(free, self.free):
            self.S = sparse_gram(self.plan, np.where(free, self.inv_p, 0.0))
            self.free = free
        return self.S
