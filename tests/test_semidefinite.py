"""Positive semidefinite (singular) P: proximal point outer loop, exact answers."""

import numpy as np
import pytest
import qpsolvers
import scipy.sparse as spa
from hypothesis import given, settings
from hypothesis import strategies as st
from problems import (
    PEERS,
    banded_dense_rows_problem,
    kkt_rel,
    qpsolvers_kkt_rel,
    solve,
    without_interior_point,
)

PEER = "clarabel" if "clarabel" in qpsolvers.available_solvers else None
PEER_SETTINGS = dict(tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)


def psd_problem(seed: int, n: int, m: int, rank: int, dense: bool, infinite: float):
    """A feasible problem with a P of rank ``rank``; bounded when no bound is infinite."""
    rng = np.random.default_rng(seed)
    if dense:
        M = rng.standard_normal((n, rank))
        P = M @ M.T
    else:
        p = rng.uniform(0.1, 10.0, n)
        p[rng.choice(n, n - rank, replace=False)] = 0.0
        P = np.diag(p)
    q = rng.standard_normal(n)
    lb = rng.uniform(-2.0, 0.0, n)
    ub = lb + rng.uniform(0.1, 2.0, n)
    x = np.clip(rng.uniform(-1.0, 1.0, n), lb, ub)
    lb[rng.random(n) < infinite] = -np.inf
    ub[rng.random(n) < infinite] = np.inf
    A = rng.standard_normal((m, n))
    if m == 0:
        return qpsolvers.Problem(P, q, lb=lb, ub=ub)
    return qpsolvers.Problem(P, q, A=A, b=A @ x, lb=lb, ub=ub)


# Random bounded semidefinite problems, for _check_bounded_semidefinite.
BOUNDED_SEMIDEFINITE = dict(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 40),
    m=st.integers(0, 12),
    rank_fraction=st.sampled_from([0.0, 0.3, 0.7, 0.95]),
    dense=st.booleans(),
)


@given(**BOUNDED_SEMIDEFINITE)
def test_bounded_semidefinite_problems_are_solved_exactly(seed, n, m, rank_fraction, dense):
    _check_bounded_semidefinite(seed, n, m, rank_fraction, dense)


@settings(max_examples=60)
@given(**BOUNDED_SEMIDEFINITE)
def test_the_proximal_loop_and_augmented_lagrangian_alone(seed, n, m, rank_fraction, dense):
    # The interior point method solves nearly all of these first: without
    # it the iterations behind it must still solve them.
    with without_interior_point():
        _check_bounded_semidefinite(seed, n, m, rank_fraction, dense)


def _check_bounded_semidefinite(seed, n, m, rank_fraction, dense):
    m = min(m, n - 1)
    problem = psd_problem(seed, n, m, int(rank_fraction * n), dense, infinite=0.0)
    sol = solve(problem)
    assert sol.found, sol.extras
    assert kkt_rel(sol) <= 1e-9, sol.extras["kkt"]
    assert qpsolvers_kkt_rel(sol) <= 1e-9
    if PEER is not None:
        # x need not be unique: compare objectives.
        peer = qpsolvers.solve_problem(problem, solver=PEER, **PEER_SETTINGS)
        if peer.found:
            assert abs(sol.obj - peer.obj) <= 1e-7 * max(1.0, abs(peer.obj))


def test_semidefinite_with_infinite_bounds_and_a_unique_solution():
    # Curvature only on x0; x1 is pinned down by the equality.
    P = np.diag([2.0, 0.0])
    problem = qpsolvers.Problem(
        P, np.array([-2.0, 3.0]), A=np.array([[1.0, 1.0]]), b=np.array([1.0])
    )
    sol = solve(problem)
    assert sol.found
    # min x0^2 - 2 x0 + 3 (1 - x0): x0 = 2.5, x1 = -1.5.
    np.testing.assert_allclose(sol.x, [2.5, -1.5], atol=1e-14)
    assert qpsolvers_kkt_rel(sol) <= 1e-12


def test_linear_program():
    # min x0 + 2 x1 s.t. x0 + x1 = 1, x >= 0: the vertex (1, 0), y = -1.
    problem = qpsolvers.Problem(
        np.zeros((2, 2)),
        np.array([1.0, 2.0]),
        A=np.ones((1, 2)),
        b=np.array([1.0]),
        lb=np.zeros(2),
    )
    sol = solve(problem)
    assert sol.found
    np.testing.assert_allclose(sol.x, [1.0, 0.0], atol=1e-14)
    np.testing.assert_allclose(sol.y, [-1.0], atol=1e-14)
    np.testing.assert_allclose(sol.z_box, [0.0, -1.0], atol=1e-14)


@pytest.mark.parametrize(
    "P, q, kwargs",
    [
        (np.diag([1.0, 0.0]), [0.0, -1.0], {}),
        (np.diag([1.0, 0.0]), [1.0, -1.0], dict(lb=np.zeros(2))),
        (
            np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 2.0]]),
            [1.0, -1.0, 0.0],
            dict(A=np.array([[0.0, 0.0, 1.0]]), b=np.array([1.0])),
        ),
        (
            np.zeros((3, 3)),
            [-1.0, -1.0, 0.0],
            dict(A=np.array([[1.0, -1.0, 0.0]]), b=np.array([0.0]), lb=np.zeros(3)),
        ),
    ],
)
def test_unbounded_problem_is_dual_infeasible(P, q, kwargs):
    problem = qpsolvers.Problem(P, np.asarray(q), **kwargs)
    sol = solve(problem)
    assert not sol.found
    assert sol.x is None
    assert sol.extras["status"] == "dual_infeasible"
    assert sol.extras["proximal_iterations"] <= 10
    d = sol.extras["certificate"]
    assert np.abs(problem.P @ d).max() <= 1e-12
    assert problem.q @ d < 0.0
    if problem.A is not None:
        assert np.abs(problem.A @ d).max() <= 1e-12


def test_a_bound_stops_the_null_direction():
    problem = qpsolvers.Problem(
        np.diag([1.0, 0.0]), np.array([0.0, -1.0]), ub=np.array([5.0, 3.0])
    )
    sol = solve(problem)
    assert sol.found
    np.testing.assert_allclose(sol.x, [0.0, 3.0], atol=1e-14)
    np.testing.assert_allclose(sol.z_box, [0.0, 1.0], atol=1e-14)


def test_infeasible_semidefinite_problem():
    problem = qpsolvers.Problem(
        np.diag([1.0, 0.0]),
        np.zeros(2),
        A=np.ones((1, 2)),
        b=np.array([5.0]),
        lb=-np.ones(2),
        ub=np.ones(2),
    )
    sol = solve(problem)
    assert not sol.found
    assert sol.extras["status"] == "primal_infeasible"


def test_warm_start_from_the_solution():
    problem = psd_problem(3, 30, 5, 10, dense=False, infinite=0.0)
    cold = solve(problem)
    warm = solve(problem, initvals=cold.x)
    assert warm.found
    assert warm.extras["proximal_iterations"] <= cold.extras["proximal_iterations"]
    np.testing.assert_allclose(warm.obj, cold.obj, rtol=1e-12, atol=1e-12)


@pytest.mark.skipif("highs" not in qpsolvers.available_solvers, reason="needs HiGHS")
def test_linear_program_16x11_matches_highs():
    # Formerly a known stall (issue 5): with 11 rows and 16 variables most
    # partitions leave A_F rank deficient, and the dual iteration of the
    # subproblem grew its multipliers until rounding stopped it.
    problem = psd_problem(0, 16, 11, 0, False, infinite=0.0)
    sol = solve(problem)
    assert sol.found, sol.extras
    assert qpsolvers_kkt_rel(sol) <= 1e-12
    peer = qpsolvers.solve_problem(problem, solver="highs")
    assert peer.found
    np.testing.assert_allclose(sol.x, peer.x, atol=1e-9)
    assert abs(problem.q @ sol.x - problem.q @ peer.x) <= 1e-12 * max(1.0, abs(problem.q @ peer.x))


def test_a_negative_diagonal_entry_is_a_clear_error():
    # An entry of a diagonal P is data, not a rounded eigenvalue: no weakly
    # nonconvex treatment (test_weakly_convex) for it.
    P = np.diag([1.0, -1.3e-7, 1.0])
    with pytest.raises(ValueError, match="not positive semidefinite"):
        solve(qpsolvers.Problem(P, np.zeros(3)))


@pytest.mark.usefixtures("no_interior_point")
def test_a_stalled_proximal_loop_gets_the_augmented_lagrangian():
    # Sparse banded rows, three dense, a third of P zero (from a robustness
    # sweep): the proximal loop stalls after 30 outer steps, its residual
    # rising at rho's floor; the augmented Lagrangian, its last resort since
    # session 9, solves it exactly. (Until session 15 this was seed 31,
    # which the proximal loop now solves itself: it stalled while travelling.)
    problem = banded_dense_rows_problem(56)
    sol = solve(problem)
    assert sol.found and "alm" in sol.extras["safeguards"]
    assert qpsolvers_kkt_rel(sol) <= 1e-11
    peer = qpsolvers.solve_problem(problem, solver="clarabel", **PEERS["clarabel"])
    assert peer.found
    assert abs(sol.obj - peer.obj) <= 1e-8 * max(1.0, abs(peer.obj))


@pytest.mark.usefixtures("no_interior_point")
def test_a_budget_keeps_the_proximal_loop_alone():
    sol = solve(banded_dense_rows_problem(56), max_iter=150)
    assert "alm" not in sol.extras["safeguards"]


def test_a_row_of_small_terms_is_met_on_its_own_scale():
    """Rows of terms 1, 1e6 and 1e-5; P diagonal with two zero entries.

    Found by ``python -m comparisons fuzz`` (seed 1322, session 15). The
    proximal loop accepted a point (safeguard ``rounding_floor``) whose third
    row was off by 3% of its own terms, 2.8e-13 of the largest row's, as
    qpsolvers measures it: objective -34.6 against the true -30.73 of
    Clarabel, ProxSuite and DAQP. Each row is now also met on its own scale.
    """
    P = np.diag([0.6853415117881922, 0.0, 0.011718035650656322, 0.0])
    q = np.array([29.494161096664097, 9.46954910356071, -4.206610853948614, -1.3445597885120943])
    A = np.array(
        [
            [
                -2.7587276961845636e-01,
                -3.9830677951710863e-01,
                -8.374281710197824e-01,
                -6.5679431093500107e-01,
            ],
            [
                4.0601607318338397e05,
                7.443221289678388e04,
                8.3410936307566497e05,
                -2.4782560031115281e05,
            ],
            [
                1.7361281885472063e-06,
                7.8177571854376068e-06,
                2.1124856440942008e-06,
                -2.0120346930439385e-06,
            ],
        ]
    )
    b = np.array([3.1924416934015742e-01, 3.466856199604093e05, -4.6858496285219495e-06])
    lb = np.array(
        [-1.463386196056273, -1.048804130457839, -1.0485500726277073, -0.5702466340484664]
    )
    ub = np.array(
        [-0.13227862348952057, -0.7540499196716599, 0.7294773909946484, 0.09457718041648833]
    )
    problem = qpsolvers.Problem(P, q, A=A, b=b, lb=lb, ub=ub)
    sol = solve(problem)
    assert sol.found, sol.extras
    terms = np.abs(A) @ np.abs(sol.x) + np.abs(b)
    assert (np.abs(A @ sol.x - b) <= 1e-10 * terms).all()
    reference = qpsolvers.solve_problem(problem, solver="daqp", **PEERS["daqp"])
    assert reference.found
    assert sol.obj == pytest.approx(reference.obj, rel=1e-9)


@pytest.mark.parametrize(
    "P, rows",
    [
        (np.diag([1.0, 0.0]), {"A": np.array([[1.0, 2.0], [3.0, 4.0]]), "b": np.zeros(2)}),
        (
            np.diag([1.0, 2.0]),
            {"G": np.array([[1.0, 2.0], [3.0, -4.0], [-1.0, 1.0]]), "h": np.zeros(3)},
        ),
    ],
)
def test_a_solution_at_the_origin_meets_the_row_test(P, rows):
    """x* = 0 with b = 0 (or h = 0): the per-row test is at least 1 times tol in scale.

    Its first version scaled each row by |A_i|_1 |x|_inf, which tends to 0
    with x: rounding noise of 1e-23 in x left rows at 0.1 of that scale, and
    these stalled (a review, session 15: 258 of 300 problems with G x <= 0
    active at the origin).
    """
    problem = qpsolvers.Problem(P, np.array([0.3, 0.7]), lb=-np.ones(2), ub=np.ones(2), **rows)
    sol = solve(problem)
    assert sol.found, sol.extras
    np.testing.assert_allclose(sol.x, 0.0, atol=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_low_rank_P_beside_few_rows_takes_the_proximal_loop_first(seed):
    # rank(P) = 20 and m = 10 for n = 300: the working form has 30 rows, and
    # the augmented Lagrangian, first before, took 263-376 Newton steps
    # (0.5-0.9 s against 0.02 s).
    rng = np.random.default_rng(seed)
    n, m = 300, 10
    F = rng.standard_normal((n, 20))
    A = rng.standard_normal((m, n))
    x = rng.uniform(0.0, 1.0, n)
    problem = qpsolvers.Problem(
        F @ F.T, rng.standard_normal(n), A=A, b=A @ x, lb=np.zeros(n), ub=np.ones(n)
    )
    sol = solve(problem)
    assert sol.found, sol.extras
    assert "alm" not in sol.extras["safeguards"]
    assert qpsolvers_kkt_rel(sol) <= 1e-9
    if PEER is not None:
        peer = qpsolvers.solve_problem(problem, solver=PEER, **PEER_SETTINGS)
        assert peer.found
        assert abs(sol.obj - peer.obj) <= 1e-7 * max(1.0, abs(peer.obj))


def _partition_kkt_residual(qp, part, solved) -> float:
    x, y = solved
    P = spa.diags(qp.diag) if qp.diag is not None else qp.P
    gradient = P @ x + qp.q + qp.A.T @ y
    size = max(1.0, *(float(np.abs(v).max()) for v in (P @ x, qp.q, qp.A.T @ y)))
    stationarity = float(np.abs(gradient[part.free]).max(initial=0.0)) / size
    rows = float(np.abs(qp.A @ x - qp.b).max(initial=0.0)) / max(1.0, np.abs(qp.b).max())
    return max(stationarity, rows)


@settings(max_examples=150)
@given(seed=st.integers(0, 2**32 - 1), sparse=st.booleans())
def test_free_slacks_leave_the_polish_as_good(seed, sparse):
    # Free variables without curvature alone in a row are eliminated with
    # their rows (``_polish._free_slacks``): whenever the whole system has a
    # solution on the partition, the reduced one gives one as exact.
    from unittest import mock

    from qpsolvers_partition import _polish
    from qpsolvers_partition._box import Partition
    from qpsolvers_partition._validation import normalize

    rng = np.random.default_rng(seed)
    n, m = int(rng.integers(2, 12)), int(rng.integers(1, 8))
    A = rng.standard_normal((m, n)) * (rng.random((m, n)) < 0.5)
    d = np.where(rng.random(n) < 0.5, 0.0, rng.uniform(0.1, 5, n))
    x0 = rng.uniform(-1, 1, n)
    lb, ub = x0 - rng.uniform(0, 1, n), x0 + rng.uniform(0, 1, n)
    P = spa.diags(d, format="csc") if sparse else np.diag(d)
    A_in = spa.csr_matrix(A) if sparse else A
    qp = normalize(P, rng.standard_normal(n), None, None, A_in, A @ x0, lb, ub)
    lower = (rng.random(n) < 0.3) & (rng.random(n) < 0.5)
    upper = (rng.random(n) < 0.3) & ~lower
    part = Partition(lower, upper)
    if _polish._free_slacks(qp, part.free) is None:
        return
    x, y = np.clip(x0, qp.lb, qp.ub), rng.standard_normal(qp.m)
    reduced = _polish.solve_on_partition(qp, x, part, y)
    with mock.patch.object(_polish, "_free_slacks", lambda qp, free: None):
        whole = _polish.solve_on_partition(qp, x, part, y)
    if whole is not None and _partition_kkt_residual(qp, part, whole) <= 1e-12:
        assert reduced is not None
    if reduced is not None and whole is not None:
        exact = _partition_kkt_residual(qp, part, whole)
        # Compared where the whole system's answer solves it: seed 80406427
        # (the stress profile, session 19) has none, both residuals O(1)
        # beside |y| = 1e18, and nothing to be as good as.
        if exact <= 1e-9:
            assert _partition_kkt_residual(qp, part, reduced) <= max(1e-12, 10 * exact)


def test_a_stored_zero_is_not_a_free_slack():
    # A CSR A may store zeros: a column whose only stored entry is 0 has no
    # row to eliminate (y_r = -q_j / 0 gave inf and NaN).
    import dataclasses

    from qpsolvers_partition import _polish
    from qpsolvers_partition._box import Partition
    from qpsolvers_partition._validation import normalize

    A = spa.csr_matrix((np.array([1.0, 0.0]), np.array([0, 1]), np.array([0, 2])), shape=(1, 2))
    qp = normalize(np.diag([1.0, 0.0]), np.array([1.0, 0.0]), None, None, A, np.array([2.0]),
                   np.array([-10.0, -1.0]), np.array([10.0, 1.0]))  # fmt: skip
    qp = dataclasses.replace(qp, A=A)  # small problems are densified: keep it CSR
    part = Partition(np.zeros(2, dtype=bool), np.zeros(2, dtype=bool))
    assert _polish._free_slacks(qp, part.free) is None
    x, y = _polish.solve_on_partition(qp, np.zeros(2), part, np.zeros(1))
    np.testing.assert_allclose(x, [2.0, 0.0])
    np.testing.assert_allclose(y, [-3.0])
