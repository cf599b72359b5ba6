"""Small nasty QPs against Clarabel, PIQP and DAQP: ``python -m comparisons fuzz``.

``python -m comparisons fuzz [--seeds A:B] [--exponent E]``

Each seed draws one problem: n = 1-12, m = 0 to n + 2 equality rows, 40%
with 1-4 inequalities; P diagonal, diagonal with zero entries, low-rank
dense, or diagonal with entries 10^U(-E, E); rows duplicated, scaled by up
to 1e+-6 or zeroed; fixed variables, infinite bounds, some right-hand sides
moved off the feasible set; a quarter of them sparse. Partition runs at its
defaults, the peers at 1e-10 (DAQP 1e-12). Prints each seed where

- ``wrong``: partition's answer leaves its rows (1e-9 of each row's own
  terms, not of the largest row's), its box or its inequalities, or has a
  higher objective (1e-6 relative) than a peer's answer that meets the same
  tests;
- ``missed``: partition found nothing where a peer found an answer that
  meets them (the peers that did are named);
- ``error``: an exception other than a ValueError for a nonconvex P.

Exit status 1 if any answer is wrong. A nonconvex draw (low-rank P is
exactly semidefinite, its rounding may not be) is skipped when refused.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np
import qpsolvers
import scipy.sparse as spa

PEERS = {
    "clarabel": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10},
    "piqp": {"eps_abs": 1e-10, "eps_rel": 1e-10},
    "daqp": {"primal_tol": 1e-12, "dual_tol": 1e-12},
}


def problem(seed: int, exponent: float) -> qpsolvers.Problem:
    """The QP of one seed (see the module docstring)."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 13))
    m = int(rng.integers(0, n + 3))
    p = int(rng.integers(0, 5)) if rng.random() < 0.4 else 0
    kind = rng.integers(0, 4)
    if kind == 0:
        P = np.diag(rng.uniform(0.1, 10, n))
    elif kind == 1:
        d = rng.uniform(0, 10, n)
        d[rng.random(n) < 0.4] = 0.0
        P = np.diag(d)
    elif kind == 2:
        B = rng.standard_normal((int(rng.integers(1, n + 1)), n))
        P = B.T @ B
    else:
        P = np.diag(10.0 ** rng.uniform(-exponent, exponent, n))
    q = rng.standard_normal(n) * 10.0 ** rng.uniform(-2, 3)
    x_feas = rng.uniform(-1, 1, n)
    A = rng.standard_normal((m, n))
    if m >= 2 and rng.random() < 0.3:
        A[1] = A[0] * rng.choice([1.0, -2.0, 1e-3])
    if m >= 1 and rng.random() < 0.2:
        A[-1] = 0.0
    if m and rng.random() < 0.3:
        A[:, rng.random(n) < 0.3] = 0.0
    if m and rng.random() < 0.2:
        A *= 10.0 ** rng.uniform(-6, 6, (m, 1))
    b = A @ x_feas
    if m and rng.random() < 0.15:
        b[int(rng.integers(m))] += rng.choice([1e-6, 1.0, 1e3])
    lb = x_feas - rng.uniform(0, 2, n)
    ub = x_feas + rng.uniform(0, 2, n)
    r = rng.random(n)
    lb[r < 0.15] = -np.inf
    ub[(r > 0.15) & (r < 0.3)] = np.inf
    fix = rng.random(n) < 0.1
    lb[fix] = ub[fix] = x_feas[fix]
    if rng.random() < 0.1:
        lb, ub = np.full(n, -np.inf), np.full(n, np.inf)
    G = h = None
    if p:
        G = rng.standard_normal((p, n))
        h = G @ x_feas + rng.uniform(0, 1, p)
        if rng.random() < 0.2:
            h[0] -= 5.0
        if rng.random() < 0.2:
            h[-1] = np.inf
    if rng.random() < 0.25:
        P = spa.csc_matrix(P)
        A = spa.csc_matrix(A) if m else A
        if G is not None:
            G = spa.csc_matrix(G)
    return qpsolvers.Problem(P, q, G, h, A if m else None, b if m else None, lb, ub)


def _finite_rows(pr: qpsolvers.Problem) -> qpsolvers.Problem:
    """The same problem without its inequalities h = +inf (PIQP prints a warning for each)."""
    if pr.G is None or np.isfinite(pr.h).all():
        return pr
    keep = np.flatnonzero(np.isfinite(pr.h))
    G = pr.G[keep] if keep.size else None
    h = pr.h[keep] if keep.size else None
    return qpsolvers.Problem(pr.P, pr.q, G, h, pr.A, pr.b, pr.lb, pr.ub)


def feasible(pr: qpsolvers.Problem, x: np.ndarray) -> bool:
    """x meets the rows to 1e-9 of their terms, and the box and inequalities to 1e-9."""
    ok = pr.lb is None or bool((x >= pr.lb - 1e-9 * (1 + np.abs(pr.lb))).all())
    ok &= pr.ub is None or bool((x <= pr.ub + 1e-9 * (1 + np.abs(pr.ub))).all())
    for M, v, equal in ((pr.A, pr.b, True), (pr.G, pr.h, False)):
        if M is None:
            continue
        size = abs(M) @ np.abs(x) + np.abs(v) + np.finfo(float).tiny
        gap = M @ x - v
        gap = np.abs(gap) if equal else np.where(np.isfinite(v), gap, -np.inf)
        ok &= bool((gap <= 1e-9 * np.where(np.isfinite(size), size, 1.0)).all())
    return ok


def objective(pr: qpsolvers.Problem, x: np.ndarray) -> float:
    return float(0.5 * x @ (pr.P @ x) + pr.q @ x)


def check(seed: int, exponent: float, peers: list[str]) -> tuple[str, str] | None:
    """(kind, detail) when the seed shows a problem, else None."""
    pr = problem(seed, exponent)
    try:
        sol = qpsolvers.solve_problem(pr, solver="partition")
    except ValueError as e:
        return None if "semidefinite" in str(e) else ("error", f"ValueError: {e}")
    except Exception as e:  # noqa: BLE001 (any other exception is the finding)
        return "error", f"{type(e).__name__}: {e}"
    found = []
    for name in peers:
        try:
            peer = qpsolvers.solve_problem(_finite_rows(pr), solver=name, **PEERS[name])
        except Exception:  # noqa: BLE001 (a peer's failure is not partition's)
            continue
        if peer.found and peer.x is not None and feasible(pr, peer.x):
            found.append((name, objective(pr, peer.x)))
    status = sol.extras.get("status")
    if not sol.found:
        if not found:
            return None
        return "missed", f"{status}; found by {','.join(name for name, _ in found)}"
    if not feasible(pr, sol.x):
        return "wrong", f"{status}: x is not feasible"
    value = objective(pr, sol.x)
    for name, other in found:
        if value > other + 1e-6 * max(1.0, abs(other)):
            return "wrong", f"objective {value:.10g} above {name}'s {other:.10g}"
    return None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m comparisons fuzz", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--seeds", default="0:1500", help="A:B, the seeds A to B - 1")
    parser.add_argument("--exponent", type=float, default=5.0, help="diagonal P 10^U(-E, E)")
    args = parser.parse_args(argv)
    warnings.simplefilter("ignore")
    import qpsolvers_partition  # noqa: F401 (registers "partition")

    peers = [name for name in PEERS if name in qpsolvers.available_solvers]
    start, stop = (int(v) for v in args.seeds.split(":"))
    began = time.perf_counter()
    counts = {"wrong": 0, "missed": 0, "error": 0}
    for seed in range(start, stop):
        finding = check(seed, args.exponent, peers)
        if finding is not None:
            counts[finding[0]] += 1
            print(f"seed {seed}: {finding[0]} ({finding[1]})", flush=True)
    elapsed = time.perf_counter() - began
    summary = ", ".join(f"{v} {k}" for k, v in counts.items())
    print(
        f"[fuzz] seeds {start}-{stop - 1}, exponent {args.exponent:g}, peers "
        f"{','.join(peers)}: {summary} in {elapsed:.0f} s"
    )
    return 1 if counts["wrong"] else 0
