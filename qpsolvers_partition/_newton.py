"""The partitioning step in its lean form: diagonal P, A given dense (stored compressed if sparse).

Most solves of a muscle problem are a few undamped Newton steps on the dual,
each one a partitioning step that the Armijo test accepts at unit length. At
muscle sizes (m ~ 30) the linear algebra of a step costs a few microseconds,
while the same step in numpy costs some forty calls of microseconds each. So
the steps run in a compiled kernel (``_lean.pyx``: the clipped minimiser, the
equality residual, the dual value, rank updates of the Schur complement, its
Cholesky factor, the line search when the unit step fails and proximal steps
on singular pieces); the numpy loop :func:`numpy_steps`, without those two
safeguards, is the kernel's fallback where it is not built and its reference
in the tests.

As soon as another safeguard is needed (for the numpy loop also a singular
Schur complement or a failed unit step; for both a nearly linear piece, a
certificate of infeasibility, a Newton step on one quadratic piece that does
not converge and whose rounding the kernel's refinement of that piece does
not remove) the loop stops and hands its last accepted point,
and its proximal term, to the globalised iteration of ``_active_set``, which
continues from there. Every accepted step increases the maximised function,
so the combination keeps the guarantees of the globalised iteration.
"""

from __future__ import annotations

import contextvars
from dataclasses import dataclass

import numpy as np

from . import _deadline
from ._box import Partition, clip_partition
from ._kkt import DRIFT_RATIO, REBUILD_EVERY, factor_reduced

try:
    from . import _lean
except ImportError:  # not built (a source checkout without a compiler)
    _lean = None
try:
    from ._ordering import approximate_minimum_degree
except ImportError:  # not built: S is factored dense
    approximate_minimum_degree = None

#: Whether the compiled kernel is in use (else the numpy fallback, slower).
COMPILED = _lean is not None

# The line search, here and in the globalised iteration (``_active_set``).
ARMIJO = 1e-4
# Directional derivative still above this fraction of its initial value at the
# unit step: d is nearly linear along the direction (the globalised iteration
# then extends the step or looks for unboundedness).
LINEAR = 0.5
LINE_SEARCH_EVALS = 60
EXTENSION = 8.0
MAX_EXTENSIONS = 40
# Proximal weight mu relative to the largest diagonal entry of a singular S,
# and how well a proximal subproblem must be solved before the anchor moves.
PROX_MU_START = 1e-2
PROX_SOLVED = 0.1
# Growth of mu when the kernel retries a proximal step that found no
# increase (from the same point, up to PROX_MU_START times S's largest
# diagonal entry; ``_lean.newton_loop``).
PROX_RETRY = 100.0
# Relative margin of a Farkas certificate that rounding cannot explain.
CERTIFICATE_MARGIN = 1e-9
# Lean steps (compiled, or numpy_steps) before the globalised iteration takes
# over (a lean step never cycles, it is monotone, but long runs are the
# globalised iteration's business).
# 50 until session 12: full-body muscle problems at capacity (71 x 416) need
# 50-80, and each step the globalised iteration takes in numpy costs about
# 1 ms against the kernel's 80 us.
MAX_STEPS = 500
# Rows from which, and L's entries relative to a dense triangle's up to
# which, the kernel factors S sparse (``_sparse_factor``).
SPARSE_FACTOR_ROWS = 48
SPARSE_FACTOR_FILL = 0.5
# The kernel's reason (``_lean.STOPS``) for a full Newton step that kept its
# free set and left a residual: rounding, for the polish.
ROUNDING_ON_ONE_PIECE = "rounding on one piece"


@dataclass
class Handoff:
    """Where the lean loop stopped: the globalised iteration starts from y.

    ``y`` is in the rows scaled by ``_active_set.DualProblem``; ``steps`` is
    the number of Newton steps taken (0: start afresh from the seed).
    """

    y: np.ndarray
    steps: int
    safeguards: list
    #: The proximal term to go on with at y, mu/2 |y - anchor|^2 (mu = 0:
    #: none): the smallest mu of the kernel's proximal episode, not the
    #: larger one of a retried step (``_lean.newton_loop``).
    mu: float = 0.0
    anchor: np.ndarray | None = None
    #: Why the lean loop stopped, and how many proximal steps it retried
    #: with a larger mu (for diagnosis).
    reason: str = ""
    retries: int = 0


@dataclass
class Converged:
    """x(y) meets the row tolerance: the quantities the result needs (scaled rows)."""

    y: np.ndarray
    x: np.ndarray
    #: The fixed sets of x = clip(-c / p); variables with lb = ub count as lower.
    partition: Partition
    g: np.ndarray
    abs_Ax: np.ndarray
    ATy: np.ndarray
    #: max_i |g_i| / tolerance_i (at most 1).
    residual: float
    steps: int
    row_scale: np.ndarray
    safeguards: list
    #: Proximal steps the kernel retried with a larger mu (as ``Handoff``'s).
    retries: int = 0


def lean_applies(qp) -> bool:
    """Whether the lean loop applies: P is diagonal, A dense with rows."""
    return qp.diag is not None and isinstance(qp.A, np.ndarray) and qp.m > 0


def compiled(qp) -> bool:
    """Whether the compiled loop applies: it is built and :func:`lean_applies`."""
    return _lean is not None and lean_applies(qp)


def compiled_steps(qp, tol: float, eps_abs: float, seed, max_steps: int, exact: bool = True):
    """Lean Newton steps by the compiled kernel, from the seeded partition at y = 0.

    ``seed`` is a ``_box.Partition`` or None (cold: every variable free).
    With ``exact`` a refused unit step goes to the maximiser along the step
    (``_active_set.maximiser_on_line``), else to Illinois' root of the slope.
    Returns :class:`Converged` or :class:`Handoff`.
    """
    As, start, index, value, rows = _lean.prepare(np.ascontiguousarray(qp.A), qp.b)
    factor = _sparse_factor(start, index, qp.m)
    if seed is None:
        lower = upper = np.zeros(qp.n, dtype=np.uint8)
    else:
        lower, upper = seed.lower.view(np.uint8), seed.upper.view(np.uint8)
    (
        converged,
        steps,
        y,
        x,
        lower,
        upper,
        g,
        abs_Ax,
        ATy,
        residual,
        searched,
        singular,
        mu,
        anchor,
        stop,
        extended,
        retries,
    ) = _lean.newton_loop(
        As,
        start,
        index,
        value,
        factor,
        rows,
        eps_abs,
        qp.q,
        qp.diag,
        qp.lb,
        qp.ub,
        tol,
        lower,
        upper,
        min(max_steps, MAX_STEPS),
        ARMIJO,
        LINEAR,
        EXTENSION,
        MAX_EXTENSIONS,
        LINE_SEARCH_EVALS,
        REBUILD_EVERY,
        DRIFT_RATIO,
        PROX_MU_START,
        PROX_SOLVED,
        PROX_RETRY,
        CERTIFICATE_MARGIN,
        _deadline.current(),
        exact,
    )
    safeguards = (
        ["extended_step"] * extended + ["line_search"] * searched + ["singular_schur"] * singular
    )
    if converged:
        partition = Partition(lower.view(bool), upper.view(bool))
        return Converged(
            y, x, partition, g, abs_Ax, ATy, residual, steps, rows[0], safeguards, retries
        )
    return Handoff(y, steps, safeguards, mu, anchor, stop, retries)


# The last sparse-factor analysis and its pattern, kept across the solves of
# a sequence (``sequence.PartitionSolver`` sets it for its solves; unset for
# a single solve): a one-item list, its item ``(m, start, index, analysis)``
# or None. A motion's frames have the pattern of their moment arms, and the
# analysis is a fifth of a warm full-body frame (71 rows); it depends on the
# pattern alone, so the answers are the same bits.
LAST_ANALYSIS: contextvars.ContextVar = contextvars.ContextVar("last_analysis")


def _sparse_factor(start: np.ndarray, index: np.ndarray, m: int) -> tuple:
    """The kernel's analysis for a sparse Cholesky of S, or () (dense).

    Where A is stored compressed (``start`` not empty) with at least
    ``SPARSE_FACTOR_ROWS`` rows, S = A_F D A_F' is sparse too: MyoSuite's
    full body (71 rows) has 1249 of its 5041 entries, and in an approximate
    minimum degree order its L 660 of the 2556 of a dense one. The dense
    unblocked Cholesky there took half of each step. The order and L's
    pattern are those of every column free, which hold any free set's; the
    last analysis is reused where ``LAST_ANALYSIS`` holds one of this pattern.
    """
    if not _factored_sparse(start, m):
        return ()
    holder = LAST_ANALYSIS.get(None)
    if holder is not None and holder[0] is not None:
        last_m, last_start, last_index, analysis = holder[0]
        same = last_m == m and np.array_equal(start, last_start)
        if same and np.array_equal(index, last_index):
            return analysis
    analysis = _analysed_factor(start, index, m)
    if holder is not None:
        holder[0] = (m, start, index, analysis)
    return analysis


def _factored_sparse(start: np.ndarray, m: int) -> bool:
    """Whether S may be factored sparse: A compressed, at least ``SPARSE_FACTOR_ROWS`` rows."""
    # The kernel's offsets into S are C ints: m^2 below 2^31 (S itself, m^2
    # doubles, would then be 16 GB).
    sized = SPARSE_FACTOR_ROWS <= m < 46341
    return start.size > 0 and sized and approximate_minimum_degree is not None


def _analysed_factor(start: np.ndarray, index: np.ndarray, m: int) -> tuple:
    """The analysis of :func:`_sparse_factor`, made afresh, or () where L fills too much."""
    indptr, indices = _lean.schur_pattern(start, index, m)
    analysis = _lean.cholesky_pattern(indptr, indices, approximate_minimum_degree(indptr, indices))
    if analysis[4][-1] > SPARSE_FACTOR_FILL * (m * (m + 1) // 2):
        return ()
    return analysis


def numpy_steps(dual, tol: float, floor: np.ndarray, y, free, g0, max_steps: int):
    """Lean Newton steps with numpy: the kernel's fallback and reference.

    A unit step without sufficient increase stops it (the kernel runs the
    line search instead).

    ``dual`` is the row-scaled ``_active_set.DualProblem`` of a diagonal P
    with dense A; ``free`` is the free set of the point the first step starts
    from and ``g0`` its equality residual (cold: the seeded partition's point
    at y = 0, so that the first step lands on its KKT solution). Returns
    :class:`Converged` or :class:`Handoff`.
    """
    max_steps = min(max_steps, MAX_STEPS)
    curv = dual.curv
    A, absA, b, abs_b, row_sum = dual.A, dual.absA, dual.b, dual.abs_b, dual.row_sum
    q, p, inv_p, lb, ub = dual.qp.q, curv.p, curv.inv_p, curv.lb, curv.ub
    pinned = curv.pinned if curv.pinned.any() else None
    schur = curv._schur
    step = _newton_direction(schur, free, g0)
    if step is None:
        return Handoff(y, 0, [])
    value = s0 = None
    for k in range(1, max_steps + 1):
        y_new = y + step
        c = q + A.T @ y_new
        u = -c * inv_p
        x = np.minimum(np.maximum(u, lb), ub)
        g = A @ x - b
        abs_g = np.abs(g)
        if (abs_g <= tol * (row_sum * np.abs(x).max(initial=0.0) + abs_b) + floor).all():
            abs_Ax = absA @ np.abs(x)
            row_tol = tol * (abs_Ax + abs_b) + floor
            if (abs_g <= row_tol).all():
                residual = float((abs_g / row_tol).max())
                partition = clip_partition(u, lb, ub, curv.pinned)
                return Converged(
                    y_new, x, partition, g, abs_Ax, c - q, residual, k, dual.row_scale, []
                )
        _deadline.check()  # after the convergence test: a converged step is returned
        new_value = 0.5 * float(x @ (p * x)) + float(c @ x) - float(y_new @ b)
        s0 = float(step @ g0)
        s1 = float(step @ g)
        if not _accepted(value, new_value, s0, s1):
            return Handoff(y, k - 1, [])
        new_free = (u >= lb) & (u <= ub)
        if pinned is not None:
            new_free &= ~pinned
        if np.array_equal(new_free, free):
            # Newton's step is exact on one quadratic piece: a residual left is
            # rounding, which the globalised iteration's polish deals with.
            return Handoff(y_new, k, [], reason=ROUNDING_ON_ONE_PIECE)
        y, free, g0, value = y_new, new_free, g, new_value
        step = _newton_direction(schur, free, g)
        if step is None or not float(step @ g) > 0.0:
            return Handoff(y, k, [])
    return Handoff(y, max_steps, [])


def _accepted(value, new_value, s0: float, s1: float) -> bool:
    """The unit step's line-search test, as the globalised iteration applies it.

    ``value`` is None for the first step, which goes from a partition's KKT
    point rather than from x(y): like the globalised iteration's first step,
    it is taken whatever its length.
    """
    if value is None:
        return True
    if s1 >= 0.0:
        return s1 <= LINEAR * s0
    change = new_value - value
    if abs(change) <= 1e3 * np.finfo(float).eps * abs(value):
        change = 0.5 * (s0 + s1)
    return change >= ARMIJO * s0


def _newton_direction(schur, free: np.ndarray, g: np.ndarray) -> np.ndarray | None:
    """S^-1 g for S = A_F P_FF^-1 A_F', or None when S is numerically singular."""
    reduced = factor_reduced(schur(free), int(free.sum()))
    return None if reduced is None else reduced.newton_step(g)
