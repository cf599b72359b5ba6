"""Inequalities G x <= h: slack variables, exact duals z >= 0, against peers."""

from unittest import mock

import numpy as np
import pytest
import qpsolvers
import scipy.sparse as spa
from hypothesis import given, settings
from hypothesis import strategies as st
from problems import definite_P, kkt_rel, qpsolvers_kkt_rel, solve, without_interior_point

from qpsolvers_partition import partition_
from qpsolvers_partition._validation import normalize

REFERENCE = "daqp" if "daqp" in qpsolvers.available_solvers else None


def inequality_problem(
    seed: int, n: int, m: int, p: int, dense_P: bool, bounds: bool, sparse=False
):
    """A feasible strictly convex QP with p inequalities, some active."""
    rng = np.random.default_rng(seed)
    P = definite_P(rng, n, dense_P)
    q = 10.0 * rng.standard_normal(n)
    x = rng.uniform(-1.0, 1.0, n)
    G = rng.standard_normal((p, n))
    h = G @ x + rng.uniform(0.0, 1.0, p)
    A = rng.standard_normal((m, n))
    lb = x - rng.uniform(0.0, 2.0, n) if bounds else None
    ub = x + rng.uniform(0.0, 2.0, n) if bounds else None
    convert = spa.csc_matrix if sparse else np.asarray
    return qpsolvers.Problem(
        P if dense_P else convert(P),
        q,
        G=convert(G),
        h=h,
        A=convert(A) if m else None,
        b=A @ x if m else None,
        lb=lb,
        ub=ub,
    )


def check_solution(problem, sol):
    assert sol.found, sol.extras
    assert kkt_rel(sol) <= 1e-9, sol.extras["kkt"]
    assert sol.z.shape == (problem.G.shape[0],)
    assert (sol.z >= 0.0).all()
    slack = problem.h - problem.G @ sol.x
    assert slack.min() >= -1e-9 * max(1.0, np.abs(problem.h).max())
    # Complementarity: an inactive row has z = 0.
    assert np.abs(sol.z * slack).max() <= 1e-9 * max(1.0, np.abs(sol.z).max())


# Random problems with G x <= h, for _check_against_daqp.
INEQUALITY_PROBLEMS = dict(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 30),
    m=st.integers(0, 8),
    p=st.integers(1, 40),
    dense_P=st.booleans(),
    bounds=st.booleans(),
)


@given(**INEQUALITY_PROBLEMS)
def test_random_inequality_problems_agree_with_daqp(seed, n, m, p, dense_P, bounds):
    _check_against_daqp(seed, n, m, p, dense_P, bounds)


@pytest.mark.parametrize("interior_point", [True, False])
@settings(max_examples=60)
@given(**INEQUALITY_PROBLEMS)
def test_the_paths_behind_the_dual_active_set(interior_point, seed, n, m, p, dense_P, bounds):
    # The dual active set solves most of these first: without it, the
    # interior point method on the lifted problem, and without both the
    # slack path's proximal loop, must solve them too.
    with mock.patch.object(partition_, "solve_dual_active_set", lambda qp, tol: None):
        if interior_point:
            _check_against_daqp(seed, n, m, p, dense_P, bounds)
        else:
            with without_interior_point():
                _check_against_daqp(seed, n, m, p, dense_P, bounds)


def _check_against_daqp(seed, n, m, p, dense_P, bounds):
    problem = inequality_problem(seed, n, min(m, n - 1), p, dense_P, bounds)
    sol = solve(problem)
    check_solution(problem, sol)
    if REFERENCE is not None:
        ref = qpsolvers.solve_problem(problem, solver=REFERENCE, primal_tol=1e-12, dual_tol=1e-12)
        assert ref.found
        scale = max(1.0, np.abs(ref.x).max())
        assert np.abs(sol.x - ref.x).max() <= 1e-8 * scale
        assert np.abs(sol.z - ref.z).max() <= 1e-6 * max(1.0, np.abs(ref.z).max())


def test_sparse_inequalities_match_dense():
    dense = inequality_problem(5, 40, 5, 60, dense_P=False, bounds=True)
    sparse = inequality_problem(5, 40, 5, 60, dense_P=False, bounds=True, sparse=True)
    a, b = solve(dense), solve(sparse)
    check_solution(dense, a)
    check_solution(sparse, b)
    np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-10)
    np.testing.assert_allclose(a.z, b.z, rtol=0, atol=1e-9)


def test_rows_with_infinite_h_are_ignored():
    problem = qpsolvers.Problem(
        np.eye(2), -np.ones(2), G=np.array([[1.0, 1.0], [1.0, 0.0]]), h=np.array([1.0, np.inf])
    )
    sol = solve(problem)
    assert sol.found
    np.testing.assert_allclose(sol.x, [0.5, 0.5], atol=1e-14)
    np.testing.assert_allclose(sol.z, [0.5, 0.0], atol=1e-14)


def test_active_set_reports_and_seeds_inequality_rows():
    problem = inequality_problem(11, 20, 3, 25, dense_P=False, bounds=True)
    cold = solve(problem)
    check_solution(problem, cold)
    rows = cold.extras["active_set"].G_indices
    assert rows == np.flatnonzero(problem.h - problem.G @ cold.x <= 1e-9).tolist()
    warm = solve(problem, active_set=cold.extras["active_set"])
    assert warm.found
    assert warm.extras["iterations"] <= cold.extras["iterations"]
    np.testing.assert_allclose(warm.x, cold.x, atol=1e-12)
    again = solve(problem, initvals=cold.x)
    np.testing.assert_allclose(again.x, cold.x, atol=1e-12)


def test_infeasible_inequalities():
    # x0 + x1 <= -1 and -x0 - x1 <= -1 (i.e. x0 + x1 >= 1).
    G = np.array([[1.0, 1.0], [-1.0, -1.0]])
    problem = qpsolvers.Problem(np.eye(2), np.zeros(2), G=G, h=-np.ones(2))
    sol = solve(problem)
    assert not sol.found
    assert sol.extras["status"] == "primal_infeasible"


def test_contradictory_rows_among_others_are_certified():
    # x0 <= 1 and x0 >= 2 among two other rows (the review's example): the
    # certificate (0, 0, 1, 1) was in hand from the first proximal steps,
    # but its rows 0 and 1 carried multipliers of 1e-25, which on a slack
    # bounded on one side make the margin -inf: max_iter after 5,035 dual
    # steps. Entries at rounding level of the largest are zeros now.
    G = np.array([[-2.0, -1.0], [0.0, -1.0], [1.0, 0.0], [-1.0, 0.0]])
    h = np.array([-2.0, 0.0, 1.0, -2.0])
    sol = solve(qpsolvers.Problem(np.eye(2), np.zeros(2), G=G, h=h))
    assert sol.extras["status"] == "primal_infeasible" and sol.extras["iterations"] < 50
    w = sol.extras["certificate"]  # rows of the slack form G x + s = h, s >= 0
    assert np.all(w >= 0.0) and np.abs(G.T @ w).max() <= 1e-12 * np.abs(w).max() and w @ h < 0


def test_shapes_without_other_constraints():
    problem = qpsolvers.Problem(np.eye(3), -np.ones(3), G=np.ones((1, 3)), h=np.ones(1))
    sol = solve(problem)
    assert sol.y.shape == (0,)
    assert sol.z_box.shape == (0,)
    assert sol.z.shape == (1,)


def test_sparse_non_diagonal_P_with_inequalities():
    """Below the dense size a sparse P is lifted dense, with the same answer."""
    for seed in range(3):
        dense = inequality_problem(seed, 30, 5, 8, dense_P=True, bounds=True)
        d = dense
        sparse = qpsolvers.Problem(spa.csc_matrix(d.P), d.q, d.G, d.h, d.A, d.b, d.lb, d.ub)
        expected, got = solve(dense), solve(sparse)
        check_solution(sparse, got)
        np.testing.assert_allclose(got.x, expected.x, rtol=0, atol=1e-10)


def test_large_sparse_P_with_inequalities_is_lifted_sparse():
    """Above the dense size, the lifted P (zero on the slacks) stays sparse."""
    n, p = 450, 30
    B = spa.random(n, n, density=0.005, random_state=1, format="csc")
    P = spa.csc_matrix(B @ B.T + 0.1 * spa.eye(n))
    d = inequality_problem(0, n, 5, p, dense_P=False, bounds=True)
    sparse = qpsolvers.Problem(P, d.q, d.G, d.h, d.A, d.b, d.lb, d.ub)
    dense = qpsolvers.Problem(P.toarray(), d.q, d.G, d.h, d.A, d.b, d.lb, d.ub)
    assert spa.issparse(normalize(*sparse.unpack()).P)
    expected, got = solve(dense), solve(sparse)
    check_solution(sparse, got)
    np.testing.assert_allclose(got.x, expected.x, rtol=0, atol=1e-9)
    assert qpsolvers_kkt_rel(got) <= 1e-9


def test_equality_rows_that_fix_x_beside_inequalities():
    """A x = b fixes x (A square); two inactive inequalities; curvatures 1.6e-2 and 1.9e3.

    Found by a fuzz (session 15). The proximal loop stalled at rho's floor
    while y still travelled 30% a step towards the point that frees x_1 from
    its bound, and the polish nearest the far iterate then stopped at a
    duality gap of 1.4e-8 (y is 1.6e4); the augmented system's LU is exact.
    """
    A = np.array(
        [[1.0590461889358196, 0.2219554767986453], [0.5283668781631711, 0.18560204878684083]]
    )
    b = np.array([-0.289449341832481, -0.0957259126272956])
    G = np.array(
        [[-0.08090759217419531, 0.2807326673697506], [0.9257855642764846, -1.1422009072964072]]
    )
    h = np.array([0.46234396128522487, -0.5873661803123577])
    P = np.diag([1.6395473439822665e-02, 1.9223446741652906e03])
    q = np.array([67.87265650726073, -3.783651535118082])
    lb = np.array([-0.8455037930030005, 0.26052906448118485])
    ub = np.array([1.2193272044637895, 1.129650914614409])
    for P_ in (P, spa.csc_matrix(P)):
        sol = solve(qpsolvers.Problem(P_, q, G, h, A, b, lb, ub))
        assert sol.found, sol.extras
        np.testing.assert_allclose(sol.x, np.linalg.solve(A, b), rtol=0, atol=1e-12)
        assert qpsolvers_kkt_rel(sol) <= 1e-12
        assert (sol.z == 0.0).all()


@pytest.mark.parametrize("seed", range(4))
def test_the_polish_without_free_slacks_is_the_polish_with_them(monkeypatch, seed):
    # Eliminating a free slack and its row (y_r = -q_j / a_j) leaves the
    # solution on the partition unchanged.
    from qpsolvers_partition import _polish
    from qpsolvers_partition._box import Partition

    rng = np.random.default_rng(seed)
    n, p = 20, 40
    G = rng.standard_normal((p, n))
    h = G @ rng.uniform(-1, 1, n) + rng.uniform(0, 1, p)
    P = np.diag(rng.uniform(0.5, 2.0, n))
    problem = qpsolvers.Problem(
        P, 5 * rng.standard_normal(n), G=G, h=h, A=np.ones((1, n)), b=np.array([0.5])
    )
    sol = solve(problem)
    assert sol.found
    qp = normalize(*problem.unpack())
    slack = G @ sol.x - h
    x = np.concatenate([sol.x, -slack])
    y = np.concatenate([sol.y, sol.z])
    active = np.concatenate([np.zeros(n, dtype=bool), sol.z > 0])
    part = Partition(active, np.zeros(n + p, dtype=bool))
    assert _polish._free_slacks(qp, part.free) is not None
    x1, y1 = _polish.solve_on_partition(qp, x, part, y)
    monkeypatch.setattr(_polish, "_free_slacks", lambda qp, free: None)
    x2, y2 = _polish.solve_on_partition(qp, x, part, y)
    np.testing.assert_allclose(x1, x2, rtol=0, atol=1e-10)
    np.testing.assert_allclose(y1, y2, rtol=0, atol=1e-10)
    np.testing.assert_allclose(x1[:n], sol.x, rtol=0, atol=1e-9)


def _rows_apart_lp():
    # A review's LP: rows of G of norms 6e-7 and 8e7. With unit slack
    # weights the slack of the large row stayed fixed with a multiplier of
    # -6e-10 (within every sign test's rounding), which x's stationarity
    # weighs 8e7 times: an answer returned optimal with qpsolvers' dual
    # residual 0.46, by the interior point method and by the other paths.
    q = np.array([-1.8561872258680856, -0.5653651991031247])
    G = np.array(
        [
            [5.9232117775918418e-07, 3.0156561965622681e-08],
            [4.1419426245105758e07, -7.9903344775661424e07],
        ]
    )
    h = np.array([2.3691678963636734e-07, -6.2358580310420997e07])
    lb = np.array([-np.inf, 0.17782591214723664])
    ub = np.array([np.inf, 1.5921773644751775])
    return qpsolvers.Problem(np.zeros((2, 2)), q, G=G, h=h, lb=lb, ub=ub)


def _is_the_minimiser(solution, problem) -> bool:
    norms = np.abs(problem.G).max(axis=1)
    normalised = qpsolvers.Problem(
        problem.P, problem.q, G=problem.G / norms[:, None], h=problem.h / norms,
        lb=problem.lb, ub=problem.ub,
    )  # fmt: skip
    reference = solve(normalised)
    q, h = problem.q, problem.h
    # Terms of about 2 (|q|, |G'z|): qpsolvers' absolute residuals.
    return (
        reference.found
        and solution.dual_residual() <= 1e-12
        and solution.duality_gap() <= 1e-12
        and solution.primal_residual() <= 1e-12 * np.abs(h).max()
        and (solution.z >= 0.0).all()
        and abs(q @ solution.x - q @ reference.x) <= 1e-12 * abs(q @ reference.x)
    )


def test_rows_of_G_on_scales_far_apart_give_the_minimiser():
    problem = _rows_apart_lp()
    solution = solve(problem)
    assert solution.found and _is_the_minimiser(solution, problem)


@pytest.mark.parametrize("weighed", [True, False])
def test_no_path_returns_a_wrong_answer_for_rows_far_apart(weighed, monkeypatch):
    # Without the interior point method, with the slacks weighed or not (as
    # before the weights), the answer is the minimiser or not found: the
    # check of qpsolvers' residuals in the original variables refuses the
    # rest (status "inaccurate").
    from qpsolvers_partition import _validation

    if not weighed:
        monkeypatch.setattr(_validation, "slack_weights", lambda norms, h: np.ones(norms.size))
    problem = _rows_apart_lp()
    with without_interior_point():
        solution = solve(problem)
    assert (solution.found and _is_the_minimiser(solution, problem)) or (
        not solution.found and solution.extras["status"] in ("inaccurate", "stalled", "max_iter")
    )
    if not weighed:
        assert solution.extras["status"] == "inaccurate"


def test_slack_weights_are_powers_of_2_near_the_rows_norms():
    from qpsolvers_partition._inequalities import row_norms, slack_weights

    G = np.array([[3.0, -5.0], [0.0, 0.0], [1e-310, 0.0], [1e-200, 1e-201], [8e7, 1.0]])
    h = np.array([1.0, 1.0, 1.0, 1e250, -6e7])
    weights = slack_weights(row_norms(G), h)
    assert np.array_equal(np.frexp(weights)[0], np.full(5, 0.5))  # powers of 2: exact
    assert weights[1] == 1.0  # a zero row
    assert weights[3] == 1.0  # h / w would leave the float range
    norms = np.abs(G).max(axis=1) / weights
    for i in (0, 4):
        assert 0.5 <= norms[i] < 1.0
    assert np.array_equal(slack_weights(row_norms(spa.csr_matrix(G)), h), weights)


def test_a_zero_row_of_G_with_h_below_zero_is_infeasible_at_once():
    # A review's problem took 2.7-9 s to report it through the iterations.
    rng = np.random.default_rng(11)
    n, p = 60, 40
    G = rng.standard_normal((p, n))
    G[7] = 0.0
    h = np.abs(rng.standard_normal(p))
    h[7] = -0.18
    A = rng.standard_normal((5, n))
    problem = qpsolvers.Problem(np.eye(n), np.ones(n), G=G, h=h, A=A, b=A @ np.zeros(n))
    solution = solve(problem)
    assert not solution.found and solution.extras["status"] == "primal_infeasible"
    assert solution.extras["safeguards"] == ["zero_row"]
    w = solution.extras["certificate"]
    assert w.shape == (5 + p,) and w[5 + 7] == 1.0 and np.abs(w).sum() == 1.0
    # Within the rows' tolerance the row is met: the problem is solved.
    h[7] = -1e-12
    assert solve(qpsolvers.Problem(np.eye(n), np.ones(n), G=G, h=h)).found
    # Beyond it, with eps_abs covering it, the iterations decide (they find
    # it infeasible too: eps_abs widens the equality rows, not s >= 0).
    h[7] = -1e-9
    widened = solve(qpsolvers.Problem(np.eye(n), np.ones(n), G=G, h=h), eps_abs=1e-8)
    assert widened.extras["safeguards"] != ["zero_row"]


def test_a_problem_with_G_that_the_weighed_slacks_do_not_solve_is_solved_with_unit_weights(
    monkeypatch,
):
    # The second opinion of solve_with_curvature: stalled (or max_iter, or
    # inaccurate) with the weights, then solved with unit weights. Here the
    # weighed attempt is made to stall; a budget (max_iter below 200) skips it.
    from qpsolvers_partition._active_set import Result

    original = partition_._solve

    def stalls_when_weighed(qp, options, seed, initvals, settings):
        if (qp.ineq.weights != 1.0).any():
            return Result("stalled", None, None, 0, None), {}
        return original(qp, options, seed, initvals, settings)

    monkeypatch.setattr(partition_, "_solve", stalls_when_weighed)
    G = np.array([[1.0, 1.0], [8.0, -3.0]])  # max-norms 1 and 8: weights 2 and 16
    problem = qpsolvers.Problem(np.eye(2), -np.ones(2), G=G, h=np.array([1.0, 4.0]))
    solution = solve(problem)
    assert solution.found and "unit_slack_weights" in solution.extras["safeguards"]
    assert np.allclose(solution.x, [0.5, 0.5])
    assert solve(problem, max_iter=50).extras["status"] == "stalled"
