"""The interior point method as a partition finder (``_interior``, ``_interior_system``)."""

import numpy as np
import pytest
import qpsolvers
import scipy.sparse as spa
import scipy.sparse.linalg as spla
from hypothesis import given, settings
from hypothesis import strategies as st
from problems import PEERS, definite_P, qpsolvers_kkt_rel, solve, staircase_rows
from test_dual_active_set import dense_problem
from test_known_failures import wide_curvature_problem
from test_semidefinite import psd_problem

from comparisons.corpora import maros
from qpsolvers_partition import _interior
from qpsolvers_partition._active_set import Settings
from qpsolvers_partition._alm_system import NewtonSystem
from qpsolvers_partition._box import Partition
from qpsolvers_partition._interior import solve_interior
from qpsolvers_partition._interior_system import (
    DenseNewton,
    SchurNewton,
    SlackSchurNewton,
    SparseSchurNewton,
    newton_system,
)
from qpsolvers_partition._polish import refine_on_partition, solve_on_partition
from qpsolvers_partition._validation import normalize

PEER = "clarabel" if "clarabel" in qpsolvers.available_solvers else None


def _objective(problem, x):
    return 0.5 * x @ (problem.P @ x) + problem.q @ x


def _assert_matches_peer(problem, sol, rel=1e-8):
    if PEER is None:
        return
    peer = qpsolvers.solve_problem(problem, solver=PEER, **PEERS[PEER])
    assert peer.found
    reference = _objective(problem, peer.x)
    assert abs(_objective(problem, sol.x) - reference) <= rel * max(1.0, abs(reference))


# Maros-Meszaros problems the augmented Lagrangian took hundreds of Newton
# steps on (GOULDQP2: 640, one or two bounds a step), or a crossover after
# (QSCSD8), or a dense Schur complement a step (STCQP2, sparse definite P):
# 21, 11 and 5 interior point iterations, each new partition polished.
@pytest.mark.parametrize("name", ["GOULDQP2", "QSCSD8", "QGROW15", "STCQP2"])
def test_maros_problems_solved_by_the_interior_point_method(name):
    (bench,) = maros.load(max_n=100_000, names={name})
    sol = solve(bench.problem)
    assert sol.found and sol.extras["safeguards"] == ["interior_point", "exact_polish"]
    assert sol.extras["iterations"] <= 30
    # qpbenchmark's high accuracy (absolute) and the solver's own (relative).
    assert max(sol.primal_residual(), sol.dual_residual(), sol.duality_gap()) <= 1e-9
    kkt = sol.extras["kkt"]
    assert max(kkt["primal_residual_rel"], kkt["dual_residual_rel"]) <= 1e-12


@pytest.mark.parametrize("seed", [9, 32])
def test_wide_curvature_problem_solved_after_the_dual_iteration(seed):
    # cond(P) = 1e16: the dual iteration fails and so does the augmented
    # Lagrangian (known failures until sessions 17 and 21); the interior
    # point method, the last resort's first attempt, finds the partition.
    # Seed 32's polish is found only by refinement on the method's own
    # factorisation (``_polish.refine_on_partition``): the partition's
    # fresh LU refines to no solution there.
    problem = wide_curvature_problem(seed)
    sol = solve(problem)
    assert sol.found and "interior_point" in sol.extras["safeguards"]
    assert qpsolvers_kkt_rel(sol) <= 1e-9
    if "daqp" in qpsolvers.available_solvers:
        peer = qpsolvers.solve_problem(problem, solver="daqp", **PEERS["daqp"])
        assert peer.found
        assert np.abs(sol.x - peer.x).max() <= 1e-9 * max(1.0, np.abs(peer.x).max())


def ill_scaled_sparse_problem(seed: int, n: int = 60, m: int = 20) -> qpsolvers.Problem:
    """A sparse non-diagonal definite P scaled by 10^U(-2, 2) on both sides, sparse rows, a box."""
    rng = np.random.default_rng(seed)
    B = spa.random(n, n, 3.0 / n, random_state=seed, data_rvs=rng.standard_normal)
    d = spa.diags(10.0 ** rng.uniform(-2, 2, n))
    P = spa.csc_matrix(d @ (B.T @ B + spa.diags(10.0 ** rng.uniform(-3, 0, n))) @ d)
    normal = rng.standard_normal
    A = spa.csc_matrix(spa.random(m, n, 4.0 / n, random_state=seed + 1, data_rvs=normal))
    x0 = rng.uniform(-1, 1, n)
    lb, ub = x0 - rng.uniform(0, 1, n), x0 + rng.uniform(0, 1, n)
    q = rng.standard_normal(n) * 10.0 ** rng.uniform(-1, 2)
    return qpsolvers.Problem(P, q, A=A, b=A @ x0, lb=lb, ub=ub)


@pytest.mark.parametrize("seed", range(3))
def test_a_crawling_dual_iteration_hands_over_to_the_interior_point_method(seed, monkeypatch):
    """An ill-scaled non-diagonal P: the dual steps (each an inner box QP) crawl.

    Found by a review: a sparse P with condition 4e10 (n = 1293, 306 rows)
    took 3879 dual steps and 543 s; after CRAWL_STEPS steps without halving
    the residual the last resort's interior point method finishes (4.3 s).
    """
    from qpsolvers_partition import _active_set

    problem = ill_scaled_sparse_problem(seed)
    sol = solve(problem)
    assert sol.found and "interior_point" in sol.extras["safeguards"]
    assert qpsolvers_kkt_rel(sol) <= 1e-9
    _assert_matches_peer(problem, sol)
    guard = _active_set.CRAWL_STEPS
    monkeypatch.setattr(_active_set, "CRAWL_STEPS", 10**9)
    crawled = solve(problem)
    assert crawled.found and "interior_point" not in crawled.extras["safeguards"]
    assert crawled.extras["iterations"] >= 3 * guard  # 74-123 steps
    assert abs(crawled.obj - sol.obj) <= 1e-9 * max(1.0, abs(sol.obj))


@pytest.mark.parametrize("compiled", [False, True])
def test_degenerate_vertex_with_dependent_rows_solves(compiled, monkeypatch):
    # Found by the stress profile in session 16 (a strict xfail until 17):
    # rows of rank 4 leave two degrees of freedom and the optimum has three
    # active inequalities beside them, multipliers up to 5e3. The numpy dual
    # active set leaves it to the slack path, whose dual iteration stalls;
    # the interior point method's partition polishes to rounding. The
    # compiled dual active set's rounding finds an answer within tol itself.
    from qpsolvers_partition import _dual_active_set

    if not compiled:
        monkeypatch.setattr(_dual_active_set, "_dual_kernel", None)
    elif _dual_active_set._dual_kernel is None:
        pytest.skip("the compiled kernel is not built")
    problem = dense_problem(22904, 6, 5, 6, dependent=True, bounds=True)
    sol = solve(problem)
    assert sol.found
    assert compiled or "interior_point" in sol.extras["safeguards"]
    assert qpsolvers_kkt_rel(sol) <= 1e-12
    _assert_matches_peer(problem, sol)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(2, 40),
    m=st.integers(0, 12),
    rank_fraction=st.sampled_from([0.0, 0.3, 0.7]),
    dense=st.booleans(),
    infinite=st.sampled_from([0.0, 0.2]),
)
def test_its_answers_are_exact_and_it_finds_most(seed, n, m, rank_fraction, dense, infinite):
    # Called directly: None hands the problem on; an answer must be exact.
    problem = psd_problem(seed, n, min(m, n - 1), int(rank_fraction * n), dense, infinite)
    qp = normalize(*problem.unpack())
    found = solve_interior(qp, Settings())
    sol = solve(problem)
    if found is not None and found.status != "optimal":  # its certificate
        assert not sol.found and sol.extras["status"] == found.status
    elif found is not None:
        assert found.residual <= 1e-12
        assert sol.found and "interior_point" in sol.extras["safeguards"]
    if sol.found:
        assert qpsolvers_kkt_rel(sol) <= 1e-9
        _assert_matches_peer(problem, sol, rel=1e-7)


def test_it_finds_most_bounded_semidefinite_problems():
    found = 0
    for seed in range(60):
        problem = psd_problem(seed, 30, 8, 10, dense=seed % 2 == 0, infinite=0.0)
        found += solve_interior(normalize(*problem.unpack()), Settings()) is not None
    assert found >= 57  # measured: 60


@pytest.mark.parametrize("dense", [False, True])
def test_an_infeasible_problem_gets_its_certificate(dense):
    # x0 + x1 = 3 with both in [0, 1] and P singular: the interior point
    # method stalls, and its multipliers' direction is a Farkas vector.
    P = np.diag([1.0, 0.0, 0.0])
    A = np.array([[1.0, 1.0, 0.0]])
    if not dense:
        P, A = spa.csc_matrix(P), spa.csc_matrix(A)
    problem = qpsolvers.Problem(
        P, np.ones(3), A=A, b=np.array([3.0]), lb=np.zeros(3), ub=np.ones(3)
    )
    result = solve_interior(normalize(*problem.unpack()), Settings())
    assert result is not None and result.status == "primal_infeasible"
    sol = solve(problem)
    assert not sol.found and sol.extras["status"] == "primal_infeasible"
    _assert_farkas(problem, sol.extras["certificate"])


def _assert_farkas(problem, w):
    """min over the box of w'Ax > w'b (the lifted problem's, without G)."""
    v = problem.A.T @ w
    lowest = np.where(v > 0, problem.lb * v, np.where(v < 0, problem.ub * v, 0.0)).sum()
    assert np.isfinite(lowest) and lowest > w @ problem.b


def test_many_infeasible_sparse_inequalities_are_proved_by_the_interior_point_method():
    # G x <= h and -G x <= -h - 1 (2000 sparse rows each, x free): the
    # stalled iteration's y, projected onto G'w = 0, proves it. The proximal
    # loop took 122 s (session 18, before).
    rng = np.random.default_rng(3)
    G = spa.csc_matrix(spa.random(400, 200, density=0.05, random_state=3))
    h = G @ rng.uniform(-1, 1, 200)
    problem = qpsolvers.Problem(
        spa.diags(rng.uniform(0.1, 10, 200), format="csc"), rng.standard_normal(200),
        G=spa.csc_matrix(spa.vstack([G, -G])), h=np.concatenate([h, -h - 1.0]),
    )  # fmt: skip
    sol = solve(problem)
    assert not sol.found and sol.extras["status"] == "primal_infeasible"
    assert sol.extras["safeguards"] == ["interior_point"]
    w = sol.extras["certificate"]  # rows of the lifted G x + s = h, s >= 0
    G2 = problem.G
    assert w.min() >= 0.0
    assert np.abs(G2.T @ w).max() <= 1e-12 * (abs(G2).T @ np.abs(w)).max()
    assert w @ problem.h < 0.0


def test_an_unbounded_problem_gets_its_ray():
    # x1 free with cost -1 and no curvature: x grows along e_1.
    problem = qpsolvers.Problem(
        np.diag([1.0, 0.0]), np.array([0.0, -1.0]), A=np.array([[1.0, 0.0]]), b=np.array([1.0])
    )
    result = solve_interior(normalize(*problem.unpack()), Settings())
    assert result is not None and result.status == "dual_infeasible"
    sol = solve(problem)
    assert not sol.found and sol.extras["status"] == "dual_infeasible"
    np.testing.assert_allclose(sol.extras["certificate"], [0.0, 1.0], atol=1e-12)


def test_a_warm_start_on_the_right_partition_skips_it():
    problem = psd_problem(3, 30, 8, 10, dense=True, infinite=0.0)
    cold = solve(problem)
    assert cold.found
    warm = solve(problem, initvals=cold.x)
    assert warm.found and "interior_point" not in warm.extras["safeguards"]
    assert warm.extras["iterations"] == 0
    np.testing.assert_allclose(warm.x, cold.x, rtol=0, atol=1e-10)


def _random_K(seed: int, n: int, m: int, sparse: bool):
    rng = np.random.default_rng(seed)
    p = np.where(rng.random(n) < 0.3, 0.0, rng.uniform(0.1, 10.0, n))
    A = rng.standard_normal((m, n)) * (rng.random((m, n)) < 0.3)
    w, c = rng.uniform(0.1, 100.0, n), rng.uniform(1e-3, 1.0, m)
    A = spa.csc_matrix(A) if sparse else A
    K = spa.bmat([[spa.diags(p + w), spa.csc_matrix(A).T], [A, spa.diags(-c)]], format="csc")
    return p, A, w, c, K, rng.standard_normal(n + m)


@pytest.mark.parametrize("sparse", [False, True])
@pytest.mark.parametrize("seed", range(3))
def test_schur_newton_solves_the_system_it_is_given(seed, sparse):
    p, A, w, c, K, rhs = _random_K(seed, 50, 12, sparse)
    system = SchurNewton(p, A)
    assert system.factor(np.concatenate([w, -c]))
    expected = spla.spsolve(K, rhs)
    assert np.abs(system.solve(rhs) - expected).max() <= 1e-10 * np.abs(expected).max()


@pytest.mark.parametrize("seed", range(3))
def test_the_sparse_newton_system_solves_any_right_hand_side(seed):
    p, A, w, c, K, rhs = _random_K(seed, 50, 12, sparse=True)
    system = NewtonSystem(spa.csc_matrix(spa.diags(p)), A)
    for _ in range(2):  # the second factorisation reuses the first's order
        assert system.factor(np.concatenate([w, -c]))
        expected = spla.spsolve(K, rhs)
        assert np.abs(system.solve(rhs) - expected).max() <= 1e-10 * np.abs(expected).max()
    assert system.order is not None


def test_the_schur_complement_is_used_where_it_is_small():
    P = spa.csc_matrix(spa.diags(np.ones(600)))
    rows = spa.csc_matrix(spa.random(30, 600, density=0.1, random_state=0))
    many = spa.csc_matrix(spa.random(600, 600, density=0.01, random_state=0))
    assert isinstance(newton_system(P, rows, dense_A=False), SchurNewton)
    assert isinstance(newton_system(P, many, dense_A=True), SchurNewton)
    assert isinstance(newton_system(P, many, dense_A=False), NewtonSystem)
    banded = spa.csc_matrix(spa.diags([np.ones(599), 2 * np.ones(600), np.ones(599)], [-1, 0, 1]))
    assert isinstance(newton_system(banded, rows, dense_A=False), NewtonSystem)


@pytest.mark.parametrize("seed", range(3))
def test_the_sparse_schur_complement_solves_the_system_it_is_given(seed):
    rng = np.random.default_rng(seed)
    n, m = 700, 600
    A = staircase_rows(m, n, np.random.default_rng(m))
    p = np.where(rng.random(n) < 0.3, 0.0, rng.uniform(0.1, 10.0, n))
    w, c = rng.uniform(0.1, 100.0, n), rng.uniform(1e-3, 1.0, m)
    system = newton_system(spa.csc_matrix(spa.diags(p)), A, dense_A=False)
    assert isinstance(system, SparseSchurNewton)
    K = spa.bmat([[spa.diags(p + w), A.T], [A, spa.diags(-c)]], format="csc")
    rhs = rng.standard_normal(n + m)
    for _ in range(2):  # a second factorisation with the same plan
        assert system.factor(np.concatenate([w, -c]))
        expected = spla.spsolve(K, rhs)
        assert np.abs(system.solve(rhs) - expected).max() <= 1e-10 * np.abs(expected).max()
    # A curvature that is not positive is refused, not factored.
    assert not system.factor(np.concatenate([-p - 1.0, -c]))


@pytest.mark.parametrize("seed", range(3))
def test_a_small_dense_system_is_factored_whole(seed):
    rng = np.random.default_rng(seed)
    n, m = 20, 6
    B = rng.standard_normal((n, 3))
    P, A = B @ B.T, rng.standard_normal((m, n))
    system = newton_system(P, A, dense_A=True)
    assert isinstance(system, DenseNewton)
    assert isinstance(newton_system(np.diag(np.diag(P)), A, dense_A=True), SchurNewton)
    w, c = rng.uniform(0.1, 10.0, n), rng.uniform(1e-3, 1.0, m)
    assert system.factor(np.concatenate([w, -c]))
    K = np.block([[P + np.diag(w), A.T], [A, -np.diag(c)]])
    rhs = rng.standard_normal(n + m)
    np.testing.assert_allclose(K @ system.solve(rhs), rhs, rtol=0, atol=1e-10)


@pytest.mark.parametrize("dense_A", [False, True])
@pytest.mark.parametrize("seed", range(3))
def test_slacks_and_their_rows_are_eliminated_exactly(seed, dense_A):
    # The lifted form of G x <= h beside equality rows: [[A, 0], [G, I]] in
    # (x, s), P curved on x only (a dense block, to cover the general case).
    rng = np.random.default_rng(seed)
    n, m_E, p = 30, 4, 90
    B = rng.standard_normal((n, 3))
    P = spa.block_diag([B @ B.T + np.diag(rng.uniform(0.0, 1.0, n)), spa.csc_matrix((p, p))])
    P = spa.csc_matrix(P)
    G = spa.random(p, n, density=0.2, random_state=seed) * 3.0
    A = spa.bmat([[rng.standard_normal((m_E, n)), None], [G, spa.diags(rng.uniform(0.5, 2, p))]])
    A = spa.csc_matrix(A)
    system = newton_system(P, A, dense_A=dense_A)
    assert isinstance(system, SlackSchurNewton)
    w, c = rng.uniform(0.1, 100.0, n + p), rng.uniform(1e-3, 1.0, m_E + p)
    assert system.factor(np.concatenate([w, -c]))
    K = spa.bmat([[P + spa.diags(w), A.T], [A, spa.diags(-c)]], format="csc")
    rhs = rng.standard_normal(n + p + m_E + p)
    expected = spla.spsolve(K, rhs)
    assert np.abs(system.solve(rhs) - expected).max() <= 1e-10 * np.abs(expected).max()


@pytest.mark.parametrize("seed", range(40))
def test_slack_elimination_on_odd_structures(seed):
    # No variable besides the slacks, rows of zeros, rows with two slacks,
    # slacks with curvature: the eliminated system is still K's.
    from qpsolvers_partition._interior_system import slack_columns

    rng = np.random.default_rng(seed)
    n_X, m, n_s = int(rng.integers(0, 4)), int(rng.integers(1, 6)), int(rng.integers(1, 8))
    A_X = rng.standard_normal((m, n_X)) * (rng.random((m, n_X)) < 0.6)
    A_s = np.zeros((m, n_s))
    A_s[rng.integers(0, m, n_s), np.arange(n_s)] = rng.uniform(0.5, 2, n_s)
    A = spa.csc_matrix(np.hstack([A_X, A_s]))
    B = rng.standard_normal((n_X, n_X))
    curvature = spa.diags(rng.uniform(0, 1, n_s) * rng.integers(0, 2))
    P = spa.csc_matrix(spa.block_diag([B @ B.T, curvature]))
    slack = slack_columns(P, A)
    assert slack[n_X:].all()
    n = n_X + n_s
    w, c = rng.uniform(0.1, 10, n), rng.uniform(1e-3, 1, m)
    K = spa.bmat([[P + spa.diags(w), A.T], [A, spa.diags(-c)]], format="csc")
    rhs = rng.standard_normal(n + m)
    expected = spla.spsolve(K, rhs)
    for dense_A in (False, True):
        system = SlackSchurNewton(P, A, slack, dense_A)
        assert system.factor(np.concatenate([w, -c]))
        error = np.abs(system.solve(rhs) - expected).max()
        assert error <= 1e-9 * max(1.0, np.abs(expected).max())


def test_slacks_are_eliminated_only_where_their_M_is_not_too_sparse():
    # A banded G: M = A_X' D^-1 A_X is banded too, and its dense Cholesky
    # would cost n_X^3 / 3 where a sparse factor is O(n).
    n, p = 400, 800
    rows = np.repeat(np.arange(p), 2)
    cols = (np.repeat(np.arange(p) // 2, 2) + np.tile([0, 1], p)) % n
    banded = spa.csc_matrix((np.ones(2 * p), (rows, cols)), shape=(p, n))
    spread = spa.csc_matrix(spa.random(p, n, density=0.05, random_state=0))
    P = spa.csc_matrix(spa.block_diag([spa.identity(n), spa.csc_matrix((p, p))]))
    for G, eliminated in ((banded, False), (spread, True)):
        A = spa.csc_matrix(spa.hstack([G, spa.identity(p)]))
        system = newton_system(P, A, dense_A=False)
        assert isinstance(system, SlackSchurNewton) == eliminated


def _one_dense_column_problem(n: int = 3000, m: int = 600):
    rng = np.random.default_rng(5)
    A = spa.lil_matrix(spa.random(m, n, density=3 / n, random_state=5))
    A[:, 0] = rng.standard_normal((m, 1))
    A = spa.csc_matrix(A + spa.hstack([spa.eye(m), spa.csc_matrix((m, n - m))]))
    x = rng.uniform(0, 1, n)
    P = spa.diags(rng.uniform(0.1, 10, n), format="csc")
    q = 10 * rng.standard_normal(n)
    return qpsolvers.Problem(P, q, A=A, b=A @ x, lb=np.zeros(n), ub=np.ones(n))


def test_a_variable_in_every_row_sends_a_diagonal_P_to_the_interior_point_method():
    # Its column makes the dual iteration's S dense (m x m each step);
    # K's sparse factor eliminates it last.
    from qpsolvers_partition._sparse_schur import dense_by_its_columns

    problem = _one_dense_column_problem()
    assert dense_by_its_columns(problem.A)
    assert not dense_by_its_columns(spa.csc_matrix(problem.A[:, 1:]))
    assert not dense_by_its_columns(problem.A[:400])  # fewer rows: S is small
    sol = solve(problem)
    assert sol.found and "interior_point" in sol.extras["safeguards"]
    assert qpsolvers_kkt_rel(sol) <= 1e-12
    _assert_matches_peer(problem, sol)


def test_a_stored_zero_does_not_make_a_slack():
    from qpsolvers_partition._interior_system import slack_columns

    A = spa.csc_matrix((np.array([1.0, 0.0, 2.0]), np.array([0, 0, 1]), np.array([0, 1, 3])),
                       shape=(2, 2))  # fmt: skip
    P = spa.csc_matrix(spa.identity(2))
    # Column 1 stores a zero in row 0 beside its one entry: a slack of row 1.
    np.testing.assert_array_equal(slack_columns(P, A), [True, True])
    A.data[2] = 0.0  # now column 1 holds only zeros: no slack
    np.testing.assert_array_equal(slack_columns(P, A), [True, False])


def test_an_lp_takes_primal_and_dual_steps_of_their_own_lengths():
    from types import SimpleNamespace

    from qpsolvers_partition._interior import _step_lengths

    p = SimpleNamespace(sl=np.array([1.0]), su=np.array([0.0]), zl=np.array([1.0]),
                        zu=np.array([0.0]))  # fmt: skip
    # The slack would reach 0 at t = 0.5, the multiplier at t = 0.25.
    d = (np.array([-2.0]), np.array([0.0]), np.array([-4.0]), np.array([0.0]))
    lp, qp = SimpleNamespace(linear=True), SimpleNamespace(linear=False)
    assert _step_lengths(lp, d, p, 1.0) == (0.5, 0.25)
    assert _step_lengths(qp, d, p, 1.0) == (0.25, 0.25)


@pytest.mark.parametrize("first", [False, True])
def test_the_interior_point_method_runs_once_per_solve(first, monkeypatch):
    # Where it ran before the dual iteration, a failed dual iteration's last
    # resort goes on to the augmented Lagrangian without running it again.
    from qpsolvers_partition import partition_
    from qpsolvers_partition._active_set import Result

    calls = []
    monkeypatch.setattr(partition_, "solve_interior", lambda qp, o: calls.append(1))
    monkeypatch.setattr(partition_, "_interior_first", lambda qp: first)
    stalled = Result("stalled", None, None, 0, None)
    monkeypatch.setattr(partition_, "solve_dual", lambda *a, **k: stalled)
    monkeypatch.setattr(partition_, "solve_alm", lambda *a, **k: None)
    problem = qpsolvers.Problem(np.eye(3), np.ones(3), lb=np.zeros(3), ub=np.ones(3))
    solve(problem)
    assert len(calls) == 1


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.booleans(), st.booleans())
def test_the_preconditioned_polish_agrees_with_the_factored_one(seed, sparse, diagonal):
    # Both polishes solve the partition's KKT system: the one by refinement
    # on an approximate inverse (here the regularised K with the fixed
    # variables weighted out, as the interior point method provides) must
    # land on the factored polish's x and y, from a rough start.
    rng = np.random.default_rng(seed)
    n, m = 30, 8
    A = rng.standard_normal((m, n))
    P = np.diag(rng.uniform(0.5, 2.0, n)) if diagonal else definite_P(rng, n, True)
    lower = np.zeros(n, dtype=bool)
    lower[rng.choice(n, 10, replace=False)] = True
    # The solution on the partition: x* inside the box on the free variables.
    x_star = np.where(lower, -1.0, rng.uniform(-0.5, 0.5, n))
    y_star = rng.standard_normal(m)
    q = -(P @ x_star + A.T @ y_star) + np.where(lower, rng.uniform(0.1, 1.0, n), 0.0)
    problem = qpsolvers.Problem(
        spa.csc_matrix(P) if sparse else P, q,
        A=spa.csc_matrix(A) if sparse else A, b=A @ x_star, lb=-np.ones(n), ub=np.ones(n),
    )  # fmt: skip
    qp = normalize(*problem.unpack())
    part = Partition(lower, np.zeros(n, dtype=bool))
    x = x_star + np.where(lower, 0.0, 1e-3 * rng.standard_normal(n))
    y = y_star + 1e-3 * rng.standard_normal(m)
    weights = np.where(part.free, 1e-9, 1e9)
    K = np.block([[P + np.diag(weights), A.T], [A, -1e-9 * np.eye(m)]])
    fast = refine_on_partition(qp, x, part, y, spla.splu(spa.csc_matrix(K)).solve)
    slow = solve_on_partition(qp, x, part, y)
    assert fast is not None and slow is not None
    assert np.abs(fast[0] - slow[0]).max() <= 1e-12
    assert np.abs(fast[1] - slow[1]).max() <= 1e-12 * max(1.0, np.abs(slow[1]).max())
    assert np.abs(fast[0] - x_star).max() <= 1e-12
    assert np.array_equal(fast[0][lower], -np.ones(10))


def test_a_useless_approximate_inverse_gives_no_polish():
    qp = normalize(np.eye(3), np.ones(3), A=np.ones((1, 3)), b=np.ones(1))
    part = Partition(np.zeros(3, dtype=bool), np.zeros(3, dtype=bool))
    assert refine_on_partition(qp, np.zeros(3), part, np.zeros(1), lambda r: 0.0 * r) is None


def _counting_solves(monkeypatch, refined_fails: bool = False) -> list:
    """Patch the two partition solves of ``_interior`` to log 'fresh' or 'refined' calls."""
    calls = []
    fresh, refined = _interior.solve_on_partition, _interior.refine_on_partition

    def counted_fresh(*args):
        calls.append("fresh")
        return fresh(*args)

    def counted_refined(*args):
        calls.append("refined")
        return None if refined_fails else refined(*args)

    monkeypatch.setattr(_interior, "solve_on_partition", counted_fresh)
    monkeypatch.setattr(_interior, "refine_on_partition", counted_refined)
    return calls


def test_a_small_problem_is_polished_by_a_fresh_factorisation_first(monkeypatch):
    # CVXQP1_S (n + m = 150): the partition's dense LU costs microseconds,
    # the refinement on the method's regularised factor more.
    calls = _counting_solves(monkeypatch)
    sol = solve(maros.load(names=["CVXQP1_S"])[0].problem)
    assert sol.found and calls == ["fresh"]
    assert max(sol.primal_residual(), sol.dual_residual(), sol.duality_gap()) <= 1e-9


def test_a_polish_at_rounding_ends_the_candidates(monkeypatch):
    # QGROW7: its iterate's partition polishes to 1e-16, and the snapped
    # candidate (5 ms of LU, no better) is not tried. Its free slacks leave
    # the fresh factorisation's system, which therefore comes first; the
    # refinement on the interior point method's factorisation is not needed.
    calls = _counting_solves(monkeypatch)
    sol = solve(maros.load(names=["QGROW7"])[0].problem)
    assert sol.found and sol.extras["safeguards"] == ["interior_point", "exact_polish"]
    assert calls == ["fresh"]


def test_without_free_slacks_the_refinement_on_the_methods_factor_comes_first(monkeypatch):
    # CVXQP2_M (n = 1000, no free slacks): one refinement on the Newton
    # system with the partition's weights polishes it, and no fresh ordering
    # and LU is paid.
    calls = _counting_solves(monkeypatch)
    bench = maros.load(names=["CVXQP2_M"])[0]
    sol = solve(bench.problem)
    assert sol.found and sol.extras["safeguards"] == ["interior_point", "exact_polish"]
    assert calls == ["refined"]
    # The reference objective is printed to two decimals.
    assert abs(sol.obj + bench.r - bench.ref_obj) <= 5e-3
    assert max(sol.primal_residual(), sol.dual_residual(), sol.duality_gap()) <= 1e-9


def test_a_failed_refinement_hands_the_partition_to_the_fresh_factorisation(monkeypatch):
    # The refinement's failure may be its approximate inverse's, not the
    # partition's: the fresh factorisation still polishes it.
    calls = _counting_solves(monkeypatch, refined_fails=True)
    bench = maros.load(names=["CVXQP2_M"])[0]
    sol = solve(bench.problem)
    assert sol.found and calls == ["refined", "fresh"]
    assert max(sol.primal_residual(), sol.dual_residual()) <= 1e-9


@pytest.mark.parametrize("seed", range(6))
def test_compiled_equilibration_is_the_numpy_loop_to_the_last_bit(seed):
    # The Ruiz steps in _equilibration.pyx and in numpy, and the scaled
    # matrices built entry by entry against the products of sparse matrices:
    # magnitudes over 20 orders, empty rows and columns, explicit zeros,
    # duplicates (summed first) and entries whose scaled value underflows.
    from qpsolvers_partition import _alm

    if _alm.ruiz_scales is None:
        pytest.skip("the compiled kernels are not built")
    rng = np.random.default_rng(seed)
    n, m = 60, 25
    F = spa.random(n, n, density=0.05, random_state=rng, format="coo")
    F.data *= 10.0 ** rng.uniform(-10, 10, F.nnz)
    P = spa.lil_matrix(F + F.T)
    P[3, 3] = 0.0  # a zero diagonal entry
    A = spa.random(m, n, density=0.1, random_state=rng, format="coo")
    A.data *= 10.0 ** rng.uniform(-10, 10, A.nnz)
    A = spa.lil_matrix(A)
    A[m - 1, :] = 0.0  # an empty row
    A[:, 2] = 0.0
    A[0, 2] = 1e-300  # with a scale of 1e-200 below: underflows to a dropped 0
    P = spa.csc_matrix(P)
    A = spa.csc_matrix(A)
    P.data[0] = 0.0  # an explicit zero
    # A duplicate of the last entry of a column j (summed before the steps).
    j = int(np.flatnonzero(np.diff(A.indptr) > 0)[-1])
    end = A.indptr[j + 1]
    A = spa.csc_matrix(
        (np.insert(A.data, end, 2.0), np.insert(A.indices, end, A.indices[end - 1]),
         np.concatenate([A.indptr[: j + 1], A.indptr[j + 1 :] + 1])),
        shape=(m, n),
    )  # fmt: skip
    assert not A.has_canonical_format
    Ps, As, D, E = _alm._equilibrated(P, A)

    P0, A0 = spa.csc_matrix(P, copy=True), spa.csc_matrix(A, copy=True)
    P0.sum_duplicates()
    A0.sum_duplicates()
    D0, E0 = np.ones(n), np.ones(m)
    _alm._ruiz_steps(P0, A0, spa.csr_matrix(A0), D0, E0)
    assert np.array_equal(D, D0) and np.array_equal(E, E0)
    tiny = D.copy()
    tiny[2] = 1e-200
    for M, left, right, scaled in ((P0, D, D, Ps), (A0, E, D, As), (A0, E, tiny, None)):
        expected = spa.csc_matrix(spa.diags(left) @ M @ spa.diags(right))
        got = _alm._scaled(M, left, right) if scaled is None else scaled
        assert scaled is not None or expected.nnz < M.nnz  # the underflow was dropped
        assert np.array_equal(got.indptr, expected.indptr)
        assert np.array_equal(got.indices, expected.indices)
        assert np.array_equal(got.data, expected.data)


def test_compiled_step_arithmetic_is_numpys_to_the_last_bit(monkeypatch):
    # Each loop of _interior_steps.pyx against its numpy expression, on
    # vectors with absent bounds, zeros of both signs and wide magnitudes;
    # then whole solves of three LP-like Maros problems through either.
    from qpsolvers_partition import _interior as ip

    if ip._steps is None:
        pytest.skip("the compiled kernels are not built")
    rng = np.random.default_rng(5)
    n = 400

    def vector():
        v = rng.standard_normal(n) * 10.0 ** rng.uniform(-12, 12, n)
        v[rng.random(n) < 0.05] = 0.0
        v[rng.random(n) < 0.05] = -0.0
        return v

    L, U = rng.random(n) < 0.7, rng.random(n) < 0.5
    s = ip._Scaled(None, None, None, None, None, None, None, L, U, None, None)
    p = ip._Point(vector(), None, np.abs(vector()), np.abs(vector()), np.abs(vector()),
                  np.abs(vector()))  # fmt: skip
    r = ip._Residuals(vector(), None, vector(), vector(), 0.0, 0.0, 0.0, 0.0, 0.0)
    products = p.sl * p.zl, p.su * p.zu
    dx, cl, cu = vector(), vector(), vector()

    def both(function, *args):
        compiled = function(*args)
        monkeypatch.setattr(ip, "_steps", None)
        reference = function(*args)
        monkeypatch.undo()
        for a, b in zip(compiled, reference, strict=True):
            assert np.array_equal(np.signbit(a), np.signbit(b))
            assert np.array_equal(a, b, equal_nan=True)
        return compiled

    sl, su, _ = both(ip._barrier_weights, s, p)
    for target in (0.0, 1e-3):
        args = (s, p, r, products, target, cl, cu, sl, su)
        rest_l, rest_u, _ = both(ip._complementarity_rhs, *args)
        both(ip._bound_steps, s, p, r, dx, rest_l, rest_u, sl, su)
    pairs = ((p.sl, vector()), (p.zu, vector()), (p.zl, np.abs(vector())))
    both(lambda *a: [np.array([ip._max_step(*a)])], pairs, 0.99)
    # A tie between +0 and -0 at the boundary (numpy's max and the loop break
    # it differently; the step is +0 either way).
    tie = ((np.array([0.0, -0.0, 1.0, -0.0]), -np.ones(4)),)
    assert not np.signbit(both(lambda *a: [np.array([ip._max_step(*a)])], tie, 0.99)[0])

    for bp in maros.load(4100, {"QBANDM", "GOULDQP3", "QSCSD1"}):
        compiled = qpsolvers.solve_problem(bp.problem, solver="partition")
        monkeypatch.setattr(ip, "_steps", None)
        reference = qpsolvers.solve_problem(bp.problem, solver="partition")
        monkeypatch.undo()
        assert np.array_equal(compiled.x, reference.x)
        assert np.array_equal(compiled.y, reference.y)
