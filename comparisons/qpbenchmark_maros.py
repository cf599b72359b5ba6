"""qpbenchmark's Maros-Meszaros benchmark on the bundled problems, with partition.

    python -m comparisons.qpbenchmark_maros run [--solvers a,b] [--time-limit S] [--max-n N]
    python -m comparisons.qpbenchmark_maros report [the run's --max-n and --time-limit]
    python -m comparisons.qpbenchmark_maros list

Needs ``qpbenchmark`` (``pip install -e ".[qpbenchmark]"``, best in a virtual
environment of its own; see docs/results_maros.md). The test set is a
:class:`qpbenchmark.TestSet`; qpbenchmark's own ``run`` solves it, its
``Results`` write the CSV and its ``Report`` writes the markdown report
(success rates, shifted geometric means). What this module adds:

* ``partition`` in qpbenchmark's table of solvers with known settings, which
  it otherwise skips ("available but skipped as its settings are unknown");
* a test set class that follows the one of the upstream repository
  qpsolvers/maros_meszaros_qpbenchmark (``maros_meszaros.py``, Apache-2.0,
  Copyright 2022 Stephane Caron, 2023-2024 Inria): same reading of the
  sif2mat ``.mat`` files, same split into equalities and inequalities, same
  known solver issues and timeouts, sparse solvers only, and partition's
  ``time_limit`` set to each settings group's time limit, as qpbenchmark
  does for OSQP and HiGHS. It reads
  ``comparisons/data/maros/`` (the equality + box subset, 51 of the 138
  problems) unless ``--data-dir`` points elsewhere, e.g. at the upstream
  ``data/`` directory;
* ``--max-n``, a size cap, and ``--time-limit``, the runtime tolerance
  (upstream: 1000 s);
* ``--dense``: the upstream dense subset instead (n <= 1000 and at most 1000
  constraints, dense matrices, dense solvers such as DAQP included).

qpbenchmark passes the time limit to the solvers that have one (OSQP, HiGHS
here, and partition's ``time_limit`` through this module) and cannot stop the
others (ProxQP, PIQP, Clarabel). Those run to their end; qpbenchmark then
counts a solve as a success if its residuals pass, whatever its runtime, and
charges the measured runtime in the shifted geometric mean. Only a solve that
returns no solution is charged the time limit. Upstream skips pairs it
measured to run far beyond the limit (``known_solver_timeouts``).
``--hard-limit S`` bounds the run instead: each solve runs in a forked child,
killed after S seconds and then recorded as not found, i.e. a failure charged
the time limit.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import qpsolvers
import scipy.io as spio
import scipy.sparse as spa

INSTALL_HINT = (
    "qpbenchmark is not installed. Install it in a virtual environment of its "
    "own (it brings pandas and pyarrow): python -m venv --system-site-packages "
    "/tmp/qpb-venv && /tmp/qpb-venv/bin/pip install qpbenchmark==2.7.1, then "
    "run /tmp/qpb-venv/bin/python -m comparisons.qpbenchmark_maros "
    "(see docs/results_maros.md)"
)

try:
    import qpbenchmark
    from qpbenchmark.solver_settings import SolverSettings
    from qpbenchmark.utils import time_solve_problem
except ImportError:
    if __name__ == "__main__":
        sys.exit(INSTALL_HINT)
    raise ImportError(INSTALL_HINT) from None

import qpsolvers_partition  # noqa: E402  (registers "partition" with qpsolvers)

from .maros_benchmark import Worker  # noqa: E402

PARTITION = qpsolvers_partition.NAME
DATA_DIR = Path(__file__).resolve().parent / "data" / "maros"
RESULTS_DIR = Path(__file__).resolve().parent / "results" / "qpbenchmark"
UPSTREAM_TIME_LIMIT = 1000.0  # upstream's define_tolerances(runtime=1000.0)
INFINITY = 9e19  # sif2mat stores an absent bound as 1e20
EQ_TOL = 1e-10  # a row with u - l below this is an equality
DENSE_MAX = 1000  # upstream dense subset: at most this many variables and constraints
MINUTES = 60.0

# Upstream known issues (segmentation faults), kept for the bundled problems.
KNOWN_SOLVER_ISSUES = {("CONT-200", "highs"), ("CONT-201", "highs")}

# Upstream's measured runtimes (s) of unstoppable solves, for the bundled
# problems: (problem, solver, settings or "*") -> seconds.
UPSTREAM_TIMEOUTS = {
    ("AUG2D", "highs", "*"): 40 * MINUTES,
    ("AUG2D", "proxqp", "high_accuracy"): 40 * MINUTES,
    ("AUG2DC", "highs", "*"): 40 * MINUTES,
    ("AUG2DC", "proxqp", "high_accuracy"): 40 * MINUTES,
    ("AUG2DCQP", "proxqp", "high_accuracy"): 20 * MINUTES,
    ("AUG2DQP", "proxqp", "high_accuracy"): 30 * MINUTES,
    ("BOYD1", "proxqp", "*"): 30 * MINUTES,
    ("CONT-101", "proxqp", "*"): 30 * MINUTES,
    ("CONT-200", "proxqp", "*"): 20 * MINUTES,
    ("CONT-201", "proxqp", "*"): 30 * MINUTES,
    ("CONT-300", "highs", "default"): 30 * MINUTES,
    ("CONT-300", "highs", "high_accuracy"): 30 * MINUTES,
    ("CONT-300", "proxqp", "*"): 60 * MINUTES,
    ("CVXQP1_L", "proxqp", "*"): 20 * MINUTES,
    ("CVXQP2_L", "proxqp", "high_accuracy"): 30 * MINUTES,
    ("CVXQP3_L", "proxqp", "*"): 30 * MINUTES,
    ("DTOC3", "proxqp", "high_accuracy"): 20 * MINUTES,
    ("DTOC3", "proxqp", "low_accuracy"): 20 * MINUTES,
    ("DTOC3", "proxqp", "mid_accuracy"): 20 * MINUTES,
    ("UBH1", "proxqp", "*"): 20 * MINUTES,
}


def register_partition() -> None:
    """Make qpbenchmark run ``partition`` instead of skipping it.

    qpbenchmark keeps one settings dict per solver of
    ``SolverSettings.IMPLEMENTED_SOLVERS``, created empty. Partition's
    defaults (relative residual 1e-12 per equality row) are tighter than every
    settings group's 1e-9 absolute target, and ``eps_abs`` would only loosen
    them, so its dict holds only the time limit (set with the other
    solvers' in ``MarosMeszaros.define_solver_settings``). Must run before any
    ``SolverSettings`` is built.
    """
    SolverSettings.IMPLEMENTED_SOLVERS.add(PARTITION)


def _vector(mat: dict, key: str) -> np.ndarray:
    # Files store small integers as int8/uint8: cast before any arithmetic.
    return np.asarray(mat[key], dtype=float).T.flatten()


def _with_infinities(v: np.ndarray) -> np.ndarray:
    v = v.copy()
    v[v > INFINITY] = np.inf
    v[v < -INFINITY] = -np.inf
    return v


def from_double_sided(P, q, C, lo, up, lb, ub, name: str) -> qpbenchmark.Problem:
    """Problem ``min x'Px/2 + q'x, lo <= Cx <= up, lb <= x <= ub`` in qpsolvers form.

    Rows with ``up - lo < 1e-10`` become equalities ``Cx = up``; the others
    become ``Cx <= up`` and ``-Cx <= -lo``, without the infinite sides.
    """
    equality = up - lo < EQ_TOL
    G = spa.vstack([C[~equality], -C[~equality]], format="csc")
    h = np.hstack([up[~equality], -lo[~equality]])
    finite = h < np.inf
    G, h = G[finite], h[finite]
    A, b = C[equality], up[equality]
    return qpbenchmark.Problem(
        P,
        q,
        G if G.shape[0] > 0 else None,
        h if h.size > 0 else None,
        A if A.shape[0] > 0 else None,
        b if b.size > 0 else None,
        lb,
        ub,
        name=name,
    )


def load_mat(path: Path) -> qpbenchmark.Problem:
    """Read one sif2mat file: ``l <= [C; I] x <= u`` with infinity stored as 1e20."""
    mat = spio.loadmat(path)
    n = int(mat["n"].item())
    m = int(mat["m"].item())
    A = spa.csc_matrix(mat["A"], dtype=float)
    if A.shape != (m, n):
        raise ValueError(f"{path.name}: A has shape {A.shape}, expected {(m, n)}")
    lo = _with_infinities(_vector(mat, "l"))
    up = _with_infinities(_vector(mat, "u"))
    return from_double_sided(
        spa.csc_matrix(mat["P"], dtype=float),
        _vector(mat, "q"),
        A[:-n],
        lo[:-n],
        up[:-n],
        lo[-n:],
        up[-n:],
        name=path.stem,
    )


def count_constraints(problem: qpbenchmark.Problem) -> int:
    """Rows of G and A plus one per variable, as upstream's dense subset counts them."""
    return sum(M.shape[0] for M in (problem.G, problem.A) if M is not None) + problem.q.size


class MarosMeszaros(qpbenchmark.TestSet):
    """qpbenchmark's Maros-Meszaros test set read from a directory of ``.mat`` files.

    Parameters
    ----------
    data_dir :
        Directory of sif2mat ``.mat`` files.
    max_n :
        Keep problems with at most this many variables (None: all).
    time_limit :
        Runtime tolerance of every settings group, in seconds.
    settings :
        Settings groups to keep among qpbenchmark's four (``default``,
        ``high_accuracy``, ``mid_accuracy``, ``low_accuracy``). qpbenchmark's
        report needs results for every group the test set defines.
    solvers :
        Solvers to run (None: every available solver with known settings).
    dense :
        The upstream dense subset instead: dense matrices and solvers, at
        most 1000 variables and 1000 constraints.
    """

    def __init__(
        self,
        data_dir: Path = DATA_DIR,
        max_n: int | None = None,
        time_limit: float = UPSTREAM_TIME_LIMIT,
        settings: tuple[str, ...] = ("high_accuracy",),
        solvers: list[str] | None = None,
        dense: bool = False,
    ):
        self.data_dir = Path(data_dir)
        self.max_n = max_n
        self.time_limit = time_limit
        self.kept_settings = tuple(settings)
        self.dense = dense
        register_partition()
        super().__init__()  # calls define_tolerances and define_solver_settings
        if solvers is not None:
            unknown = set(solvers) - self.solvers
            if unknown:
                raise ValueError(
                    f"solvers {sorted(unknown)} not in this test set: {sorted(self.solvers)}"
                )
            self.solvers = set(solvers)
        self.known_solver_issues |= KNOWN_SOLVER_ISSUES
        self.known_solver_timeouts.update(UPSTREAM_TIMEOUTS)

    @property
    def description(self) -> str:
        """Description of the test set, as printed in the report."""
        subset = (
            f"dense subset (n and constraints <= {DENSE_MAX})" if self.dense else "sparse solvers"
        )
        cap = f", n <= {self.max_n}" if self.max_n is not None else ""
        return (
            "Standard set of problems designed to be difficult: the .mat files "
            f"of {self.data_dir.name}/ ({subset}{cap}), run by comparisons/"
            "qpbenchmark_maros.py of qpsolvers-partition."
        )

    @property
    def title(self) -> str:
        """Report title."""
        return "Maros-Meszaros dense subset" if self.dense else "Maros-Meszaros test set"

    @property
    def sparse_only(self) -> bool:
        """Only sparse solvers, as upstream, unless on the dense subset."""
        return not self.dense

    def define_tolerances(self) -> None:
        """qpbenchmark's tolerances, at our time limit."""
        super().define_tolerances(runtime=self.time_limit)

    def define_solver_settings(self) -> None:
        """qpbenchmark's solver settings; then only the kept groups, with their tolerances."""
        super().define_solver_settings()  # reads the tolerances of all four groups
        unknown = set(self.kept_settings) - set(self.solver_settings)
        if unknown:
            raise ValueError(f"settings {sorted(unknown)} unknown: {sorted(self.solver_settings)}")
        self.solver_settings = {k: self.solver_settings[k] for k in self.kept_settings}
        self.tolerances = {k: self.tolerances[k] for k in self.kept_settings}
        for name, group in self.solver_settings.items():
            # qpbenchmark's set_time_limit knows only its own table of solvers.
            group.set_param(PARTITION, "time_limit", self.tolerances[name].runtime)

    def _keep(self, problem: qpbenchmark.Problem) -> bool:
        n = problem.q.size
        if self.max_n is not None and n > self.max_n:
            return False
        return not self.dense or (n <= DENSE_MAX and count_constraints(problem) <= DENSE_MAX)

    def __iter__(self) -> Iterator[qpbenchmark.Problem]:
        """Problems in name order (upstream: directory order)."""
        for path in sorted(self.data_dir.glob("*.mat")):
            problem = load_mat(path)
            if self._keep(problem):
                yield problem.to_dense() if self.dense else problem


def _timed_solve(problem, solver: str, kwargs: dict) -> tuple:
    solution, runtime = time_solve_problem(problem, solver, **kwargs)
    return runtime, solution.found, solution.x, solution.y, solution.z, solution.z_box


def hard_limited_solve(seconds: float):
    """qpbenchmark's ``time_solve_problem``, in a worker process killed after ``seconds``.

    One worker per solver, forked at its first solve and reused for the
    next (qpbenchmark runs every solve in its own process; a fresh child per
    solve charged each one its copy-on-write page copies, see
    ``maros_benchmark``), replaced after a kill. The worker times the solve
    exactly as qpbenchmark does. A killed or crashed solve returns an empty
    solution (``found`` False), which qpbenchmark records as a failure
    charged the time limit. ``solve.workers`` holds the workers, for
    :func:`hard_limit` to close.
    """
    workers: dict = {}

    def solve(problem, solver: str, **kwargs):
        start = time.perf_counter()
        solution = qpsolvers.Solution(problem)
        worker = workers.setdefault(solver, Worker(_timed_solve))
        try:
            runtime, solution.found, solution.x, solution.y, solution.z, solution.z_box = (
                worker.call((problem, solver, kwargs), seconds)
            )
        except (TimeoutError, EOFError):  # killed here, or the solver crashed
            runtime = time.perf_counter() - start
            qpbenchmark.logging.warning(
                "%s on %s stopped after %.0f s (hard limit %g s)",
                solver,
                problem.name,
                runtime,
                seconds,
            )
        return solution, runtime

    solve.workers = workers
    return solve


@contextlib.contextmanager
def hard_limit(seconds: float | None):
    """Within the block, qpbenchmark's runner stops every solve after ``seconds``."""
    if seconds is None:
        yield
        return
    # The package attribute ``qpbenchmark.run`` is the function: fetch the module.
    runner = importlib.import_module("qpbenchmark.run")
    original = runner.time_solve_problem
    solve = hard_limited_solve(seconds)
    runner.time_solve_problem = solve
    try:
        yield
    finally:
        runner.time_solve_problem = original
        for worker in solve.workers.values():
            worker.close()


def results_path(settings: tuple[str, ...], dense: bool, out: Path = RESULTS_DIR) -> Path:
    """Default CSV: one file per settings selection, since the report needs them all."""
    stem = "maros_meszaros_dense" if dense else "maros_meszaros"
    return out / f"{stem}_{'_'.join(settings)}.csv"


def write_report(results: qpbenchmark.Results, author: str) -> Path:
    """qpbenchmark's markdown report next to the results CSV."""
    md_path = results.file_path.with_suffix(".md")
    qpbenchmark.Report(author, results).write(str(md_path))
    return md_path


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m comparisons.qpbenchmark_maros",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("command", choices=["run", "report", "list"])
    p.add_argument("--solvers", help="comma-separated (default: all of the test set)")
    p.add_argument(
        "--time-limit",
        type=float,
        default=UPSTREAM_TIME_LIMIT,
        help=f"runtime tolerance in s (default: upstream's {UPSTREAM_TIME_LIMIT:g})",
    )
    p.add_argument("--max-n", type=int, help="largest number of variables (default: no cap)")
    p.add_argument(
        "--hard-limit",
        type=float,
        help="kill any solve after this many s, recorded as not found (default: never)",
    )
    p.add_argument(
        "--settings",
        default="high_accuracy",
        help="comma-separated qpbenchmark settings groups (default: high_accuracy)",
    )
    p.add_argument("--dense", action="store_true", help="the upstream dense subset instead")
    p.add_argument("--data-dir", type=Path, default=DATA_DIR, help="directory of .mat files")
    p.add_argument("--results", type=Path, help="results CSV (default: under comparisons/results)")
    p.add_argument("--rerun", action="store_true", help="solve again pairs already in the CSV")
    p.add_argument(
        "--rerun-timeouts",
        action="store_true",
        help="with --rerun, also pairs whose recorded runtime exceeds the time limit "
        "(qpbenchmark keeps those otherwise)",
    )
    p.add_argument("--author", default="qpsolvers-partition", help="'Run by' field of the report")
    p.add_argument("-v", "--verbose", action="store_true", help="log every solve")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    settings = tuple(s.strip() for s in args.settings.split(",") if s.strip())
    test_set = MarosMeszaros(
        data_dir=args.data_dir,
        max_n=args.max_n,
        time_limit=args.time_limit,
        settings=settings,
        solvers=args.solvers.split(",") if args.solvers else None,
        dense=args.dense,
    )
    if args.command == "list":
        print("\n".join(problem.name for problem in test_set))
        return 0
    path = args.results or results_path(settings, args.dense)
    path.parent.mkdir(parents=True, exist_ok=True)
    results = qpbenchmark.Results(path, test_set)
    if args.command == "run":
        with hard_limit(args.hard_limit):
            qpbenchmark.run(
                test_set,
                results,
                rerun=args.rerun,
                rerun_timeouts=args.rerun_timeouts,
                verbose=args.verbose,
            )
    elif not path.exists():
        sys.exit(f"no results to report: {path} does not exist (run first)")
    print(f"wrote {write_report(results, args.author)} from {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
