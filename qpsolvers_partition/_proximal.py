"""Proximal outer loop for a positive semidefinite (singular) P.

The problem min 1/2 x'Px + q'x s.t. Ax = b, lb <= x <= ub with a singular P
has no strictly convex dual to run the partitioning iteration on. The
proximal method of multipliers replaces it by a sequence of strictly convex
subproblems around (x_k, y_k),

    min 1/2 x'Px + q'x + rho/2 |x - x_k|^2 + 1/(2 delta) |v|^2 + y_k'v
    s.t.  Ax - v = b,  lb <= x <= ub,

whose dual is d(y) - delta/2 |y - y_k|^2: its Schur complement is
S + delta I, nonsingular however degenerate the vertex (an LP vertex with
fewer free variables than rows made S singular, and the dual iteration of the
plain proximal point subproblem grew y until rounding stopped it).

The subproblems are solved by :func:`solve_dual` in a *working form* with a
diagonal P (see :class:`Lift`): a dense P = floor I + L L' becomes curvature
``floor`` on its curved variables plus the rows L'x - w = 0 with curvature 1
on w, so the inner minimiser is a clip and the Schur complement has
m + rank(L) rows, instead of a Cholesky of P_FF at every block pivot. Each
subproblem is solved only to a fraction of the outer residual (an inexact
proximal method), warm-started from the previous partition.

What makes the final answer exact is the *polish* (``_polish.py``): the KKT
system of the original problem on an identified partition, solved nearest the iterate
(regularised iterative refinement, so that where x or y is not unique on the
partition the iterate's components are kept). It is tried once the partition
repeats, on the partition with near-bound variables snapped to their bound
once the residual is small, and on the converged iterate. Whatever produced
it, a point is returned only if the original problem's relative KKT
residuals (``_residuals.partition_residual``: ``kkt_point`` plus the signs
of z) are below
``Settings.tol``.

A problem that is unbounded below shows as iterates moving by a constant step
d with Pd = 0, Ad = 0, q'd < 0 and d in the recession cone of the box: that d
is returned as a certificate, status ``dual_infeasible``. An infeasible one
shows as y moving along a Farkas direction: y_{k+1} - y_k (or -v) is returned
when it proves min over the box of w'Ax > w'b, status ``primal_infeasible``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as spa
from scipy.linalg import lapack

from . import _deadline
from ._active_set import (
    CERTIFICATE_MARGIN,
    Result,
    Settings,
    certificate_margin,
    solve_dual,
    without_noise,
)
from ._alm import solve_alm
from ._box import Partition
from ._polish import POLISH_BELOW, candidate_partitions, polish
from ._residuals import partition_residual
from ._validation import SINGULAR_TOL, BoxQP, curved_variables

# rho relative to the largest curvature of the working form (max P_ii for a
# diagonal P, at least 1 for a lifted dense one, 1 when P = 0). The first
# subproblems are well conditioned; rho then drops while the residual does
# not contract fast, down to a floor that keeps the subproblems' Schur
# complements within double precision.
RHO_START = 1e-2
RHO_DECREASE = 10.0
RHO_MIN = 1e-8
# Dual steps of a subproblem above which rho is kept.
CHEAP_SUBPROBLEM = 10
# Residual ratio between outer iterations below which rho is kept.
FAST_CONTRACTION = 0.1
MAX_OUTER = 200
# Relative tolerances of a recession direction: Ad = 0 and the cone to
# RAY_TOL; Pd = 0 tighter, so that a direction of small but nonzero curvature
# (a far-away but finite minimum) is never taken for a ray.
RAY_TOL = 1e-9
CURVATURE_TOL = 1e-12
# Failed subproblems (rounding floor at a tiny rho) allowed before giving up.
MAX_RETREATS = 3
# Outer iterations without halving the best residual: the rounding floor of
# the original problem's residuals. The best point is then accepted if it is
# within ROUNDING_FLOOR * tol (seen: 1.07e-12 at tol = 1e-12), else "stalled".
STALL_ITERATIONS = 5
ROUNDING_FLOOR = 100.0
# Iterates that still travel at rho's floor are not stalled: two successive
# moves of x, or of y, longer than TRAVEL times the iterate's size (rounding
# moves are some 1e-12 of it) and within CONSISTENT of the same direction.
TRAVEL = 1e-6
CONSISTENT = 0.9
# Outer steps at the floor, without halving the best residual, for which
# travel defers the stall test: beyond, travel that slow is a stall too
# (fuzzed problems with curvatures 1e16 apart ran to MAX_OUTER, still failing).
TRAVEL_STEPS = 40
# Absolute row tolerance of a subproblem: INNER_ABS times the outer residual
# (between tol and INNER_MAX) times the largest row term.
INNER_ABS = 0.1
INNER_MAX = 1e-6
# Proximal weight of the multipliers relative to rho.
DELTA = 1.0
# A non-diagonal P whose working form has at most this fraction of n rows,
# and at most this many, goes to the proximal loop before the augmented
# Lagrangian (see ``alm_first``).
LIFT_FRACTION = 0.1
LIFT_ROWS_MAX = 1000
# Above this many entries the lifted rows of a dense P are built sparse.
LIFT_DENSE_ENTRIES = 4_000_000


def solve_proximal(
    qp: BoxQP, settings: Settings, seed: Partition | None = None, x0: np.ndarray | None = None
) -> tuple[Result, dict]:
    """Solve a QP with a positive semidefinite P by proximal point iterations.

    Parameters
    ----------
    qp :
        Validated problem; ``qp.singular`` is expected but not required.
    settings :
        Solver settings; ``tol`` is also the target of the original
        problem's relative KKT residuals.
    seed :
        Initial partition (warm start), or ``None``.
    x0 :
        Initial proximal anchor, or ``None`` for the point of the box
        nearest to the origin.

    Returns
    -------
    :
        The result, in the shape :func:`solve_dual` returns, and extras:
        ``proximal_iterations`` and the final ``rho``.
    """
    anchor = np.clip(np.zeros(qp.n) if x0 is None else x0, qp.lb, qp.ub)
    if seed is not None:
        # A warm start on the right partition needs no proximal step at all.
        seeded = polish_seed(qp, anchor, seed, settings)
        if seeded is not None:
            return seeded, {"proximal_iterations": 0, "rho": 0.0}
    if alm_first(qp):
        found = solve_alm(qp, settings, anchor)
        if found is not None:
            return found, {"proximal_iterations": 0, "rho": 0.0}
    work, lift = working_form(qp)
    seed, anchor = lift.seed(seed), lift.point(anchor)
    y_anchor = np.zeros(qp.m)
    scale = _curvature_scale(work)
    rho = RHO_START * scale
    part = seed
    inner = 0
    safeguards: set = set()
    previous_res = np.inf
    retreats = 0
    stalls = flat = 0
    best: tuple | None = None
    last, previous_moves = None, (None, None)
    for k in range(1, MAX_OUTER + 1):
        _deadline.check()
        inner_settings = _inner_settings(qp, settings, anchor[: qp.n], previous_res)
        sub = solve_dual(
            _subproblem(work, lift, rho, anchor, DELTA * rho, y_anchor), inner_settings, part
        )
        inner += sub.iterations
        safeguards.update(sub.safeguards)
        info = {"proximal_iterations": k, "rho": rho}
        if sub.status != "optimal":
            # Rounding floor of a badly conditioned subproblem: a larger rho
            # is better conditioned and still converges.
            retreats += 1
            if retreats > MAX_RETREATS:
                break
            rho *= RHO_DECREASE**2
            continue
        x, y, new_part = sub.x, sub.y, sub.partition
        point = lift.back(x, y, new_part)
        res = partition_residual(qp, *point)
        # While rho can still decrease, a flat residual is the iterates still
        # travelling (an LP-like variable crosses its box in steps of its
        # reduced cost over rho): only at the floor is it rounding.
        floor = rho <= RHO_MIN * scale
        # Nor is it rounding while the iterates still travel there: 2 x 2
        # problems whose equality rows fix x (a variable of curvature 1e3
        # among ones of 1e-2) ended stalled, y still moving 30% a step
        # towards the point that frees the variable (found by a fuzz).
        moves = (None, None) if last is None else (point[0] - last[0], point[1] - last[1])
        # A move that raises the residual is no progress (a banded problem
        # travelled 170 outer steps so, its residual 2e-6 -> 4e-5).
        travelling = ROUNDING_FLOOR * settings.tol < res < previous_res and any(
            _travelling(step, before, v)
            for step, before, v in zip(moves, previous_moves, point[:2], strict=True)
        )
        if best is None or res < 0.5 * best[0] or not floor:
            stalls, flat = 0, 0
        else:
            flat += 1
            stalls += not (travelling and flat <= TRAVEL_STEPS)
        if best is None or res < best[0]:
            best = (res, *point)
        repeated = part is not None and np.array_equal(new_part.free, part.free)
        converged = res <= settings.tol
        for candidate in candidate_partitions(qp, point[0], point[2], repeated or converged, res):
            exact = _exact_polish(qp, point, candidate, settings.tol)
            if exact is None:
                continue
            # A converged iterate is exact only to tol: its polish, when
            # better, is exact to rounding.
            if exact[2] <= settings.tol and exact[2] < res:
                safeguards.add("exact_polish")
                return _done(*exact[:2], candidate, inner, k, safeguards, exact[2]), info
        if converged:
            return _done(*point, inner, k, safeguards, res), info
        ray = recession_direction(qp, (x - anchor)[: qp.n])
        if ray is not None:
            return Result(
                "dual_infeasible", None, None, inner, None, sorted(safeguards), ray
            ), info
        cert = _farkas(qp, point[1] - y_anchor)
        if cert is None:
            cert = _farkas(qp, -x[lift.slacks])
        if cert is not None:
            return Result(
                "primal_infeasible", None, None, inner, None, sorted(safeguards), cert
            ), info
        if stalls >= STALL_ITERATIONS:
            break
        # A subproblem that took many dual steps is still moving the
        # partition: a smaller rho would only give the next one more pieces.
        if res > FAST_CONTRACTION * previous_res and sub.iterations <= CHEAP_SUBPROBLEM:
            rho = max(rho / RHO_DECREASE, RHO_MIN * scale)
        previous_res = res
        anchor, part, y_anchor = x, new_part, point[1]
        last, previous_moves = point[:2], moves
    info = {"proximal_iterations": k, "rho": rho}
    if best is not None and best[0] <= ROUNDING_FLOOR * settings.tol:
        res, x, y, new_part = best
        safeguards.add("rounding_floor")
        return _done(x, y, new_part, inner, k, safeguards, res), info
    status = "max_iter" if k == MAX_OUTER and retreats <= MAX_RETREATS else "stalled"
    residual = best[0] if best is not None else np.inf
    return Result(status, None, None, inner, None, sorted(safeguards), residual=residual), info


# A diagonal P with at most this many more variables than rows, relative to
# the rows, goes to the augmented Lagrangian first: CONT-101 (n - m = 99,
# m = 10098) took 225 proximal dual steps and 17-25 s, the augmented
# Lagrangian 8.4 s. With more slack the proximal loop is faster (AUG2D,
# AUG2DQP, AUG3D*, DTOC3: 1.1-3x) and AUG2D's answer is more accurate.
LITTLE_SLACK = 0.05


def alm_first(qp: BoxQP) -> bool:
    """Whether the augmented Lagrangian runs before the proximal loop.

    It does for a diagonal P with little slack, and for a non-diagonal one
    unless its working form is small (:func:`_small_lift`).
    """
    if qp.diag is not None:
        return _little_slack(qp)
    return not _small_lift(qp)


def _small_lift(qp: BoxQP) -> bool:
    """Whether the working form has few rows: m + rank(P) small against n.

    The rank is bounded by the curved variables (rows of P that are not
    zero); when that bound is too large, a dense P's rank is measured by
    pivoted Cholesky, which stops after rank(P) columns: O(n^2 rank).
    """
    room = min(LIFT_FRACTION * qp.n, LIFT_ROWS_MAX) - qp.m
    if room < 1:
        return False
    P = qp.P
    if curved_variables(P).size <= room:
        return True
    if spa.issparse(P):
        return False
    top = float(P.diagonal().max(initial=0.0))
    rank = lapack.dpstrf(P, tol=SINGULAR_TOL * top, lower=1)[2] if top > 0.0 else 0
    return rank <= room


def _little_slack(qp: BoxQP) -> bool:
    return qp.ineq is None and qp.n - qp.m <= LITTLE_SLACK * qp.m


def _exact_polish(qp: BoxQP, point: tuple, part: Partition, tol: float) -> tuple | None:
    """(x, y, residual) of the polish on ``part``, or None when there is none.

    Nearest the iterate first. With a diagonal P, a polish that comes close
    (``POLISH_BELOW``) but misses is solved again by the augmented system's
    LU: the refinement nearest a far iterate can stop short of rounding (a
    2 x 2 problem with inequalities, curvatures 1e-2 and 2e3 and y of 1.6e4,
    kept a primal residual of 8e-13, a duality gap of 1.4e-8), and so does
    the elimination of the curved variables (3e-11).
    """
    polished = polish(qp, point[0], part, point[1])
    found = None if polished is None else (*polished, partition_residual(qp, *polished, part))
    if qp.diag is None or found is None or found[2] <= tol or not found[2] <= POLISH_BELOW:
        return found
    direct = polish(qp, point[0], part, augmented=True)
    if direct is None:
        return found
    pres = partition_residual(qp, *direct, part)
    return (*direct, pres) if pres < found[2] else found


def polish_seed(qp: BoxQP, x: np.ndarray, seed: Partition, settings: Settings) -> Result | None:
    """The exact KKT solution on the seeded partition, if it meets ``tol``."""
    part = Partition(seed.lower & np.isfinite(qp.lb), seed.upper & np.isfinite(qp.ub))
    x = np.where(part.lower, qp.lb, np.where(part.upper, qp.ub, x))
    polished = polish(qp, x, part)
    if polished is None:
        return None
    px, py = polished
    res = partition_residual(qp, px, py, part)
    if res > settings.tol:
        return None
    return _done(px, py, part, 0, 0, {"exact_polish"}, res)


def _inner_settings(qp: BoxQP, settings: Settings, x: np.ndarray, res: float) -> Settings:
    """Settings of a subproblem: an absolute row tolerance at the outer loop's scale.

    The outer loop measures the primal residual against the largest row term
    (``kkt_point``), so a subproblem needs no finer absolute accuracy than a
    fraction of the outer residual ``res`` reached so far (an inexact
    proximal point method; the exact answer comes from the final polish).
    A relative row test alone cannot be met: a row whose variables all sit
    within rounding of a bound at 0 has terms of 1e-30, and x = anchor - c/rho
    carries the rounding of c amplified by 1/rho (the subproblem then ends
    ``stalled``). The answer is still accepted only on the original problem's
    residuals at ``tol``.
    """
    absA = qp.abs_A
    size = max(1.0, float((absA @ np.abs(x) + np.abs(qp.b)).max(initial=0.0)))
    target = min(max(res, settings.tol), INNER_MAX)
    eps_abs = max(settings.eps_abs, INNER_ABS * target * size)
    return dataclasses.replace(settings, eps_abs=eps_abs)


@dataclasses.dataclass
class Lift:
    """The working form of the problem: diagonal curvature, elastic rows.

    Variables (x, w, v) and rows [A 0 -I; L' -I 0] (x, w, v) = (b, 0):

    * w = L' x with P = L L' (``factor`` is L' on the columns ``curved``,
      the rows of P that are not zero): 1/2 |w|^2 = 1/2 x'Px, so P becomes
      diagonal (0 on x, 1 on w; no w when P is already diagonal);
    * v = A x - b is the elastic slack of the equality rows. A subproblem
      gives it the curvature 1/delta and the linear term y_k, which makes its
      dual d(y) - delta/2 |y - y_k|^2: the proximal method of multipliers.
      Its Schur complement is S + delta I, nonsingular on every partition,
      however degenerate the vertex.

    The multipliers of the first m rows are those of the original problem.
    """

    n: int
    m: int
    curved: np.ndarray
    factor: np.ndarray

    @property
    def rank(self) -> int:
        return self.factor.shape[0]

    @property
    def slacks(self) -> slice:
        return slice(self.n + self.rank, self.n + self.rank + self.m)

    def point(self, x: np.ndarray) -> np.ndarray:
        return np.concatenate([x, self.factor @ x[self.curved], np.zeros(self.m)])

    def seed(self, part: Partition | None) -> Partition | None:
        if part is None:
            return None
        none = np.zeros(self.rank + self.m, dtype=bool)
        return Partition(np.concatenate([part.lower, none]), np.concatenate([part.upper, none]))

    def back(self, x: np.ndarray, y: np.ndarray, part: Partition) -> tuple:
        n = self.n
        return x[:n], y[: self.m], Partition(part.lower[:n], part.upper[:n])


def working_form(qp: BoxQP) -> tuple[BoxQP, Lift]:
    """The problem in the variables of :class:`Lift`, and how to map back.

    The dual iteration on a diagonal P clips instead of solving a box QP by
    pivoting, and its Schur complement has m + rank(P) rows whatever n is: on
    LP-like problems (most rows of P zero) that is far cheaper than the dense
    path's Cholesky of P_FF at every pivot.
    """
    n, m = qp.n, qp.m
    if qp.diag is not None:
        curved, factor, curvature = np.zeros(0, dtype=int), np.zeros((0, 0)), qp.diag
    else:
        curved, factor, floor = _factor(qp.P)
        curvature = np.zeros(n)
        curvature[curved] = floor
    r = factor.shape[0]
    # The rows of L' are dense: a sparse product A diag(w) A' over them costs
    # more than the dense one (and dense rows allow rank updates of S).
    sparse = spa.issparse(qp.A) if r == 0 else (m + r) * (n + r + m) > LIFT_DENSE_ENTRIES
    if sparse:
        L = spa.csr_matrix(factor)  # its columns are the curved variables
        L_rows = spa.csr_matrix((L.data, curved[L.indices], L.indptr), shape=(r, n))
        A = spa.bmat(
            [
                [spa.csr_matrix(qp.A), spa.csr_matrix((m, r)), -spa.eye(m)],
                [L_rows, -spa.eye(r), spa.csr_matrix((r, m))],
            ],
            format="csr",
        )
    else:
        L_rows = np.zeros((r, n))
        L_rows[:, curved] = factor
        A = np.block(
            [
                [qp.A.toarray() if spa.issparse(qp.A) else qp.A, np.zeros((m, r)), -np.eye(m)],
                [L_rows, -np.eye(r), np.zeros((r, m))],
            ]
        )
    free = np.full(r + m, np.inf)
    work = BoxQP(
        np.concatenate([curvature, np.ones(r), np.ones(m)]),
        None,
        np.concatenate([qp.q, np.zeros(r + m)]),
        A,
        np.concatenate([qp.b, np.zeros(r)]),
        np.concatenate([qp.lb, -free]),
        np.concatenate([qp.ub, free]),
        qp.has_lb,
        qp.has_ub,
        singular=True,
    )
    return work, Lift(n, m, curved, factor)


def _factor(P) -> tuple[np.ndarray, np.ndarray, float]:
    """(curved, L', floor) with P = floor I + L L' on the rows that are not zero.

    ``floor`` is the smallest eigenvalue of that block: the curved variables
    keep it as their own (diagonal) curvature, so that only the rest of P goes
    through the rows L' x - w = 0. A variable without curvature of its own
    makes the subproblems' dual far more piecewise (x = anchor - c / rho).
    """
    curved = curved_variables(P)
    if spa.issparse(P):
        block = P.tocsr()[curved][:, curved].toarray()
    else:
        block = P[np.ix_(curved, curved)]
    lam, V = np.linalg.eigh(block)
    top = float(lam.max(initial=0.0))
    floor = float(lam.min()) if lam.size else 0.0
    floor = floor if floor > SINGULAR_TOL * top else 0.0
    # Eigenvalues at the level validation calls rounding noise are dropped.
    keep = lam - floor > SINGULAR_TOL * top
    return curved, np.sqrt(lam[keep] - floor)[:, None] * V[:, keep].T, floor


def _subproblem(
    work: BoxQP, lift: Lift, rho: float, anchor: np.ndarray, delta: float, y_anchor: np.ndarray
) -> BoxQP:
    """Proximal terms rho/2 |(x, w) - anchor|^2 and delta/2 |y - y_anchor|^2."""
    sub = shifted(work, rho, anchor)
    diag, q = sub.diag.copy(), sub.q.copy()
    diag[lift.slacks] = 1.0 / delta
    q[lift.slacks] = y_anchor
    return dataclasses.replace(sub, diag=diag, q=q)


def _travelling(step, before, point: np.ndarray) -> bool:
    """Whether two successive moves of an iterate go one way, far above its rounding."""
    if step is None or before is None:
        return False
    size = TRAVEL * (1.0 + float(np.max(np.abs(point), initial=0.0)))
    a, b = float(np.linalg.norm(step)), float(np.linalg.norm(before))
    return a > size and b > size and float(step @ before) >= CONSISTENT * a * b


def _farkas(qp: BoxQP, w: np.ndarray) -> np.ndarray | None:
    """w scaled to unit max-norm if min over the box of w'Ax exceeds w'b, else None.

    The test of the dual iteration's certificates (``certificate_margin``).
    """
    size = float(np.max(np.abs(w), initial=0.0))
    if not np.isfinite(size) or size == 0.0:
        return None
    w = without_noise(w / size)
    absA = qp.abs_A
    margin = certificate_margin(qp.A, absA, qp.b, qp.lb, qp.ub, w)
    return w if margin > CERTIFICATE_MARGIN else None


def _done(x, y, part, inner, k, safeguards, res) -> Result:
    safeguards.add("proximal")
    return Result("optimal", x, y, inner, part, sorted(safeguards), residual=res)


def _curvature_scale(qp: BoxQP) -> float:
    """Largest diagonal entry of P, or 1 when P = 0 (a linear program)."""
    diag = qp.diag if qp.diag is not None else qp.P.diagonal()
    top = float(np.max(np.abs(diag), initial=0.0))
    return top if top > 0.0 else 1.0


def shifted(qp: BoxQP, rho: float, anchor: np.ndarray) -> BoxQP:
    """The strictly convex subproblem: P + rho I and q - rho anchor."""
    q = qp.q - rho * anchor
    if qp.diag is not None:
        return dataclasses.replace(qp, diag=qp.diag + rho, q=q, singular=False)
    P = qp.P.copy()
    P[np.diag_indices_from(P)] += rho
    return dataclasses.replace(qp, P=P, q=q, singular=False)


def feasible_ray(qp: BoxQP, d: np.ndarray) -> np.ndarray | None:
    """d scaled to unit max-norm if Ad = 0 and no finite bound stops it (to RAY_TOL), else None."""
    size = float(np.max(np.abs(d), initial=0.0))
    if not np.isfinite(size) or size == 0.0:
        return None
    d = d / size
    A, absA = qp.A, qp.abs_A
    if (np.abs(A @ d) > RAY_TOL * (absA @ np.ones(qp.n))).any():
        return None
    if (np.isfinite(qp.lb) & (d < -RAY_TOL)).any() or (np.isfinite(qp.ub) & (d > RAY_TOL)).any():
        return None
    return d


def recession_direction(qp: BoxQP, d: np.ndarray) -> np.ndarray | None:
    """d scaled to unit max-norm if it proves the problem unbounded below, else None.

    A direction with Pd = 0, Ad = 0, q'd < 0 that no finite bound stops
    lowers the objective without limit from any feasible point.
    """
    d = feasible_ray(qp, d)
    if d is None:
        return None
    if qp.diag is not None:
        Pd, P_size = qp.diag * d, np.abs(qp.diag)
    else:
        Pd, P_size = qp.P @ d, np.abs(qp.P) @ np.ones(qp.n)
    if (np.abs(Pd) > CURVATURE_TOL * (P_size + np.finfo(float).tiny)).any():
        return None
    descent = float(qp.q @ d)
    return d if descent < -RAY_TOL * float(np.abs(qp.q) @ np.abs(d)) else None
