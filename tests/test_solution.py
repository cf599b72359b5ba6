"""The Solution follows qpsolvers' conventions; warm starts and settings."""

import numpy as np
import qpsolvers
from problems import kkt_rel, random_problem, solve

import qpsolvers_partition  # noqa: F401


def muscle_like():
    # Two muscles about one joint pulling the same way: the strong one saturates.
    P = np.diag([2.0, 2.0, 2.0])
    A = np.array([[1.0, 3.0, -1.0]])
    b = np.array([3.5])
    return qpsolvers.Problem(P, np.zeros(3), A=A, b=b, lb=np.zeros(3), ub=np.ones(3))


def test_fields_and_signs():
    problem = muscle_like()
    sol = solve(problem)
    assert sol.found and sol.extras["status"] == "optimal"
    x = sol.x
    # KKT point worked by hand: x = (0.5, 1, 0), y = -1, z_box = (0, 1, -1).
    np.testing.assert_allclose(x, [0.5, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(sol.y, [-1.0], atol=1e-15)
    np.testing.assert_allclose(sol.z_box, [0.0, 1.0, -1.0], atol=1e-15)
    assert sol.z.shape == (0,)
    assert sol.z_box[1] > 0  # active upper bound
    assert sol.z_box[2] < 0  # active lower bound
    assert sol.z_box[0] == 0.0
    assert sol.obj == 0.5 * x @ problem.P @ x
    assert sol.is_optimal(1e-12)
    active = sol.extras["active_set"]
    assert active.lb_indices == [2] and active.ub_indices == [1] and active.G_indices == []
    assert sol.build_time >= 0 and sol.solve_time >= 0
    assert kkt_rel(sol) <= 1e-15
    assert sol.extras["iterations"] >= 1


def test_empty_arrays_for_absent_constraints():
    P = np.diag([1.0, 2.0])
    sol = solve(qpsolvers.Problem(P, np.array([1.0, -1.0])))
    np.testing.assert_allclose(sol.x, [-1.0, 0.5])
    assert sol.y.shape == (0,) and sol.z.shape == (0,) and sol.z_box.shape == (0,)
    sol = solve(qpsolvers.Problem(P, np.ones(2), A=np.ones((1, 2)), b=np.ones(1)))
    assert sol.y.shape == (1,) and sol.z_box.shape == (0,)
    assert sol.is_optimal(1e-12)


def test_only_lower_bounds():
    sol = solve(qpsolvers.Problem(np.eye(3), np.array([1.0, -1.0, 0.0]), lb=np.zeros(3)))
    np.testing.assert_allclose(sol.x, [0.0, 1.0, 0.0])
    assert sol.z_box[0] < 0 and sol.z_box.shape == (3,)
    assert sol.is_optimal(1e-14)


def test_warm_start_from_solution_is_one_iteration():
    problem = random_problem(3, 40, 8, load=5.0)
    cold = solve(problem)
    warm = solve(problem, initvals=cold.x)
    assert warm.found and np.abs(warm.x - cold.x).max() <= 1e-12
    assert warm.extras["iterations"] <= 1 < cold.extras["iterations"]
    seeded = solve(problem, active_set=cold.extras["active_set"])
    assert seeded.extras["iterations"] <= 1
    np.testing.assert_allclose(seeded.x, cold.x, atol=1e-12)


def test_bad_warm_start_still_exact():
    problem = random_problem(4, 30, 5, load=3.0)
    reference = solve(problem)
    wrong = qpsolvers.ActiveSet(lb_indices=range(0, 30, 2), ub_indices=range(1, 30, 2))
    sol = solve(problem, active_set=wrong)
    assert sol.found
    np.testing.assert_allclose(sol.x, reference.x, atol=1e-12)


def test_max_iter_gives_found_false():
    problem = random_problem(5, 60, 10, load=10.0)
    assert solve(problem).extras["iterations"] > 1
    sol = solve(problem, max_iter=1)
    assert not sol.found and sol.extras["status"] == "max_iter"
    assert sol.x is None


def test_verbose_prints_log(capsys):
    solve(muscle_like(), verbose=True)
    out = capsys.readouterr().out
    assert "partition it" in out and "|g|/tol" in out


def test_sparse_inputs_match_dense():
    import scipy.sparse as spa

    for dense_P in (False, True):
        problem = random_problem(6, 30, 6, dense_P=dense_P, load=3.0)
        sparse = qpsolvers.Problem(
            spa.csc_matrix(problem.P),
            problem.q,
            A=spa.csc_matrix(problem.A),
            b=problem.b,
            lb=problem.lb,
            ub=problem.ub,
        )
        a, b = solve(problem), solve(sparse)
        assert a.found and b.found
        np.testing.assert_allclose(a.x, b.x, atol=1e-12, rtol=0)


def test_a_variable_at_its_upper_bound_with_zero_multiplier_is_listed_there():
    # The unconstrained minimiser sits exactly at ub: z = -0.0 there, which
    # the sign test z <= 0 had listed as an active *lower* bound (there is
    # no lb), so the active set could not be passed back.
    P = np.array([[2.0, 0.5], [0.5, 1.0]])
    problem = qpsolvers.Problem(P, -P @ np.ones(2), ub=np.ones(2))
    sol = solve(problem, initvals=np.ones(2))
    assert sol.found and sol.extras["active_set"].ub_indices == [0, 1]
    assert sol.extras["active_set"].lb_indices == []
    again = solve(problem, active_set=sol.extras["active_set"])
    assert again.found and np.allclose(again.x, 1.0)


def test_an_answer_whose_residuals_miss_in_the_original_variables_is_not_found(monkeypatch):
    # The last check (partition_._accurate): whatever a path accepted in its
    # own scaling, qpsolvers' residuals of the returned answer must be within
    # 1e-9 of their terms (or 1000 tol, or eps_abs absolutely).
    from qpsolvers_partition import partition_
    from qpsolvers_partition._active_set import Result
    from qpsolvers_partition._box import Partition

    problem = muscle_like()
    right = solve(problem)
    at_bounds = Partition(right.z_box < 0.0, right.z_box > 0.0)

    def answer(x):
        def fake(qp, options, seed, initvals, settings):
            return Result("optimal", x, right.y.copy(), 0, at_bounds), {}

        return fake

    wrong = right.x + np.array([1e-6, 0.0, 0.0])
    monkeypatch.setattr(partition_, "_solve", answer(wrong))
    refused = solve(problem)
    assert not refused.found and refused.extras["status"] == "inaccurate"
    assert refused.extras["kkt"]["primal_residual"] > 1e-7
    assert solve(problem, eps_abs=1e-5).found  # within the caller's absolute tolerance
    monkeypatch.setattr(partition_, "_solve", answer(right.x.copy()))
    assert solve(problem).found
