"""Tests of the cross-check harness (comparisons/): CSV schema and gate logic."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import qpsolvers

from comparisons import gate, runner, solvers
from comparisons.__main__ import main
from comparisons.corpora import CORPORA, maros, muscles
from comparisons.corpora.base import BenchProblem
from comparisons.metrics import COLUMNS, make_row

REQUIRED = [
    "problem",
    "family",
    "n",
    "m",
    "solver",
    "settings",
    "found",
    "time_s",
    "dx_inf",
    "obj",
    "primal_residual",
    "dual_residual",
    "duality_gap",
]


def test_csv_schema_on_tiny_corpus(tmp_path):
    code = main(
        [
            "run",
            "--corpus",
            "tiny",
            "--solvers",
            "osqp,clarabel",
            "--repeats",
            "1",
            "--out",
            str(tmp_path),
            "--no-progress",
        ]
    )
    assert code == 0
    with open(tmp_path / "results.csv", newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    assert set(REQUIRED) <= set(reader.fieldnames)
    assert reader.fieldnames == COLUMNS
    n_problems = len(CORPORA["tiny"](0))
    # 2 solvers x 2 settings labels per problem.
    assert len(rows) == n_problems * 4
    assert {r["solver"] for r in rows} == {"osqp", "clarabel"}
    assert {r["settings"] for r in rows} == {"high", "default"}
    assert all(float(r["time_s"]) > 0 for r in rows)
    assert (tmp_path / "report.md").read_text().startswith("# Partition cross-check report")
    assert (tmp_path / "time_vs_size.png").stat().st_size > 0
    assert (tmp_path / "speedups.png").stat().st_size > 0


def test_maros_loader_keeps_constant_and_bounds():
    (bp,) = maros.load(names={"HS53"})
    assert (bp.n, bp.m) == (5, 3)
    assert bp.r == 6.0
    assert np.all(bp.problem.lb == -10) and np.all(bp.problem.ub == 10)
    sol = qpsolvers.solve_problem(bp.problem, solver="clarabel")
    obj = 0.5 * sol.x @ bp.problem.P @ sol.x + bp.problem.q @ sol.x + bp.r
    assert obj == pytest.approx(bp.ref_obj, rel=1e-6)


def test_solver_exception_is_recorded_not_raised():
    bp = muscles.load(seeds=(0,), loads=("light",))[0]
    sol, elapsed, error = runner.solve_once(bp.problem, "osqp", {"no_such_setting": 1})
    assert sol is None and elapsed >= 0 and error


# --- gate ------------------------------------------------------------------ #


def _small_problem() -> BenchProblem:
    """Strictly convex QP with active bounds and an equality."""
    rng = np.random.default_rng(3)
    M = rng.standard_normal((8, 8))
    P = M @ M.T + np.eye(8)
    problem = qpsolvers.Problem(
        P=P,
        q=rng.standard_normal(8) * 5,
        A=np.ones((1, 8)),
        b=np.array([1.0]),
        lb=np.zeros(8),
        ub=np.full(8, 0.5),
    )
    return BenchProblem("toy", "test", problem, strictly_convex=True)


def _rows(perturb: float = 0.0, ref_found: bool = True):
    """Gate rows with quadprog's exact solution standing in for partition."""
    bp = _small_problem()
    exact = qpsolvers.solve_problem(bp.problem, solver="quadprog")
    peer = qpsolvers.solve_problem(bp.problem, solver="osqp", **solvers.SETTINGS["osqp"]["high"])
    ref = qpsolvers.Solution(
        bp.problem, found=ref_found, x=exact.x + perturb, y=exact.y, z_box=exact.z_box
    )
    x_ref = ref.x if ref_found else None
    return [
        make_row(bp, "partition", "default", ref, [1e-3], x_ref),
        make_row(bp, "osqp", "high", peer, [1e-3], x_ref),
    ]


def test_gate_passes_on_good_rows():
    rows = _rows()
    assert rows[1]["found"] and rows[1]["dx_inf"] < 1e-9
    assert gate.evaluate(rows) == []


def test_gate_catches_perturbed_partition_answer():
    violations = gate.evaluate(_rows(perturb=1e-6))
    rules = {v.rule for v in violations}
    assert "disagreement" in rules
    assert "kkt" in rules  # a shifted x also breaks the equality / optimality


def test_gate_catches_partition_failure_where_peer_succeeds():
    violations = gate.evaluate(_rows(ref_found=False))
    assert [v.rule for v in violations] == ["missed-solution"]


def _row(**kw):
    base = dict(
        problem="p",
        family="f",
        n=2,
        m=1,
        solver="partition",
        settings="default",
        found=True,
        dx_inf=0.0,
        x_inf=1.0,
        expected_feasible=True,
        primal_residual=0.0,
        dual_residual=0.0,
        duality_gap=0.0,
        primal_scale=1.0,
        dual_scale=1.0,
        gap_scale=1.0,
        obj=0.0,
        status="",
        error="",
    )
    base.update(kw)
    return base


def test_gate_thresholds_are_relative_to_solution_scale():
    ref = _row()
    close = _row(solver="daqp", settings="high", dx_inf=5e-8, x_inf=10.0)  # 5e-8 <= 1e-8 * 10
    far = _row(solver="daqp", settings="high", dx_inf=2e-7, x_inf=10.0)
    assert gate.evaluate([ref, close]) == []
    assert [v.rule for v in gate.evaluate([ref, far])] == ["disagreement"]
    # KKT: 1e-9 relative to the residual's scale.
    assert gate.evaluate([_row(dual_residual=5e-9, dual_scale=10.0)]) == []
    assert [v.rule for v in gate.evaluate([_row(dual_residual=5e-9)])] == ["kkt"]


def test_gate_on_infeasible_instances():
    peer_claims = _row(solver="osqp", settings="high", dx_inf=float("nan"))
    ok = [_row(found=False, expected_feasible=False), peer_claims]
    assert gate.evaluate(ok) == []  # peers "succeeding" there are not held against partition
    bad = [_row(found=True, expected_feasible=False)]
    assert [v.rule for v in gate.evaluate(bad)] == ["false-solution"]


def test_gate_ignores_default_settings_and_interior_point_unless_strict():
    ref = _row()
    default_peer = _row(solver="osqp", settings="default", dx_inf=1e-3)
    ipm = _row(solver="clarabel", settings="high", dx_inf=1e-6)
    assert gate.evaluate([ref, default_peer, ipm]) == []
    assert [v.rule for v in gate.evaluate([ref, ipm], strict=True)] == ["disagreement"]


def test_gate_requires_reference_rows():
    assert [v.rule for v in gate.evaluate([_row(solver="osqp", settings="high")])] == ["missing"]


def test_gate_holds_interior_point_peers_to_the_objective():
    ref = _row(obj=1.0)
    lower = _row(solver="clarabel", settings="high", dx_inf=1e-6, obj=1.0 - 1e-6)
    close = _row(solver="clarabel", settings="high", dx_inf=1e-6, obj=1.0 - 1e-10)
    infeasible = _row(solver="clarabel", settings="high", obj=0.5, primal_residual=1e-3)
    assert [v.rule for v in gate.evaluate([ref, lower])] == ["better-objective"]
    assert gate.evaluate([ref, close]) == []
    assert gate.evaluate([ref, infeasible]) == []


@pytest.mark.parametrize("name", ["AUG2DC", "STCQP1"])
def test_refinement_step_reaches_the_absolute_gap_of_qpbenchmark(name):
    # Both are found at the 1e-12 row tolerance with absolute gaps of 7.9e-9
    # and 8.2e-8 without the refinement step (STCQP1's final S is singular).
    (bp,) = maros.load(max_n=100_000, names={name})
    sol = qpsolvers.solve_problem(bp.problem, solver="partition")
    assert sol.found
    assert max(sol.primal_residual(), sol.dual_residual(), sol.duality_gap()) <= 1e-9


def test_polish_refines_each_row_to_its_rounding_floor():
    # CVXQP3_S's polished systems are singular (A_F rank-deficient at a
    # degenerate vertex) with rows of ~1e0 terms beside ~1e3 ones. Refined
    # to the largest term only, its primal residual stayed at 1.2e-12 and,
    # times |y| ~ 1e3, gave an absolute gap of 1.4e-9 (and 586 iterations:
    # earlier polishes fell short of tol).
    (bp,) = maros.load(max_n=100_000, names={"CVXQP3_S"})
    sol = qpsolvers.solve_problem(bp.problem, solver="partition")
    assert sol.found
    assert sol.primal_residual() <= 1e-13
    assert max(sol.dual_residual(), sol.duality_gap()) <= 1e-9


def test_exact_gap_sums_the_terms_of_qpsolvers_gap_exactly():
    from fractions import Fraction

    from comparisons.exact_gap import exact_gap

    # x'Px = 2e8 and q'x = -2e8 + 1e-5: the floating-point sum keeps 1.0e-5
    # to 3 digits, the exact one (of the same doubles) to all of them.
    x, q = 1e4, -19999.999999999
    problem = qpsolvers.Problem(np.array([[2.0]]), np.array([q]), lb=np.zeros(1), ub=np.full(1, x))
    sol = qpsolvers.Solution(problem)
    sol.found, sol.x, sol.y, sol.z = True, np.array([x]), np.empty(0), np.empty(0)
    sol.z_box = np.zeros(1)
    expected = float(abs(2 * Fraction(x) ** 2 + Fraction(q) * Fraction(x)))
    assert exact_gap(problem, sol) == expected
    assert sol.duality_gap() != expected
    sol.z_box = np.array([1.0])  # at the upper bound: ub * z_box is added
    assert exact_gap(problem, sol) == float(Fraction(expected) + Fraction(x))


def test_capacity_command_solves_every_pose_at_capacity(capsys):
    from comparisons import capacity

    cases = capacity.problems(1, 0)
    assert len(cases) == 49
    for (m, n, delta), problem in cases:
        assert delta in capacity.DISTANCES and problem.A.shape == (m, n)
        # Feasible by construction: the torques are those of a point of the box.
    assert capacity.main(["--draws", "1", "--solvers", "partition"]) == 0
    out = capsys.readouterr().out
    assert "partition  solved 49/49" in out
    # Deltas of one's own: 1e-9 inside capacity, the hardest measured.
    assert capacity.main(["--draws", "1", "--solvers", "partition", "--distances", "1e-9"]) == 0
    out = capsys.readouterr().out
    assert "partition  solved 49/49" in out and "@1e-09" in out and "@1e-06" not in out
    # Wide curvatures and a linear term, as tests/test_muscles.py's _wide_at_capacity.
    wide = capacity.problems(1, 0, wide=True)
    curvatures = np.concatenate([problem.P.diagonal() for _, problem in wide])
    assert curvatures.min() < 1e-2 and curvatures.max() > 1e2
    assert any(np.abs(problem.q).max() > 0.0 for _, problem in wide)


@pytest.mark.skipif("piqp" not in qpsolvers.available_solvers, reason="PIQP not installed")
def test_exact_gap_command_runs_a_peer_at_its_high_settings(capsys):
    # PIQP leaves Solution.obj unset: the command printed None with a float
    # format and failed until session 13.
    from comparisons.exact_gap import main

    assert main(["HS51", "--solver", "piqp"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("HS51: qpsolvers' gap") and "objective" in out


def test_fuzz_command_checks_partition_against_the_peers(capsys, monkeypatch):
    from comparisons import fuzz

    # Seed 1322 was a wrong answer until session 15 (tests/test_semidefinite.py).
    assert fuzz.main(["--seeds", "1320:1324", "--exponent", "5"]) == 0
    out = capsys.readouterr().out
    assert "seeds 1320-1323" in out and "0 wrong" in out
    # A wrong answer is reported, and sets the exit status.
    monkeypatch.setattr(fuzz, "feasible", lambda pr, x: False)
    assert fuzz.main(["--seeds", "1322:1323"]) == 1
    assert "seed 1322: wrong" in capsys.readouterr().out


def test_families_command_checks_partition_against_the_peers(capsys, monkeypatch):
    from comparisons import families

    assert families.main(["--seeds", "1", "--only", "lp,low-rank-dense,portfolio"]) == 0
    out = capsys.readouterr().out
    assert "low-rank-dense" in out and "wrong answers: 0" in out
    # A wrong answer is reported, and sets the exit status.
    monkeypatch.setattr(families, "feasible", lambda pr, x: False)
    assert families.main(["--seeds", "1", "--only", "lp"]) == 1
    assert "wrong answers: 1" in capsys.readouterr().out


def _echo_or_wait(value, seconds):
    import time

    time.sleep(seconds)
    return value


def test_a_maros_worker_serves_calls_in_turn_and_is_replaced_after_a_timeout():
    from comparisons.maros_benchmark import Worker

    worker = Worker(_echo_or_wait)
    try:
        first = worker.proc
        assert first is None  # started by the first call
        assert worker.call((1, 0.0), 10.0) == 1
        pid = worker.proc.pid
        assert worker.call((2, 0.0), 10.0) == 2
        assert worker.proc.pid == pid  # the same process serves the next call
        with pytest.raises(TimeoutError):
            worker.call((3, 5.0), 0.2)
        assert worker.proc is None
        assert worker.call((4, 0.0), 10.0) == 4  # a new process
        assert worker.proc.pid != pid
    finally:
        worker.close()


def test_the_maros_benchmark_runs_in_workers_and_in_fresh_children(capsys):
    from comparisons import maros_benchmark

    for flags in ([], ["--fork-each"], ["--exact-gap"]):
        maros_benchmark.main(["--max-n", "5", "--solvers", "partition", *flags])
        out = capsys.readouterr().out
        assert "partition     4/4" in out
        assert ("exact duality gap" in out) == ("--exact-gap" in flags)


def test_run_one_reports_the_exact_gap():
    from comparisons.maros_benchmark import run_one

    # HS51's terms are small: its floating and exact gaps are both at rounding.
    (bench,) = maros.load(max_n=5, names={"HS51"})
    out = run_one(bench.problem, "partition", 10.0, exact=True)
    assert out["success"] and out["exact_success"]
    assert out["exact_gap"] <= 1e-12


def test_a_maros_failure_says_why():
    from comparisons.maros_benchmark import failure

    assert failure(dict(time=1.0, status="optimal", residuals=(1e-15, 1e-12, 1.9e-9))) == "F 2e-09"
    assert failure(dict(time=np.inf, status="time limit", residuals=(np.inf,) * 3)) == "T"
    assert failure(dict(time=12.0, status="optimal", residuals=(1e-15,) * 3)) == "T"
    assert failure(dict(time=1.0, status="stalled", residuals=(np.inf,) * 3)) == "N"


def test_peers_with_two_backends_are_timed_in_both_formats():
    import scipy.sparse as spa

    from comparisons import bench

    bp = muscles.load()[0]
    problem = bp.problem
    formats = dict(solvers.variants(problem, "piqp"))
    assert set(formats) == {"dense", "sparse"}
    assert isinstance(formats["dense"].P, np.ndarray) and spa.issparse(formats["sparse"].P)
    assert spa.issparse(formats["sparse"].A)
    # One format for the others: their native one.
    assert [fmt for fmt, _ in solvers.variants(problem, "osqp")] == ["sparse"]
    assert [fmt for fmt, _ in solvers.variants(problem, "partition")] == ["native"]
    names = [n for n in ("partition", "piqp") if n in qpsolvers.available_solvers]
    won: dict = {}
    times = bench.median_times([problem], names, 2, won)
    assert all(np.isfinite(times[n][0]) and times[n][0] > 0.0 for n in names)
    if "piqp" in names:
        assert won["piqp"][0] in ("dense", "sparse")
        chosen = runner.faster_variant(problem, "piqp", solvers.settings_for("piqp", "high"))
        assert spa.issparse(chosen.P) == spa.issparse(chosen.A)  # one of the two formats
        assert qpsolvers.solve_problem(chosen, solver="piqp").found


def test_the_maximal_effort_motion_is_feasible_and_its_warm_frames_match_cold_ones():
    from comparisons import bench
    from qpsolvers_partition.sequence import PartitionSolver

    frames = bench.motion_at_capacity(6)
    if frames is None:
        pytest.skip("no bundled full-body poses")
    assert len(frames) == 6 and all(p.A.shape == (71, 416) for p in frames)
    # A quick run is the start of the same motion.
    longer = bench.motion_at_capacity(8)
    assert all(np.array_equal(a.b, b.b) for a, b in zip(frames, longer[:6], strict=True))
    solver = PartitionSolver()
    for problem in frames:
        cold = qpsolvers.solve_problem(problem, solver="partition")
        warm = solver.solve(problem)
        assert cold.found and warm.found and np.abs(cold.x - warm.x).max() <= 1e-9
        # 1e-4 of the box inside capacity: most muscles on a bound.
        on_bounds = np.isclose(cold.x, problem.lb) | np.isclose(cold.x, problem.ub)
        assert on_bounds.mean() > 0.5


def test_a_format_that_fails_keeps_the_other_formats_time(monkeypatch):
    # A review's reproducer: a finite dense time, then a failing sparse
    # format, must leave the dense time (NaN erased it, and the peer's case
    # dropped out of the fastest-peer ratios).
    import scipy.sparse as spa

    from comparisons import bench

    def fake(problem, name, kwargs, repeats):
        if name == "partition":
            return 2e-3
        return np.nan if spa.issparse(problem.P) else 1e-3

    monkeypatch.setattr(bench, "_median_time", fake)
    won: dict = {}
    problem = muscles.load()[0].problem
    times = bench.median_times([problem], ["partition", "piqp"], 1, won)
    assert times["piqp"][0] == 1e-3 and won["piqp"] == {0: "dense"}
    assert times["partition"][0] == 2e-3
