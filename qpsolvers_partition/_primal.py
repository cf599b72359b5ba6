"""Primal active-set steps from a feasible point: the crossover's last repair.

Muscle problems whose torques lie within 1e-6 of what the box allows have
solutions with exactly m free variables, some of them 1e-7 from a bound
with a multiplier of 0. With curvatures from 1e-3 to 1e3, the dual point
of such a solution lies within 1e-12 of the kinks of the dual function:
below the rounding of y, so that the dual iteration, the augmented
Lagrangian and the crossover's primal-dual steps all end a few bounds
from the exact partition, on partitions without a solution (too few free
variables for the rows). From a feasible point, the classical primal
active-set method needs no dual accuracy: each step solves the equality
problem on the partition and goes towards it up to the first bound, or,
at its solution, frees the one bound whose multiplier has the most wrong
sign. The objective decreases at every step, and each answer is checked
on the original problem.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import lsq_linear

from . import _deadline
from ._box import Partition, blocked_step
from ._kkt import clip_to_box
from ._polish import solve_on_partition
from ._residuals import kkt_point, partition_residual, rows_met, stationarity_terms, wrong_sign
from ._validation import BoxQP

# The largest problems repaired, and the steps per repair. scipy's BVLS
# frees a variable at a time, each with a least-squares solve: from a
# vertex of the box it took 0.2-0.3 s at 60 x 600-900, 0.9 s at 100 x 1500,
# 7.7 s at 250 x 2000 and 66 s at 500 x 4000. A step is an exact solve on
# the partition, about 3 ms at 60 x 600.
PRIMAL_MAX_ROWS = 100
PRIMAL_MAX_ENTRIES = 200_000
PRIMAL_STEPS = 1000
# A multiplier on the wrong side of 0 by less than this, against the terms
# of its stationarity row, is rounding.
SIGN_ROUNDING = 1e-13
# Rows met by the feasible point: residual against the rows' largest term.
ROWS_MET = 1e-12


def primal_repair(
    qp: BoxQP, x: np.ndarray, part: Partition, y: np.ndarray, tol: float
) -> tuple | None:
    """Exact KKT point by primal active-set steps from a feasible point near x, or None.

    ``(x, y, partition, residual)`` with the residual within ``tol``. Only
    for a diagonal P and a dense A up to ``PRIMAL_MAX_ROWS`` rows and
    ``PRIMAL_MAX_ENTRIES`` entries.
    """
    dense = isinstance(qp.A, np.ndarray) and qp.A.size <= PRIMAL_MAX_ENTRIES
    if qp.diag is None or not dense or not 0 < qp.m <= PRIMAL_MAX_ROWS:
        return None
    movable = qp.lb < qp.ub
    # The free variables first: BVLS leaves most variables it may move a
    # rounding off their bounds, each of which a primal step then fixes
    # again (a full-body problem 1e-8 inside capacity: 178 of its 345 fixed
    # variables, 179 steps of 1 ms). From near the partition the steps can
    # cycle at a degenerate vertex; then from all variables moved at once.
    tried = []
    for movers in ((movable & part.free, movable), (movable,)):
        start = feasible_point(qp, x, part, movers)
        if start is None or any(np.array_equal(start[0], t) for t in tried):
            continue
        tried.append(start[0])
        repaired = primal_active_set(qp, *start, y, tol)
        if repaired is not None:
            return repaired
    return None


def feasible_point(qp: BoxQP, x: np.ndarray, part: Partition, movers=None) -> tuple | None:
    """A point of the box with A x = b near x, and its partition, or None.

    x with its fixed variables at their bounds, moved by bounded least
    squares (BVLS) to meet the rows: the variables of each mask of
    ``movers`` in turn until they are met (default: all with lb < ub); None
    when the rows are not met to ``ROWS_MET`` (no feasible point found).
    """
    x = np.where(part.lower, qp.lb, np.where(part.upper, qp.ub, np.clip(x, qp.lb, qp.ub)))
    for moving in (qp.lb < qp.ub,) if movers is None else movers:
        if rows_met(qp, x, ROWS_MET):
            break
        x = _rows_met_by(qp, x, np.flatnonzero(moving))
    if not rows_met(qp, x, ROWS_MET):
        return None
    lower = x <= qp.lb
    return x, Partition(lower, (x >= qp.ub) & ~lower)


def _rows_met_by(qp: BoxQP, x: np.ndarray, moving: np.ndarray) -> np.ndarray:
    """x with its variables ``moving`` changed by BVLS towards A x = b, within the box."""
    if moving.size == 0:
        return x
    step = lsq_linear(
        qp.A[:, moving],
        qp.b - qp.A @ x,
        bounds=(qp.lb[moving] - x[moving], qp.ub[moving] - x[moving]),
        method="bvls",
        tol=1e-14,
    )
    x = x.copy()
    x[moving] = np.clip(x[moving] + step.x, qp.lb[moving], qp.ub[moving])
    return x


def primal_active_set(
    qp: BoxQP, x: np.ndarray, part: Partition, y: np.ndarray, tol: float
) -> tuple | None:
    """Primal active-set steps from a feasible x whose fixed variables are at their bounds.

    Returns ``(x, y, partition, residual)`` when a stationary point's
    residual meets ``tol``; None when a solve fails, a partition repeats,
    or after ``PRIMAL_STEPS``.
    """
    seen = set()
    for _ in range(PRIMAL_STEPS):
        _deadline.check()
        solved = solve_on_partition(qp, x, part, y)
        if solved is None:
            return None
        target, y = solved
        inside = clip_to_box(target, qp.lb, qp.ub)
        if inside is None:
            _, x, part = blocked_step(x, target, part, qp.lb, qp.ub)
            continue
        x = inside
        z_box, _ = kkt_point(qp, x, y, ~part.free)
        wrong = wrong_sign(qp, part, z_box) / stationarity_terms(qp, x, y)
        j = int(np.argmax(wrong))
        if wrong[j] <= SIGN_ROUNDING:
            res = partition_residual(qp, x, y, part)
            return (x, y, part, res) if res <= tol else None
        key = (part.lower.tobytes(), part.upper.tobytes())
        if key in seen:
            return None
        seen.add(key)
        lower, upper = part.lower.copy(), part.upper.copy()
        lower[j] = upper[j] = False
        part = Partition(lower, upper)
    return None
