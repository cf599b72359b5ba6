"""Muscles at capacity: every bundled MyoSuite pose with torques just inside what it can produce.

``python -m comparisons capacity [--draws N] [--solvers a,b] [--seed S] [--distances a,b]
[--wide]``

For each of ``--draws`` rounds and each bundled pose (feasible or not as
bundled: the torques are made here), b = A x* with x* = (1 - delta) v +
delta u: v the vertex of the box that maximises w'Ax for a random w, u a
random point of the box, delta drawn from 1e-6, 1e-4 and 1e-2 (the frames
of a maximal effort; ``--distances`` gives others). Muscle weights
P = diag(p), p = 10^U(-1, 1) for half of the problems and 1 for the
others; q = 0. With ``--wide``, p = 10^U(-3, 3) and q normal times 0,
0.01, 1 or 100 (as ``tests/test_muscles.py``'s ``_wide_at_capacity``). Each solver is called once a
problem (PIQP and Clarabel at 1e-10, DAQP at its tight tolerance): a
problem counts as solved when x meets the rows to 1e-8 of max |b| and the
box to 1e-9. Prints, per solver, the problems solved, the total and the
largest time, and the median time per pose size and delta.
"""

from __future__ import annotations

import argparse
import time
import warnings
from collections import defaultdict

import numpy as np
import qpsolvers
import scipy.sparse as spa

from . import environment
from .bench import torques_at_capacity
from .corpora.myosim import load_bundled

DISTANCES = (1e-6, 1e-4, 1e-2)
SETTINGS = {
    "partition": {},
    "piqp": {"eps_abs": 1e-10, "eps_rel": 1e-10},
    "clarabel": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10},
    "daqp": {"primal_tol": 1e-12},
}


def problems(
    draws: int, seed: int, distances: tuple = DISTANCES, wide: bool = False
) -> list[tuple[tuple, qpsolvers.Problem]]:
    """``((m, n, delta), problem)`` for ``draws`` rounds over the bundled poses."""
    rng = np.random.default_rng(seed)
    poses = load_bundled()
    out = []
    for _ in range(draws):
        for pose in poses:
            A, lb, ub = pose["A"], pose["lb"], pose["ub"]
            m, n = A.shape
            delta = float(rng.choice(distances))
            b = torques_at_capacity(A, lb, ub, delta, rng)
            if wide:
                p = 10.0 ** rng.uniform(-3.0, 3.0, n)
                q = rng.standard_normal(n) * float(rng.choice([0.0, 0.01, 1.0, 100.0]))
            else:
                p = 10.0 ** rng.uniform(-1.0, 1.0, n) if rng.random() < 0.5 else np.ones(n)
                q = np.zeros(n)
            P = spa.diags(p, format="csc")
            problem = qpsolvers.Problem(P, q, A=A, b=b, lb=lb, ub=ub)
            out.append(((m, n, delta), problem))
    return out


def solved(problem: qpsolvers.Problem, solution: qpsolvers.Solution) -> bool:
    """x found, on the rows to 1e-8 of max |b| and in the box to 1e-9."""
    x = solution.x
    if not solution.found or x is None:
        return False
    rows = np.abs(problem.A @ x - problem.b).max() <= 1e-8 * max(1.0, np.abs(problem.b).max())
    return bool(rows and (x >= problem.lb - 1e-9).all() and (x <= problem.ub + 1e-9).all())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m comparisons capacity", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--draws", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--solvers", default=",".join(SETTINGS))
    parser.add_argument(
        "--distances", default=",".join(f"{d:g}" for d in DISTANCES), help="deltas, a,b,..."
    )
    parser.add_argument("--wide", action="store_true", help="curvatures 1e-3 to 1e3, random q")
    args = parser.parse_args(argv)
    distances = tuple(float(d) for d in args.distances.split(","))
    warnings.simplefilter("ignore")
    names = [s for s in args.solvers.split(",") if s in qpsolvers.available_solvers]
    env = environment.describe()
    print("environment: " + ", ".join(f"{k}={v}" for k, v in env.items()))
    cases = problems(args.draws, args.seed, distances, args.wide)
    print(f"{len(cases)} problems ({args.draws} draws x {len(cases) // max(args.draws, 1)} poses)")
    for name in names:
        total, count, slowest, by = 0.0, 0, 0.0, defaultdict(list)
        for key, problem in cases:
            start = time.perf_counter()
            solution = qpsolvers.solve_problem(problem, solver=name, **SETTINGS.get(name, {}))
            elapsed = time.perf_counter() - start
            total += elapsed
            slowest = max(slowest, elapsed)
            count += solved(problem, solution)
            by[key[:2], key[2]].append(elapsed)
        cells = "  ".join(
            f"{m}x{n}@{delta:g} {1e3 * np.median(t):.2f}"
            for ((m, n), delta), t in sorted(by.items())
        )
        print(
            f"{name:10s} solved {count}/{len(cases)} in {total:.3f} s (slowest "
            f"{1e3 * slowest:.1f} ms); median ms: {cells}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
