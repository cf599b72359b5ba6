"""The duality gap of a solution, summed exactly, beside qpsolvers' own.

    python -m comparisons.exact_gap QGROW7,QGROW15 [--solver partition]

qpsolvers' ``Solution.duality_gap()`` sums terms as large as the objective in
floating point. Where the objective is 1e7-1e8 (QGROW*, AUG2DQP) one unit in
its last place is 1e-9 to 3e-8, so whether the gap passes an absolute 1e-9
depends on how that sum rounds. Here the same terms, of the same returned
doubles, are summed in exact rational arithmetic. A peer runs at the "high"
settings of ``comparisons/solvers.py``, as in the benchmark.
"""

from __future__ import annotations

import argparse
from fractions import Fraction

import numpy as np
import qpsolvers
import scipy.sparse as spa

from .corpora import maros
from .solvers import HIGH, SETTINGS, settings_for


def _dot(a, b) -> Fraction:
    products = (Fraction(float(u)) * Fraction(float(v)) for u, v in zip(a, b, strict=True))
    return sum(products, Fraction(0))


def exact_gap(problem: qpsolvers.Problem, solution: qpsolvers.Solution) -> float:
    """|x'Px + q'x + h'z + b'y + lb'min(z_box, 0) + ub'max(z_box, 0)|, summed exactly.

    The terms of ``qpsolvers.Solution.duality_gap`` (infinite bounds left out).
    """
    x, P = solution.x, spa.coo_matrix(problem.P)
    total = sum(
        (Fraction(float(v)) * Fraction(float(x[i])) * Fraction(float(x[j])))
        for i, j, v in zip(P.row, P.col, P.data, strict=True)
    )
    total += _dot(problem.q, x)
    if problem.h is not None:
        total += _dot(problem.h, solution.z)
    if problem.b is not None:
        total += _dot(problem.b, solution.y)
    for bound, part in ((problem.lb, np.minimum), (problem.ub, np.maximum)):
        if bound is not None and solution.z_box.size:
            total += _dot(np.where(np.isfinite(bound), bound, 0.0), part(solution.z_box, 0.0))
    return abs(float(total))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m comparisons.exact_gap", description=__doc__)
    parser.add_argument("names", help="comma-separated Maros-Meszaros problem names")
    parser.add_argument("--solver", default="partition")
    args = parser.parse_args(argv)
    if args.solver == "partition":
        import qpsolvers_partition  # noqa: F401 - registers "partition"
    names = set(args.names.split(","))
    for bp in maros.load(max_n=100_000, names=names):
        # Peers at the benchmark's high settings, partition at its defaults.
        high = args.solver != "partition" and args.solver in SETTINGS
        kwargs = settings_for(args.solver, HIGH) if high else {}
        sol = qpsolvers.solve_problem(bp.problem, solver=args.solver, **kwargs)
        if not sol.found:
            print(f"{bp.name}: not found")
            continue
        # Some backends (PIQP among them) leave Solution.obj unset.
        P, q, x = bp.problem.P, bp.problem.q, sol.x
        objective = sol.obj if sol.obj is not None else 0.5 * x @ (P @ x) + q @ x
        print(
            f"{bp.name}: qpsolvers' gap {sol.duality_gap():.2e}, exact gap of the returned "
            f"doubles {exact_gap(bp.problem, sol):.2e}, objective {objective:.3e}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
