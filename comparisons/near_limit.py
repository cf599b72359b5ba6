"""Stress run at the seed paper's size: many near-limit 508 x 30 muscle problems.

``python -m comparisons near-limit [--count 500] [--timing-repeats 20]``

Counts failures of partition (not found, KKT residuals above 1e-9, or x more
than 1e-8 from DAQP at tight tolerances), prints iteration statistics and the
safeguards used, then the median time of partition, OSQP and DAQP (and the
other installed peers, at the high-accuracy settings of ``solvers.py``) on
the same problems, measured side by side in one run.
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np
import qpsolvers

from . import bench
from .corpora.synthetic import muscle_problem

# The reference is held tighter than the peers' "high" settings: 1e-12, so
# that 1e-8 agreement tests partition and not DAQP's own tolerance.
REFERENCE = dict(primal_tol=1e-12, dual_tol=1e-12)
TIMED_PEERS = ("daqp", "osqp", "clarabel", "proxqp")


def problem_of(seed: int, load: str) -> qpsolvers.Problem:
    mp = muscle_problem(seed, load)
    return qpsolvers.Problem(mp.P, mp.q, A=mp.A, b=mp.T, lb=mp.lb, ub=mp.ub)


def kkt_max(solution) -> float:
    kkt = solution.extras["kkt"]
    return max(kkt["primal_residual_rel"], kkt["dual_residual_rel"], kkt["duality_gap_rel"])


def stress(count: int, load: str) -> dict:
    failures, iterations, safeguards, dx = [], [], {}, []
    for seed in range(count):
        problem = problem_of(seed, load)
        sol = qpsolvers.solve_problem(problem, solver="partition")
        iterations.append(sol.extras["iterations"])
        for name in sol.extras["safeguards"]:
            safeguards[name] = safeguards.get(name, 0) + 1
        if not sol.found or kkt_max(sol) > 1e-9:
            failures.append((seed, sol.extras["status"]))
            continue
        ref = qpsolvers.solve_problem(problem, solver="daqp", **REFERENCE)
        if ref.found:
            dx.append(np.abs(sol.x - ref.x).max())
            if dx[-1] > 1e-8:
                failures.append((seed, f"dx {dx[-1]:.2e} from daqp"))
    return dict(failures=failures, iterations=np.array(iterations), safeguards=safeguards, dx=dx)


def main(argv=None) -> int:
    import qpsolvers_partition  # noqa: F401  (registers "partition")

    parser = argparse.ArgumentParser(
        prog="python -m comparisons near-limit", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--count", type=int, default=500)
    parser.add_argument("--timing-repeats", type=int, default=20)
    args = parser.parse_args(argv)
    warnings.simplefilter("ignore")
    total = 0
    for load in ("near_limit", "heavy", "light"):
        count = args.count if load == "near_limit" else max(1, args.count // 5)
        r = stress(count, load)
        its = r["iterations"]
        total += len(r["failures"])
        print(
            f"{load:10s} {count:4d} problems  failures {len(r['failures'])}  "
            f"iterations median {np.median(its):.0f} mean {its.mean():.1f} max {its.max()}  "
            f"max dx vs daqp {max(r['dx'], default=np.nan):.1e}  safeguards {r['safeguards']}"
        )
        for seed, why in r["failures"][:10]:
            print(f"    seed {seed}: {why}")
    solvers = ["partition"] + [s for s in TIMED_PEERS if s in qpsolvers.available_solvers]
    for load in ("light", "near_limit"):
        problems = [problem_of(seed, load) for seed in range(10)]
        # Solvers take turns problem by problem, as in the bench (see there why).
        per_problem = bench.median_times(problems, solvers, args.timing_repeats)
        med = {name: float(np.nanmedian(t)) for name, t in per_problem.items()}
        cells = "  ".join(
            f"{name} {1e3 * t:.3f} ms ({t / med['partition']:.0f}x)" for name, t in med.items()
        )
        print(f"median time, {load}, 508 x 30: {cells}")
    return 1 if total else 0


if __name__ == "__main__":
    raise SystemExit(main())
