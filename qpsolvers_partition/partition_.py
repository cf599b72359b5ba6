"""Solver interface of the partition method, in the shape of qpsolvers' backends.

The partition method solves equality- and box-constrained strictly convex QPs

    min 1/2 x'Px + q'x   s.t.   Ax = b,  lb <= x <= ub

by a globalised primal-dual active-set iteration (see ``docs/method.md``).
A semidefinite P goes through a proximal point outer loop, and inequalities
G x <= h become equalities with nonnegative slacks (which makes P singular).

**Warm-start:** this solver interface supports warm starting: ``initvals``
seeds the fixed set from the bounds it touches, ``active_set`` seeds it directly.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import scipy.sparse as spa
from qpsolvers import ActiveSet, ParamError, Problem, Solution, SolverError

from ._active_set import BUDGET_MIN_ITER, RANK_DEFICIENT, Result, Settings, solve_dual
from ._alm import solve_alm
from ._box import Partition
from ._deadline import OutOfTime, deadline
from ._dual_active_set import solve_dual_active_set
from ._inequalities import lift_matrix, lift_point, original_kkt, row_multipliers
from ._interior import solve_interior
from ._kkt import SPARSE_MIN_ROWS
from ._proximal import alm_first, polish_seed, solve_proximal
from ._residuals import kkt_point
from ._sparse_schur import dense_by_its_columns
from ._validation import BoxQP, check_settings, normalize, refuse_complex
from ._weakly_convex import solve_weakly_convex

# The default iteration budget grows with the number of variables: on
# LP-like problems (small P, large q) with few more variables than rows the
# dual iteration frees one or two bounds a step, as a simplex method pivots:
# staircases with n - m = 2 needed 186 to 830 steps at n = 602 and 1502
# (sparse), and up to 2.9n at n = 152 (dense), a millisecond each.
MIN_DEFAULT_ITER = BUDGET_MIN_ITER
MAX_DEFAULT_ITER = 3000


def default_max_iter(n: int) -> int:
    """The ``max_iter`` of a definite P used when none is given: 3n, within [200, 3000]."""
    return min(max(MIN_DEFAULT_ITER, 3 * n), MAX_DEFAULT_ITER)


SETTINGS = frozenset(f.name for f in dataclasses.fields(Settings) if f.name != "verbose")

# Status of a solve that the ``time_limit`` setting ended (checked between the
# steps of every iteration: a solve may overrun by the work between two
# checks, one step or a few exact solves, see docs/api.md).
TIME_LIMIT = "time_limit"
# Status of an answer that a path accepted but whose residuals in the
# original variables (qpsolvers' measure, each relative to its terms) exceed
# ORIGINAL_TOL (``_accurate``): reported not found.
INACCURATE = "inaccurate"
ORIGINAL_TOL = 1e-9
# Statuses after which a problem with G is solved again with unit slack
# weights: on a review's invariance runs (300 seeds) the weights cured rows
# scaled 1e+-8 (40 -> 15 not found, 3 wrong -> 0) and hurt variables scaled
# 1e+-4 (1 -> 17 not found), which unit weights then solve.
RETRIED = ("stalled", "max_iter", INACCURATE)
CERTIFIED = ("primal_infeasible", "dual_infeasible")


def partition_solve_problem(
    problem: Problem,
    initvals: np.ndarray | None = None,
    verbose: bool = False,
    **settings,
) -> Solution:
    """Solve a quadratic program with the partition method.

    Parameters
    ----------
    problem :
        Quadratic program to solve: ``P`` positive semidefinite (dense or
        scipy.sparse; a diagonal ``P`` takes the Schur-complement fast path;
        a weakly nonconvex one, eigenvalues down to -1e-5 of the largest,
        is solved with a convexity certificate, see ``_weakly_convex``),
        inequalities ``G x <= h``, equality constraints ``A x = b`` and
        bounds ``lb <= x <= ub``, each optional.
    initvals :
        Warm-start guess of the primal solution: variables at a bound of the
        box seed the fixed set.
    verbose :
        Print an iteration log.
    settings :
        ``max_iter`` (default 3n within [200, 3000] for a definite P
        without G, 200 otherwise), ``tol`` (relative equality tolerance per
        row, default 1e-12), ``eps_abs`` (absolute tolerance, default 0),
        ``time_limit`` (seconds from the call, default none: past it the
        solve ends with status ``time_limit``; it is checked between steps,
        so a solve may overrun by the work between two checks, one step or
        a few exact solves) and
        ``active_set`` (a ``qpsolvers.ActiveSet`` seeding the fixed set).

    Returns
    -------
    :
        Solution with ``x``, ``y``, ``z``, ``z_box``, ``obj``, ``found`` and
        ``extras``: ``status`` (``optimal``, ``primal_infeasible``,
        ``dual_infeasible``, ``max_iter``, ``stalled``, ``time_limit``,
        ``nonconvex`` or ``inaccurate``: an answer whose residuals in the
        original variables miss 1e-9 of their terms), ``iterations``
        (Newton steps after the first; 0 after a time limit),
        ``safeguards``, when found ``active_set`` and ``kkt`` (absolute and
        relative residuals), ``proximal_iterations``
        and ``rho`` (semidefinite or weakly nonconvex P, or G; not after a
        time limit) and, when infeasible, ``certificate``: a vector ``w`` with
        ``min_{lb<=x<=ub} w'Ax > w'b``, or when unbounded a direction ``d``
        with ``Pd = 0, Ad = 0, q'd < 0`` (or, for a weakly nonconvex P,
        ``d'Pd < 0, Ad = 0``) that no bound stops; ``convexification`` for
        a weakly nonconvex P.

    Raises
    ------
    ValueError
        For invalid input, naming the argument.
    qpsolvers.ParamError
        For an unknown setting, a setting of the wrong type or range, or an
        ``active_set`` that is not a ``qpsolvers.ActiveSet``.
    qpsolvers.ProblemError
        When only one of ``A``, ``b`` (or ``G``, ``h``) is given.
    """
    return solve_with_curvature(problem, initvals, verbose, None, **settings)[0]


def solve_with_curvature(
    problem: Problem,
    initvals: np.ndarray | None,
    verbose: bool,
    curvature: tuple | None,
    seed: Partition | None = None,
    **settings,
) -> tuple[Solution, tuple]:
    """:func:`partition_solve_problem`, reusing a known analysis of P.

    Returns the solution and ``curvature``, the analysis of P that a later
    call with the very same P may pass back (see ``_validation.normalize``).
    ``seed``, when given, is the initial fixed set (problems without G),
    instead of one made from ``initvals`` or the ``active_set`` setting.
    """
    build_start = time.perf_counter()
    active_set = settings.pop("active_set", None)
    validate_settings(settings)
    if settings.get("time_limit", math.inf) is None:
        del settings["time_limit"]  # None: no limit, the default
    qp = normalize(*problem.unpack(), curvature=curvature)
    if curvature is None and qp.ineq is None:
        curvature = (qp.diag, qp.P, qp.singular, qp.nonconvexity)
    if seed is None or qp.ineq is not None:
        seed = _seed(qp, initvals, active_set)
    else:
        # A seed from an earlier frame may name a bound that is now infinite.
        seed = Partition(seed.lower & np.isfinite(qp.lb), seed.upper & np.isfinite(qp.ub))
    options = Settings(verbose=verbose, **settings)
    solve_start = time.perf_counter()
    solution = _attempt(problem, qp, options, seed, initvals, settings, build_start)
    budget = settings.get("max_iter", BUDGET_MIN_ITER) < BUDGET_MIN_ITER
    unit = _with_unit_weights(qp) if solution.extras["status"] in RETRIED and not budget else None
    if unit is not None:
        # The slacks with unit weights, a second opinion (see _inequalities).
        again = _attempt(
            problem, unit, options, _seed(unit, initvals, active_set), initvals, settings,
            build_start,
        )  # fmt: skip
        # An answer, or a certificate (which the paths verify), over a stall.
        if again.found or again.extras["status"] in CERTIFIED:
            again.extras["safeguards"] = [*again.extras["safeguards"], "unit_slack_weights"]
            solution = again
    solution.build_time = solve_start - build_start
    solution.solve_time = time.perf_counter() - solve_start
    return solution, curvature


def _attempt(problem, qp: BoxQP, options: Settings, seed, initvals, settings, build_start):
    """The Solution of one solve of ``qp`` (within the time limit counted from build_start)."""
    try:
        if options.time_limit < math.inf:
            with deadline(build_start, options.time_limit):
                result, info = _solve(qp, options, seed, initvals, settings)
        else:  # the context costs 1.7 us, 3% of a small problem's solve
            result, info = _solve(qp, options, seed, initvals, settings)
    except OutOfTime:
        result, info = Result(TIME_LIMIT, None, None, 0, None), {}
    except KeyError as e:  # qpsolvers would report a KeyError as "not installed"
        raise SolverError(f"partition solver internal error: {e!r}") from e
    solution = _solution(problem, qp, result, options)
    solution.extras.update(info)
    return solution


def validate_settings(settings: dict) -> None:
    """Raise ParamError for an unknown setting (``active_set`` aside) or a bad value, naming it."""
    unknown = settings.keys() - SETTINGS
    if unknown:
        raise ParamError(
            f"unknown setting(s) {sorted(unknown)} for the partition solver; "
            f"known settings: {sorted(SETTINGS) + ['active_set']}"
        )
    check_settings(settings)


def _solve(qp: BoxQP, options: Settings, seed, initvals, settings: dict) -> tuple[Result, dict]:
    """The path of the problem's curvature: weakly nonconvex, semidefinite or definite.

    Problems with inequalities, a semidefinite P or a sparse non-diagonal P
    first try the fast paths whose answers are verified: a warm start
    (``seed``) polished on its partition, the dual active-set method
    (``_dual_active_set``, small dense problems with inequalities and a
    definite P), then the interior point method (``_interior``). A definite
    diagonal P (the muscle problems) goes to the dual iteration at once.
    """
    if qp.ineq is not None:
        refuted = _zero_row_refuted(qp.ineq, qp.m, options)
        if refuted is not None:
            return refuted, {}
    if qp.nonconvexity:
        return solve_weakly_convex(qp, options, seed, _anchor(qp, initvals))
    interior_first = _interior_first(qp)
    if interior_first:
        if seed is not None:
            anchor = _anchor(qp, initvals)
            start = np.clip(np.zeros(qp.n) if anchor is None else anchor, qp.lb, qp.ub)
            seeded = polish_seed(qp, start, seed, options)
            if seeded is not None:
                return seeded, {"proximal_iterations": 0, "rho": 0.0}
        found = None if qp.ineq is None else solve_dual_active_set(qp, options.tol)
        if found is not None:
            return found, {}
        found = solve_interior(qp, options) or _interior_with_unit_weights(qp, options)
        if found is not None:
            return found, {"proximal_iterations": 0, "rho": 0.0}
    if qp.singular:
        return _solve_semidefinite(qp, options, seed, _anchor(qp, initvals))
    # Only here: the proximal loops keep 200 for their subproblems, where a
    # stall only means a retreat.
    if "max_iter" not in settings:
        options.max_iter = default_max_iter(qp.n)
    return _solve_definite(qp, options, seed, interior=not interior_first), {}


def _with_unit_weights(qp: BoxQP) -> BoxQP | None:
    """The problem lifted with unit slack weights, or None (no G, or every weight 1)."""
    ineq = qp.ineq
    if ineq is None or (ineq.weights == 1.0).all():
        return None
    k, n = ineq.kept.size, ineq.n
    ones = np.ones(k)
    return dataclasses.replace(
        qp,
        A=lift_matrix(qp.A[: qp.m - k, :n], ineq.rows, n, ones),
        ineq=dataclasses.replace(ineq, weights=ones),
    )


def _interior_with_unit_weights(qp: BoxQP, options: Settings) -> Result | None:
    """The interior point method on the lifting with unit slack weights, in qp's slacks.

    With G, where it fails on the weighed slacks: before the proximal loop,
    whose steps can take seconds where this takes milliseconds (a review's
    21-variable problem with 37 sparse rows of G, rows 1e+-10: 10 s to
    max_iter, where the unit weights' interior point method finds the ray in
    10 ms). The slack of row i is w_i times the weighed one: an answer's and
    a ray's slack entries are divided by w (the ray renormalised); a Farkas
    vector is over the same rows.
    """
    unit = _with_unit_weights(qp)
    found = None if unit is None else solve_interior(unit, options)
    if found is None:
        return None
    ineq, n = qp.ineq, qp.ineq.n
    safeguards = [*found.safeguards, "unit_slack_weights"]
    if found.status == "dual_infeasible":
        ray = found.certificate.copy()
        ray[n:] /= ineq.weights
        ray /= np.abs(ray).max()
        return dataclasses.replace(found, certificate=ray, safeguards=safeguards)
    if found.x is None:
        return dataclasses.replace(found, safeguards=safeguards)
    x = found.x.copy()
    x[n:] /= ineq.weights
    return dataclasses.replace(found, x=x, products=None, safeguards=safeguards)


def _zero_row_refuted(ineq, m: int, options: Settings) -> Result | None:
    """primal_infeasible at once when a zero row of G has h below what the rows' tolerance
    forgives, -(eps_abs + tol max(1, |h|)): 0 <= h fails.

    The iterations find it too, but slowly: a review's problem with 107 rows
    of G took 2.7-9 s to report it. The certificate is that row's unit vector
    among the lifted rows (its slack s >= 0 cannot reach h < 0).
    """
    if not ineq.empty.any():
        return None
    h = ineq.h[ineq.kept]
    # A violation within the tolerance is an answer (h = -1e-12: the paths,
    # Clarabel and PIQP all return one, a review).
    forgiven = options.eps_abs + options.tol * np.maximum(1.0, np.abs(h))
    refuted = np.flatnonzero(ineq.empty & (h < -forgiven))
    if not refuted.size:
        return None
    certificate = np.zeros(m)
    certificate[m - ineq.kept.size + refuted[0]] = 1.0
    return Result("primal_infeasible", None, None, 0, None, ["zero_row"], certificate)


def _interior_first(qp: BoxQP) -> bool:
    """Whether the interior point method runs before the problem's own iteration.

    Where the dual iteration's steps are many (semidefinite P: LP-like
    problems cross one bound a step in the augmented Lagrangian, 640 steps on
    GOULDQP2) or dear (a sparse non-diagonal P: a dense m x m Schur
    complement each step, 0.3 s on STCQP1, m = 2052), measured on Maros-Meszaros:
    QGROW22 1.1 s -> 0.12 s, QSCSD8 1.2 s -> 0.05 s, STCQP1 2.1 -> 0.6 s.
    Not where a non-diagonal semidefinite P has a small working form (m +
    rank(P) <= n/10, ``_proximal.alm_first``): the proximal loop's Schur
    complements have m + rank(P) rows there, where the interior point
    method factors the whole (n + m) system (n = 100,000 with 10 rows and
    100 curved variables: 85 MB against 12). A diagonal P only where a few
    dense columns of A make S dense (``dense_by_its_columns``; 2000 rows,
    one variable in all of them: 11 s -> 0.35 s).
    """
    if qp.ineq is not None:
        return True
    if qp.singular:
        return qp.diag is not None or alm_first(qp)
    if qp.diag is not None:
        # Random sparse rows whose S is dense stay with the dual iteration
        # (its S takes rank updates: 1000 rows, 0.57 s against 1.18 s).
        return dense_by_its_columns(qp.A)
    # With fewer rows the dual iteration's S is small: the banded family of
    # ``comparisons families`` (n = 3000, 300 rows) 0.18 s, against 0.38 s.
    return spa.issparse(qp.P) and qp.m >= SPARSE_MIN_ROWS


def partition_solve_qp(
    P,
    q: np.ndarray,
    G=None,
    h: np.ndarray | None = None,
    A=None,
    b: np.ndarray | None = None,
    lb: np.ndarray | None = None,
    ub: np.ndarray | None = None,
    initvals: np.ndarray | None = None,
    verbose: bool = False,
    **settings,
) -> np.ndarray | None:
    """Solve ``min 1/2 x'Px + q'x s.t. Gx <= h, Ax = b, lb <= x <= ub``.

    Returns
    -------
    :
        The primal solution, or ``None`` when none was found. See
        :func:`partition_solve_problem` for the parameters.
    """
    # Lists and numbers as arrays: qpsolvers' Problem reads their .ndim.
    q, h, b, lb, ub = (
        _vector(v, name) for v, name in ((q, "q"), (h, "h"), (b, "b"), (lb, "lb"), (ub, "ub"))
    )
    problem = Problem(P, q, G, h, A, b, lb, ub)
    solution = partition_solve_problem(problem, initvals, verbose, **settings)
    return solution.x if solution.found else None


def _vector(v, name: str):
    if v is None or isinstance(v, np.ndarray):
        return v
    refuse_complex(v, name)
    return np.asarray(v, dtype=float)


def _solve_definite(qp: BoxQP, options: Settings, seed, interior: bool) -> Result:
    """The dual iteration, or the augmented Lagrangian where its S loses rank at once.

    From a cold start with a sparse S (many sparse rows), a first step that
    fixes more than n - m variables makes S singular by its rank; the dual
    iteration's proximal steps then free a few variables each. CONT-100
    (m = 9801, n - m = 396, 1741 variables fixed by the first step) took 179
    of them, 18 s, and CONT-200 more than 40 s, against 1.5 s and 7.5 s for
    the augmented Lagrangian, which needs no rank. Where the first step keeps
    S's rank (AUG2DC, AUG3DC and their QP variants; sparse staircases) the
    dual iteration goes on: there it is 1.4-7x faster. The augmented
    Lagrangian ignores ``max_iter`` and ``eps_abs``, as it does for a
    non-diagonal P.

    The augmented Lagrangian is also the last resort when the dual
    iteration ends ``stalled`` or ``max_iter``, unless ``max_iter`` was set
    below 200 (a budget, kept: real-time frames): with a diagonal P
    of condition 1e16 (``tests/test_known_failures.py``) the dual iteration
    failed 17 of 60 problems and the augmented Lagrangian solved 15 of them
    exactly, in 0.05-0.1 s each. The same holds for a non-diagonal definite P.
    The interior point method goes before it in that last resort, unless it
    already ran before the dual iteration (``interior`` False): it is
    deterministic, and would only fail again.

    With a diagonal P the last resort starts with the dual iteration run
    once more with the inexact line search (Illinois on the slope) in place
    of the exact maximiser along each step. The exact one ends nearer the
    solution (a full-body pose 1e-9 inside capacity: 140 -> 75 steps,
    177 -> 5.4 ms, no crossover), but at capacity with curvatures 1e-3 to
    1e3 each line search leaves the crossover its own degenerate vertices,
    where its primal steps can cycle: of 6000 such problems
    (``tests/test_muscles.py``'s ``_wide_at_capacity``) 10 failed with the
    exact steps alone and 6 with Illinois alone (session 18), 5 with this
    rerun. It goes before the interior point method and the augmented
    Lagrangian: of the 21 such problems of three families that reached the
    last resort (capacity ``--wide``, ``_wide_at_capacity``,
    ``wide_curvature_problem``), the rerun solved 19, the interior point
    method 1 and the augmented Lagrangian none.
    """
    # A non-diagonal P: a dual step solves an inner box QP, and on an
    # ill-conditioned P the steps can crawl (a review's sparse P with
    # cond 4e10, n = 1293, 306 rows: 3879 steps, 543 s; the interior point
    # method 2.6 s, Clarabel 1.4 s): CRAWL_STEPS without halving the residual
    # hand it to the last resort.
    crawl = qp.diag is None
    result = solve_dual(qp, options, seed, rank_exit=seed is None, cross_over=True, crawl=crawl)
    rank_lost = result.status == RANK_DEFICIENT
    if not (rank_lost or _needs_last_resort(result, options)):
        return result
    if qp.diag is not None and not rank_lost:
        inexact = solve_dual(qp, options, seed, cross_over=True, exact_steps=False)
        if not _needs_last_resort(inexact, options):
            return _after(result, inexact)
    # From 0: a rank exit is a cold start (no initvals), and a failed
    # iteration's last point is no better a start.
    found = (solve_interior(qp, options) if interior else None) or solve_alm(
        qp, options, np.zeros(qp.n)
    )
    if found is not None:
        return _after(result, found)
    return solve_dual(qp, options, seed, cross_over=True) if rank_lost else result


def _solve_semidefinite(qp: BoxQP, options: Settings, seed, anchor) -> tuple[Result, dict]:
    """The proximal loop, and the augmented Lagrangian as its last resort.

    Where the augmented Lagrangian did not run first (a diagonal P with
    slack), it runs after a proximal loop that ends ``stalled`` or
    ``max_iter``, unless ``max_iter`` is a budget (below 200), as for a
    definite P: sparse banded problems with three dense rows and a third of
    P zero (n = 1418-1871, a robustness sweep) stalled in the proximal
    loop after 19-28 outer steps (1.3-2.2 s); the augmented Lagrangian
    solves them exactly in 0.5-0.6 s.
    """
    result, info = solve_proximal(qp, options, seed, anchor)
    if alm_first(qp) or not _needs_last_resort(result, options):
        return result, info
    found = solve_alm(qp, options, np.zeros(qp.n))
    return (result, info) if found is None else (_after(result, found), info)


def _needs_last_resort(result: Result, options: Settings) -> bool:
    """Whether a failed iteration gets the augmented Lagrangian after it.

    Not when ``max_iter`` is below the smallest default, 200 (as before the
    default grew with n): that is the caller's budget (real-time frames).
    """
    failed = result.status in ("stalled", "max_iter")
    return failed and options.max_iter >= BUDGET_MIN_ITER


def _after(tried: Result, found: Result) -> Result:
    """The augmented Lagrangian's answer, with the dual iteration's steps and safeguards."""
    found.safeguards = sorted(set(found.safeguards) | set(tried.safeguards))
    found.iterations += tried.iterations
    return found


def _seed(qp: BoxQP, initvals, active_set) -> Partition | None:
    """Initial fixed set from a warm-start point or an explicit active set.

    With inequalities, a row of ``active_set.G_indices`` fixes its slack at 0.
    """
    ineq = qp.ineq
    n = qp.n if ineq is None else ineq.n
    if active_set is not None:
        if not isinstance(active_set, ActiveSet):
            raise ParamError("active_set must be a qpsolvers.ActiveSet")
        rows = _mask(active_set.G_indices, 0 if ineq is None else ineq.p, "active_set.G_indices")
        lower = _mask(active_set.lb_indices, n, "active_set.lb_indices")
        upper = _mask(active_set.ub_indices, n, "active_set.ub_indices")
        if ineq is not None:
            lower = np.concatenate([lower, rows[ineq.kept]])
            upper = np.concatenate([upper, np.zeros(ineq.kept.size, dtype=bool)])
        if (lower & ~np.isfinite(qp.lb)).any() or (upper & ~np.isfinite(qp.ub)).any():
            raise ValueError("active_set names a bound that is infinite")
        return Partition(lower, upper & ~lower)
    x0 = _anchor(qp, initvals)
    if x0 is None:
        return None
    slack = 1e-9 * (1.0 + np.abs(x0))
    lower = x0 <= qp.lb + slack
    upper = (x0 >= qp.ub - slack) & ~lower
    return Partition(lower, upper)


def _anchor(qp: BoxQP, initvals) -> np.ndarray | None:
    """The warm-start point in the solver's variables (x, and slacks when G is given)."""
    if initvals is None:
        return None
    ineq = qp.ineq
    n = qp.n if ineq is None else ineq.n
    refuse_complex(initvals, "initvals")
    try:
        x0 = np.asarray(initvals, dtype=float).ravel()
    except (TypeError, ValueError) as e:
        raise ValueError(f"initvals must be a real vector: {e}") from None
    if x0.shape != (n,) or not np.isfinite(x0).all():
        raise ValueError(f"initvals must be a finite vector of length {n}")
    if ineq is None:
        return x0
    return lift_point(x0, ineq.rows, ineq.h[ineq.kept], ineq.weights)


def _mask(indices, n: int, name: str) -> np.ndarray:
    idx = np.asarray(list(indices))
    if idx.size == 0:
        return np.zeros(n, dtype=bool)
    if idx.ndim != 1:
        raise ValueError(f"{name} must be a flat list of indices, got shape {idx.shape}")
    integral = np.issubdtype(idx.dtype, np.floating) and bool((idx == np.round(idx)).all())
    if not (np.issubdtype(idx.dtype, np.integer) or integral):
        # Cast to int, 0.5 named variable 0, and a boolean mask variables 0 and 1.
        raise ValueError(f"{name} must be a list of integer indices, got {idx.dtype} entries")
    idx = idx.astype(int)
    if idx.min() < 0 or idx.max() >= n:
        raise ValueError(f"{name} has an index outside [0, {n})")
    mask = np.zeros(n, dtype=bool)
    mask[idx] = True
    return mask


def _accurate(kkt: dict, options: Settings) -> bool:
    """Whether each residual is within ``ORIGINAL_TOL`` of its terms (or ``tol``'s 1000
    times), or within ``eps_abs`` absolutely.

    The paths accept an answer by their own tests, in their own scaling (rows
    at unit norm, equilibrated, or lifted with slacks); this is qpsolvers'
    measure of the answer returned, a last check that no path's scaling hid
    an error (a review's answers with G, returned optimal at a relative dual
    residual of 0.01-0.5, would now fail it).
    """
    bound, eps = max(ORIGINAL_TOL, 1e3 * options.tol), options.eps_abs
    return (
        (kkt["primal_residual_rel"] <= bound or kkt["primal_residual"] <= eps)
        and (kkt["dual_residual_rel"] <= bound or kkt["dual_residual"] <= eps)
        and (kkt["duality_gap_rel"] <= bound or kkt["duality_gap"] <= eps)
    )


def _original_kkt(qp: BoxQP, x, y, z, z_box) -> dict:
    """:func:`_inequalities.original_kkt` of the lifted problem's answer."""
    n, m = x.size, y.size
    P_x = qp.diag[:n] * x if qp.diag is not None else qp.P[:n, :n] @ x
    A = qp.A[:m, :n]
    return original_kkt(P_x, qp.q[:n], A, qp.b[:m], qp.ineq, qp.lb[:n], qp.ub[:n], x, y, z, z_box)


def _unscaled(certificate: np.ndarray, ineq, status: str) -> np.ndarray:
    """A certificate in the rows and slacks of [A 0; G I], as documented.

    The lifted problem weighs the slacks (``_inequalities``): a ray's slack
    entries take their weights (then the unit max-norm again); a Farkas
    vector's rows are G's own.
    """
    if ineq is None or status == "primal_infeasible":
        return certificate
    k = ineq.kept.size
    certificate = certificate.copy()
    certificate[certificate.size - k :] *= ineq.weights
    return certificate / np.abs(certificate).max()


def _solution(problem: Problem, qp: BoxQP, result: Result, options: Settings) -> Solution:
    solution = Solution(problem)
    solution.found = result.status == "optimal"
    extras = {
        "status": result.status,
        "iterations": result.iterations,
        "safeguards": result.safeguards,
    }
    if result.certificate is not None:
        extras["certificate"] = _unscaled(result.certificate, qp.ineq, result.status)
    solution.extras = extras
    if not solution.found:
        return solution
    x, y = result.x, result.y
    lower_active = result.partition.lower
    fixed = lower_active | result.partition.upper
    z_box, kkt = kkt_point(qp, x, y, fixed, result.products)
    rows: list = []
    z = np.empty(0)
    ineq = qp.ineq
    if ineq is not None:
        # Map the lifted (x, s) problem back: slacks and their rows come last.
        n, k = ineq.n, ineq.kept.size
        z = row_multipliers(y[y.size - k :], ineq)
        rows = ineq.kept[fixed[n:]].tolist()
        x, y, z_box, fixed, lower_active = (
            x[:n],
            y[: y.size - k],
            z_box[:n],
            fixed[:n],
            lower_active[:n],
        )
        objective = kkt["objective"]
        kkt = _original_kkt(qp, x, y, z, z_box)
        kkt["objective"] = objective
    if not _accurate(kkt, options):
        extras["status"] = INACCURATE
        extras["kkt"] = kkt
        solution.found = False
        return solution
    solution.x = x
    solution.y = y if problem.A is not None else np.empty(0)
    solution.z = z
    solution.z_box = z_box if (qp.has_lb or qp.has_ub) else np.empty(0)
    solution.obj = kkt.pop("objective")
    extras["active_set"] = ActiveSet(
        G_indices=rows,
        lb_indices=np.flatnonzero(lower_active).tolist(),
        ub_indices=np.flatnonzero(fixed ^ lower_active).tolist(),
    )
    extras["kkt"] = kkt
    return solution
