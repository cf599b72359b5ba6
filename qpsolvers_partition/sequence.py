"""A reusable solver for sequences of related problems (frames of a motion).

Consecutive frames of a motion have nearly the same fixed set. Seeding each
solve with the previous frame's active set makes the first Newton step the
exact KKT solution whenever that set is still right, so a warm frame usually
takes a single Newton step (``extras["iterations"]`` 0). The object also
keeps the analysis of the last P it validated, so the O(n^2) scan of a dense
P is paid once per motion, not once per frame, as long as the frames share
the same P object and have no G (a new P object is validated again; do not
modify P in place between frames), and the compiled kernel's analysis of
the sparse Cholesky factor of S for the last pattern of A.
"""

from __future__ import annotations

import numpy as np
import qpsolvers
from qpsolvers import ParamError, ProblemError

from ._box import Partition
from ._newton import LAST_ANALYSIS
from .partition_ import solve_with_curvature, validate_settings


class PartitionSolver:
    """Solve a sequence of QPs of one size with warm starts.

    Parameters
    ----------
    warm_start :
        Seed each solve with the active set of the previous solution found.
    settings :
        Solver settings, as for :func:`partition_solve_problem` (checked
        here: ParamError for an unknown one, or ``initvals``, whose place the
        warm start takes); an ``active_set`` among them seeds the first solve.

    Examples
    --------
    >>> solver = PartitionSolver()
    >>> for problem in frames:  # doctest: +SKIP
    ...     solution = solver.solve(problem)
    """

    def __init__(self, warm_start: bool = True, **settings):
        self.warm_start = warm_start
        self.verbose = bool(settings.pop("verbose", False))
        self.active_set: qpsolvers.ActiveSet | None = settings.pop("active_set", None)
        if "initvals" in settings:
            raise ParamError(
                "PartitionSolver takes no initvals: each frame starts from the last "
                "solution's active set; seed the first frame with active_set"
            )
        validate_settings(settings)  # here, not at the first frame
        self.settings = settings
        self._shape: tuple | None = None
        self._P = None
        self._curvature: tuple | None = None
        self._fixed: tuple = (None, None)
        # The compiled kernel's analysis of the last sparse factor of S.
        self._analysis: list = [None]

    def reset(self) -> None:
        """Forget the last active set (the next solve is cold)."""
        self.active_set = None

    def solve(self, problem: qpsolvers.Problem) -> qpsolvers.Solution:
        """Solve one problem, warm-started from the previous one when shapes match."""
        if not isinstance(problem, qpsolvers.Problem):
            raise ProblemError(
                f"problem must be a qpsolvers.Problem, got {type(problem).__name__}"
            )
        shape = _shape(problem)
        if shape is None or shape != self._shape:
            if self._shape is not None:  # not the first solve: keep a given active_set
                self.reset()
            self._shape = shape
        if problem.P is not self._P or problem.G is not None:
            self._P, self._curvature = problem.P, None
        warm = self.warm_start and self.active_set is not None
        # The last fixed set as masks, unless active_set was set from outside
        # (the caller's: validated as such).
        own = warm and self._fixed[0] is self.active_set
        fixed = self._fixed[1] if own else None
        active_set = self.active_set if warm else None
        if own and problem.G is not None:
            # With G the set, not the masks, seeds the solve; the masks' bounds
            # are checked against this frame's in solve_with_curvature.
            active_set = _within(active_set, problem)
        token = LAST_ANALYSIS.set(self._analysis)
        try:
            solution, self._curvature = solve_with_curvature(
                problem,
                None,
                self.verbose,
                self._curvature,
                fixed,
                active_set=active_set,
                **self.settings,
            )
        finally:
            LAST_ANALYSIS.reset(token)
        if solution.found:
            self.active_set = solution.extras["active_set"]
            # Turning the active set's index lists back into masks took 30 us
            # of a 240 us warm frame; the signs of z_box give the same set but
            # for fixed variables with z = 0 (seeded free: a seed is a guess).
            z = solution.z_box
            self._fixed = (self.active_set, Partition(z < 0.0, z > 0.0) if z.size else None)
        return solution


def _shape(problem: qpsolvers.Problem) -> tuple | None:
    """(n, rows of A, rows of G), or None where one is not an array (validation names it)."""

    def rows(M) -> int:
        return 0 if M is None else np.shape(M)[0]

    try:
        return rows(problem.q), rows(problem.A), rows(problem.G)
    except (IndexError, TypeError, ValueError):
        return None


def _within(active_set: qpsolvers.ActiveSet, problem: qpsolvers.Problem) -> qpsolvers.ActiveSet:
    """The active set without the bounds that this frame does not have (absent or infinite).

    A bound of the last frame may be gone from this one; as a seed the set is
    a guess, not the caller's statement, so such bounds are dropped rather
    than refused.
    """

    def finite(indices, bound):
        if bound is None:
            return []
        indices = np.asarray(list(indices), dtype=int)
        return indices[np.isfinite(np.asarray(bound, dtype=float).ravel()[indices])].tolist()

    return qpsolvers.ActiveSet(
        G_indices=active_set.G_indices,
        lb_indices=finite(active_set.lb_indices, problem.lb),
        ub_indices=finite(active_set.ub_indices, problem.ub),
    )
