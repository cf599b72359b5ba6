"""The partitioning (primal-dual active-set) iteration, globalised.

The iteration works on the dual function of the equality constraints,

    d(y) = min_{lb <= x <= ub} 1/2 x'Px + q'x + y'(Ax - b),

which is concave, piecewise quadratic and continuously differentiable, with
gradient g(y) = A x(y) - b. A Newton step on d,

    S dy = g,     S = A_F P_FF^{-1} A_F',

is exactly one step of the partitioning method: fix the variables that leave
their bounds (they make up the fixed set of x(y)), re-solve the equality KKT
system for the free ones, release the fixed ones whose multiplier has the
wrong sign (they are free in x(y + dy)). The undamped method is this Newton
step with unit length. Two safeguards make it terminate on every problem:

* when A_F loses rank (all variables of an equality row fixed) S is singular
  and d is linear along its null space: the iteration then maximises
  d - mu/2 |y - anchor|^2 (Hessian -(S + mu I), nonsingular) and moves the
  anchor whenever that subproblem is solved: the proximal point method on d;
* a line search on the maximised function: the unit step is kept whenever it
  gives sufficient (Armijo) increase, otherwise the step goes to the
  maximiser along the direction. The function increases monotonically, which
  rules out cycling.

If rounding stops progress (large multipliers, badly scaled P), the KKT system
of the final partition is solved once more in augmented form.

At every iterate, x(y) satisfies bounds, stationarity and complementarity
exactly, by construction; only the equality residual g(y) is driven to zero.
An unbounded d (primal infeasible) shows as a direction w along which d grows
linearly; w is returned as a Farkas certificate: min over the box of w'Ax
exceeds w'b.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as spa

from . import _deadline, _newton
from ._box import BoxPoint, DenseCurvature, DiagonalCurvature, Partition
from ._crossover import crossover
from ._kkt import (
    clip_to_box,
    factor_reduced,
    factor_shifted,
    partition_system,
    solve_augmented,
)
from ._newton import (
    ARMIJO,
    CERTIFICATE_MARGIN,
    EXTENSION,
    LINE_SEARCH_EVALS,
    LINEAR,
    MAX_EXTENSIONS,
    PROX_MU_START,
    PROX_SOLVED,
)
from ._sparse_curvature import SparseCurvature
from ._validation import BoxQP

# Steps between certificate tests while the residual does not contract.
CERTIFICATE_EVERY = 8
# A converged iterate whose residual is still above this fraction of the row
# tolerance gets one more Newton step (see :func:`_refined`).
REFINE_ABOVE = 1e-2
# The fraction of the scale of a singular S (with every variable free) below
# which a later S is given the plain Cholesky again (see ``dependent_rows``).
DEPENDENT_SCALE = 0.5
# Shift of a singular S for that step, relative to its largest diagonal entry.
REFINE_SHIFT = 1e-6
# Status of a cold solve given up after its first step (``solve_dual``'s
# ``rank_exit``): the caller tries another method. Never a user's status.
RANK_DEFICIENT = "rank_deficient"
# The rank deficit of S (rows minus free variables) after the first step above
# which ``rank_exit`` gives up. Each freed variable is a kink of d that the
# line search crosses, a few per proximal step (about 8 on CONT-050 and
# CONT-100, deficits of 225 and 1345: 56 and 179 steps). Measured on sparse
# staircases with n - m = 2, deficits of 1 to 11 take 2 to 128 quick steps,
# where the augmented Lagrangian took 7 to 55 times as long (once by failing
# first, the dual iteration then running from the start).
RANK_DEFICIT_MAX = 100
# Flat Newton steps on one free set that make a stall, and the stalls (each
# tries the polish) before the iteration gives up. Near a degenerate face it
# can stand still for a few steps and then move on: on muscle-like problems
# whose torques lie within 1e-6 of the edge of what the box allows, 7 of 23
# ended stalled at their first stall; with 6 stalls, 1 of those 7 (one took
# 287 -> 352 steps). 3 stalls left 3 of the 7, 10 stalls still 1. The
# definite path only (``solve_dual``'s ``cross_over``).
STALL_STEPS = 3
STALLS = 6
# Steps without halving the residual after which ``solve_dual``'s ``crawl``
# ends the iteration as stalled (a non-diagonal P: see ``partition_``).
CRAWL_STEPS = 20
# A max_iter below this is the caller's budget (real-time frames): no exact
# solves after it, and no last resort (``partition_``). The smallest default.
BUDGET_MIN_ITER = 200


@dataclass
class Settings:
    """Solver settings (keyword arguments of ``solve_problem``)."""

    max_iter: int = 200
    #: Relative tolerance on each equality row: |A_i x - b_i| <= tol * (|A_i| |x| + |b_i|).
    tol: float = 1e-12
    #: Absolute tolerance added to the row tolerance.
    eps_abs: float = 0.0
    #: Seconds from the call after which the solve ends with status ``time_limit``.
    time_limit: float = math.inf
    verbose: bool = False


@dataclass
class Result:
    """Outcome of the iteration, in the caller's row scaling."""

    status: str
    x: np.ndarray | None
    y: np.ndarray | None
    iterations: int
    partition: Partition | None
    safeguards: list = field(default_factory=list)
    certificate: np.ndarray | None = None
    residual: float = np.inf
    #: A x - b, |A| |x| and A'y at x, y (caller's scaling), when the iteration has them.
    products: tuple | None = None


@dataclass
class _Iterate:
    """A dual point; ``ascent``/``objective`` are those of the maximised function.

    Without a proximal term they are g and d themselves; with one (see
    :class:`Proximal`) they are the gradient and value of d - mu/2 |y - anchor|^2.
    """

    y: np.ndarray
    point: BoxPoint
    g: np.ndarray
    value: float
    ascent: np.ndarray
    objective: float


@dataclass
class Proximal:
    """Proximal term mu/2 |y - anchor|^2 subtracted from d.

    Maximising d - mu/2 |y - anchor|^2 has the nonsingular Hessian -(S + mu I);
    moving the anchor to each subproblem's maximiser is the proximal point
    method on d (the method of multipliers on the primal), which reaches the
    maximum of a piecewise quadratic concave function where the undamped
    Newton method would crawl along its linear pieces.
    """

    mu: float
    anchor: np.ndarray


class DualProblem:
    """Evaluation of d(y), x(y) and g(y) for a row-scaled QP."""

    def __init__(self, qp: BoxQP):
        self.qp = qp
        A = qp.A
        if spa.issparse(A):
            absA = abs(A)
            norms = absA.max(axis=1).toarray().ravel()
        else:
            absA = np.abs(A)
            norms = absA.max(axis=1) if A.shape[1] else np.zeros(A.shape[0])
        # Unit row norms keep S well scaled whatever the units of each row.
        self.row_scale = 1.0 / np.where(norms > 0.0, norms, 1.0)
        if spa.issparse(A):
            scale = spa.diags(self.row_scale)
            self.A = spa.csr_matrix(scale @ A)
            self.absA = spa.csr_matrix(scale @ absA)
        else:
            self.A = A * self.row_scale[:, None]
            self.absA = absA * self.row_scale[:, None]
        # |A_i x| <= row_sum_i * max|x|: a cheap bound on each row's tolerance.
        self.row_sum = np.asarray(self.absA.sum(axis=1)).ravel()
        self.b = qp.b * self.row_scale
        self.abs_b = np.abs(self.b)
        if qp.diag is not None:
            self.curv = DiagonalCurvature(qp.diag, qp.lb, qp.ub, self.A)
        elif spa.issparse(qp.P):
            self.curv = SparseCurvature(qp.P, qp.lb, qp.ub, self.A)
        else:
            self.curv = DenseCurvature(qp.P, qp.lb, qp.ub, self.A)
        # Diagonal P and dense A: the lean Newton loop of ``_newton`` can run first.
        self.lean = _newton.lean_applies(qp)

    def evaluate(
        self, y: np.ndarray, warm: Partition | None = None, prox: Proximal | None = None
    ) -> _Iterate:
        c = self.qp.q + self.A.T @ y
        point = self.curv.minimize(c, warm)
        return self._iterate(y, c, point, prox)

    def on_partition(self, y: np.ndarray, part: Partition) -> _Iterate:
        c = self.qp.q + self.A.T @ y
        return self._iterate(y, c, self.curv.on_partition(c, part), None)

    def _iterate(self, y, c, point, prox) -> _Iterate:
        x = point.x
        g = self.A @ x - self.b
        value = self.curv.quadratic(x) + float(c @ x) - float(y @ self.b)
        return _reweigh(_Iterate(y, point, g, value, g, value), prox)

    def tolerance_floor(self, settings: Settings) -> np.ndarray:
        """Absolute part of the row tolerance, in the scaled rows."""
        return settings.eps_abs * self.row_scale + np.finfo(float).tiny

    def row_tolerance(self, x: np.ndarray, settings: Settings, exact: bool = True) -> np.ndarray:
        """Per-row tolerance at x: tol times the size of the terms of A_i x - b_i.

        ``exact=False`` bounds |A_i| |x| by row_sum_i max|x| (one max instead
        of a product with |A|): an upper bound, enough to tell that an iterate
        has not converged.
        """
        if exact:
            size = self.absA @ np.abs(x) + self.abs_b
        else:
            size = self.row_sum * float(np.abs(x).max(initial=0.0)) + self.abs_b
        return settings.tol * size + self.tolerance_floor(settings)

    def certificate_margin(self, w: np.ndarray) -> float:
        """min over the box of w'Ax minus w'b, relative to its terms (> 0 proves infeasibility)."""
        return certificate_margin(self.A, self.absA, self.b, self.qp.lb, self.qp.ub, w)


# Entries of a candidate certificate below this fraction of its largest are
# rounding: set to 0 before the test.
CERTIFICATE_NOISE = 1e-13


def without_noise(w: np.ndarray) -> np.ndarray:
    """w with its entries below CERTIFICATE_NOISE of the largest set to 0.

    On a row whose slack has a bound on one side only, a multiplier of
    -1e-25 against 1 elsewhere picks the infinite bound and makes the
    margin -inf: contradictory rows G x <= h went to ``max_iter`` (5,035
    proximal dual steps on 2 variables) with the right certificate in hand
    but for such entries. The test then holds for the returned w exactly.
    """
    size = float(np.max(np.abs(w), initial=0.0))
    return np.where(np.abs(w) <= CERTIFICATE_NOISE * size, 0.0, w)


def certificate_margin(A, absA, b: np.ndarray, lb: np.ndarray, ub: np.ndarray, w) -> float:
    """min over lb <= x <= ub of w'Ax - w'b, relative to its terms (Farkas: > 0, infeasible)."""
    v = A.T @ w
    # Entries of A'w at rounding level are zeros (w is then in a left null space).
    v = np.where(np.abs(v) <= 1e-13 * (absA.T @ np.abs(w)), 0.0, v)
    with np.errstate(invalid="ignore"):
        vertex = np.where(v > 0.0, lb, np.where(v < 0.0, ub, 0.0))
        terms = v * vertex
    if np.isnan(terms).any() or np.isinf(terms).any():
        return -np.inf
    gap = terms.sum() - w @ b
    scale = np.abs(terms).sum() + np.abs(w) @ np.abs(b)
    return gap / scale if scale > 0 else 0.0


def _line_search(
    dual: DualProblem,
    it: _Iterate,
    d: np.ndarray,
    safeguards: list,
    prox: Proximal | None,
    exact: bool = True,
):
    """Step length along d; returns (iterate, certificate or None).

    With ``exact``, a unit step that is refused goes to the maximiser along d
    where P is diagonal (:func:`maximiser_on_line`); otherwise, and for other
    curvatures, geometric bracketing and Illinois on the slope.
    """
    s0 = float(d @ it.ascent)
    trial = dual.evaluate(it.y + d, it.point.partition, prox)
    s1 = float(d @ trial.ascent)
    if s1 >= 0.0:
        if s1 <= LINEAR * s0:
            return trial, None
        # Nearly linear: either unbounded along d, or the maximiser is farther.
        if prox is None and dual.certificate_margin(d) > CERTIFICATE_MARGIN:
            return trial, d
        found = _exact_step(dual, it, d, prox, "extended_step", safeguards) if exact else None
        if found is not None:
            return found, None
        lo_t, lo, t = 1.0, trial, 1.0
        for _ in range(MAX_EXTENSIONS):
            t *= EXTENSION
            far = dual.evaluate(it.y + t * d, lo.point.partition, prox)
            s = float(d @ far.ascent)
            if s <= LINEAR * s0:
                if s >= 0.0:
                    safeguards.append("extended_step")
                    return far, None
                return _bracketed(dual, it, d, (lo_t, lo), (t, far), s0, safeguards, prox), None
            lo_t, lo = t, far
        safeguards.append("extended_step")
        return lo, None
    if _sufficient_increase(it, trial, s0, s1):
        return trial, None
    found = _exact_step(dual, it, d, prox, "line_search", safeguards) if exact else None
    if found is not None:
        return found, None
    # A step along a nearly linear piece has no natural length and can overshoot
    # by orders of magnitude: bracket the maximiser geometrically, then interpolate.
    hi_t, hi = 1.0, trial
    for _ in range(MAX_EXTENSIONS):
        t = hi_t / EXTENSION
        near = dual.evaluate(it.y + t * d, it.point.partition, prox)
        s = float(d @ near.ascent)
        if s >= 0.0:
            if s <= LINEAR * s0:
                safeguards.append("line_search")
                return near, None
            return _bracketed(dual, it, d, (t, near), (hi_t, hi), s0, safeguards, prox), None
        hi_t, hi = t, near
    return _bracketed(dual, it, d, (0.0, it), (hi_t, hi), s0, safeguards, prox), None


def _exact_step(dual, it: _Iterate, d: np.ndarray, prox, name: str, safeguards):
    """The maximiser of the (proximal) dual along d for a diagonal P, evaluated; or None.

    None for other curvatures, when d is a direction of unbounded increase,
    or when rounding leaves the point below the start's objective.
    """
    if not isinstance(dual.curv, DiagonalCurvature):
        return None
    c = dual.qp.q + dual.A.T @ it.y
    w = dual.A.T @ d
    mu, r = (0.0, 0.0) if prox is None else (prox.mu, float(d @ (it.y - prox.anchor)))
    curv = dual.curv
    t = maximiser_on_line(c, w, curv.p, curv.lb, curv.ub, float(d @ dual.b), mu, r, float(d @ d))
    if t is None or not t > 0.0:
        return None
    trial = dual.evaluate(it.y + t * d, it.point.partition, prox)
    if not trial.objective >= it.objective:
        return None
    safeguards.append(name)
    return trial


def maximiser_on_line(c, w, p, lb, ub, db: float, mu: float, r: float, dd: float):
    """argmax over t >= 0 of d(y + t s) - mu/2 |y + t s - anchor|^2 for P = diag(p), or None.

    With c = q + A'y, w = A's, db = s'b, r = s'(y - anchor) and dd = s's,
    the slope is w'x(t) - db - mu (r + t dd) with x(t) = clip(-(c + t w) / p):
    piecewise linear and nonincreasing, each x_j free between the two times
    it meets its bounds. The slope's zero from its values at the sorted
    breakpoints; None when it stays positive (unbounded along s).
    """
    moving = w != 0.0
    with np.errstate(invalid="ignore", divide="ignore"):
        at_lb = -(c + lb * p) / w
        at_ub = -(c + ub * p) / w
    start, end = np.minimum(at_lb, at_ub), np.maximum(at_lb, at_ub)
    # Pinned variables and infinite bounds give NaN or infinite times: no event.
    kink = np.where(moving, w * w / p, 0.0)
    x0 = np.clip(-c / p, lb, ub)
    slope = float(w @ x0) - db - mu * r
    if not slope > 0.0:
        return None
    free0 = moving & (start <= 0.0) & (end > 0.0)
    rate = -float(kink[free0].sum()) - mu * dd
    times = np.concatenate([start[moving], end[moving]])
    changes = np.concatenate([-kink[moving], kink[moving]])
    ahead = np.isfinite(times) & (times > 0.0)
    times, changes = times[ahead], changes[ahead]
    order = np.argsort(times, kind="stable")
    times, changes = times[order], changes[order]
    rates = rate + np.concatenate([[0.0], np.cumsum(changes)])
    knots = np.concatenate([[0.0], times])
    values = slope + np.concatenate([[0.0], np.cumsum(rates[:-1] * np.diff(knots))])
    down = np.flatnonzero(values <= 0.0)
    k = (down[0] if down.size else knots.size) - 1
    left = float(knots[k])
    right = float(knots[k + 1]) if k + 1 < knots.size else np.inf
    if k > 0:
        # Past the first piece, its slope and rate afresh: the sums above
        # carry the rounding of every earlier piece (1e-10 of t where mu is tiny).
        inside = left + 1.0 if right == np.inf else 0.5 * (left + right)
        rate = -float(kink[moving & (start < inside) & (end > inside)].sum()) - mu * dd
        slope = float(w @ np.clip(-(c + left * w) / p, lb, ub)) - db - mu * (r + left * dd)
    if not rate < 0.0:
        return None
    return min(max(left - slope / rate, left), right)


def _sufficient_increase(it: _Iterate, trial: _Iterate, s0: float, s1: float) -> bool:
    """Armijo's test on the unit step.

    Near the solution the change in d drowns in the rounding of d itself;
    there the trapezoid (s0 + s1) / 2, exact on one quadratic piece, stands in
    for the change.
    """
    change = trial.objective - it.objective
    if abs(change) <= 1e3 * np.finfo(float).eps * abs(it.objective):
        change = 0.5 * (s0 + s1)
    return change >= ARMIJO * s0


def _bracketed(dual, it, d, lo, hi, s0, safeguards, prox):
    """Root of the nonincreasing derivative t -> d'g(y + t d) inside [lo, hi] (Illinois)."""
    safeguards.append("line_search")
    (ta, a), (tb, b) = lo, hi
    sa, sb = float(d @ a.ascent), float(d @ b.ascent)
    best = a
    side = 0
    for _ in range(LINE_SEARCH_EVALS):
        t = tb - sb * (tb - ta) / (sb - sa)
        if not ta < t < tb:
            t = 0.5 * (ta + tb)
        c = dual.evaluate(it.y + t * d, b.point.partition, prox)
        sc = float(d @ c.ascent)
        if c.objective > best.objective:
            best = c
        if abs(sc) <= 1e-3 * s0:
            return c if c.objective >= it.objective else best
        if sc > 0:
            ta, sa = t, sc
            if side == 1:
                sb *= 0.5
            side = 1
        else:
            tb, sb = t, sc
            if side == -1:
                sa *= 0.5
            side = -1
        if tb - ta <= 1e-15 * tb:
            break
    return best


def solve_dual(
    qp: BoxQP,
    settings: Settings,
    seed: Partition | None = None,
    rank_exit: bool = False,
    cross_over: bool = False,
    exact_steps: bool = True,
    crawl: bool = False,
) -> Result:
    """Run the globalised partitioning iteration on a validated QP.

    With a diagonal P and dense A the lean Newton loop of ``_newton`` runs
    first; the globalised iteration continues from where it stops. With
    ``settings.verbose`` the globalised iteration runs alone, to log each step.

    With ``rank_exit``, a sparse S whose first step leaves more than
    ``RANK_DEFICIT_MAX`` fewer free variables than rows ends the solve with
    status ``RANK_DEFICIENT``. S is then singular by its rank, and stays so
    while more than n - m variables are fixed; the proximal steps that
    follow free a few variables each.

    With ``cross_over`` (the definite path), a stall whose polish fails
    does not end the iteration until the ``STALLS``-th, and the last tries
    the crossover of ``_crossover`` from its final partition. Inside
    proximal subproblems a stall only means a retreat: the first is final
    (going on there took a failing semidefinite problem from 353 dual steps
    to 5,932, 0.5 -> 8-11 s).

    ``exact_steps`` is the line search's ``exact`` (see :func:`_line_search`).

    With ``crawl``, ``CRAWL_STEPS`` steps in a row that do not halve the
    residual end the iteration as ``stalled``, its last exact solves
    (polish, crossover) included, so that the caller's last resort runs.
    """
    lean = None
    if _newton.compiled(qp) and not settings.verbose:
        lean = _newton.compiled_steps(
            qp, settings.tol, settings.eps_abs, seed, settings.max_iter + 1, exact_steps
        )
        if isinstance(lean, _newton.Converged):
            return _lean_result(qp, lean)
    # Before the first step below (a Schur complement and its factor), and
    # after a kernel that stopped at the deadline.
    _deadline.check()
    dual = DualProblem(qp)
    m = qp.m
    safeguards: list = []
    y0 = np.zeros(m)
    if seed is None:
        seed = Partition(dual.curv.pinned.copy(), np.zeros(qp.n, dtype=bool))
    start = dual.on_partition(y0, seed)
    if lean is None and dual.lean and not settings.verbose:
        lean = _newton.numpy_steps(
            dual,
            settings.tol,
            dual.tolerance_floor(settings),
            y0,
            seed.free,
            start.g,
            settings.max_iter + 1,
        )
        if isinstance(lean, _newton.Converged):
            return _lean_result(qp, lean)
    steps = 0 if lean is None else lean.steps
    if lean is not None:
        safeguards += lean.safeguards
    # The largest diagonal entry of S when S is singular with every variable
    # free but the pinned ones (else 0): A then has dependent rows, and every
    # later S, a sum of fewer of the same terms, so no larger, is singular
    # too, as long as the rank test's scale (the largest diagonal entry) has
    # not dropped: the plain Cholesky is then not tried. STCQP1 (2052 rows,
    # rank-deficient) spent half of each step on that failed Cholesky. A
    # badly scaled column leaving the free set lowers the scale, and S may
    # then pass the test (seen: 5 steps instead of 1 with a column of 1e8).
    dependent_rows = 0.0
    if steps == 0:
        # First step: the KKT solution of the seeded partition (all free when cold).
        S = dual.curv.schur(start.point)
        reduced = factor_reduced(S, int(start.point.partition.free.sum()))
        if reduced is None:
            safeguards.append("singular_schur")
            reduced = factor_shifted(S, PROX_MU_START * _top(S))
            if np.array_equal(start.point.partition.free, ~dual.curv.pinned):
                dependent_rows = _top(S)
        it = dual.evaluate(reduced.newton_step(start.g), seed)
        sparse_S = not isinstance(S, np.ndarray)
        if rank_exit and sparse_S and m - it.point.partition.free.sum() > RANK_DEFICIT_MAX:
            return Result(RANK_DEFICIENT, None, None, 1, None, sorted(set(safeguards)))
    else:
        it = dual.evaluate(lean.y)
    prox: Proximal | None = None
    if lean is not None and lean.mu > 0.0:  # the lean loop's proximal term goes on
        prox = Proximal(lean.mu, lean.anchor)
        it = _reweigh(it, prox)
    if lean is not None and lean.reason == _newton.ROUNDING_ON_ONE_PIECE:
        # The lean steps ended on one quadratic piece with a residual left:
        # rounding, which the polish removes. The stall test below needs
        # three flat steps whose residual does not halve, and the rounding
        # noise of the residual kept resetting it: full-body muscle problems
        # at the edge of capacity (71 x 416) then took 10-26 more steps,
        # 1 ms each, on the exact partition.
        polished = _polished_result(dual, it, settings, steps - 1, safeguards)
        if polished is not None:
            return polished
    previous = None
    stalls, stalled = 0, 0
    allowed_stalls = STALLS if cross_over else 1
    # The smallest residual since it last halved, and the step it was reached at.
    crawl_best = (np.inf, 0)
    # The factor of the last Newton step and the free set it was built for.
    reduced, factored = None, None
    # Whether the last step was a unit Newton step that kept the free set, and
    # the last free set polished after one.
    on_one_piece, polished_free = False, None
    # The iterate at index k is the point after k + 1 Newton steps.
    for k in range(max(steps - 1, 0), settings.max_iter + 1):
        abs_g = np.abs(it.g)
        tol = dual.row_tolerance(it.point.x, settings, exact=False)
        res = float((abs_g / tol).max()) if m else 0.0
        if res <= 1.0:
            tol = dual.row_tolerance(it.point.x, settings, exact=True)
            res = float((abs_g / tol).max()) if m else 0.0
        if settings.verbose:
            free = int(it.point.partition.free.sum())
            print(f"partition it {k:3d}  free {free:5d}  |g|/tol {res:9.3e}  d(y) {it.value:.12e}")
        free = it.point.partition.free
        if res <= 1.0:
            if res > REFINE_ABOVE:
                if reduced is None or reduced.singular or not np.array_equal(free, factored):
                    reduced = _refinement_factor(dual.curv.schur(it.point), int(free.sum()))
                refined = _refined(dual, it, reduced, settings, res)
                if refined is not None:
                    (it, res), k = refined, k + 1
            return _result("optimal", dual, it, k, safeguards, residual=res)
        # After the convergence test: a converged iterate is returned.
        _deadline.check()
        if res < 0.5 * crawl_best[0]:
            crawl_best = (res, k)
        elif crawl and k - crawl_best[1] >= CRAWL_STEPS:
            break
        if on_one_piece and not np.array_equal(free, polished_free):
            # Newton's unit step is exact on one quadratic piece: a residual
            # left is rounding, as where the kernel stops (ROUNDING_ON_ONE_PIECE).
            # The stall test below waits for three flat steps whose residual
            # does not halve, and rounding noise reset it: at capacity, 71 x
            # 416 poses took 7-32 more steps (1 ms each) on the final free set.
            polished_free = free
            polished = _polished_result(dual, it, settings, k, safeguards)
            if polished is not None:
                return polished
        size = float(np.abs(it.y).max())
        if previous is not None:
            last_free, last_res, last_value, last_size, last_y = previous
            # Rounding floor: a Newton step inside one piece of d that neither
            # increases d nor reduces the residual can only be rounding error.
            flat = it.value <= last_value + 1e-15 * abs(it.value)
            same = flat and res >= 0.5 * last_res and np.array_equal(free, last_free)
            stalls = stalls + 1 if same else 0
            if stalls >= STALL_STEPS:
                stalled, stalls = stalled + 1, 0
                if stalled >= allowed_stalls:
                    break
                polished = _polish(dual, it, settings)
                if polished is not None:
                    safeguards.append("augmented_polish")
                    return _result("optimal", dual, polished, k, safeguards, residual=res)
            # On an infeasible problem y grows without bound while the residual
            # does not contract: only then look for a certificate. With a
            # proximal term y grows only linearly: look every few steps too
            # (measured: an infeasible 10 x 9 problem went 200 steps without).
            growing = size > 2.0 * last_size or k % CERTIFICATE_EVERY == 0
            if res >= 0.5 * last_res and growing:
                cert = _certificate(dual, it, it.y - last_y)
                if cert is not None:
                    return _result("primal_infeasible", dual, it, k, safeguards, certificate=cert)
        previous = (free, res, it.value, size, it.y)
        if k == settings.max_iter:
            break
        S = dual.curv.schur(it.point)
        singular = dependent_rows > 0.0 and _top(S) >= DEPENDENT_SCALE * dependent_rows
        reduced = None if singular else factor_reduced(S, int(free.sum()))
        factored = free
        if reduced is not None:
            if prox is not None:  # a nonsingular piece: plain Newton again
                prox = None
                it = _reweigh(it, None)
        else:
            safeguards.append("singular_schur")
            if prox is None:
                prox = Proximal(PROX_MU_START * _top(S), it.y)
                it = _reweigh(it, prox)
            reduced = factor_shifted(S, prox.mu)
        d = reduced.newton_step(it.ascent)
        if not float(d @ it.ascent) > 0.0:
            break
        start = it
        it, cert = _line_search(dual, it, d, safeguards, prox, exact_steps)
        if cert is not None:
            return _result("primal_infeasible", dual, it, k + 1, safeguards, certificate=cert)
        on_one_piece = (
            prox is None
            and np.array_equal(it.point.partition.free, start.point.partition.free)
            and np.array_equal(it.y, start.y + d)
        )
        if prox is not None and np.abs(it.ascent).max() <= PROX_SOLVED * np.abs(it.g).max():
            # Subproblem solved: move the anchor (a proximal point step) and
            # trust the model more.
            prox = Proximal(prox.mu * 0.1, it.y)
            it = _reweigh(it, prox)
    cert = _certificate(dual, it)
    if cert is not None:
        return _result("primal_infeasible", dual, it, k, safeguards, certificate=cert)
    ran_out = k >= settings.max_iter
    # Out of steps, the same exact solves, unless max_iter is the caller's
    # budget: at capacity with curvatures 1e-3 to 1e3 the iteration ran to
    # max_iter (1248 steps) without a stall, and the crossover solved it.
    if not ran_out or (cross_over and settings.max_iter >= BUDGET_MIN_ITER):
        # Progress stopped at rounding level: large multipliers or a badly
        # scaled P make q + A'y lose digits to cancellation. The augmented KKT
        # system of the partition does not; its answer must still meet the
        # plain tolerance.
        polished = _polish(dual, it, settings)
        if polished is not None:
            safeguards.append("augmented_polish")
            return _result("optimal", dual, polished, k, safeguards, residual=res)
        # A partition a bound or two from the exact one, where the rounding of
        # large multipliers hides the way (|y| = 8e7 on an LP-like staircase,
        # one bound too many fixed): exact active-set steps from it.
        crossed = None
        if cross_over:
            y_orig = it.y * dual.row_scale
            crossed = crossover(
                dual.qp, it.point.x, it.point.partition, y_orig, settings.tol, repair=True
            )
        # The crossover accepts a normwise residual: the rows must also meet
        # this iteration's own test, each against its own terms.
        rows_met = (
            crossed is not None
            and (
                np.abs(dual.A @ crossed[0] - dual.b) <= dual.row_tolerance(crossed[0], settings)
            ).all()
        )
        if rows_met:
            x, y, part, res, labels = crossed
            safeguards = sorted(set(safeguards) | set(labels))
            return Result("optimal", x, y, k, part, safeguards, residual=res)
    return _result("max_iter" if ran_out else "stalled", dual, it, k, safeguards, residual=res)


def _polished_result(dual: DualProblem, it: _Iterate, settings: Settings, k: int, safeguards):
    """The optimal result of the polish of it's partition, with its own residual, or None."""
    polished = _polish(dual, it, settings)
    if polished is None:
        return None
    safeguards.append("augmented_polish")
    tol = dual.row_tolerance(polished.point.x, settings)
    res = float((np.abs(polished.g) / tol).max()) if dual.qp.m else 0.0
    return _result("optimal", dual, polished, k, safeguards, residual=res)


def _refinement_factor(S, free_count: int):
    """Factor of S for the refinement step; of S + mu I, mu tiny, when S is singular.

    On a singular S (A_F without full row rank) the dual maximisers form a
    set, and the shifted step moves y within range(S) to rounding level while
    its components along the null space (the residual's, at rounding level
    there) stay small: measured on STCQP1, whose final S is singular, the
    absolute gap went from 8.2e-8 to 1.6e-11 with mu = 1e-6 max S_ii
    (1.5e-10 with 1e-10).
    """
    return factor_reduced(S, free_count) or factor_shifted(S, REFINE_SHIFT * _top(S))


def _refined(dual: DualProblem, it: _Iterate, reduced, settings: Settings, res: float):
    """One more Newton step on a converged iterate: (iterate, residual) or None.

    The step is kept (not None) if it keeps the free set and the dual value
    and lowers the residual. ``reduced`` is the factor of S for the iterate's
    free set. On that piece
    d is quadratic and the step lands on its maximiser up to rounding: the
    residual goes from the tolerance (1e-12 relative) to rounding level, and
    with it the duality gap y'(b - Ax), which is only as small as |y| |g|
    (measured: STCQP1's absolute gap 8e-8 after 9 steps, 1.5e-10 after 10).
    The compiled kernel's solves (muscle problems) do without this step.
    """
    part = it.point.partition
    trial = dual.evaluate(it.y + reduced.newton_step(it.g), part)
    if not np.array_equal(trial.point.partition.free, part.free):
        return None
    # An ascent step on d (the rounding of d aside): a shifted step must not
    # trade the residual for a worse dual value (a y grown along null(S)).
    if trial.value < it.value - 1e3 * np.finfo(float).eps * abs(it.value):
        return None
    trial_res = float((np.abs(trial.g) / dual.row_tolerance(trial.point.x, settings)).max())
    return (trial, trial_res) if trial_res < res else None


def _polish(dual: DualProblem, it: _Iterate, settings: Settings) -> _Iterate | None:
    """Re-solve the KKT system of the final partition in the augmented form.

    Used when the dual iterate has reached its rounding floor (large
    multipliers, badly scaled P): the augmented system gives x_F without the
    cancellation in q + A'y. The result must meet the plain tolerance and keep
    every bound and multiplier sign, or it is refused (None).
    """
    qp, part = dual.qp, it.point.partition
    free = part.free
    x = it.point.x.copy()
    A = dual.A
    solved = solve_augmented(*partition_system(qp.diag, qp.P, qp.q, A, dual.b, x, free))
    if solved is None:
        return None
    x[free], y = solved
    x = clip_to_box(x, qp.lb, qp.ub)
    if x is None:
        return None
    c = qp.q + A.T @ y
    Px = dual.curv.times(x)
    grad = Px + c
    terms = (Px, qp.q, c - qp.q)
    scale = max(float(np.max(np.abs(t), initial=0.0)) for t in terms)
    # A wrong sign below 1e-9 (|c_j| + 1) is rounding; with terms below 1
    # the 1 is their size: an objective of 1e-9 passed a multiplier of the
    # wrong sign there, x 0.3 from the minimiser (a review).
    wrong = (part.lower & ~dual.curv.pinned & (grad < 0)) | (part.upper & (grad > 0))
    if (wrong & (np.abs(grad) > 1e-9 * (np.abs(c) + min(1.0, scale)))).any():
        return None
    # Free variables must be stationary too, against the size of the terms
    # (qpsolvers' relative dual residual): with dependent rows the LU of the
    # augmented system can return a y of 1e13 along null(A_F'), and x then
    # solves its rows only to the rounding of |A'||y| (seen: a dual residual
    # of 9e-3 relative, reported optimal; stress profile). Per entry against
    # |A'||y| that passes, and against |c| it refuses exact answers whose
    # A'y cancels (|A'||y| = 1e8, c = 1e-8). No floor of 1, as above.
    if float(np.max(np.abs(grad[free]), initial=0.0)) > 1e-9 * scale:
        return None
    point = BoxPoint(x, part)
    polished = dual._iterate(y, c, point, None)
    if not (np.abs(polished.g) <= dual.row_tolerance(polished.point.x, settings)).all():
        return None
    return polished


def _top(S) -> float:
    """Largest diagonal entry of S (dense or ``_sparse_schur.SparseGram``), or 1 if none."""
    top = float(S.diagonal().max(initial=0.0))
    return top if top > 0.0 else 1.0


def _reweigh(it: _Iterate, prox: Proximal | None) -> _Iterate:
    """The same point with the ascent and objective of another proximal term."""
    if prox is None:
        if it.ascent is it.g:
            return it
        return _Iterate(it.y, it.point, it.g, it.value, it.g, it.value)
    r = it.y - prox.anchor
    ascent = it.g - prox.mu * r
    return _Iterate(
        it.y, it.point, it.g, it.value, ascent, it.value - 0.5 * prox.mu * float(r @ r)
    )


def _certificate(dual: DualProblem, it: _Iterate, *steps: np.ndarray) -> np.ndarray | None:
    """A Farkas certificate among the candidates, if any.

    Along a recession direction w of d the iterates grow like t w and the
    gradient tends to the residual of a vertex of the box: both are
    candidates. So is the last step (``steps``): y keeps the part of its
    first steps that lies in the range of A, while the steps of proximal
    iterations along a recession direction of a singular S are that
    direction to rounding (A x = b with two copies of a row 1e-3 apart and
    no bounds: y needed more than 200 steps to pass the test, a step 3).
    """
    for w in (it.y, it.g, *steps):
        w = without_noise(w)
        if dual.certificate_margin(w) > CERTIFICATE_MARGIN:
            return w
    return None


def _lean_result(qp: BoxQP, lean: _newton.Converged) -> Result:
    """The optimal result of the lean Newton loop, in the caller's row scaling."""
    scale = lean.row_scale
    return Result(
        status="optimal",
        x=lean.x,
        y=lean.y * scale,
        iterations=lean.steps - 1,
        partition=lean.partition,
        safeguards=lean.safeguards,
        residual=lean.residual,
        products=(lean.g / scale, lean.abs_Ax / scale, lean.ATy),
    )


def _result(status, dual, it, k, safeguards, certificate=None, residual=np.inf) -> Result:
    scale = dual.row_scale
    if it.point.primal_steps and "primal_active_set" not in safeguards:
        safeguards.append("primal_active_set")
    ok = status == "optimal"
    products = None
    if ok:
        # What the reported KKT residuals need, from the iteration's own data.
        x = it.point.x
        products = (it.g / scale, (dual.absA @ np.abs(x)) / scale, dual.A.T @ it.y)
    return Result(
        status=status,
        products=products,
        x=it.point.x if ok else None,
        y=it.y * scale if ok else None,
        iterations=k,
        partition=it.point.partition if ok else None,
        safeguards=sorted(set(safeguards)),
        certificate=_unit(certificate * scale) if certificate is not None else None,
        residual=residual,
    )


def _unit(w: np.ndarray) -> np.ndarray:
    return w / np.max(np.abs(w))
