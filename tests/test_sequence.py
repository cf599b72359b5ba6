"""PartitionSolver: warm-started frame sequences give the cold answers."""

import numpy as np
import pytest
import qpsolvers
from problems import kkt_rel

from comparisons.bench import motion, motion_at_capacity
from qpsolvers_partition import _newton
from qpsolvers_partition.sequence import PartitionSolver


def test_warm_frames_match_cold_frames_in_fewer_iterations():
    solver = PartitionSolver()
    warm_iterations, cold_iterations = [], []
    for problem in motion(30, n_muscles=120, n_joints=12):
        cold = qpsolvers.solve_problem(problem, solver="partition")
        warm = solver.solve(problem)
        assert cold.found and warm.found and kkt_rel(warm) <= 1e-12
        np.testing.assert_allclose(warm.x, cold.x, atol=1e-10, rtol=0)
        assert warm.problem is problem
        warm_iterations.append(warm.extras["iterations"])
        cold_iterations.append(cold.extras["iterations"])
    assert np.median(warm_iterations[1:]) < np.median(cold_iterations[1:])


def test_new_shape_or_reset_starts_cold():
    solver = PartitionSolver()
    first, *_ = motion(2, n_muscles=60, n_joints=6)
    assert solver.solve(first).found and solver.active_set is not None
    other, *_ = motion(1, n_muscles=40, n_joints=5)
    assert solver.solve(other).found  # a stale active set of another size is not used
    solver.reset()
    assert solver.active_set is None


def test_changed_P_is_validated_again():
    solver = PartitionSolver()
    problem, *_ = motion(1, n_muscles=30, n_joints=4)
    assert solver.solve(problem).found
    bad = qpsolvers.Problem(
        -problem.P, problem.q, A=problem.A, b=problem.b, lb=problem.lb, ub=problem.ub
    )
    with pytest.raises(ValueError, match="positive semidefinite"):
        solver.solve(bad)


def test_an_active_set_assigned_by_the_user_seeds_the_next_solve():
    # The solver keeps the last fixed set as masks too; an active set set
    # from outside must win over them.
    first, _, third = motion(3, n_muscles=120, n_joints=12)
    cold = qpsolvers.solve_problem(third, solver="partition")
    solver = PartitionSolver()
    assert solver.solve(first).found
    solver.active_set = cold.extras["active_set"]
    seeded = solver.solve(third)
    assert seeded.found and seeded.extras["iterations"] == 0
    np.testing.assert_allclose(seeded.x, cold.x, atol=1e-10, rtol=0)


def test_a_seeded_bound_that_became_infinite_is_not_used():
    # Frame 1 fixes x0 at its lower bound; frame 2 drops that bound.
    P, A, b = np.eye(4), np.ones((1, 4)), np.array([0.5])
    q, ub = np.array([1.0, 1.0, -1.0, 0.0]), np.ones(4)
    first = qpsolvers.Problem(P, q, A=A, b=b, lb=np.zeros(4), ub=ub)
    second = qpsolvers.Problem(P, q, A=A, b=b, lb=np.array([-np.inf, 0.0, 0.0, 0.0]), ub=ub)
    solver = PartitionSolver()
    assert solver.solve(first).found and 0 in solver.active_set.lb_indices
    warm, cold = solver.solve(second), qpsolvers.solve_problem(second, solver="partition")
    assert warm.found and cold.found
    np.testing.assert_allclose(warm.x, cold.x, atol=1e-12, rtol=0)


def test_fewer_inequality_rows_start_cold():
    # The shape includes G's rows: the last frame's row indices may not exist.
    solver, P, q = PartitionSolver(), np.eye(4), -10.0 * np.ones(4)
    assert solver.solve(qpsolvers.Problem(P, q, G=np.eye(3, 4), h=np.zeros(3))).found
    sol = solver.solve(qpsolvers.Problem(P, q, G=np.eye(1, 4), h=np.zeros(1)))
    assert sol.found and np.allclose(sol.x, [0.0, 10.0, 10.0, 10.0])


def test_with_inequalities_a_bound_that_became_infinite_is_not_used():
    solver, P, q = PartitionSolver(), np.eye(4), -10.0 * np.ones(4)
    G, h = np.ones((1, 4)), np.array([10.0])
    assert solver.solve(qpsolvers.Problem(P, q, G=G, h=h, ub=np.ones(4))).found
    assert solver.active_set.ub_indices  # every variable at its upper bound
    sol = solver.solve(qpsolvers.Problem(P, q, G=G, h=h))
    assert sol.found and np.allclose(sol.x, 2.5)


def test_an_active_set_setting_seeds_the_first_solve():
    problem = motion(1, n_muscles=120, n_joints=12)[0]
    cold = qpsolvers.solve_problem(problem, solver="partition")
    solver = PartitionSolver(active_set=cold.extras["active_set"])
    seeded = solver.solve(problem)
    assert seeded.found and seeded.extras["iterations"] == 0


def test_a_repeated_frame_with_inequalities_is_warm():
    rng = np.random.default_rng(0)
    n = 30
    problem = qpsolvers.Problem(
        np.eye(n),
        -np.ones(n) + 0.01 * rng.standard_normal(n),
        G=rng.standard_normal((10, n)),
        h=np.ones(10),
        lb=-np.ones(n),
        ub=np.ones(n),
    )
    solver = PartitionSolver()
    cold, warm = solver.solve(problem), solver.solve(problem)
    assert cold.found and "dual_active_set" in cold.extras["safeguards"]
    # The previous frame's active set is polished at once: no step at all.
    assert warm.found and warm.extras["proximal_iterations"] == 0
    assert warm.extras["iterations"] == 0
    np.testing.assert_allclose(warm.x, cold.x, atol=1e-10, rtol=0)


def test_an_active_set_setting_is_validated_as_in_solve_problem():
    problem = qpsolvers.Problem(np.eye(4), -np.ones(4), lb=np.zeros(4), ub=np.ones(4))
    with pytest.raises(ValueError, match="active_set.lb_indices"):
        PartitionSolver(active_set=qpsolvers.ActiveSet(lb_indices=[10])).solve(problem)
    with pytest.raises(qpsolvers.ParamError, match="qpsolvers.ActiveSet"):
        PartitionSolver(active_set=[0]).solve(problem)
    unbounded = qpsolvers.Problem(np.eye(4), -np.ones(4))
    with pytest.raises(ValueError, match="infinite"):
        PartitionSolver(active_set=qpsolvers.ActiveSet(lb_indices=[0])).solve(unbounded)


def test_verbose_is_a_setting_like_any_other(capsys):
    # PartitionSolver(verbose=True) raised TypeError (verbose passed twice).
    first, second = motion(2, n_muscles=60, n_joints=6)
    solver = PartitionSolver(verbose=True)
    assert solver.solve(first).found and solver.solve(second).found
    assert "partition it" in capsys.readouterr().out


@pytest.mark.skipif(not _newton.COMPILED, reason="the compiled kernel is not built")
def test_frames_of_one_pattern_share_the_sparse_factor_analysis(monkeypatch):
    # A maximal effort of the full body (71 x 416: S factored sparse): S's
    # pattern analysed once for the frames whose A has one pattern, to the
    # same bits as analysing every frame afresh.
    frames = motion_at_capacity(12)
    if frames is None:
        pytest.skip("no bundled full-body pose")
    analysed = []
    original = _newton._analysed_factor
    monkeypatch.setattr(_newton, "_analysed_factor", lambda *a: analysed.append(1) or original(*a))
    solver = PartitionSolver()
    shared = [solver.solve(frame).x for frame in frames]
    patterns = {(frame.A != 0).tobytes() for frame in frames}
    assert len(analysed) == len(patterns) < len(frames)
    analysed.clear()
    solver = PartitionSolver()
    fresh = []
    for frame in frames:
        solver._analysis[0] = None  # forget it: each frame analysed afresh
        fresh.append(solver.solve(frame).x)
    assert len(analysed) == len(frames)
    for one, two in zip(shared, fresh, strict=True):
        assert np.array_equal(one, two)


def test_bad_frames_and_settings_get_named_errors():
    # A review: PartitionSolver crashed on what solve_problem accepts or
    # refuses by name (a list P, a number P, a tuple for the problem,
    # initvals among its settings).
    from qpsolvers import ParamError, ProblemError

    solver = PartitionSolver()
    listed = qpsolvers.Problem(np.eye(3).tolist(), np.ones(3))
    assert np.allclose(solver.solve(listed).x, -np.ones(3))
    with pytest.raises(ValueError, match="P has shape"):
        solver.solve(qpsolvers.Problem(2.0, np.ones(1)))
    with pytest.raises(ProblemError, match="qpsolvers.Problem, got tuple"):
        solver.solve((np.eye(3), np.ones(3)))
    with pytest.raises(ParamError, match="no initvals"):
        PartitionSolver(initvals=np.zeros(3))
    with pytest.raises(ParamError, match="unknown setting"):
        PartitionSolver(foo=3)
    with pytest.raises(ParamError, match="tol"):
        PartitionSolver(tol=-1.0)
