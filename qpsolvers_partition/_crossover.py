"""Crossover: exact active-set steps from a nearly right partition.

The augmented Lagrangian (``_alm``) identifies a partition only
approximately. At the degenerate faces of LP-like problems its partitions
are a few bounds away from an exact one, and their polish (``_polish``)
leaves the box. The steps here move the partition, each checked by an exact
solve of the original problem's KKT system on it.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as spa

from . import _deadline
from ._box import Partition, blocked_step
from ._kkt import clip_to_box
from ._polish import solve_on_partition
from ._primal import primal_repair
from ._residuals import kkt_point, partition_residual, rows_met, stationarity_terms, wrong_sign
from ._validation import BoxQP

# Active-set steps per crossover, and of them the frees of the weakest bound
# of a partition without a solution (the narrow staircases needed 2).
CROSSOVER_STEPS = 50
WEAKEST_FREES = 3


def crossover(
    qp: BoxQP, x: np.ndarray, part: Partition, y: np.ndarray, tol: float, repair: bool = False
) -> tuple | None:
    """Exact KKT point from a partition a few bounds away, or None.

    Primal-dual active-set steps (:func:`primal_dual_steps`), then, when
    they fail and ``repair`` is set, primal active-set steps from a
    feasible point near x (``_primal.primal_repair``: a diagonal P and a
    small dense A only; seconds at most, so once a dual iteration, not at
    each of the augmented Lagrangian's crossovers). The answer is ``(x, y,
    partition, residual, safeguards)``, the last ``("crossover",)`` or
    ``("crossover", "primal_repair")``.
    """
    crossed = primal_dual_steps(qp, x, part, y, tol)
    if crossed is not None:
        return (*crossed, ("crossover",))
    repaired = primal_repair(qp, x, part, y, tol) if repair else None
    return None if repaired is None else (*repaired, ("crossover", "primal_repair"))


def primal_dual_steps(
    qp: BoxQP, x: np.ndarray, part: Partition, y: np.ndarray, tol: float
) -> tuple | None:
    """Exact KKT point from a partition a few bounds away: (x, y, partition, residual) or None.

    Primal-dual active-set steps on the original problem, each an exact
    solve on the partition: when it leaves the box, a step towards it up to
    the first bound, fixed there; otherwise (or when the partition has no
    solution) the fixed variables whose multiplier has the wrong sign are
    freed. At the degenerate faces of LP-like problems (QSCSD8, QGROW15:
    variables at a bound with z = 0, more free variables than rows and
    curvature) the partition read off an augmented Lagrangian iterate can
    be dozens of such steps from an exact one. Stops after
    ``CROSSOVER_STEPS``, or when a partition repeats (the steps can cycle);
    the answer counts only when its residual meets ``tol``.
    """
    seen = set()
    x = np.clip(x, qp.lb, qp.ub)
    weakest = 0
    for _ in range(CROSSOVER_STEPS):
        _deadline.check()
        key = (part.lower.tobytes(), part.upper.tobytes())
        if key in seen:
            return None
        seen.add(key)
        x = np.where(part.lower, qp.lb, np.where(part.upper, qp.ub, x))
        solved = solve_on_partition(qp, x, part, y)
        least_squares = x
        if solved is not None and not rows_met(qp, solved[0], ROWS_MET):
            # More rows than free variables: a least-squares point only.
            least_squares, solved = solved[0], None
        if solved is not None:
            inside = clip_to_box(solved[0], qp.lb, qp.ub)
            if inside is None:
                # Nothing blocking (an infinite step) leaves the partition to repeat.
                _, x, part = blocked_step(x, solved[0], part, qp.lb, qp.ub)
                continue
            x, y = inside, solved[1]
            res = partition_residual(qp, x, y, part)
            if res <= tol:
                return x, y, part, res
        # A wrong sign, or no solution on the partition (too many variables
        # fixed): the multipliers of the last point say which to free.
        z_box, _ = kkt_point(qp, x, y, ~part.free)
        wrong = wrong_sign(qp, part, z_box) > 0.0
        if not wrong.any():
            if solved is not None:
                return None
            # No solution on the partition and every sign right: free the
            # bound whose multiplier is nearest 0 (seen: a sparse staircase
            # with n - m = 2, one or two bounds too many fixed by the
            # augmented Lagrangian, multipliers 1e-5 of their terms). Only a
            # few times: on an inconsistent A x = b no partition has a
            # solution, and each free would cost an exact solve.
            if weakest == 0:
                repaired = _one_free_repair(qp, x, part, y, z_box, least_squares, tol)
                if repaired is not None:
                    return repaired
            weakest += 1
            wrong = _weakest_bound(qp, part, x, y, z_box) if weakest <= WEAKEST_FREES else None
            if wrong is None:
                return None
        part = Partition(part.lower & ~wrong, part.upper & ~wrong)
    return None


# Rows whose residual, relative to their largest term, is above this are
# not solved by a point on the partition.
ROWS_MET = 1e-9


def _weakest_bound(qp: BoxQP, part: Partition, x, y, z_box) -> np.ndarray | None:
    """A mask of the one movable fixed variable whose |z| is smallest against its terms."""
    weakness = _weakness(qp, part, x, y, z_box)
    if not np.isfinite(weakness).any():
        return None
    mask = np.zeros(qp.n, dtype=bool)
    mask[int(np.argmin(weakness))] = True
    return mask


def _weakness(qp: BoxQP, part: Partition, x, y, z_box) -> np.ndarray:
    """|z_j| against the terms of its stationarity row, for movable fixed variables (else inf)."""
    movable = ~part.free & (qp.lb < qp.ub)
    return np.where(movable, np.abs(z_box) / stationarity_terms(qp, x, y), np.inf)


# Fixed variables freed alone by _one_free_repair: this many from each of
# three orders; of those solved, how many nearest a solution get the refined
# solve; and the most rows for which it runs (each try is an exact solve).
REPAIR_CANDIDATES = 40
REPAIR_REFINED = 3
REPAIR_MAX_ROWS = 500


def _one_free_repair(
    qp: BoxQP, x, part: Partition, y, z_box, least_squares, tol: float
) -> tuple | None:
    """The exact KKT point of the partition with one fixed variable freed, if one meets ``tol``.

    A partition with one free variable too few for the rows has no
    solution, and freeing the weakest bound (the smallest |z| against its
    terms) is a guess. Muscle problems whose torques lie within 1e-6 of
    what the box allows stalled there: the dual iteration's last partition
    was one bound from exact (44 free variables for 45 rows). The right
    bound was the 20th weakest at one seed; at others it ranked 292nd (and
    18th by how much its column reduces the rows' residual at the
    partition's least-squares point) or 92nd (29th by the residual at x). So
    ``REPAIR_CANDIDATES`` from each order are tried by a direct solve; on
    these ill-conditioned systems the right partition's direct solve can
    leave the box by 6e-9 or miss the rows (the refined one meets 1e-16), so
    the ``REPAIR_REFINED`` with the smallest residuals are solved again
    refined (6-11 ms each there). Each answer is checked on the original
    problem. Only for a diagonal P (each try a Schur complement solve) and
    up to ``REPAIR_MAX_ROWS`` rows: with a dense P of n = 500 each try is a
    dense augmented solve, and on nearly inconsistent rows (no partition has
    a solution) the repair added 0.2-2.5 s to each crossover (a review).
    """
    if qp.diag is None or qp.m > REPAIR_MAX_ROWS:
        return None
    weakness = _weakness(qp, part, x, y, z_box)
    movable = np.isfinite(weakness)
    if not movable.any():
        return None
    near = []
    for j in _repair_candidates(qp, part, weakness, (x, least_squares)):
        _deadline.check()
        lower, upper = part.lower.copy(), part.upper.copy()
        lower[j] = upper[j] = False
        candidate = Partition(lower, upper)
        # The solve puts the fixed variables at their bounds itself.
        solved = solve_on_partition(qp, x, candidate, None)
        if solved is None:
            continue
        answer, res = _checked(qp, solved, candidate, tol)
        if answer is not None:
            return answer
        near.append((res, j, candidate))
    for _, _, candidate in sorted(near, key=lambda c: c[:2])[:REPAIR_REFINED]:
        solved = solve_on_partition(qp, x, candidate, y)
        if solved is not None and (answer := _checked(qp, solved, candidate, tol)[0]) is not None:
            return answer
    return None


def _checked(qp: BoxQP, solved: tuple, part: Partition, tol: float) -> tuple:
    """``(answer or None, residual)`` of a solve on a partition.

    The residual is taken at the point clipped to the box: the rows, the box
    (through the clip) and the multipliers' signs in one number. The answer
    ``(x, y, partition, residual)`` is there when it meets ``tol`` in the box.
    """
    inside = clip_to_box(solved[0], qp.lb, qp.ub)
    point = np.clip(solved[0], qp.lb, qp.ub) if inside is None else inside
    res = partition_residual(qp, point, solved[1], part)
    exact = inside is not None and res <= tol and rows_met(qp, solved[0], ROWS_MET)
    return ((inside, solved[1], part, res) if exact else None), res


def _repair_candidates(qp: BoxQP, part: Partition, weakness, points) -> list[int]:
    """Movable fixed variables to free: the weakest bounds, then at each point those
    whose columns best reduce the rows' residual, moving off their bound."""
    movable = np.isfinite(weakness)
    orders = [np.argsort(weakness)]
    A = qp.A
    norms = np.sqrt(
        np.asarray(abs(A).power(2).sum(axis=0)).ravel() if spa.issparse(A) else (A * A).sum(axis=0)
    )
    for point in points:
        # Off a lower bound x_j grows, off an upper one it shrinks.
        reduction = (A.T @ (qp.b - A @ point)) / (norms + np.finfo(float).tiny)
        reduction = np.where(part.upper, -reduction, reduction)
        orders.append(np.argsort(np.where(movable, -reduction, np.inf)))
    count = min(REPAIR_CANDIDATES, int(movable.sum()))
    return list(dict.fromkeys(int(j) for order in orders for j in order[:count]))
