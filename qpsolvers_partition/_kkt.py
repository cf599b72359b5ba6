"""KKT linear algebra: the reduced (Schur complement) system of a partition.

For a partition of the variables into free ones ``F`` and ones fixed at a
bound, the KKT system of the equality-constrained subproblem reduces, after
eliminating ``x_F``, to the m x m Schur complement

    S = A_F P_FF^{-1} A_F'

With a diagonal P this is ``A diag(w) A'`` with ``w_i = 1 / P_ii`` on free
variables and 0 elsewhere, so the (n + m)^2 KKT matrix is never formed.
LAPACK is called directly: at muscle sizes (m ~ 30) the Python overhead of the
convenience wrappers costs more than the factorisation. With many sparse rows
S stays sparse instead (``_sparse_schur``); the functions that factor S take
either form.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as spa
import scipy.sparse.linalg as spla
from scipy.linalg import lapack

from . import _deadline

# Pivots of the Cholesky factor (and eigenvalues) below this fraction of the
# largest diagonal entry of S mean A_F has numerically lost rank.
RANK_TOL = 1e-14
# Rank-k updates of S are cheaper than a rebuild while few variables change;
# a periodic rebuild bounds the drift of the updates (drift in S only slows
# Newton's method: the residual that decides convergence is computed afresh).
UPDATE_FRACTION = 0.25
REBUILD_EVERY = 16
# Downdates S -= w_j a_j a_j' cancel: S is rebuilt once their mass,
# sum of w_j |a_j|^2, exceeds this multiple of S's largest diagonal entry
# (so that eps times the mass stays below 1e-10 of S).
DRIFT_RATIO = 1e6
# Rows from which a sparse A may keep S sparse (``_sparse_schur``, where the
# measurement is), and from which no m x m dense array is formed for it.
SPARSE_MIN_ROWS = 500


# OpenBLAS's gemm takes floor(M N K / 262,144) threads, at most one per core
# (its SMP_THRESHOLD_MIN x GEMM_MULTITHREAD_THRESHOLD): a product of fewer
# entries than this runs on the calling thread (numpy's OpenBLAS 0.3.31: 71
# rows x 104 columns on one thread, x 105 on two). A split product first
# wakes a sleeping thread: on 2 shared cores a 71 x 416 Gram product after a
# pause took 3-24 ms as one call, 0.2-0.5 ms in blocks.
SERIAL_PRODUCT = 524_288
# Blocks of fewer columns, or more blocks, than these cost more than the
# threads' wake-up (a review: 16-column blocks at 128 x 20,000, 30 ms
# against 18 ms as one product): one product then.
SERIAL_MIN_COLUMNS = 16
SERIAL_MAX_BLOCKS = 16


def gram_dense_by_a_column(A: spa.csc_matrix) -> bool:
    """Whether a dense column makes A A' dense: the product alone would cost m^2."""
    m = A.shape[0]
    return float(np.sum(np.diff(A.indptr).astype(float) ** 2)) > m * m


def weighted_gram(A, w: np.ndarray) -> np.ndarray:
    """Return ``A diag(w) A'`` (w >= 0) as a dense array.

    Dense: in blocks of columns that BLAS runs on the calling thread.
    """
    if spa.issparse(A):
        return np.asarray((A.multiply(w) @ A.T).todense())
    m, n = A.shape
    width = (SERIAL_PRODUCT - 1) // max(m * m, 1)
    if n <= width or width < SERIAL_MIN_COLUMNS or n > SERIAL_MAX_BLOCKS * width:
        return (A * w) @ A.T
    S = np.zeros((m, m))
    for j in range(0, n, width):
        block = A[:, j : j + width]
        S += (block * w[j : j + width]) @ block.T
    return S


class DiagonalSchur:
    """S = A diag(free / p) A', kept up to date as the free set changes."""

    def __init__(self, A, inv_p: np.ndarray):
        self.A = A
        self.inv_p = inv_p
        self.free: np.ndarray | None = None
        self.S: np.ndarray | None = None
        self.updates = 0
        self.mass = 0.0

    def __call__(self, free: np.ndarray) -> np.ndarray:
        if self.free is not None:
            changed = np.flatnonzero(free != self.free)
            if changed.size == 0:
                return self.S
            if (
                not spa.issparse(self.A)
                and changed.size <= UPDATE_FRACTION * free.size
                and self.updates < REBUILD_EVERY
            ):
                A_c = self.A[:, changed]
                signed = np.where(free[changed], self.inv_p[changed], -self.inv_p[changed])
                S = self.S + (A_c * signed) @ A_c.T
                self.mass += float(np.maximum(-signed, 0.0) @ (A_c * A_c).sum(axis=0))
                if self.mass <= DRIFT_RATIO * S.diagonal().max(initial=0.0):
                    self.S = S
                    self.free = free
                    self.updates += 1
                    return self.S
        self.S = weighted_gram(self.A, np.where(free, self.inv_p, 0.0))
        self.free = free
        self.updates = 0
        self.mass = 0.0
        return self.S


def cholesky(M: np.ndarray) -> np.ndarray | None:
    """Lower Cholesky factor, or None when M is not (numerically) positive definite."""
    factor, info = lapack.dpotrf(M, lower=1, clean=0)
    return factor if info == 0 else None


def cholesky_solve(factor: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    return lapack.dpotrs(factor, rhs, lower=1)[0]


@dataclass
class ReducedSystem:
    """Cholesky factor of S, or of S + shift I (the proximal Hessian)."""

    factor: np.ndarray
    shift: float = 0.0

    @property
    def singular(self) -> bool:
        return self.shift > 0.0

    def newton_step(self, g: np.ndarray) -> np.ndarray:
        return cholesky_solve(self.factor, g) if g.size else g.copy()


def factor_reduced(S, free_count: int | None = None) -> ReducedSystem | None:
    """Cholesky of S, or None when S is (numerically) singular.

    ``S`` is a dense array or a ``_sparse_schur.SparseGram``, which factors
    itself (sparse L D L', the same singularity test). With ``free_count``
    (the number of free variables) fewer than S's rows, S = A_F ... A_F' is
    singular by its rank, whatever the pivots the rounding of updated S gives.
    """
    if free_count is not None and free_count < S.shape[0]:
        return None
    if not isinstance(S, np.ndarray):
        return S.factor()
    if S.shape[0] == 0:
        return ReducedSystem(np.zeros((0, 0)))
    top = S.diagonal().max()
    if top > 0.0:
        factor = cholesky(S)
        if factor is not None and factor.diagonal().min() ** 2 > RANK_TOL * top:
            return ReducedSystem(factor)
    return None


def factor_shifted(S, mu: float) -> ReducedSystem:
    """Cholesky of S + mu I, with mu raised until rounding in S cannot defeat it.

    ``S`` is a dense array or a ``_sparse_schur.SparseGram`` (sparse L D L').
    """
    top = max(float(S.diagonal().max(initial=0.0)), np.finfo(float).tiny)
    mu = max(mu, RANK_TOL * top)
    while True:
        reduced = _factor_plus(S, mu)
        if reduced is not None:
            return reduced
        mu *= 10.0


def _factor_plus(S, mu: float):
    """The factor of S + mu I (dense or sparse, as S), or None when it fails."""
    if not isinstance(S, np.ndarray):
        return S.shifted(mu)
    shifted = S.copy()  # not S + mu I: an identity of S's size costs as much again
    shifted[np.diag_indices_from(shifted)] += mu
    factor = cholesky(shifted)
    return None if factor is None else ReducedSystem(factor, mu)


def partition_system(diag, P, q: np.ndarray, A, b: np.ndarray, x: np.ndarray, free: np.ndarray):
    """Blocks of the augmented KKT system of a partition, with x_B at its bounds.

    [[H_FF, A_F'], [A_F, 0]] [x_F; y] = [top; bottom], top = -q_F - P_FB x_B,
    bottom = b - A_B x_B; ``H_FF`` is a vector when P is diagonal (``diag``).
    """
    fixed = ~free
    bottom = b - A[:, fixed] @ x[fixed]
    if diag is not None:
        return diag[free], A[:, free], -q[free], bottom
    top = -q[free] - P[np.ix_(free, fixed)] @ x[fixed]
    return P[np.ix_(free, free)], A[:, free], top, bottom


# Largest augmented system solved densely by least squares when it is singular,
# and the largest with a diagonal H_FF (and a dense A_F) factored densely.
LSTSQ_MAX = 3000
DENSE_AUGMENTED_MAX = 1000
# Regularisations of the refined solve (relative to max |K|), tried in turn,
# its steps, and the residual (relative to the largest term) it must reach.
# A step shrinks the error along an eigenvalue lambda of K by
# eps / (eps + lambda): near a degenerate vertex K has eigenvalues of 1e-7
# of its largest, where 1e-8 gains 0.85 a step (CVXQP1_M); 1e-12 converges in
# a few steps, unless its factorisation is too inaccurate, and then 1e-8 is
# the fallback (not after a drift at 1e-12: ``refined_solve``).
REFINE_EPS = (1e-12, 1e-8)
REFINE_STEPS = 50
# Growth of the normwise residual past its smallest at which refinement stops.
DIVERGED = 100.0
REFINE_TOL = 1e-14
# SuperLU's factorisations of the regularised (quasi-definite) K, tried in
# turn: L D L' in a symmetric fill-reducing order (diagonal pivots), then LU
# with partial pivoting, whose fill is larger (the lifted KKT matrix of 2000
# sparse inequalities: 1.5 s against 0.07 s; QGROW22's polish, order 1198:
# 7.5 against 2.6 ms) but whose refinement can end closer to rounding on
# ill-conditioned systems (once measured: CVXQP1_M through the augmented
# Lagrangian, K of order 1500, an absolute duality gap of 1.2e-9 after the
# L D L' and below 1e-9 after the LU; the L D L' has come first at every
# order since session 24, and test_alm's CVXQP1_M passes through it). From
# LDL_FIRST_MIN rows the compiled L D L' comes before both, and the Newton
# system's first factorisation is its own (``_alm_system``).
LDL_FIRST_MIN = 4000
# Up to this order a dense (H_FF, A_F) system is refined with LAPACK's LU.
DENSE_REFINE_MAX = 300
REFINE_FACTORS = (
    dict(permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}),
    {},
)
# The polish through S (below): up to this many rows, where S's Cholesky runs
# on the calling thread (OpenBLAS's dpotrf splits from order 100, measured)
# and S costs less than the LU; and the rowwise residual its answer must
# reach. Refinement from S stops on the normwise test, which large y meet
# with rows of A x = b off by O(1) (a review: |y| ~ 1e15, rows nearly
# dependent, 2.4 against 4.4e-15 from the LU).
SCHUR_POLISH_MAX_ROWS = 100
# The largest fraction of a sparse S (many rows) that may be nonzero for the
# refined solve to go through it (CONT-200's: 0.03 %, CONT-050's 0.5 %).
SCHUR_POLISH_MAX_FILL = 0.01
ROWWISE_TOL = 1e-14


def solve_augmented(H_FF, A_F, top: np.ndarray, bottom: np.ndarray):
    """Solve [[H_FF, A_F'], [A_F, 0]] [x_F; y] = [top; bottom] to the augmented system's accuracy.

    The Schur complement squares the conditioning of the free block, and
    recovering x_F = -H_FF^{-1}(q_F + A_F'y) from large multipliers y loses
    digits to cancellation; the augmented system does neither. A positive
    diagonal H_FF beside a small dense A_F goes through S nonetheless, refined
    on the augmented residual, when that meets the LU path's test and every
    row its own terms to ``ROWWISE_TOL``; otherwise an LU of the full matrix.
    ``H_FF`` is a vector (diagonal) or a dense matrix. When A_F lacks full
    row rank (fewer free variables than rows at a degenerate vertex) the
    matrix is singular but the system may still be consistent: x_F is then
    unique and y is not, and a least-squares solution is returned if it
    solves the system (dense; for a sparse A_F with ``SPARSE_MIN_ROWS`` rows
    or more, the refined solve from 0, which converges to the same
    minimum-norm solution in O(nnz(factor)) memory). Returns None otherwise.
    """
    k, m = top.shape[0], bottom.shape[0]
    rhs = np.concatenate([top, bottom])
    # A diagonal H_FF beside a dense A_F: dense up to DENSE_AUGMENTED_MAX (LAPACK's
    # LU 4-10x faster than SuperLU's overhead at 70-500, slower by 2600).
    small = H_FF.ndim == 1 and k + m <= DENSE_AUGMENTED_MAX
    sparse = spa.issparse(A_F) or spa.issparse(H_FF) or (H_FF.ndim == 1 and not small)
    if small and not sparse and m < SCHUR_POLISH_MAX_ROWS and k >= m and (H_FF > 0.0).all():
        # Through S = A_F H^-1 A_F', refined on the augmented residual, and
        # accepted only when every row meets its own terms to ROWWISE_TOL: no
        # LU of order k + m, which OpenBLAS splits over threads from order 128-145
        # (0.25 ms on one thread at 145-203, 2-65 ms on two shared cores).
        solve = _schur_solver(H_FF, A_F)
        if solve is not None:
            K = _DiagonalAugmented(H_FF, A_F)
            sol = refine(K, K.absolute(), solve, rhs, solve(rhs), rowwise_tol=ROWWISE_TOL)
            if sol is not None:
                return sol[:k], sol[k:]
    if sparse:
        H = spa.diags(H_FF) if H_FF.ndim == 1 else spa.csc_matrix(H_FF)
        K = spa.bmat([[H, spa.csc_matrix(A_F).T], [spa.csc_matrix(A_F), None]], format="csc")
    else:
        H = np.diag(H_FF) if H_FF.ndim == 1 else H_FF
        K = np.block([[H, A_F.T], [A_F, np.zeros((m, m))]])
    sol = None
    if k >= m:
        solve = _lu_solver(K, sparse)
        sol = None if solve is None else solve(rhs)
        if sol is not None and np.isfinite(sol).all():
            # Partial pivoting bounds the residual by eps |L||U||sol|: rows of
            # A x = b can inherit the rounding of large multipliers (seen:
            # |y| = 4e4 beside a P of 1e-3 left A x = b 3x above its 1e-12
            # tolerance). Refinement with the same factor brings each row to
            # its own rounding level.
            refined = refine(K, abs(K) if sparse else np.abs(K), solve, rhs, sol)
            if refined is not None:
                sol = refined
            return sol[:k], sol[k:]
    if spa.issparse(A_F) and m >= SPARSE_MIN_ROWS:
        return refined_solve(H_FF, A_F, top, bottom, np.zeros(k + m))
    if k + m > LSTSQ_MAX:
        return None
    dense = K.toarray() if sparse else K
    for sol in (np.linalg.lstsq(dense, rhs, rcond=None)[0], _rows_first(dense, k, rhs)):
        if sol is None or not np.isfinite(sol).all():
            continue
        size = np.abs(dense) @ np.abs(sol) + np.abs(rhs)
        if (np.abs(dense @ sol - rhs) <= 1e-12 * size + np.finfo(float).tiny).all():
            return sol[:k], sol[k:]
    return None


def _rows_first(K: np.ndarray, k: int, rhs: np.ndarray) -> np.ndarray | None:
    """x_F from the rows alone when they fix it (A_F of full column rank), then y of least norm.

    ``K`` is the dense [[H, A_F'], [A_F, 0]] with k free variables, ``rhs``
    its (top, bottom).

    The least squares of the whole augmented matrix cuts its singular values
    at eps times the largest, a curvature: beside curvatures of 7e7 that cut
    the rows' own (a 4 x 2 problem, rows of 1 and 1e-4, ended stalled while
    its rows fix x to 2e-16). Solved apart, A_F x_F = bottom and
    A_F' y = top - H x_F each keep their own scale. None when the rows do
    not fix x_F.
    """
    A = K[k:, :k]
    if k == 0 or A.shape[0] < k:
        return None
    x, _, rank, _ = np.linalg.lstsq(A, rhs[k:], rcond=None)
    if rank < k:
        return None
    y = np.linalg.lstsq(A.T, rhs[:k] - K[:k, :k] @ x, rcond=None)[0]
    return np.concatenate([x, y])


def _schur_solver(h: np.ndarray, A_F: np.ndarray):
    """rhs -> K^-1 rhs for K = [[diag(h), A_F'], [A_F, 0]], h > 0, by the Cholesky of S.

    None when S = A_F diag(1/h) A_F' is numerically singular.
    """
    inv = 1.0 / h
    reduced = factor_reduced(weighted_gram(A_F, inv), h.size)
    if reduced is None:
        return None
    k = h.size

    def solve(rhs: np.ndarray) -> np.ndarray:
        top = rhs[:k]
        y = reduced.newton_step(A_F @ (inv * top) - rhs[k:])
        return np.concatenate([inv * (top - A_F.T @ y), y])

    return solve


class _DiagonalAugmented:
    """K = [[diag(h), A'], [A, 0]] as a product by blocks: no (k + m)^2 array."""

    def __init__(self, h: np.ndarray, A: np.ndarray):
        self.h, self.A = h, A

    def __matmul__(self, v: np.ndarray) -> np.ndarray:
        k = self.h.size
        return np.concatenate([self.h * v[:k] + self.A.T @ v[k:], self.A @ v[:k]])

    def absolute(self) -> _DiagonalAugmented:
        return _DiagonalAugmented(np.abs(self.h), np.abs(self.A))


def _lu_solver(K, sparse: bool):
    """rhs -> K^-1 rhs by an LU with partial pivoting, or None when K is exactly singular."""
    if sparse:
        try:
            return spla.splu(K).solve
        except RuntimeError:
            return None
    lu, piv, info = lapack.dgetrf(K)
    if info != 0:
        return None
    return lambda rhs: lapack.dgetrs(lu, piv, rhs)[0]


def refined_solve(H_FF, A_F, top: np.ndarray, bottom: np.ndarray, start: np.ndarray):
    """The solution of a singular but consistent KKT system nearest ``start``.

    At a degenerate vertex, or on a face of optimal solutions, the augmented
    system of the partition is singular: x_F (or y) is not unique, and the
    least-squares solution can lie far from the iterate, outside the box.
    Iterative refinement with the quasi-definite [[H + eps I, A'], [A, -eps I]]
    is the proximal point method on the linear system: it converges to a
    solution when one exists and leaves the null-space components of
    ``start`` (the current iterate) where they are. Returns (x_F, y), or None
    when the residual does not reach rounding level.
    """
    k, m = top.shape[0], bottom.shape[0]
    dense = k + m <= DENSE_REFINE_MAX and not (spa.issparse(H_FF) or spa.issparse(A_F))
    if dense:  # small: LAPACK, without the sparse objects' overhead (1-2 ms)
        H = np.diag(H_FF) if H_FF.ndim == 1 else H_FF
        K = np.block([[H, A_F.T], [A_F, np.zeros((m, m))]])
        absK = np.abs(K)
    else:
        H = spa.diags(H_FF) if H_FF.ndim == 1 else spa.csc_matrix(H_FF)
        A_F = spa.csc_matrix(A_F)
        K = spa.bmat([[H, A_F.T], [A_F, spa.csc_matrix((m, m))]], format="csc")
        absK = abs(K)
    rhs = np.concatenate([top, bottom])
    signs = np.concatenate([np.ones(k), -np.ones(m)])
    # A positive diagonal H_FF beside many sparse rows: S = A_F H^-1 A_F' is
    # positive definite, so its L D L' is stable where K's is not (CONT-200:
    # K's diverged in refinement, 0.44 s, before K's LU, 0.96 s; S's 0.42 s).
    schur = H_FF.ndim == 1 and not dense and m >= SPARSE_MIN_ROWS and bool((H_FF > 0.0).all())
    epsilons = [relative * max(1.0, float(absK.max())) for relative in REFINE_EPS]
    # The cheaper factorisations at every shift before the dearer ones: S's
    # (positive definite), K's compiled L D L' (CONT-300's polish: 4e-12
    # refines to no solution, 4e-8 does, 0.4 s a factor against SuperLU's
    # 2.6 s), then SuperLU's.
    compiled = not dense and K.shape[0] >= LDL_FIRST_MIN
    analysis: list = []  # the compiled factorisation's order and analysis, once

    # The kinds of factorisation, each at every shift, made only when reached.
    kinds = (
        (schur, lambda e: _sparse_schur_solvers(H_FF + e, A_F, e)),
        (compiled, lambda e: _compiled_solvers(K, e * signs, analysis)),
        (True, lambda e: _regularised_solvers(K, e * signs, dense)),
    )
    # A refinement that drifts at shift e stood still with its solution
    # running off: the system is most likely inconsistent, and a shift as
    # large converges no faster (its rate is e / (e + lambda)); a smaller
    # one may still be tried (a consistent system whose rate at 1e-8 was
    # near 1: nearly dependent rows, multipliers of 1e6, a review).
    drifted_at = np.inf
    for wanted, factorisations in kinds:
        for e in epsilons if wanted else ():
            if e >= drifted_at:
                continue
            for solve, rowwise_tol in factorisations(e):
                drifted: list = []
                best = refine(K, absK, solve, rhs, start, rowwise_tol, drifted)
                if best is not None:
                    return best[:k], best[k:]
                if drifted:  # nor will this shift's other factorisations
                    drifted_at = e
                    break
    return None


def _compiled_solvers(K, shift: np.ndarray, analysis: list):
    """(solve with K + diag(shift), inf) by the compiled L D L' in a minimum-degree order.

    ``analysis`` keeps the order and analysis for the next shift; nothing
    where the kernels are not built or the factor meets a zero pivot.
    """
    from ._sparse_schur import factor_in_order, symmetric_analysis  # (it imports this module)

    _deadline.check()
    regularised = spa.csc_matrix(K + spa.diags(shift))
    if not analysis:
        analysis.extend(symmetric_analysis(regularised)[:2])
    if analysis[1] is not None:
        solve = factor_in_order(regularised, analysis[0], analysis[1])
        if solve is not None:
            yield solve, np.inf


def _regularised_solvers(K, shift: np.ndarray, dense: bool):
    """(solve with K + diag(shift), inf) per factorisation of ``REFINE_FACTORS`` that works."""
    if dense:
        solve = _lu_solver(K + np.diag(shift), sparse=False)
        if solve is not None:
            yield solve, np.inf
        return
    regularised = spa.csc_matrix(K + spa.diags(shift))
    for options in REFINE_FACTORS:
        # A polish can try several factorisations of seconds each (the
        # proximal loop on 4000 infeasible rows: 37 s a polish).
        _deadline.check()
        try:
            yield spla.splu(regularised, **options).solve, np.inf
        except RuntimeError:
            continue


def _sparse_schur_solvers(h: np.ndarray, A_F, c: float):
    """(solve with [[diag(h), A_F'], [A_F, -c I]], ROWWISE_TOL), by the L D L' of S + c I.

    S = A_F diag(1/h) A_F', on the dual iteration's plan of a sparse S (its
    order and compiled factorisations). Nothing when S is dense, when its
    factor would cost a dense one's (no plan: until session 21 SuperLU
    tried it below ``SCHUR_POLISH_MAX_FILL``), or when a pivot is not
    positive: K's factorisations follow. The rowwise test is the dense Schur
    polish's (``solve_augmented``): S loses rows of A x = b beside large
    multipliers.
    """
    from ._sparse_schur import ldl, sparse_gram, sparse_gram_plan  # (it imports this module)

    inv = 1.0 / h
    k, m = h.size, A_F.shape[0]
    A_F = spa.csc_matrix(A_F)
    if gram_dense_by_a_column(A_F):  # S is dense: K's own factors
        return
    # The dual iteration's sparse S and its compiled factorisations, in an
    # order of this A_F's own (not cached: each polish has its free set).
    plan = sparse_gram_plan(A_F, cache=False)
    if plan is None:
        return
    S = sparse_gram(plan, inv).matrix
    # A denser S fills its factor towards m^3 / 3 flops, where K's own
    # factor stays sparse: 2000 random sparse inequalities, lifted and
    # doubled (m = 4000, S 10 % full), 2.3 s a factor against K's 0.3 s.
    if S.nnz > SCHUR_POLISH_MAX_FILL * m * m:
        return
    lu = ldl(spa.csc_matrix(S + c * spa.eye(m)), 0.0, plan.symbolic)
    if lu is None:
        return
    order = plan.order

    def solve(rhs: np.ndarray) -> np.ndarray:
        top = rhs[:k]
        y = np.empty(m)
        y[order] = lu.solve((A_F @ (inv * top) - rhs[k:])[order])
        return np.concatenate([inv * (top - A_F.T @ y), y])

    yield solve, ROWWISE_TOL


def refine(
    K,
    absK,
    solve,
    rhs: np.ndarray,
    start: np.ndarray,
    rowwise_tol: float = np.inf,
    drifted: list | None = None,
) -> np.ndarray | None:
    """Iterative refinement of K s = rhs from ``start``; ``solve`` applies a (rough) K^-1.

    The best iterate, once it meets ``REFINE_TOL`` normwise and every row
    its own terms to ``rowwise_tol``; else None. When the refinement stops
    because it drifts (:func:`_drifting`: the mark of an inconsistent
    system, or of one this inverse cannot solve), True is appended to
    ``drifted`` when given.
    """
    sol, best, best_error = start.copy(), None, (np.inf, np.inf)
    best_normwise, history, path = np.inf, [], []
    for step in range(REFINE_STEPS):
        residual = rhs - K @ sol
        error_rows = np.abs(residual)
        path.append((float(error_rows.max(initial=0.0)), float(np.abs(sol).max(initial=0.0))))
        if _drifting(path):
            if drifted is not None:
                drifted.append(True)
            break
        size = absK @ np.abs(sol) + np.abs(rhs)
        normwise = float(error_rows.max(initial=0.0)) / max(1.0, float(size.max(initial=0.0)))
        # Past REFINE_TOL (normwise), refine on while the rows' own errors
        # fall: a row of small terms (A x = b beside a large P x) reaches its
        # rounding floor only then, and the duality gap multiplies its
        # residual by y. Near a singular system each step gains little (0.6
        # seen), hence the 0.9 and the many steps.
        rowwise = float((error_rows / np.maximum(size, np.finfo(float).tiny)).max(initial=0.0))
        error = (normwise if normwise > REFINE_TOL else 0.0, rowwise)
        # (>=: rows solved exactly stay so, and TAME's polish ran its 50 steps.)
        if best_error[0] == 0.0 and error[1] >= 0.9 * best_error[1]:
            break
        # Diverging: an L D L' without pivoting too unstable for this K
        # (CONT-200's polish, 50 steps to 1e103 in 0.7 s before the LU).
        if normwise > max(REFINE_TOL, DIVERGED * best_normwise):
            break
        best_normwise = min(best_normwise, normwise)
        history.append(best_normwise)
        if _out_of_reach(history, REFINE_STEPS - step - 1):
            break
        if error < best_error:
            best, best_error = sol, error
        sol = sol + solve(residual)
        if not np.isfinite(sol).all():
            break
    if best is None or best_error[0] > 0.0 or best_error[1] > rowwise_tol:
        return None
    return best


# Steps over which refinement's rate of convergence is measured, and the
# residual (times REFINE_TOL) down to which the rate is judged: nearer, a
# plateau or a swing can still end below it (a review's fuzz: 1.1e-14 for 8
# steps, then 9.6e-15).
RATE_STEPS = 5
RATE_ABOVE = 10.0
# Relative change of the largest residual over RATE_STEPS steps below which
# a refinement whose solution doubled is drifting (:func:`_drifting`).
DRIFT_STILL = 0.01


def _drifting(path: list) -> bool:
    """Whether the solution doubled over ``RATE_STEPS`` steps, its residual standing still.

    ``path`` holds (max |residual|, max |solution|) per step. On a singular,
    inconsistent system the regularised inverse moves the solution along the
    null space by a constant amount a step, and the residual stays at the
    least-squares one: the residual relative to the growing terms then falls
    as 1/k, slowly enough to look like convergence to :func:`_out_of_reach`
    (QBANDM's wrong partitions: 9.8e-4 absolute, to three digits and more,
    for 50 steps while max |x| went from 840 to 2e8, 3 ms a polish). A
    converging refinement shrinks its residual at its rate; one whose
    inverse is too inaccurate moves it about (and may end in ``DIVERGED``):
    only a residual within ``DRIFT_STILL`` of where it was counts.
    """
    if len(path) <= RATE_STEPS:
        return False
    (r_then, s_then), (r_now, s_now) = path[-1 - RATE_STEPS], path[-1]
    # From a zero start any growth doubles: only a solution of some size counts.
    return s_then > 0.0 and s_now > 2.0 * s_then and abs(r_now - r_then) <= DRIFT_STILL * r_then


def _out_of_reach(history: list, steps_left: int) -> bool:
    """Whether the normwise residual, at its rate over the last ``RATE_STEPS``, misses
    ``REFINE_TOL`` within ``steps_left`` steps.

    Refinement converges linearly, at the rate of the regularised inverse
    on the system's smallest eigenvalues; on a singular, inconsistent
    system it creeps towards the least-squares residual (QBANDM's and
    QSCSD6's failed polishes: 4e-13 to 3e-14 in 50 steps, 12 ms each).
    """
    if len(history) <= RATE_STEPS or history[-1] <= RATE_ABOVE * REFINE_TOL:
        return False
    rate = (history[-1] / history[-1 - RATE_STEPS]) ** (1.0 / RATE_STEPS)
    if rate >= 1.0:  # no fall, or one too small to survive the root
        return True
    return np.log(REFINE_TOL / history[-1]) / np.log(rate) > steps_left


def clip_to_box(x: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> np.ndarray | None:
    """x clipped to the box, or None if it leaves the box by more than rounding."""
    slack = 1e-12 * (1.0 + np.abs(x))
    if ((x < lb - slack) | (x > ub + slack)).any():
        return None
    return np.minimum(np.maximum(x, lb), ub)
