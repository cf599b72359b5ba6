"""Minimise the Lagrangian over the box: x(y) = argmin_{lb<=x<=ub} 1/2 x'Px + c'x.

The dual function of the equality constraints is d(y) = min over the box of
the Lagrangian, with c = q + A'y. Its maximiser x(y) fixes each variable that
would leave its box at that bound: this is the partition.

* Diagonal P: x(y) is the clipped unconstrained minimiser, in closed form.
* Dense P: a strictly convex box-constrained QP, i.e. a box linear
  complementarity problem with a P-matrix, solved by block principal
  pivoting; when the number of infeasibilities stops decreasing, a primal
  active-set method finishes from the clipped point (each of its steps
  lowers the objective, so it terminates).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from qpsolvers import ProblemError
from scipy.linalg import lapack

from . import _deadline
from ._kkt import DiagonalSchur, cholesky, cholesky_solve
from ._sparse_schur import SparseDiagonalSchur, sparse_gram_plan

# Block pivots allowed without a decrease in the number of infeasibilities
# before the primal active-set method takes over (Judice and Pires use 3 to
# 10 before their fallback, Murty's single least-index pivot).
BLOCK_PIVOT_TRIES = 5
# Steps of the primal active-set method per variable, a bound on a count
# that is finite only in exact arithmetic.
PRIMAL_STEPS_PER_VARIABLE = 10


@dataclass
class Partition:
    """Variables fixed at their lower or upper bound; the rest are free."""

    lower: np.ndarray
    upper: np.ndarray

    @property
    def free(self) -> np.ndarray:
        return ~(self.lower | self.upper)


def blocked_step(
    x: np.ndarray, target: np.ndarray, part: Partition, lb: np.ndarray, ub: np.ndarray
) -> tuple[float, np.ndarray, Partition]:
    """From x (in the box) towards ``target``, the free variables moving, to the first bound.

    Returns ``(step, point, partition)``: the fraction of the way to
    ``target`` (infinite when no bound blocks, x and the partition then
    unchanged), the point there, and the partition with the variables that
    reach a bound first fixed at it. Fixing every variable that ends outside
    the box instead overshoots on a face of solutions: where the system on
    the partition is singular, its solution is only the one nearest x, and
    most of those variables belong inside.
    """
    d = target - x
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d < 0.0, (lb - x) / d, np.where(d > 0.0, (ub - x) / d, np.inf))
    t = np.where(part.free, np.maximum(t, 0.0), np.inf)
    step = float(t.min(initial=np.inf))
    if not np.isfinite(step):
        return step, x, part
    blocking = part.free & (t <= step)
    low = blocking & (d < 0.0)
    lower, upper = part.lower | low, part.upper | (blocking & ~low)
    point = np.where(lower, lb, np.where(upper, ub, np.clip(x + step * d, lb, ub)))
    return step, point, Partition(lower, upper)


def clip_partition(u: np.ndarray, lb: np.ndarray, ub: np.ndarray, pinned: np.ndarray) -> Partition:
    """The fixed set of clip(u, lb, ub); variables with lb = ub (``pinned``) count as lower."""
    lower = (u < lb) | pinned
    return Partition(lower, (u > ub) & ~lower)


@dataclass
class BoxPoint:
    """x(y), its partition and the curvature data the Newton step needs."""

    x: np.ndarray
    partition: Partition
    primal_steps: int = 0
    #: Factor of P_FF: a LAPACK Cholesky factor (dense P) or a SparseFactor.
    chol: object | None = field(default=None, repr=False)


class DiagonalCurvature:
    """P = diag(p) with p > 0: the box minimiser is a clip."""

    def __init__(self, p: np.ndarray, lb: np.ndarray, ub: np.ndarray, A):
        self.p = p
        self.inv_p = 1.0 / p
        self.lb = lb
        self.ub = ub
        self.pinned = lb == ub
        # Many sparse rows: a sparse S, when its factorisation is cheaper.
        plan = sparse_gram_plan(A)
        if plan is None:
            self._schur = DiagonalSchur(A, self.inv_p)
        else:
            self._schur = SparseDiagonalSchur(plan, self.inv_p)

    def quadratic(self, x: np.ndarray) -> float:
        return 0.5 * float(x @ (self.p * x))

    def times(self, x: np.ndarray) -> np.ndarray:
        return self.p * x

    def minimize(self, c: np.ndarray, warm: Partition | None = None) -> BoxPoint:
        unconstrained = -c * self.inv_p
        x = np.minimum(np.maximum(unconstrained, self.lb), self.ub)
        return BoxPoint(x, clip_partition(unconstrained, self.lb, self.ub, self.pinned))

    def on_partition(self, c: np.ndarray, part: Partition) -> BoxPoint:
        x = np.where(part.lower, self.lb, np.where(part.upper, self.ub, -c * self.inv_p))
        return BoxPoint(x, part)

    def schur(self, point: BoxPoint):
        """S of the point's free set: a dense array or a ``_sparse_schur.SparseGram``."""
        return self._schur(point.partition.free)


class DenseCurvature:
    """Dense symmetric positive definite P."""

    def __init__(self, P: np.ndarray, lb: np.ndarray, ub: np.ndarray, A):
        self.P = P
        self.A = A.toarray() if hasattr(A, "toarray") else A
        self.lb = lb
        self.ub = ub
        self.pinned = lb == ub
        self.scale = np.maximum(np.abs(np.diag(P)), np.finfo(float).tiny)

    def quadratic(self, x: np.ndarray) -> float:
        return 0.5 * float(x @ (self.P @ x))

    def times(self, x: np.ndarray) -> np.ndarray:
        return self.P @ x

    def on_partition(self, c: np.ndarray, part: Partition) -> BoxPoint:
        """Minimiser with the fixed variables at their bounds and no bounds on the rest."""
        free = part.free
        x = np.where(part.lower, self.lb, np.where(part.upper, self.ub, 0.0))
        chol = None
        if free.any():
            # Rows, then columns, by mask: np.ix_ took 22 us a call at n = 60.
            rows = self.P[free]
            rhs = -(c[free] + rows[:, ~free] @ x[~free])
            chol = cholesky(rows[:, free])
            if chol is None:
                raise ProblemError("P is numerically singular on the free variables")
            x[free] = cholesky_solve(chol, rhs)
        return BoxPoint(x, part, chol=chol)

    def minimize(self, c: np.ndarray, warm: Partition | None = None) -> BoxPoint:
        if warm is None:
            part = Partition(self.pinned.copy(), np.zeros_like(self.pinned))
        else:
            part = Partition(warm.lower | self.pinned, warm.upper & ~self.pinned)
        best, closest = np.inf, None
        tries = BLOCK_PIVOT_TRIES
        while True:
            _deadline.check()
            point = self.on_partition(c, part)
            wrong = self._infeasible(point.x, c, part)
            count = int(wrong.sum())
            if count == 0:
                return point
            if count < best:
                best, closest, tries = count, point, BLOCK_PIVOT_TRIES
            elif tries > 0:
                tries -= 1
            else:
                # Judice and Pires fall back on Murty's single pivots, finite
                # but measured at 4,600 pivots on one box QP (n = 60, cond(P)
                # = 1e9): a solve took a minute.
                return self._primal(c, closest)
            part = self._pivot(point.x, part, wrong)

    def _primal(self, c: np.ndarray, start: BoxPoint) -> BoxPoint:
        """The box QP's minimiser by a primal active-set method from ``start`` clipped.

        Each step goes from a point in the box towards the minimiser on the
        free variables, up to the first bound, which joins the fixed set; at
        a minimiser on the free variables that lies in the box, the fixed
        variables whose multipliers have the wrong sign are freed. The
        objective falls along every step (the target minimises it over a
        larger set), strictly after a free, so no fixed set repeats there: the
        method terminates in exact arithmetic, and ``PRIMAL_STEPS_PER_VARIABLE``
        bounds it in floating point.
        """
        lb, ub, pinned = self.lb, self.ub, self.pinned
        x = np.clip(start.x, lb, ub)
        lower = start.partition.lower | pinned | (x <= lb)
        upper = (start.partition.upper | (x >= ub)) & ~lower
        x = np.where(lower, lb, np.where(upper, ub, x))
        for steps in range(1, PRIMAL_STEPS_PER_VARIABLE * x.size + 1):  # noqa: B007
            _deadline.check()
            part = Partition(lower, upper)
            point = self.on_partition(c, part)
            step, moved, blocked = blocked_step(x, point.x, part, lb, ub)
            if step < 1.0:
                x, lower, upper = moved, blocked.lower, blocked.upper
                continue
            x = point.x
            wrong = self._infeasible(x, c, part)
            if not wrong.any():
                break
            lower, upper = lower & ~wrong, upper & ~wrong
        else:
            # Out of steps (rounding cycles): the last point, which is in the
            # box, on its own fixed set; not the minimiser, and the outer
            # iteration's tests see that.
            point = self.on_partition(c, Partition(lower, upper))
            point.x = x
        point.primal_steps = steps
        return point

    def _infeasible(self, x: np.ndarray, c: np.ndarray, part: Partition) -> np.ndarray:
        free = part.free
        # Relative slack so that rounding at a bound does not count as a violation.
        tol_x = 1e-14 * (1.0 + np.abs(x))
        grad = self.P @ x + c
        tol_g = 1e-14 * (self.scale * np.abs(x) + np.abs(c) + 1.0)
        pinned = self.pinned
        return (
            (free & ((x < self.lb - tol_x) | (x > self.ub + tol_x)))
            | (part.lower & ~pinned & (grad < -tol_g))
            | (part.upper & (grad > tol_g))
        )

    def _pivot(self, x: np.ndarray, part: Partition, wrong: np.ndarray) -> Partition:
        free = part.free
        to_lower = wrong & free & (x < self.lb)
        to_upper = wrong & free & (x > self.ub)
        released = wrong & ~free
        lower = (part.lower & ~released) | to_lower
        upper = (part.upper & ~released) | to_upper
        return Partition(lower, upper)

    def schur(self, point: BoxPoint) -> np.ndarray:
        free = point.partition.free
        m = self.A.shape[0]
        if not free.any() or m == 0:
            return np.zeros((m, m))
        W = lapack.dtrtrs(point.chol, self.A[:, free].T, lower=1)[0]
        return W.T @ W
