"""scipy.sparse inputs: same answers as dense, and large problems in O(nnz) memory."""

import tracemalloc

import numpy as np
import pytest
import qpsolvers
import scipy.sparse as spa
from problems import (
    PEERS,
    kkt_rel,
    qpsolvers_kkt_rel,
    random_problem,
    solve,
    staircase_problem,
    staircase_rows,
)

from qpsolvers_partition import _validation
from qpsolvers_partition._box import Partition
from qpsolvers_partition._kkt import factor_reduced, factor_shifted, solve_augmented, weighted_gram
from qpsolvers_partition._sparse_curvature import (
    SparseCurvature,
    schur_complement,
    symmetric_order,
)
from qpsolvers_partition._sparse_schur import sparse_gram, sparse_gram_plan
from qpsolvers_partition._validation import normalize


def sparse_copy(problem: qpsolvers.Problem) -> qpsolvers.Problem:
    def convert(M):
        return None if M is None else spa.csc_matrix(M)

    p = problem
    return qpsolvers.Problem(convert(p.P), p.q, convert(p.G), p.h, convert(p.A), p.b, p.lb, p.ub)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("dense_P", [False, True])
def test_sparse_matches_dense(seed, dense_P):
    problem = random_problem(seed, 60, 10, dense_P=dense_P, redundant=1, fixed=2, infinite=0.3)
    dense, sparse = solve(problem), solve(sparse_copy(problem))
    assert dense.found and sparse.found
    np.testing.assert_allclose(sparse.x, dense.x, rtol=0, atol=1e-10)
    assert kkt_rel(sparse) <= 1e-9


@pytest.mark.parametrize("seed", range(3))
def test_sparse_semidefinite_matches_dense(seed):
    rng = np.random.default_rng(seed)
    n, m = 80, 10
    p = rng.uniform(0.1, 10.0, n)
    p[rng.random(n) < 0.3] = 0.0
    A = rng.standard_normal((m, n))
    A[rng.random((m, n)) < 0.7] = 0.0
    x = rng.uniform(0.0, 1.0, n)
    args = dict(q=rng.standard_normal(n), b=A @ x, lb=np.zeros(n), ub=np.ones(n))
    dense = solve(qpsolvers.Problem(np.diag(p), A=A, **args))
    sparse = solve(qpsolvers.Problem(spa.diags(p, format="csc"), A=spa.csc_matrix(A), **args))
    assert dense.found and sparse.found
    np.testing.assert_allclose(sparse.x, dense.x, rtol=0, atol=1e-10)


def large_problem(n: int, m: int, flat_every: int = 0) -> qpsolvers.Problem:
    """n variables, m sparse rows with about n / 10 nonzeros each, diagonal P."""
    rng = np.random.default_rng(0)
    A = spa.random(m, n, density=0.1 / m * 10, random_state=1, format="csr")
    p = rng.uniform(0.1, 10.0, n)
    if flat_every:
        p[::flat_every] = 0.0
    b = A @ rng.uniform(0.0, 1.0, n)
    q = 10.0 * rng.standard_normal(n)
    return qpsolvers.Problem(
        spa.diags(p, format="csc"), q, A=A, b=b, lb=np.zeros(n), ub=np.ones(n)
    )


@pytest.mark.parametrize(
    "flat_every", [0, 10]
)  # definite, then 10% of variables without curvature
def test_large_sparse_problem_in_bounded_memory(flat_every):
    n, m = 100_000, 100
    problem = large_problem(n, m, flat_every)
    data = problem.A.data.nbytes + problem.A.indices.nbytes + 5 * n * 8
    sol, peak = _solve_traced(problem)
    assert sol.found, sol.extras
    assert kkt_rel(sol) <= 1e-9
    # Measured 12 and 15 MB for 5 MB of data (the dual iteration and, with
    # flat variables, the proximal loop); since session 17 the flat case goes
    # to the interior point method, whose iteration keeps some 40 n-vectors
    # at its peak: 31.6 MB. A dense n x n or n x m would be 800 MB.
    assert peak <= 8 * data, peak


def sparse_definite_P(seed: int, n: int, density: float) -> spa.csc_matrix:
    """A sparse positive definite P = B B' + 0.1 I with a sparse random B."""
    B = spa.random(n, n, density=density, random_state=seed, format="csc")
    return spa.csc_matrix(B @ B.T + 0.1 * spa.eye(n))


def with_P(problem: qpsolvers.Problem, P, sparse: bool) -> qpsolvers.Problem:
    """The problem with curvature P, all matrices sparse or all dense."""
    p = problem
    if sparse:
        return qpsolvers.Problem(
            spa.csc_matrix(P), p.q, A=spa.csc_matrix(p.A), b=p.b, lb=p.lb, ub=p.ub
        )
    return qpsolvers.Problem(P.toarray(), p.q, A=p.A, b=p.b, lb=p.lb, ub=p.ub)


@pytest.mark.parametrize("seed", range(8))
def test_sparse_nondiagonal_P_stays_sparse_and_matches_dense(seed, monkeypatch):
    # A large load puts many variables on bounds: the box QPs pivot. The
    # sparse path is kept at this small size to test it cheaply.
    monkeypatch.setattr(_validation, "DENSE_P_MAX_N", 0)
    base = random_problem(seed, 80, 12, redundant=1, fixed=2, infinite=0.2, load=3.0)
    P = sparse_definite_P(seed, 80, 0.03)
    sparse_problem = with_P(base, P, sparse=True)
    assert spa.issparse(normalize(*sparse_problem.unpack()).P)
    dense, sparse = solve(with_P(base, P, sparse=False)), solve(sparse_problem)
    assert dense.found and sparse.found
    np.testing.assert_allclose(sparse.x, dense.x, rtol=0, atol=1e-10)
    assert kkt_rel(sparse) <= 1e-9


def test_sparse_semidefinite_nondiagonal_P_is_analysed_dense():
    base = random_problem(0, 40, 6, load=3.0)
    B = spa.random(40, 30, density=0.1, random_state=0, format="csc")
    P = spa.csc_matrix(B @ B.T)  # rank <= 30
    qp = normalize(*with_P(base, P, sparse=True).unpack())
    assert qp.singular and not spa.issparse(qp.P)
    dense, sparse = solve(with_P(base, P, sparse=False)), solve(with_P(base, P, sparse=True))
    assert dense.found and sparse.found
    np.testing.assert_allclose(sparse.x, dense.x, rtol=0, atol=1e-10)


def low_rank_problem(n: int, m: int, curved: int, seed: int) -> qpsolvers.Problem:
    """Sparse P coupling ``curved`` variables in pairs (rank curved / 2), the rest LP-like."""
    rng = np.random.default_rng(seed)
    pairs = [rng.uniform(0.5, 2.0) * np.ones((2, 2)) for _ in range(curved // 2)]
    P = spa.block_diag(pairs + [spa.csc_matrix((n - curved, n - curved))], format="csc")
    A = spa.random(m, n, density=3.0 / m, random_state=seed, format="csc")
    x = rng.uniform(0.0, 1.0, n)
    q = rng.standard_normal(n)
    return qpsolvers.Problem(P, q, A=A, b=A @ x, lb=np.zeros(n), ub=np.ones(n))


def test_large_sparse_semidefinite_P_stays_sparse():
    # Densified, this P alone would take 80 GB; its 100 curved variables decide.
    problem = low_rank_problem(100_000, 10, 100, 0)
    tracemalloc.start()
    try:
        qp = normalize(*problem.unpack())
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert qp.singular and spa.issparse(qp.P) and qp.nonconvexity == 0.0
    data = problem.A.data.nbytes + problem.A.indices.nbytes + 5 * 100_000 * 8
    assert peak <= 6 * data, peak


def test_large_lp_like_problem_is_solved_in_bounded_memory():
    # 100,000 variables, 100 of them curved, 10 rows: the proximal loop's
    # working form has 60 rows (the augmented Lagrangian took O(n) Newton
    # steps on such problems: 15 s at n = 20,000, 206 s here).
    n = 100_000
    problem = low_rank_problem(n, 10, 100, 1)
    data = problem.A.data.nbytes + problem.A.indices.nbytes + 5 * n * 8
    sol, peak = _solve_traced(problem)
    assert sol.found, sol.extras
    assert qpsolvers_kkt_rel(sol) <= 1e-9
    assert peak <= 6 * data, peak


def test_sparse_semidefinite_P_without_zero_rows_stays_sparse():
    # Every variable curved, P = B B' of rank 400 < n: the shifted factor decides.
    B = spa.random(500, 400, density=0.01, random_state=2, format="csc")
    P = spa.csc_matrix(B @ B.T + spa.diags(np.r_[np.ones(400), np.zeros(100)]))
    base = random_problem(0, 500, 20, load=3.0)
    qp = normalize(*with_P(base, P, sparse=True).unpack())
    assert qp.singular and spa.issparse(qp.P)
    dense, sparse = solve(with_P(base, P, sparse=False)), solve(with_P(base, P, sparse=True))
    assert dense.found and sparse.found
    np.testing.assert_allclose(sparse.x, dense.x, rtol=0, atol=1e-9)
    assert qpsolvers_kkt_rel(sparse) <= 1e-9


@pytest.mark.parametrize("seed", range(2))
def test_sparse_semidefinite_P_above_the_dense_size_matches_dense(seed):
    sparse_problem = low_rank_problem(600, 20, 100, seed)
    assert spa.issparse(normalize(*sparse_problem.unpack()).P)
    dense_problem = dense_copy(sparse_problem)
    sparse, dense = solve(sparse_problem), solve(dense_problem)
    assert sparse.found and dense.found
    np.testing.assert_allclose(sparse.x, dense.x, rtol=0, atol=1e-10)
    assert kkt_rel(sparse) <= 1e-9


def test_sparse_indefinite_P_with_zero_rows_is_still_refused():
    P = spa.lil_matrix((500, 500))
    P[0, 0], P[0, 1], P[1, 0], P[1, 1] = 1.0, 2.0, 2.0, 1.0  # eigenvalues 3 and -1
    with pytest.raises(ValueError, match="not positive semidefinite"):
        solve(qpsolvers.Problem(spa.csc_matrix(P), np.ones(500), lb=np.zeros(500)))


def test_sparse_asymmetric_P_is_rejected():
    P = sparse_definite_P(0, 20, 0.1).tolil()
    P[0, 1] += 1.0
    with pytest.raises(ValueError, match="not symmetric"):
        solve(qpsolvers.Problem(spa.csc_matrix(P), np.ones(20)))


@pytest.mark.parametrize("density", [0.02, 0.3])
def test_schur_complement_matches_its_definition(density):
    # Sparse and nearly full factor columns take the two branches of gram().
    rng = np.random.default_rng(1)
    n, m = 60, 15
    P = sparse_definite_P(2, n, density)
    A = spa.random(m, n, density=0.1, random_state=3, format="csc")
    free = rng.random(n) < 0.7
    rank = np.empty(n, dtype=int)
    rank[symmetric_order(P)] = np.arange(n)
    S = schur_complement(P, A, free, rank)
    A_F = A[:, free].toarray()
    expected = A_F @ np.linalg.solve(P.toarray()[np.ix_(free, free)], A_F.T)
    np.testing.assert_allclose(S, expected, rtol=0, atol=1e-12 * np.abs(expected).max())


def test_schur_updates_match_rebuilds():
    # Each step swaps a few variables between free and fixed: S is updated.
    rng = np.random.default_rng(4)
    n, m = 80, 20
    P = sparse_definite_P(5, n, 0.05)
    A = spa.random(m, n, density=0.2, random_state=6, format="csc")
    lb, ub = np.zeros(n), np.ones(n)
    curv = SparseCurvature(P, lb, ub, A)
    lower = rng.random(n) < 0.2
    updated = 0
    for _ in range(6):
        flip = rng.choice(n, size=2, replace=False)
        lower[flip] = ~lower[flip]
        part = Partition(lower.copy(), np.zeros(n, dtype=bool))
        point = curv.on_partition(rng.standard_normal(n), part)
        S = curv.schur(point)
        expected = schur_complement(P, spa.csc_matrix(A), ~lower, curv.rank)
        np.testing.assert_allclose(S, expected, rtol=0, atol=1e-12 * np.abs(expected).max())
        updated = max(updated, curv._schur.updates)
    assert updated > 0


def dense_copy(problem: qpsolvers.Problem) -> qpsolvers.Problem:
    p = problem
    return qpsolvers.Problem(p.P.toarray(), p.q, A=p.A.toarray(), b=p.b, lb=p.lb, ub=p.ub)


def test_sparse_schur_only_for_many_rows():
    assert sparse_gram_plan(staircase_problem(0, 600).A) is not None
    # Few rows (muscle problems: m ~ 30) keep the dense S, sparse A or not.
    assert sparse_gram_plan(staircase_problem(0, 30).A) is None
    assert sparse_gram_plan(staircase_problem(0, 600).A.toarray()) is None
    # A dense column makes S dense: no gain in a sparse factorisation.
    A = spa.random(600, 1800, density=0.005, random_state=0, format="lil")
    A[:, 0] = 1.0
    assert sparse_gram_plan(spa.csr_matrix(A)) is None


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(seed=0),
        dict(seed=1),
        dict(seed=2, flat=0.2),  # proximal loop on the working form
        dict(seed=3, pinned_row=True),  # S singular at every partition
    ],
)
def test_sparse_schur_matches_dense_schur(kwargs):
    problem = staircase_problem(m=600, **kwargs)
    sparse, dense = solve(problem), solve(dense_copy(problem))
    assert sparse.found and dense.found, (sparse.extras, dense.extras)
    scale = max(1.0, float(np.abs(dense.x).max()))
    np.testing.assert_allclose(sparse.x, dense.x, rtol=0, atol=1e-10 * scale)
    assert kkt_rel(sparse) <= 1e-9
    if kwargs.get("pinned_row"):
        assert "singular_schur" in sparse.extras["safeguards"]


def test_sparse_schur_with_pinned_row_matches_peer():
    problem = staircase_problem(4, 600, pinned_row=True)
    sol = solve(problem)
    peer = qpsolvers.solve_problem(problem, solver="clarabel", **PEERS["clarabel"])
    assert sol.found and peer.found
    objective = 0.5 * sol.x @ (problem.P @ sol.x) + problem.q @ sol.x
    peer_objective = 0.5 * peer.x @ (problem.P @ peer.x) + problem.q @ peer.x
    assert abs(objective - peer_objective) <= 1e-8 * max(1.0, abs(peer_objective))
    assert qpsolvers_kkt_rel(sol) <= 1e-9


def gram_of(A: spa.csr_matrix, w: np.ndarray) -> np.ndarray:
    return (A.toarray() * w) @ A.toarray().T


def test_sparse_gram_factor_matches_dense():
    A = staircase_problem(5, 600).A
    rng = np.random.default_rng(5)
    w = rng.uniform(0.1, 1.0, A.shape[1]) * (rng.random(A.shape[1]) < 0.8)
    plan = sparse_gram_plan(A)
    S = sparse_gram(plan, w)
    dense = gram_of(A, w)
    g = rng.standard_normal(A.shape[0])
    reduced = factor_reduced(S)
    if factor_reduced(dense) is None:
        assert reduced is None
    else:
        np.testing.assert_allclose(reduced.newton_step(g), np.linalg.solve(dense, g), rtol=1e-10)
    shifted = factor_shifted(S, 1e-3)
    step = np.linalg.solve(dense + shifted.shift * np.eye(A.shape[0]), g)
    np.testing.assert_allclose(shifted.newton_step(g), step, rtol=1e-10)
    assert shifted.singular


def test_sparse_gram_detects_lost_rank():
    A = staircase_problem(6, 600).A
    w = np.ones(A.shape[1])
    w[A[7].indices] = 0.0  # every variable of row 7 fixed: S has a zero row
    assert factor_reduced(sparse_gram(sparse_gram_plan(A), w)) is None
    # Two proportional rows on the same free variables: S singular, not zero.
    B = spa.vstack([A, 2.0 * A[10]]).tocsr()
    assert factor_reduced(sparse_gram(sparse_gram_plan(B), np.ones(A.shape[1]))) is None
    assert factor_reduced(weighted_gram(B, np.ones(A.shape[1]))) is None


def test_sparse_augmented_system_without_full_rank():
    # Fewer free variables than rows (a degenerate vertex): singular but
    # consistent, solved without a dense least squares for a sparse A.
    A = staircase_problem(7, 600).A
    rng = np.random.default_rng(7)
    A_F = spa.csr_matrix(A[:, np.sort(rng.choice(A.shape[1], 550, replace=False))])
    h = rng.uniform(0.1, 10.0, 550)
    x = rng.standard_normal(550)
    solved = solve_augmented(h, A_F, h * x, A_F @ x)
    assert solved is not None
    x_F, y = solved
    np.testing.assert_allclose(x_F, x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(A_F.T @ y, 0.0, rtol=0, atol=1e-12)


def test_large_sparse_schur_in_bounded_memory():
    # A dense S of these 5000 rows alone would take 200 MB.
    m = 5000
    problem = staircase_problem(8, m, per_row=10)
    assert problem.A.shape[1] > 50_000
    sol, peak = _solve_traced(problem)
    assert sol.found, sol.extras
    assert kkt_rel(sol) <= 1e-9
    assert peak <= 0.1 * 8 * m * m, peak


def _solve_traced(problem):
    """The solution and the peak memory traced while solving."""
    tracemalloc.start()
    try:
        sol = solve(problem)
        return sol, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.mark.parametrize("seed", range(4))
def test_small_rank_deficit_stays_on_the_dual_iteration(seed):
    # n - m = 2: the first step leaves S short of rank by at most 11 (measured),
    # which the dual iteration makes up in a few quick steps.
    problem = staircase_problem(seed, 600, per_row=1)
    sol = solve(problem)
    assert sol.found and "alm" not in sol.extras["safeguards"]
    assert kkt_rel(sol) <= 1e-9
    peer = qpsolvers.solve_problem(problem, solver="clarabel", **PEERS["clarabel"])
    assert peer.found
    objective = 0.5 * sol.x @ (problem.P @ sol.x) + problem.q @ sol.x
    peer_objective = 0.5 * peer.x @ (problem.P @ peer.x) + problem.q @ peer.x
    assert abs(objective - peer_objective) <= 1e-8 * max(1.0, abs(peer_objective))


def test_rank_exit_only_for_a_sparse_schur_complement():
    # 300 rows keep S dense (below SPARSE_MIN_ROWS): the first step leaves it
    # short of rank by 187, past RANK_DEFICIT_MAX, and the dual iteration
    # still goes on (152 steps) instead of handing over.
    from qpsolvers_partition._active_set import RANK_DEFICIT_MAX, Settings, solve_dual

    base = staircase_problem(0, 300, per_row=1)
    problem = qpsolvers.Problem(
        base.P * 1e-2, base.q * 30.0, A=base.A, b=base.b, lb=base.lb, ub=base.ub
    )
    qp = normalize(*problem.unpack())
    assert qp.m < 500 and RANK_DEFICIT_MAX < 187
    assert solve_dual(qp, Settings(), rank_exit=True).status == "optimal"


def narrow_staircase_problem(seed: int, q_scale: float, m: int = 600) -> qpsolvers.Problem:
    """m banded rows on m + 2 variables, P / 100 and q times ``q_scale``: nearly an LP.

    Found in session 7 while testing the rank exit of the dual iteration: 17
    of 18 such problems (3 seeds, q_scale 30, 300 and 3000, m = 600 and
    1500) ended ``max_iter`` or ``stalled``. The first dual step leaves S
    short of rank by hundreds; the proximal steps then free one or two
    bounds each (186 to 830 steps), and |y| reaches 1e4 to 1e8. Since
    session 8 all 18 are solved: the augmented Lagrangian's closest iterate
    crosses over (one bound wrong), the default ``max_iter`` grows with n
    (3n), and a stalled dual iteration crosses over too.
    """
    base = staircase_problem(seed, m, per_row=1)
    return qpsolvers.Problem(
        base.P * 1e-2, base.q * q_scale, A=base.A, b=base.b, lb=base.lb, ub=base.ub
    )


def _assert_matches_clarabel(problem: qpsolvers.Problem, sol: qpsolvers.Solution) -> None:
    assert sol.found and qpsolvers_kkt_rel(sol) <= 1e-11
    peer = qpsolvers.solve_problem(problem, solver="clarabel", **PEERS["clarabel"])
    assert peer.found
    assert abs(sol.obj - peer.obj) <= 1e-9 * max(1.0, abs(peer.obj))


@pytest.mark.parametrize(
    "seed, q_scale, how",
    [
        (0, 30.0, "crossover"),  # the augmented Lagrangian stops one bound away
        (0, 300.0, "augmented_polish"),  # 333 dual steps: more than 200
        (1, 3000.0, "crossover"),  # the dual iteration stalls one bound away
    ],
)
@pytest.mark.usefixtures("no_interior_point")
def test_narrow_staircase_solves(seed, q_scale, how):
    problem = narrow_staircase_problem(seed, q_scale)
    sol = solve(problem)
    assert sol.found and how in sol.extras["safeguards"]
    _assert_matches_clarabel(problem, sol)


@pytest.mark.parametrize("seed, q_scale", [(0, 30.0), (0, 300.0)])
def test_narrow_staircase_solved_by_the_interior_point_method(seed, q_scale):
    # The dual iteration loses rank at its first step (sparse S): the
    # interior point method runs before the augmented Lagrangian and the
    # crossover the test above reaches with it off.
    problem = narrow_staircase_problem(seed, q_scale)
    sol = solve(problem)
    assert sol.found and "interior_point" in sol.extras["safeguards"]
    _assert_matches_clarabel(problem, sol)


@pytest.mark.parametrize("scale", [2.0**20, 1e6])
def test_narrow_staircase_with_a_row_in_other_units(scale):
    # Row 0 in units 1e6 larger: the crossover's exact solve on the right
    # partition, regularised relative to max |K|, left the other rows at
    # 1e-4 (stalled, even at an exact power of 2) until its rows were
    # balanced (``_polish._row_scale``). Clarabel fails this one; P is
    # definite, so x is unique and must be that of the unscaled problem
    # (checked against Clarabel in test_narrow_staircase_solves).
    base = narrow_staircase_problem(1, 3000.0)
    units = np.ones(base.b.size)
    units[0] = scale
    problem = qpsolvers.Problem(
        base.P, base.q, A=spa.diags(units) @ base.A, b=units * base.b, lb=base.lb, ub=base.ub
    )
    sol, unscaled = solve(problem), solve(base)
    assert sol.found and "crossover" in sol.extras["safeguards"]
    assert qpsolvers_kkt_rel(sol) <= 1e-11
    assert np.abs(sol.x - unscaled.x).max() <= 1e-9
    assert abs(sol.obj - unscaled.obj) <= 1e-12 * abs(unscaled.obj)


def test_dense_narrow_staircase_solves_within_the_default_max_iter():
    # Dense: no rank exit, the dual iteration crawls all the way (503 steps;
    # 294 since session 19's exact line search).
    base = narrow_staircase_problem(1, 3000.0, m=300)
    problem = qpsolvers.Problem(
        base.P.toarray(), base.q, A=base.A.toarray(), b=base.b, lb=base.lb, ub=base.ub
    )
    sol = solve(problem)
    assert sol.found and sol.extras["iterations"] > 200
    _assert_matches_clarabel(problem, sol)


@pytest.mark.usefixtures("no_interior_point")
def test_narrow_staircase_keeps_a_lowered_max_iter():
    # 333 steps needed; 200 given: the caller's budget of dual steps holds
    # (the interior point method, which takes none, would solve it).
    sol = solve(narrow_staircase_problem(0, 300.0), max_iter=200)
    assert not sol.found and sol.x is None and sol.extras["status"] == "max_iter"


def test_augmented_solve_refines_rows_beside_large_multipliers():
    # |y| = 2.6e4 beside a P of 1e-3: LU alone leaves the rows at 5e-13 of
    # their terms (3x the dual iteration's tolerance in its row scaling).
    problem = narrow_staircase_problem(0, 30.0)
    sol = solve(problem)
    assert sol.found
    qp = normalize(*problem.unpack())
    free = np.ones(qp.n, dtype=bool)
    free[sol.extras["active_set"].lb_indices + sol.extras["active_set"].ub_indices] = False
    bottom = qp.b - qp.A[:, ~free] @ sol.x[~free]
    A_F = qp.A[:, free]
    x_F, y = solve_augmented(qp.diag[free], A_F, -qp.q[free], bottom)
    assert np.abs(y).max() > 1e4
    size = abs(A_F) @ np.abs(x_F) + np.abs(bottom)
    assert np.max(np.abs(A_F @ x_F - bottom) / size) <= 1e-14


def test_augmented_solve_with_a_diagonal_H_dense_and_sparse_agree(monkeypatch):
    # Up to DENSE_AUGMENTED_MAX rows a diagonal H_FF beside a dense A_F is
    # solved dense (through S here, k >= m; else LAPACK's LU), above by
    # SuperLU; both refine to the same rows.
    from qpsolvers_partition import _kkt

    rng = np.random.default_rng(0)
    k, m = 74, 71
    H, A = 10.0 ** rng.uniform(-3, 3, k), rng.standard_normal((m, k))
    top, bottom = rng.standard_normal(k), rng.standard_normal(m)
    x1, y1 = solve_augmented(H, A, top, bottom)
    monkeypatch.setattr(_kkt, "DENSE_AUGMENTED_MAX", 0)  # SuperLU
    x2, y2 = solve_augmented(H, A, top, bottom)
    for x, y in ((x1, y1), (x2, y2)):
        assert np.abs(H * x + A.T @ y - top).max() <= 1e-12 * (1 + np.abs(A.T @ y).max())
        assert np.abs(A @ x - bottom).max() <= 1e-13 * (1 + (np.abs(A) @ np.abs(x)).max())
    assert np.abs(x1 - x2).max() <= 1e-10 * (1 + np.abs(x2).max())


def test_augmented_solve_with_a_diagonal_H_goes_through_S_where_it_can(monkeypatch):
    # No LU of order k + m (OpenBLAS splits it over threads from order 128):
    # the Cholesky of S, refined on the augmented residual, to the same rows.
    from qpsolvers_partition import _kkt

    rng = np.random.default_rng(1)
    k, m = 120, 71
    H, A = 10.0 ** rng.uniform(-3, 3, k), rng.standard_normal((m, k))
    top, bottom = rng.standard_normal(k), rng.standard_normal(m)
    monkeypatch.setattr(_kkt, "_lu_solver", lambda K, sparse: pytest.fail("LU called"))
    x, y = solve_augmented(H, A, top, bottom)
    assert np.abs(H * x + A.T @ y - top).max() <= 1e-12 * (1 + np.abs(A.T @ y).max())
    assert np.abs(A @ x - bottom).max() <= 1e-14 * (1 + (np.abs(A) @ np.abs(x)).max())
    monkeypatch.undo()
    monkeypatch.setattr(_kkt, "_schur_solver", lambda h, A_F: None)
    lu_x, lu_y = solve_augmented(H, A, top, bottom)
    assert np.abs(x - lu_x).max() <= 1e-10 * (1 + np.abs(lu_x).max())


def test_augmented_solve_through_S_is_checked_row_by_row():
    # Nearly dependent unit rows (a review's sweep): the refinement from S
    # meets its normwise test with rows of A x = b off by 6e-3 of their
    # terms (|y| ~ 1e14); the row test sends the system to the LU, whose
    # refined rows meet theirs to rounding.
    from qpsolvers_partition import _kkt

    rng = np.random.default_rng(4131)
    m = int(rng.integers(20, 200))
    k = int(rng.integers(m + 1, min(1000 - m, 3 * m) + 1))
    h = 10.0 ** rng.uniform(0, 0, k)
    A = rng.standard_normal((m, k)) * 10.0 ** rng.uniform(-4, 4, k)
    A[-1] = A[0] + A[1] + 1e-6 * rng.standard_normal(k) * np.abs(A[0]).max()
    A /= np.linalg.norm(A, axis=1)[:, None]
    top, bottom = rng.standard_normal(k), rng.standard_normal(m)
    assert m < _kkt.SCHUR_POLISH_MAX_ROWS
    K, rhs = _kkt._DiagonalAugmented(h, A), np.concatenate([top, bottom])

    def rowwise(sol):
        size = np.maximum(K.absolute() @ np.abs(sol) + np.abs(rhs), np.finfo(float).tiny)
        return float((np.abs(K @ sol - rhs) / size).max())

    solve = _kkt._schur_solver(h, A)
    unchecked = _kkt.refine(K, K.absolute(), solve, rhs, solve(rhs))
    assert rowwise(unchecked) > 1e-6
    x, y = solve_augmented(h, A, top, bottom)
    assert rowwise(np.concatenate([x, y])) <= _kkt.ROWWISE_TOL


def test_augmented_solve_with_a_singular_S_falls_back():
    # k >= m free variables but A_F of rank m - 1: S is singular, the
    # consistent system still has its x_F (least squares).
    rng = np.random.default_rng(2)
    k, m = 30, 10
    B = rng.standard_normal((m - 1, k))
    A = np.vstack([B, B[0] + B[1]])
    H = 10.0 ** rng.uniform(-1, 1, k)
    x_true, y_true = rng.standard_normal(k), rng.standard_normal(m)
    solved = solve_augmented(H, A, H * x_true + A.T @ y_true, A @ x_true)
    assert solved is not None
    assert np.abs(solved[0] - x_true).max() <= 1e-10


@pytest.mark.parametrize("shape", [(71, 430), (60, 700), (30, 508), (200, 50)])
def test_weighted_gram_in_blocks_matches_the_product(shape):
    # Dense: in blocks of columns small enough for OpenBLAS's calling thread.
    rng = np.random.default_rng(3)
    A, w = rng.standard_normal(shape), rng.uniform(0.0, 2.0, shape[1])
    S = weighted_gram(A, w)
    exact = (A * w) @ A.T
    assert np.abs(S - exact).max() <= 1e-13 * np.abs(exact).max()


def test_small_sparse_definite_P_is_factored_dense():
    # Below DENSE_P_MAX_N the sparse factorisations cost more than they save.
    base = random_problem(0, 80, 12, load=3.0)
    P = sparse_definite_P(0, 80, 0.03)
    qp = normalize(*with_P(base, P, sparse=True).unpack())
    assert isinstance(qp.P, np.ndarray) and not qp.singular
    dense, sparse = solve(with_P(base, P, sparse=False)), solve(with_P(base, P, sparse=True))
    assert sparse.found and np.abs(sparse.x - dense.x).max() <= 1e-12


@pytest.mark.usefixtures("no_interior_point")
def test_singular_diagonal_P_with_little_slack_goes_to_the_augmented_lagrangian():
    # n - m = 2 and a fifth of the variables without curvature: the proximal
    # loop ended found=False on this one (and on 9 of 18 such staircases;
    # on CONT-101 it took 225 steps, 17-25 s, against 8.4 s).
    problem = staircase_problem(2, 600, per_row=1, flat=0.2)
    sol = solve(problem)
    assert sol.found and "alm" in sol.extras["safeguards"]
    assert "proximal" not in sol.extras["safeguards"]
    _assert_matches_clarabel(problem, sol)


def test_the_gram_plan_of_a_pattern_is_computed_once(monkeypatch):
    # The proximal loop's subproblems share A (rows scaled afresh): the
    # symbolic analysis of A A' ran once per subproblem, 0.7 s each with
    # 2000 inequality rows.
    from qpsolvers_partition import _sparse_schur

    monkeypatch.setattr(_sparse_schur, "_ORDERS", {})
    A = spa.random(600, 900, density=0.004, random_state=3, format="csr")
    first = sparse_gram_plan(A)
    calls = []
    monkeypatch.setattr(_sparse_schur, "_gram_analysis", lambda M: calls.append(M))
    again = sparse_gram_plan(spa.diags(np.linspace(1.0, 2.0, 600)) @ A)
    assert calls == []
    assert (first is None) == (again is None)
    if first is not None:
        np.testing.assert_array_equal(first.order, again.order)
    other = spa.random(600, 900, density=0.004, random_state=4, format="csr")
    sparse_gram_plan(other)
    assert len(calls) == 1


@pytest.mark.parametrize("dependent", [False, True])
def test_refined_solve_goes_through_a_sparse_S_for_a_diagonal_H(monkeypatch, dependent):
    # Many sparse rows beside a positive diagonal H: the L D L' of S alone
    # reaches rounding (K's own factorisations are never made), also when a
    # row repeats another (S singular, the regularised S refined).
    from qpsolvers_partition import _kkt

    rng = np.random.default_rng(7)
    k, m = 700, 600
    A = staircase_rows(m, k, rng)
    if dependent:
        A = spa.csc_matrix(spa.vstack([A[:-1], A[0]]))
    h = 10.0 ** rng.uniform(-2, 2, k)
    x_true = rng.standard_normal(k)
    top, bottom = rng.standard_normal(k), A @ x_true
    assert m >= _kkt.SPARSE_MIN_ROWS

    def no_factor_of_K(*args):
        raise AssertionError("K itself was factored")
        yield

    monkeypatch.setattr(_kkt, "_regularised_solvers", no_factor_of_K)
    x, y = _kkt.refined_solve(h, A, top, bottom, np.zeros(k + m))
    scale = np.abs(h * x).max() + np.abs(A.T @ y).max() + np.abs(top).max()
    assert np.abs(h * x + A.T @ y - top).max() <= 1e-13 * scale
    assert np.abs(A @ x - bottom).max() <= 1e-13 * max(1.0, np.abs(bottom).max())


def test_refinement_stops_once_it_diverges():
    from qpsolvers_partition import _kkt

    K = spa.identity(5, format="csc")
    calls = []

    def unstable(residual):  # each step doubles the error
        calls.append(1)
        return 3.0 * residual

    # From near the solution: the residual grows from 1e-10 of the terms.
    start = np.ones(5) + 1e-10
    assert _kkt.refine(K, abs(K), unstable, np.ones(5), start) is None
    assert len(calls) < 10 < _kkt.REFINE_STEPS


def test_refinement_stops_when_rows_are_met_exactly():
    from qpsolvers_partition import _kkt

    K = spa.identity(4, format="csc")
    calls = []

    def exact(residual):
        calls.append(1)
        return residual.copy()

    sol = _kkt.refine(K, abs(K), exact, np.arange(1.0, 5.0), np.zeros(4))
    assert sol is not None and np.array_equal(sol, np.arange(1.0, 5.0))
    assert len(calls) <= 2  # one step to the exact answer, none wasted after it


def test_refinement_stops_when_its_rate_cannot_reach_the_tolerance():
    from qpsolvers_partition import _kkt

    K = spa.identity(3, format="csc")
    calls = []

    def slow(residual):  # removes 5% of the error a step: 1e-12 needs 400 steps
        calls.append(1)
        return 0.05 * residual

    start = np.ones(3) - 1e-12
    assert _kkt.refine(K, abs(K), slow, np.ones(3), start) is None
    assert len(calls) <= _kkt.RATE_STEPS + 1 < _kkt.REFINE_STEPS

    calls.clear()

    def fast(residual):  # halves the error a step: the tolerance in 7 steps
        calls.append(1)
        return 0.5 * residual

    assert _kkt.refine(K, abs(K), fast, np.ones(3), start) is not None


def test_refinement_stops_when_it_drifts_on_an_inconsistent_system():
    # K = diag(1, 0), rhs = (1, 1e-3): no solution. The regularised inverse
    # moves x_2 by 1e-3 / eps a step while the residual stays at 1e-3; the
    # residual relative to the growing terms falls as 1/k, which the rate
    # test alone followed for all REFINE_STEPS steps (QBANDM's wrong
    # partitions). The drift is reported, and refined_solve then tries no
    # other factorisation.
    from qpsolvers_partition import _kkt

    K = spa.diags([1.0, 0.0], format="csc")
    eps = 1e-12
    calls = []

    def regularised(residual):
        calls.append(1)
        return residual / (K.diagonal() + eps)

    drifted: list = []
    start = np.array([1.0, 1e3])
    rhs = np.array([1.0, 1e-3])
    assert _kkt.refine(K, abs(K), regularised, rhs, start, np.inf, drifted) is None
    assert drifted == [True]
    assert len(calls) <= _kkt.RATE_STEPS + 1

    # Not drift: a residual that moves about (an inaccurate inverse, whose LU
    # fallback may do better) or one that falls, whatever the solution does.
    growing = [(r, 2.0**k) for k, r in enumerate([1.0, 3.0, 0.3, 2.0, 0.5, 1.5])]
    assert not _kkt._drifting(growing)
    assert not _kkt._drifting([(0.9**k, 2.0**k) for k in range(6)])
    assert _kkt._drifting([(1.0, 2.0**k) for k in range(6)])

    # Consistent systems: the same one with a solution, from off it; and one
    # converging slowly (0.9 a step) from zero while its solution grows
    # (a review: taken for drift by "the residual did not halve").
    consistent: list = []
    sol = _kkt.refine(K, abs(K), regularised, np.array([1.0, 0.0]), start, np.inf, consistent)
    assert sol is not None and sol[0] == 1.0 and sol[1] == 1e3 and not consistent
    slow = spa.diags([1.0, eps / 9.0], format="csc")

    def slow_inverse(residual):
        return residual / (slow.diagonal() + eps)

    rhs = np.array([0.01, 1e-13])
    sol = _kkt.refine(slow, abs(slow), slow_inverse, rhs, np.zeros(2), np.inf, consistent)
    assert sol is not None and not consistent
    assert np.abs(slow @ sol - rhs).max() <= 1e-14 * max(1.0, np.abs(sol).max())


def test_an_inconsistent_partition_system_costs_one_factorisation(monkeypatch):
    from qpsolvers_partition import _kkt

    rng = np.random.default_rng(3)
    k, m = 40, 30
    A = spa.random(m, k, density=0.2, random_state=rng, format="csc") + spa.eye(m, k)
    A = spa.csc_matrix(spa.vstack([A, A[0]]))  # a repeated row ...
    H = spa.diags(rng.uniform(1.0, 2.0, k)) @ spa.eye(k)
    top = rng.standard_normal(k)
    bottom = A @ rng.standard_normal(k)
    bottom[-1] += 1e-3  # ... with another right-hand side: inconsistent
    made = []
    original = _kkt._regularised_solvers

    def counted(*args):
        for solver in original(*args):
            made.append(1)
            yield solver

    monkeypatch.setattr(_kkt, "_regularised_solvers", counted)
    start = np.ones(k + m + 1)  # an iterate's, not zero (the drift needs a size)
    assert _kkt.refined_solve(spa.csc_matrix(H), A, top, bottom, start) is None
    assert len(made) == 1


def test_a_sparse_P_with_an_empty_row_is_not_factored_to_find_it_singular(monkeypatch):
    # Large LP-like P (curvature on a few variables): the definiteness test
    # stops at the empty rows, and the semidefinite one factors the rest.
    from qpsolvers_partition import _sparse_curvature as sc
    from qpsolvers_partition._validation import SINGULAR_TOL, SYMMETRY_TOL

    n = 600
    diagonal = np.zeros(n)
    diagonal[:50] = np.linspace(1.0, 2.0, 50)
    P = spa.diags(diagonal, format="csc") + spa.csc_matrix(
        ([0.1, 0.1], ([0, 1], [1, 0])), shape=(n, n)
    )
    P.eliminate_zeros()
    factored = []
    original = sc._positive_ldl

    def counted(M):
        factored.append(M.shape[0])
        return original(M)

    monkeypatch.setattr(sc, "_positive_ldl", counted)
    assert sc.definite_part(P, SYMMETRY_TOL, SINGULAR_TOL) is None
    assert factored == []
    assert sc.semidefinite_part(P, SYMMETRY_TOL, SINGULAR_TOL) is not None
    assert factored == [50]
    qp = normalize(P, np.ones(n), A=np.ones((1, n)), b=np.ones(1), lb=np.zeros(n))
    assert qp.singular and spa.issparse(qp.P)


def test_a_drift_at_one_shift_leaves_the_smaller_shifts_to_try():
    # A consistent system whose refinement at the shift 1e-8 stands still
    # (rows 0 and 1 nearly dependent, multipliers of 1e6: the rate there is
    # near 1) while the solution runs off: drift, but the factorisations at
    # 1e-12 that follow solve it (a review's reproducer; refined_solve gave
    # up after the first drift).
    from qpsolvers_partition import _kkt

    rng = np.random.default_rng(2)
    m, k, delta = 500, 520, 1e-6
    A = spa.lil_matrix(spa.eye(m, k))
    A[1, 0], A[1, 1] = 1.0, delta
    A = spa.csc_matrix(A)
    h = rng.uniform(1.0, 2.0, k)
    x, y = rng.standard_normal(k), rng.standard_normal(m)
    y[:2] = np.array([1.0, -1.0]) / delta
    top, bottom = h * x + A.T @ y, A @ x
    drifts = []
    original = _kkt._drifting

    def recorded(path):
        drifted = original(path)
        drifts.extend([True] if drifted else [])
        return drifted

    import unittest.mock

    with unittest.mock.patch.object(_kkt, "_drifting", recorded):
        solved = _kkt.refined_solve(h, A, top, bottom, np.concatenate([x + 1e-3, np.zeros(m)]))
    assert drifts and solved is not None
    # refine's own test: the residual of the whole system against its terms.
    x_F, y_F = solved
    residual = np.concatenate([h * x_F + A.T @ y_F - top, A @ x_F - bottom])
    terms = np.concatenate([np.abs(h * x_F) + abs(A).T @ np.abs(y_F), abs(A) @ np.abs(x_F)])
    rhs = np.abs(np.concatenate([top, bottom]))
    assert np.abs(residual).max() <= _kkt.REFINE_TOL * max(1.0, (terms + rhs).max())


@pytest.mark.parametrize("fmt", ["csr", "csc", "coo", "dense"])
@pytest.mark.parametrize("index", [np.int32, np.int64])
def test_products_without_scipys_dispatch_are_its_products_to_the_last_bit(fmt, index):
    # The closures of _sparse_products call scipy's own loops: the same bits
    # as M @ x and M.T @ y, for both index widths; COO and dense go through @.
    from qpsolvers_partition._sparse_products import times, times_transpose

    rng = np.random.default_rng(3)
    M = spa.random(40, 70, 0.1, format="csr", random_state=4)
    M.data *= 10.0 ** rng.uniform(-8, 8, M.nnz)
    M = M.toarray() if fmt == "dense" else M.asformat(fmt)
    if fmt in ("csr", "csc"):
        M.indptr, M.indices = M.indptr.astype(index), M.indices.astype(index)
    x, y = rng.standard_normal(70), rng.standard_normal(40)
    assert np.array_equal(times(M)(x), M @ x)
    assert np.array_equal(times_transpose(M)(y), M.T @ y)
    assert np.array_equal(times(M)(x[::-1][::-1]), M @ x)
    if fmt in ("csr", "csc"):
        with pytest.raises(ValueError, match="70 entries"):
            times(M)(y)


@pytest.mark.parametrize("compiled", [True, False])
def test_the_definiteness_test_gives_the_same_verdicts_by_either_factorisation(
    compiled, monkeypatch
):
    # The compiled L D L' in an AMD order (where built) and SuperLU's: the
    # same verdict on definite, singular, indefinite and badly conditioned P.
    from qpsolvers_partition import _sparse_curvature as sc
    from qpsolvers_partition._validation import SINGULAR_TOL, SYMMETRY_TOL

    if compiled and sc.SymbolicLDL is None:
        pytest.skip("the compiled kernels are not built")
    if not compiled:
        monkeypatch.setattr(sc, "SymbolicLDL", None)
    n = 500
    B = spa.random(n, n, 0.01, format="csc", random_state=9)
    definite = spa.csc_matrix(B @ B.T + spa.eye(n))
    assert sc.definite_part(definite, SYMMETRY_TOL, SINGULAR_TOL) is not None
    # A path graph's Laplacian: no empty row, singular (the constant vector).
    middle = np.r_[1.0, 2.0 * np.ones(n - 2), 1.0]
    laplacian = spa.diags([-np.ones(n - 1), middle, -np.ones(n - 1)], [-1, 0, 1], format="csc")
    assert sc.definite_part(laplacian, SYMMETRY_TOL, SINGULAR_TOL) is None
    # A positive diagonal, and a 2 x 2 block [[1, 2], [2, 1]] with eigenvalue -1.
    block = spa.csc_matrix(([2.0, 2.0], ([3, 7], [7, 3])), shape=(n, n))
    indefinite = spa.csc_matrix(spa.eye(n) + block)
    assert sc.definite_part(indefinite, SYMMETRY_TOL, SINGULAR_TOL) is None
    assert sc.semidefinite_part(indefinite, SYMMETRY_TOL, SINGULAR_TOL) is None
    assert sc.semidefinite_part(laplacian, SYMMETRY_TOL, SINGULAR_TOL) is not None
    # Definite in exact arithmetic, but a reciprocal condition below SINGULAR_TOL.
    scales = np.ones(n)
    scales[0] = 1e-20
    badly = spa.csc_matrix(spa.diags(scales) + 1e-12 * spa.eye(n, k=1) + 1e-12 * spa.eye(n, k=-1))
    assert sc.definite_part(badly, SYMMETRY_TOL, SINGULAR_TOL) is None
