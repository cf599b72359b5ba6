"""General QP families against Clarabel and PIQP: ``python -m comparisons families``.

``python -m comparisons families [--seeds K] [--only NAME,NAME]``

Beyond muscles: the structures a qpsolvers backend meets elsewhere (LPs,
inequalities, low-rank and banded curvature, many sparse rows, portfolios),
a few seconds each. For every family and seed it prints the time of each
solver (the median of up to 15 calls while they take under 0.05 s in all,
else one call; peers at the "high" settings of ``comparisons/solvers.py``,
partition at its defaults; PIQP in the faster of its dense and sparse
inputs), the fastest peer's time over partition's (above
1: partition faster) and partition's objective relative to the best peer's.
A ``wrong`` line is an answer whose objective is 1e-6 (relative) above a
peer's or that leaves its rows, box or inequalities by more than 1e-9 of
their terms; ``missed``: not found where a peer found an answer. Exit status
1 if any answer is wrong.
"""

from __future__ import annotations

import argparse
import math
import time
import warnings

import numpy as np
import qpsolvers
import scipy.sparse as spa

from .fuzz import feasible, objective
from .solvers import HIGH, settings_for, variants

PEERS = ("clarabel", "piqp")


def lp(rng, seed):
    """P = 0 (sparse), 1000 variables in [0, 1], 50 sparse rows."""
    n, m = 1000, 50
    A = spa.random(m, n, density=0.1, random_state=seed, format="csc")
    x = rng.uniform(0, 1, n)
    P = spa.csc_matrix((n, n))
    return qpsolvers.Problem(
        P, rng.standard_normal(n), A=A, b=A @ x, lb=np.zeros(n), ub=np.ones(n)
    )


def dense_inequalities(rng, seed):
    """Dense definite P, n = 300, 30 rows, 200 inequalities, no bounds."""
    n, m, p = 300, 30, 200
    B = rng.standard_normal((n, n))
    A, G = rng.standard_normal((m, n)), rng.standard_normal((p, n))
    x = rng.uniform(-1, 1, n)
    P = B @ B.T / n + 0.01 * np.eye(n)
    h = G @ x + rng.uniform(0, 1, p)
    return qpsolvers.Problem(P, 10 * rng.standard_normal(n), G=G, h=h, A=A, b=A @ x)


def banded(rng, seed):
    """Sparse tridiagonal definite P, n = 3000, 300 sparse rows, bounds [0, 1]."""
    n, m = 3000, 300
    off = -0.4 * np.ones(n - 1)
    P = spa.diags([rng.uniform(1, 2, n), off, off], [0, 1, -1], format="csc")
    A = spa.random(m, n, density=0.01, random_state=seed, format="csc")
    x = rng.uniform(0, 1, n)
    return qpsolvers.Problem(
        P, 3 * rng.standard_normal(n), A=A, b=A @ x, lb=np.zeros(n), ub=np.ones(n)
    )


def readme_example(rng, seed):
    """qpsolvers' README example: n = 3, one row, three inequalities (the same every seed)."""
    M = np.array([[1.0, 2.0, 0.0], [-8.0, 3.0, 2.0], [0.0, 1.0, 1.0]])
    G = np.array([[1.0, 2.0, 1.0], [2.0, 0.0, 1.0], [-1.0, 2.0, -1.0]])
    q = np.array([3.0, 2.0, 3.0]) @ M
    h = np.array([3.0, 2.0, -2.0])
    return qpsolvers.Problem(M.T @ M, q, G=G, h=h, A=np.ones((1, 3)), b=np.array([1.0]))


def small_inequalities(rng, seed):
    """Dense definite P, n = 10, 2 rows, 20 inequalities, bounds [-3, 3]: qpsolvers' usual size."""
    n, m, p = 10, 2, 20
    B = rng.standard_normal((n, n))
    G, A = rng.standard_normal((p, n)), rng.standard_normal((m, n))
    x = rng.standard_normal(n)
    lb, ub = -3 * np.ones(n), 3 * np.ones(n)
    P = B @ B.T / n + 0.1 * np.eye(n)
    h = G @ x + rng.uniform(0, 1, p)
    return qpsolvers.Problem(P, 5 * rng.standard_normal(n), G=G, h=h, A=A, b=A @ x, lb=lb, ub=ub)


def low_rank_dense(rng, seed):
    """Dense P of rank 20, n = 300, 10 rows, bounds [0, 1]."""
    n, m = 300, 10
    F, A = rng.standard_normal((n, 20)), rng.standard_normal((m, n))
    x = rng.uniform(0, 1, n)
    return qpsolvers.Problem(
        F @ F.T, rng.standard_normal(n), A=A, b=A @ x, lb=np.zeros(n), ub=np.ones(n)
    )


def low_rank_sparse(rng, seed):
    """Sparse P coupling 100 of 20,000 variables in pairs, 10 sparse rows, bounds [0, 1]."""
    n, m = 20_000, 10
    pairs = [rng.uniform(0.5, 2.0) * np.ones((2, 2)) for _ in range(50)]
    P = spa.block_diag(pairs + [spa.csc_matrix((n - 100, n - 100))], format="csc")
    A = spa.random(m, n, density=3.0 / m, random_state=seed, format="csc")
    x = rng.uniform(0, 1, n)
    return qpsolvers.Problem(
        P, rng.standard_normal(n), A=A, b=A @ x, lb=np.zeros(n), ub=np.ones(n)
    )


def box_only(rng, seed):
    """Dense definite P, n = 500, bounds [-1, 1] only."""
    n = 500
    B = rng.standard_normal((n, n))
    P = B @ B.T / n + 0.1 * np.eye(n)
    return qpsolvers.Problem(P, 10 * rng.standard_normal(n), lb=-np.ones(n), ub=np.ones(n))


def sparse_inequalities(rng, seed):
    """Diagonal P (sparse), n = 1000, 2000 sparse inequalities, no rows or bounds."""
    n, p = 1000, 2000
    G = spa.random(p, n, density=0.01, random_state=seed, format="csc")
    x = rng.uniform(-1, 1, n)
    P = spa.diags(rng.uniform(0.1, 10, n), format="csc")
    return qpsolvers.Problem(P, 10 * rng.standard_normal(n), G=G, h=G @ x + rng.uniform(0, 0.1, p))


def portfolio(rng, seed):
    """Factor-model covariance (10 factors), 500 assets, budget row, weights in [0, 0.05]."""
    n = 500
    F = 0.1 * rng.standard_normal((n, 10))
    P = F @ F.T + np.diag(rng.uniform(0.01, 0.05, n))
    return qpsolvers.Problem(
        P,
        -rng.uniform(0, 0.1, n),
        A=np.ones((1, n)),
        b=np.array([1.0]),
        lb=np.zeros(n),
        ub=np.full(n, 0.05),
    )


def lp_inequalities(rng, seed):
    """P = 0 (dense), n = 300, 600 dense inequalities, bounds [-10, 10]."""
    n, p = 300, 600
    G = rng.standard_normal((p, n))
    x = rng.uniform(-1, 1, n)
    h = G @ x + rng.uniform(0, 1, p)
    lb, ub = -10 * np.ones(n), 10 * np.ones(n)
    return qpsolvers.Problem(np.zeros((n, n)), rng.standard_normal(n), G=G, h=h, lb=lb, ub=ub)


def many_sparse_rows(rng, seed):
    """Diagonal P (sparse), n = 20,000, 2000 sparse rows, bounds [0, 1]."""
    n, m = 20_000, 2000
    A = spa.random(m, n, density=5 / n, random_state=seed, format="csc")
    A = spa.csc_matrix(A + spa.hstack([spa.eye(m), spa.csc_matrix((m, n - m))]))
    x = rng.uniform(0, 1, n)
    P = spa.diags(rng.uniform(0.1, 10, n), format="csc")
    return qpsolvers.Problem(
        P, 10 * rng.standard_normal(n), A=A, b=A @ x, lb=np.zeros(n), ub=np.ones(n)
    )


FAMILIES = {
    f.__name__.replace("_", "-"): f
    for f in (
        lp,
        readme_example,
        small_inequalities,
        dense_inequalities,
        banded,
        low_rank_dense,
        low_rank_sparse,
        box_only,
        sparse_inequalities,
        portfolio,
        lp_inequalities,
        many_sparse_rows,
    )
}


def timed(problem: qpsolvers.Problem, solver: str):
    """(solution or None, seconds): the median of calls for SHORT s, else one call.

    A peer with a dense and a sparse backend (PIQP) is timed in both input
    formats (``solvers.variants``): the faster one that finds an answer counts.
    """
    best = (None, math.inf)
    for _, prepared in variants(problem, solver):
        sol, elapsed = _timed(prepared, solver)
        if (sol is not None, -elapsed) > (best[0] is not None, -best[1]):
            best = (sol, elapsed)
    return best


def _timed(problem: qpsolvers.Problem, solver: str):
    kwargs = {} if solver == "partition" else settings_for(solver, HIGH)
    times: list = []
    while len(times) < REPEATS and sum(times) < SHORT:
        start = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                sol = qpsolvers.solve_problem(problem, solver=solver, **kwargs)
            except Exception:  # a peer's failure is reported as not found
                sol = None
        times.append(time.perf_counter() - start)
    return (sol if sol is not None and sol.found else None), float(np.median(times))


# Calls are repeated, up to REPEATS, while their total stays below SHORT
# seconds: sub-millisecond solves are timed by a median, long ones once.
REPEATS = 15
SHORT = 0.05


def main(argv=None) -> int:
    import qpsolvers_partition  # noqa: F401 - registers "partition"

    parser = argparse.ArgumentParser(prog="python -m comparisons families", description=__doc__)
    parser.add_argument("--seeds", type=int, default=2, help="seeds per family")
    parser.add_argument("--only", default="", help="comma-separated family names")
    args = parser.parse_args(argv)
    names = [s for s in args.only.split(",") if s] or list(FAMILIES)
    peers = [s for s in PEERS if s in qpsolvers.available_solvers]
    print(
        f"{'family':20s} seed    partition  "
        + "  ".join(f"{s:>11s}" for s in peers)
        + "  ratio  objective"
    )
    wrong, ratios = 0, []
    for name in names:
        for seed in range(args.seeds):
            problem = FAMILIES[name](np.random.default_rng(seed), seed)
            sol, t = timed(problem, "partition")
            found = {s: timed(problem, s) for s in peers}
            good = {
                s: objective(problem, v.x)
                for s, (v, _) in found.items()
                if v is not None and feasible(problem, v.x)
            }
            times = [found[s][1] for s in peers if found[s][0] is not None]
            ratio = min(times) / t if times else math.nan
            ratios.append(ratio)
            cells = "  ".join(
                f"{1e3 * found[s][1]:9.2f}ms" if found[s][0] is not None else f"{'fail':>11s}"
                for s in peers
            )
            if sol is None:
                verdict = "missed" if good else "not found (no peer either)"
            else:
                mine = objective(problem, sol.x)
                best = min(good.values()) if good else mine
                above = (mine - best) / max(1.0, abs(best))
                bad = not feasible(problem, sol.x) or above > 1e-6
                wrong += bad
                verdict = f"{above:+.1e}" + ("  wrong" if bad else "")
            shown = f"{1e3 * t:9.2f}ms" if sol is not None else f"{'fail':>11s}"
            print(f"{name:20s} {seed:4d}  {shown}  {cells}  {ratio:5.2f}  {verdict}", flush=True)
    finite = [r for r in ratios if np.isfinite(r)]
    if finite:
        geo = float(np.exp(np.mean(np.log(finite))))
        print(f"fastest peer / partition, geometric mean over {len(finite)}: {geo:.2f}")
    print(f"wrong answers: {wrong}")
    return 1 if wrong else 0


if __name__ == "__main__":
    raise SystemExit(main())
