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

from ._box import Partition, blocked_step
from ._kkt import clip_to_box
from ._polish import solve_on_partition
from ._residuals import kkt_point, partition_residual, wrong_sign
from ._validation import BoxQP

# Active-set steps per crossover, and of them the frees of the weakest bound
# of a partition without a solution (the narrow staircases needed 2).
CROSSOVER_STEPS = 50
WEAKEST_FREES = 3


def crossover(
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
        key = (part.lower.tobytes(), part.upper.tobytes())
        if key in seen:
            return None
        seen.add(key)
        x = np.where(part.lower, qp.lb, np.where(part.upper, qp.ub, x))
        solved = solve_on_partition(qp, x, part, y)
        if solved is not None and not _rows_met(qp, solved[0]):
            solved = None  # more rows than free variables: a least-squares point only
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
                repaired = _one_free_repair(qp, x, part, y, z_box, tol)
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


def _rows_met(qp: BoxQP, x: np.ndarray) -> bool:
    """Whether A x = b holds to ROWS_MET, relative to the rows' largest term."""
    absA = abs(qp.A) if spa.issparse(qp.A) else np.abs(qp.A)
    size = max(1.0, float((absA @ np.abs(x) + np.abs(qp.b)).max(initial=0.0)))
    return float(np.abs(qp.A @ x - qp.b).max(initial=0.0)) <= ROWS_MET * size


def _weakest_bound(qp: BoxQP, part: Partition, x, y, z_box) -> np.ndarray | None:
    """A mask of the one movable fixed variable whose |z| is smallest against its terms."""
    movable = ~part.free & (qp.lb < qp.ub)
    if not movable.any():
        return None
    Px = qp.diag * x if qp.diag is not None else qp.P @ x
    terms = np.abs(Px) + np.abs(qp.q) + np.abs(qp.A.T @ y) + np.finfo(float).tiny
    weakness = np.where(movable, np.abs(z_box) / terms, np.inf)
    mask = np.zeros(qp.n, dtype=bool)
    mask[int(np.argmin(weakness))] = True
    return mask


# Fixed variables, the weakest first, each freed alone by _one_free_repair;
# and of those whose direct solve lands in the box, how many are solved
# again with iterative refinement when the direct solve misses ``tol``.
REPAIR_CANDIDATES = 40
REPAIR_REFINED = 3


def _one_free_repair(qp: BoxQP, x, part: Partition, y, z_box, tol: float) -> tuple | None:
    """The exact KKT point of the partition with one fixed variable freed, if one meets ``tol``.

    A partition with one free variable too few for the rows has no
    solution, and freeing the weakest bound (the smallest |z| against its
    terms) is a guess. Muscle problems whose torques lie within 1e-6 of
    what the box allows stalled there: the dual iteration's last partition
    was one bound from exact (44 free variables for 45 rows), and the right
    one to free was the 20th weakest. So the ``REPAIR_CANDIDATES`` weakest
    are each tried by a direct solve (the refined one costs 6-11 ms there,
    dozens of refinement steps), checked on the original problem.
    """
    movable = ~part.free & (qp.lb < qp.ub)
    if not movable.any():
        return None
    Px = qp.diag * x if qp.diag is not None else qp.P @ x
    terms = np.abs(Px) + np.abs(qp.q) + np.abs(qp.A.T @ y) + np.finfo(float).tiny
    weakness = np.where(movable, np.abs(z_box) / terms, np.inf)
    inside_box = []
    for j in np.argsort(weakness)[: min(REPAIR_CANDIDATES, int(movable.sum()))]:
        lower, upper = part.lower.copy(), part.upper.copy()
        lower[j] = upper[j] = False
        candidate = Partition(lower, upper)
        found = _exact_inside(qp, x, candidate, None)
        if found is not None and found[3] <= tol:
            return found
        if found is not None:
            inside_box.append((found[3], int(j), candidate))
    # The direct solve of the right partition can miss tol on an
    # ill-conditioned system (9e-10 where the refined one gave 1e-15): the
    # candidates nearest tol get the refined solve.
    for _, _, candidate in sorted(inside_box, key=lambda c: c[:2])[:REPAIR_REFINED]:
        found = _exact_inside(qp, x, candidate, y)
        if found is not None and found[3] <= tol:
            return found
    return None


def _exact_inside(qp: BoxQP, x, part: Partition, y) -> tuple | None:
    """(x, y, partition, residual) of the solve on the partition, if in the box and on the rows."""
    point = np.where(part.lower, qp.lb, np.where(part.upper, qp.ub, x))
    solved = solve_on_partition(qp, point, part, y)
    if solved is None or not _rows_met(qp, solved[0]):
        return None
    inside = clip_to_box(solved[0], qp.lb, qp.ub)
    if inside is None:
        return None
    return inside, solved[1], part, partition_residual(qp, inside, solved[1], part)
