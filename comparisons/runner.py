"""Run every configured solver on every problem, interleaved, and time it."""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable

import numpy as np
import qpsolvers
from tqdm import tqdm

from . import solvers as solver_table
from .corpora.base import BenchProblem
from .metrics import has_solution, make_row

SLOW_S = 2.0  # a solve slower than this is not repeated: keeps runs short


def _warm_up(configs: list[tuple[str, str]]) -> None:
    """Solve a tiny QP once per solver so lazy imports are not timed."""
    problem = qpsolvers.Problem(
        P=np.eye(2),
        q=np.ones(2),
        A=np.ones((1, 2)),
        b=np.ones(1),
        lb=np.zeros(2),
        ub=np.ones(2),
    )
    for solver in sorted({s for s, _ in configs}):
        try:
            qpsolvers.solve_problem(solver_table.prepare(problem, solver), solver)
        except Exception:
            pass  # failures are recorded on the real problems


def solve_once(
    problem: qpsolvers.Problem, solver: str, settings: dict
) -> tuple[qpsolvers.Solution | None, float, str]:
    """Time one ``qpsolvers.solve_problem`` call; never raises.

    Returns
    -------
    :
        ``(solution or None, wall time in s, error text or "")``.
    """
    start = time.perf_counter()
    try:
        with warnings.catch_warnings():
            # Solvers warn on every failure; the status goes into the CSV.
            warnings.simplefilter("ignore")
            solution = qpsolvers.solve_problem(problem, solver=solver, **settings)
        return solution, time.perf_counter() - start, ""
    except Exception as exc:  # any solver failure is a result, not a crash
        text = f"{type(exc).__name__}: {exc}".replace("\n", " ")[:300]
        return None, time.perf_counter() - start, text


def faster_variant(problem: qpsolvers.Problem, solver: str, settings: dict) -> qpsolvers.Problem:
    """The problem in the solver's faster input format (``solvers.variants``).

    The cross-check runs each solver on one format; for the peers with two
    backends it is the faster by one call in each after a warm one (the
    gaps that matter are 2-25x, beyond a single call's noise). A format
    that fails counts as infinitely slow.
    """
    options = solver_table.variants(problem, solver)
    if len(options) == 1:
        return options[0][1]
    best, best_time = options[0][1], np.inf
    for _, candidate in options:
        solve_once(candidate, solver, settings)  # pays the backend's set-up
        sol, elapsed, _ = solve_once(candidate, solver, settings)
        if sol is not None and sol.found and elapsed < best_time:
            best, best_time = candidate, elapsed
    return best


def run_problem(
    bp: BenchProblem,
    configs: list[tuple[str, str]],
    repeats: int,
    tick: Callable[[int], None] = lambda k: None,
    time_limit: float | None = None,
) -> list[dict]:
    """All configurations on one problem, interleaved over repeats.

    Repeats cycle through the configurations in a rotated order, so that
    slow drifts (thermal, cache, other load) hit every solver alike.
    """
    prepared: dict[str, qpsolvers.Problem] = {}
    state = {}
    alias = {}  # label whose settings equal an earlier label's: solve once
    for solver, label in configs:
        same = [
            c
            for c in state
            if c[0] == solver
            and solver_table.SETTINGS[solver][c[1]] == solver_table.SETTINGS[solver][label]
        ]
        reason = solver_table.skip_reason(solver, bp.n)
        state[(solver, label)] = {
            "sol": None,
            "times": [],
            "error": reason or "",
            "done": reason is not None or bool(same),
        }
        if same:
            alias[(solver, label)] = same[0]
        if reason is None and solver not in prepared:
            # Of a peer with two backends, the faster on this problem.
            settings = solver_table.settings_for(solver, label, time_limit)
            prepared[solver] = faster_variant(bp.problem, solver, settings)
    for r in range(repeats):
        k = r % len(configs)
        for solver, label in configs[k:] + configs[:k]:
            st = state[(solver, label)]
            if st["done"]:
                tick(1)
                continue
            sol, elapsed, error = solve_once(
                prepared[solver], solver, solver_table.settings_for(solver, label, time_limit)
            )
            st["sol"], st["error"] = sol, error
            st["times"].append(elapsed)
            # Errors are deterministic and slow solves dominate the run time:
            # one sample is enough for either.
            st["done"] = bool(error) or elapsed > SLOW_S
            tick(1)
    for config, source in alias.items():
        state[config] = state[source]
    ref = state.get((solver_table.REFERENCE, solver_table.DEFAULT))
    x_ref = ref["sol"].x if ref is not None and has_solution(ref["sol"]) else None
    return [
        make_row(
            bp,
            solver,
            label,
            state[(solver, label)]["sol"],
            state[(solver, label)]["times"],
            x_ref,
            state[(solver, label)]["error"],
        )
        for solver, label in configs
    ]


def run(
    problems: list[BenchProblem],
    configs: list[tuple[str, str]],
    repeats: int = 3,
    progress: bool = True,
    time_limit: float | None = None,
) -> list[dict]:
    """Run a corpus; returns the result rows (see :data:`metrics.COLUMNS`)."""
    _warm_up(configs)
    rows: list[dict] = []
    total = len(problems) * len(configs) * repeats
    with tqdm(total=total, disable=not progress, unit="solve") as bar:
        for bp in problems:
            bar.set_postfix_str(bp.name)
            rows.extend(run_problem(bp, configs, repeats, bar.update, time_limit))
    return rows
