"""The partition method as a qpsolvers backend.

Importing this package registers the solver ``"partition"`` with qpsolvers::

    import qpsolvers_partition  # noqa: F401
    from qpsolvers import solve_qp
    x = solve_qp(P, q, A=A, b=b, lb=lb, ub=ub, solver="partition")
"""

import qpsolvers
import qpsolvers.solvers

from ._newton import COMPILED
from .partition_ import partition_solve_problem, partition_solve_qp

__version__ = "0.1.0"
__all__ = ["COMPILED", "partition_solve_problem", "partition_solve_qp", "register"]

NAME = "partition"


def register() -> None:
    """Add ``"partition"`` to qpsolvers' solver tables; idempotent.

    The tables are mutated in place: qpsolvers' modules hold references to
    these very objects, so rebinding them would not be seen.
    """
    qpsolvers.solvers.solve_function[NAME] = partition_solve_problem
    for table in (
        qpsolvers.solvers.available_solvers,
        qpsolvers.solvers.dense_solvers,
        qpsolvers.solvers.sparse_solvers,
    ):
        if NAME not in table:
            table.append(NAME)


register()
