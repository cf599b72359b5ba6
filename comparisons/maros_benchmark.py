"""Maros-Meszaros equality + box subset at qpbenchmark's high accuracy.

    python -m comparisons.maros_benchmark [--max-n N] [--time-limit S] [--solvers a,b]

Each solver solves the problems one after the other in a worker process of
its own, forked once from this one after a warm-up (as qpbenchmark runs them
all in one process); the worker is killed at a solve's time limit, so that
solvers without a native limit (partition, proxqp, piqp) are charged it like
the others, and a new one takes the next problem. With ``--fork-each`` every
solve runs in a fresh child instead, which charges each solve the copying of
the memory pages it writes (copy-on-write after ``fork``): 1-70 ms a solve
for partition, whose Python objects are many, measured in session 21.
A solve succeeds when qpsolvers' primal residual, dual
residual and duality gap are each <= 1e-9 (absolute), as in qpbenchmark's
"high accuracy" settings. The summary gives success counts and the shifted
geometric mean of the runtimes (shift 10 s, failures charged the time limit).
A failed cell reads ``F r`` (an answer whose largest residual r misses
1e-9), ``T`` (the time limit) or ``N`` (no answer).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time
import warnings

import numpy as np
import qpsolvers

from .corpora import maros
from .exact_gap import exact_gap
from .solvers import DEFAULT, HIGH, SETTINGS, prepare, select, settings_for, skip_reason

TOLERANCE = 1e-9
SHIFT = 10.0
PEERS = ["osqp", "clarabel", "proxqp", "piqp", "daqp", "highs"]


def run_in_child(function, args: tuple, seconds: float):
    """``function(*args)`` in a forked child process of its own, killed after ``seconds``.

    Returns the result; raises TimeoutError when the child is killed, and
    EOFError when it died without a result (a crash of the solver).
    """
    worker = Worker(function)
    try:
        return worker.call(args, seconds)
    finally:
        worker.close()


class Worker:
    """A forked process that runs ``function(*args)`` calls one after the other.

    :meth:`call` returns the result, raises TimeoutError (the process is
    killed; the next call starts a new one) or EOFError (it died).
    """

    def __init__(self, function):
        self.function, self.proc = function, None

    def _start(self) -> None:
        ctx = mp.get_context("fork")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_serve, args=(child, self.function))
        self.proc.start()
        child.close()

    def call(self, args: tuple, seconds: float):
        if self.proc is None:
            self._start()
        self.conn.send(args)
        if not self.conn.poll(seconds):
            self.close()
            raise TimeoutError
        try:
            return self.conn.recv()
        except EOFError:
            self.close()
            raise

    def close(self) -> None:
        if self.proc is not None:
            self.proc.kill()
            self.proc.join()
            self.conn.close()
            self.proc = None


def _serve(conn, function) -> None:
    while True:
        try:
            args = conn.recv()
        except EOFError:
            return
        conn.send(function(*args))


def _solve(problem, solver: str, kwargs: dict, exact: bool = False) -> tuple:
    warnings.simplefilter("ignore")
    try:
        start = time.perf_counter()
        sol = qpsolvers.solve_problem(problem, solver=solver, **kwargs)
        elapsed = time.perf_counter() - start
        gap = np.inf
        if sol.found and sol.x is not None:
            residuals = (sol.primal_residual(), sol.dual_residual(), sol.duality_gap())
            gap = exact_gap(problem, sol) if exact else np.nan  # after the clock
        else:
            residuals = (np.inf, np.inf, np.inf)
        status = str(sol.extras.get("status", "found" if sol.found else "not found"))
        return elapsed, bool(sol.found), residuals, status, gap
    except Exception as exc:  # a crash is a failure, reported by name
        return np.inf, False, (np.inf,) * 3, f"{type(exc).__name__}: {exc}"[:80], np.inf


def run_one(
    problem, solver: str, time_limit: float, worker: Worker | None = None, exact: bool = False
) -> dict:
    """Solve in ``worker`` (or a child process of its own); returns time, success and residuals.

    With ``exact``, also the duality gap of the returned doubles summed
    exactly (``exact_gap``) and the success it gives in place of qpsolvers'
    floating-point gap (``exact_success``).
    """
    label = DEFAULT if solver == "partition" else HIGH
    kwargs = settings_for(solver, label, time_limit)
    args = (prepare(problem, solver), solver, kwargs, exact)
    try:
        if worker is None:
            elapsed, found, residuals, status, gap = run_in_child(_solve, args, time_limit + 1.0)
        else:
            elapsed, found, residuals, status, gap = worker.call(args, time_limit + 1.0)
    except TimeoutError:
        elapsed, found, residuals, status, gap = np.inf, False, (np.inf,) * 3, "time limit", np.inf
    except EOFError:
        elapsed, found, residuals, status, gap = np.inf, False, (np.inf,) * 3, "crashed", np.inf
    in_time = found and elapsed <= time_limit
    success = in_time and max(residuals) <= TOLERANCE
    exact_success = in_time and max(residuals[0], residuals[1], gap) <= TOLERANCE
    return dict(
        time=elapsed,
        success=success,
        residuals=residuals,
        status=status,
        exact_gap=gap,
        exact_success=exact_success,
    )


def failure(out: dict) -> str:
    """A failed solve's cell: ``F r`` for an answer whose largest residual r misses the
    tolerance (as qpbenchmark's tables), ``T`` for the time limit, ``N`` for no answer."""
    largest = max(out.get("residuals", (np.inf,)))
    if out["status"] == "skipped":
        return "skipped"
    if np.isfinite(largest) and largest > TOLERANCE:
        return f"F {largest:.0e}"
    if out["status"] == "time limit" or np.isfinite(largest):  # killed, or found too late
        return "T"
    return "N"


def run_warm_up(problem, solver: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            qpsolvers.solve_problem(prepare(problem, solver), solver=solver)
        except Exception:  # noqa: S110 - the timed run reports failures
            pass


def shifted_geometric_mean(times: list[float], shift: float = SHIFT) -> float:
    """exp(mean(log(t + shift))) - shift."""
    return float(np.exp(np.mean(np.log(np.asarray(times) + shift))) - shift)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-n", type=int, default=1000, help="largest number of variables")
    parser.add_argument("--time-limit", type=float, default=10.0, help="seconds per solve")
    parser.add_argument("--solvers", default=None, help="comma-separated (default: all installed)")
    parser.add_argument(
        "--fork-each", action="store_true", help="a fresh child process for every solve"
    )
    parser.add_argument(
        "--exact-gap",
        action="store_true",
        help="also count successes with the duality gap of the returned doubles summed exactly",
    )
    args = parser.parse_args(argv)
    requested = args.solvers.split(",") if args.solvers else ["partition"] + PEERS
    solvers = [s for s in select(requested) if s in SETTINGS]
    problems = maros.load(max_n=args.max_n)
    # Warm-up in the parent: lazy imports inside the solvers would otherwise be
    # paid again in every forked child and timed as solve time.
    for solver in solvers:
        run_warm_up(problems[0].problem, solver)
    workers = {s: None if args.fork_each else Worker(_solve) for s in solvers}
    print(f"{len(problems)} problems with n <= {args.max_n}, time limit {args.time_limit} s")
    print("problem   n      " + "  ".join(f"{s:>10}" for s in solvers))
    charged = {s: [] for s in solvers}
    exact_wins = dict.fromkeys(solvers, 0)
    for bench in problems:
        cells = []
        for solver in solvers:
            if skip_reason(solver, bench.n):
                out = dict(time=np.inf, success=False, status="skipped")
            else:
                out = run_one(
                    bench.problem, solver, args.time_limit, workers[solver], args.exact_gap
                )
            exact_wins[solver] += bool(out.get("exact_success", False))
            ok = out["success"]
            charged[solver].append(out["time"] if ok else args.time_limit)
            cells.append(f"{out['time']:9.3f}s" if ok else f"{failure(out):>10}")
        print(f"{bench.name:9} {bench.n:6d} " + "  ".join(cells), flush=True)
    for worker in workers.values():
        if worker is not None:
            worker.close()
    print()
    means = {s: shifted_geometric_mean(t) for s, t in charged.items()}
    best = min(means.values())
    print("solver      success   shifted geomean (s)   relative")
    for s in solvers:
        wins = sum(t < args.time_limit for t in charged[s])
        print(f"{s:10} {wins:4d}/{len(problems):<4d} {means[s]:14.4f} {means[s] / best:14.2f}")
    if args.exact_gap:
        # qpsolvers' gap sums terms as large as the objective in floating point:
        # at 1e7-1e8 its last place is 1e-9-3e-8, and a pass can be a rounding draw.
        print("successes with the exact duality gap of the returned doubles:")
        for s in solvers:
            print(f"{s:10} {exact_wins[s]:4d}/{len(problems)}")


if __name__ == "__main__":
    main()
