"""A weakly nonconvex P: answers checked against exhaustive face enumeration and a convex peer."""

import itertools

import numpy as np
import pytest
import qpsolvers
import scipy.linalg as sla
import scipy.sparse as spa
from hypothesis import given, settings
from hypothesis import strategies as st
from problems import solve

from comparisons.corpora import maros
from qpsolvers_partition._validation import NONCONVEX_TOL
from qpsolvers_partition.sequence import PartitionSolver

PEER = "clarabel" if "clarabel" in qpsolvers.available_solvers else None


def weakly_nonconvex_P(rng, n: int, low: float) -> np.ndarray:
    """A P with 1..n-1 eigenvalues at -low of the largest, the rest in [0.1, 10]."""
    Q = np.linalg.qr(rng.standard_normal((n, n)))[0]
    lam = rng.uniform(0.1, 10.0, n)
    k = int(rng.integers(1, n))
    lam[:k] = -low * lam[k:].max()
    P = Q @ np.diag(lam) @ Q.T
    return 0.5 * (P + P.T)


def box_problem(
    seed: int, n: int, m: int, low: float, G_rows: int = 0, kind: str = "generic"
) -> qpsolvers.Problem:
    """Generic q and box; or degenerate: q = 0 with lb = 0 (x = 0 optimal, free
    variables at a bound), or q = -P ub (a vertex with z = 0 at the bounds)."""
    rng = np.random.default_rng(seed)
    P = weakly_nonconvex_P(rng, n, low)
    q = rng.standard_normal(n)
    lb = rng.uniform(-2.0, 0.0, n)
    ub = lb + rng.uniform(0.1, 2.0, n)
    if kind == "zero":
        q, lb, ub = np.zeros(n), np.zeros(n), ub - lb
    elif kind == "vertex":
        q = -P @ ub
    x0 = rng.uniform(lb, ub)
    A = rng.standard_normal((m, n)) if m else None
    G = rng.standard_normal((G_rows, n)) if G_rows else None
    h = G @ x0 + rng.uniform(0.0, 0.5, G_rows) if G_rows else None
    return qpsolvers.Problem(P, q, G, h, A, None if A is None else A @ x0, lb, ub)


def global_minimum(problem: qpsolvers.Problem) -> tuple[float, np.ndarray]:
    """Exhaustive: the best stationary point of every face of the box (3^n faces)."""
    P, q, A, b, lb, ub = problem.P, problem.q, problem.A, problem.b, problem.lb, problem.ub
    n, m = q.size, 0 if A is None else A.shape[0]
    best = (np.inf, None)
    for face in itertools.product((0, 1, 2), repeat=n):
        face = np.array(face)
        F = face == 2
        x = np.where(face == 0, lb, ub).astype(float)
        k = int(F.sum())
        K = np.zeros((k + m, k + m))
        K[:k, :k] = P[np.ix_(F, F)]
        rhs = -q[F] - P[np.ix_(F, ~F)] @ x[~F]
        if m:
            K[:k, k:], K[k:, :k] = A[:, F].T, A[:, F]
            rhs = np.concatenate([rhs, b - A[:, ~F] @ x[~F]])
        if k + m:
            try:
                x[F] = np.linalg.solve(K, rhs)[:k]
            except np.linalg.LinAlgError:
                continue
        feasible = (x >= lb - 1e-12).all() and (x <= ub + 1e-12).all()
        if feasible and (not m or np.abs(A @ x - b).max() <= 1e-10):
            f = 0.5 * x @ P @ x + q @ x
            if f < best[0]:
                best = (f, x)
    return best


def smallest_convexification(P: np.ndarray, x: np.ndarray) -> float:
    """min eps with P + eps (I - xx'/|x|^2) >= 0, in a basis (x_hat, W) of R^n (eps I at 0)."""
    if not x.any():
        return max(0.0, -np.linalg.eigvalsh(P).min())
    x_hat = x / np.linalg.norm(x)
    W = sla.null_space(x_hat[None, :])
    a = x_hat @ P @ x_hat
    if a <= 0.0:
        return np.inf
    g = W.T @ P @ x_hat
    return max(0.0, -np.linalg.eigvalsh(W.T @ P @ W - np.outer(g, g) / a).min())


def assert_certificate(P: np.ndarray, sol: qpsolvers.Solution) -> float:
    """The documented certificate, checked independently of the solver's own computation."""
    top = np.abs(np.linalg.eigvalsh(P)).max()
    eps = sol.extras["convexification"]
    assert eps <= NONCONVEX_TOL * top
    assert smallest_convexification(P, sol.x) <= eps * (1 + 1e-6) + 1e-14 * top
    return eps


def test_values_is_solved_with_a_certificate():
    # VALUES: a truncated Gaussian kernel, eigenvalues down to -1.27e-5 of 10.8.
    (bp,) = maros.load(max_n=100_000, names={"VALUES"})
    sol = solve(bp.problem)
    assert sol.found and sol.extras["safeguards"] == ["weakly_convex"]
    assert max(sol.primal_residual(), sol.dual_residual(), sol.duality_gap()) <= 1e-12
    assert abs(sol.obj - bp.ref_obj) <= 1e-7  # published to 8 digits
    eps = assert_certificate(bp.problem.P.toarray(), sol)
    assert eps <= 1.5e-5


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(2, 6),
    m=st.integers(0, 2),
    low=st.sampled_from([1e-9, 1e-7, 1e-6]),
    kind=st.sampled_from(["generic", "generic", "zero", "vertex"]),
)
def test_found_answers_carry_the_certificate_and_its_bound(seed, n, m, low, kind):
    problem = box_problem(seed, n, min(m, n - 1), low, kind=kind)
    sol = solve(problem)
    if not sol.found:
        assert sol.extras["status"] in ("nonconvex", "max_iter")
        return
    best, _ = global_minimum(problem)
    assert max(sol.primal_residual(), sol.dual_residual(), sol.duality_gap()) <= 1e-10
    eps = assert_certificate(problem.P, sol)
    # The documented bound on the objective: within eps/2 max |x'|^2 of the minimum.
    radius = np.sum(np.maximum(problem.lb**2, problem.ub**2))
    assert best - 1e-12 <= sol.obj <= best + 0.5 * eps * radius + 1e-12


def test_rates_against_enumeration():
    # 200 fixed problems, a quarter of each degenerate kind. Measured: 154
    # found, 145 of them the global minimum to 1e-12 (the others, at x = 0 or
    # at a stationary vertex, are local minima within the bound above); 46
    # refused, in 44 of which the global minimiser itself has no
    # certificate. The two left, P with eigenvalues at -1e-9 of the largest
    # (flat directions), ran out of proximal steps. The thresholds leave
    # room for other rounding; they are rates, not tolerances.
    found = exact = refused_certifiable = 0
    for seed in range(200):
        rng = np.random.default_rng(seed)
        n, m = int(rng.integers(2, 7)), int(rng.integers(0, 3))
        kind = ["generic", "generic", "zero", "vertex"][seed % 4]
        problem = box_problem(seed, n, min(m, n - 1), [1e-9, 1e-7, 1e-6][seed % 3], kind=kind)
        best, x_best = global_minimum(problem)
        sol = solve(problem)
        top = np.abs(np.linalg.eigvalsh(problem.P)).max()
        if sol.found:
            found += 1
            exact += sol.obj <= best + 1e-12 * max(1.0, abs(best))
        elif smallest_convexification(problem.P, x_best) <= NONCONVEX_TOL * top:
            refused_certifiable += 1
    assert found >= 150 and exact >= 140 and refused_certifiable <= 3


@pytest.mark.skipif(PEER is None, reason="needs clarabel")
@pytest.mark.parametrize("seed", range(12))
def test_with_inequalities_and_sparse_P_the_convexified_problem_agrees_with_a_peer(seed):
    problem = box_problem(seed, 4 + seed % 9, seed % 3, 1e-8, G_rows=1 + seed % 5)
    P = problem.P
    if seed % 2:
        problem.P = spa.csc_matrix(P)
    sol = solve(problem)
    assert sol.found, sol.extras
    assert max(sol.primal_residual(), sol.dual_residual(), sol.duality_gap()) <= 1e-10
    eps = assert_certificate(P, sol)
    x_hat = sol.x / np.linalg.norm(sol.x)
    convex = P + eps * (np.eye(P.shape[0]) - np.outer(x_hat, x_hat))
    convex = 0.5 * (convex + convex.T) + 1e-13 * np.abs(P).max() * np.eye(P.shape[0])
    peer = qpsolvers.solve_problem(
        qpsolvers.Problem(convex, *problem.unpack()[1:]),
        solver=PEER,
        tol_gap_abs=1e-11,
        tol_gap_rel=1e-11,
        tol_feas=1e-11,
    )
    assert peer.found

    def objective(x):
        return 0.5 * x @ convex @ x + problem.q @ x

    assert abs(objective(sol.x) - objective(peer.x)) <= 1e-8


def test_a_saddle_point_escapes_to_the_box_and_a_nonconvex_minimum_is_refused():
    # A zero diagonal entry coupled to another: eigenvalue -1.3e-6 of 1.5.
    # x = 0 is a KKT point and a saddle; the minimiser, at x1 = -1, has
    # x'Px < 0, which no convex P + E with Ex = 0 allows.
    P = np.array([[0.0, 1e-3, 0.0], [1e-3, 1.0, 0.5], [0.0, 0.5, 1.0]])
    box = dict(lb=-np.ones(3), ub=np.ones(3))
    sol = solve(qpsolvers.Problem(P, np.zeros(3), **box))
    assert not sol.found and sol.extras["status"] == "nonconvex"
    # With a linear term the minimiser is convex enough: found, and global.
    q = np.array([0.1, -0.2, 0.3])
    problem = qpsolvers.Problem(P, q, lb=-np.ones(3), ub=2 * np.ones(3))
    sol = solve(problem)
    assert sol.found
    assert abs(sol.obj - global_minimum(problem)[0]) <= 1e-12
    assert_certificate(P, sol)


def assert_unbounded(problem: qpsolvers.Problem) -> None:
    """found=False, dual_infeasible, and a unit max-norm d along which f falls without limit."""
    sol = solve(problem)
    assert not sol.found and sol.extras["status"] == "dual_infeasible"
    d, P = sol.extras["certificate"], problem.P
    assert np.abs(d).max() == pytest.approx(1.0)
    assert d @ P @ d < 0.0 or (np.abs(P @ d).max() <= 1e-12 and problem.q @ d < 0.0)
    for bound, blocked in ((problem.lb, d < 0.0), (problem.ub, d > 0.0)):
        if bound is not None:
            assert not (np.isfinite(bound) & blocked & (np.abs(d) > 1e-9)).any()


def test_negative_curvature_without_bounds_is_unbounded():
    P = np.array([[0.0, 1e-3, 0.0], [1e-3, 1.0, 0.5], [0.0, 0.5, 1.0]])
    assert_unbounded(qpsolvers.Problem(P, np.zeros(3)))
    # A generic q: the saddle point is far away (1e7) and the iterates run off.
    rng = np.random.default_rng(1)
    Q = np.linalg.qr(rng.standard_normal((4, 4)))[0]
    P = Q @ np.diag([-1e-7, 1.0, 2.0, 3.0]) @ Q.T
    assert_unbounded(qpsolvers.Problem(0.5 * (P + P.T), rng.standard_normal(4)))
    # A variable without curvature and a linear term: Pd = 0, q'd < 0.
    P = np.array([[1.0, 1e-3, 0.0], [1e-3, 0.0, 0.0], [0.0, 0.0, 0.0]])
    assert_unbounded(qpsolvers.Problem(P, np.array([0.1, 0.2, 1.0])))
    # Bounded on one side only: the certificate points the free way.
    e, f = np.array([1.0, 1.0]) / np.sqrt(2), np.array([1.0, -1.0]) / np.sqrt(2)
    P = -1e-7 * np.outer(e, e) + np.outer(f, f)
    assert_unbounded(qpsolvers.Problem(P, np.zeros(2), lb=-np.ones(2), ub=np.full(2, np.inf)))


@pytest.mark.parametrize("with_G", [False, True])
def test_free_variables_at_a_bound_do_not_block_the_certificate(with_G):
    # q = 0, lb = 0: x = 0 is the global minimum, its free variables sit at
    # their bound (z = 0), and the eigenvector of -1e-7 points out of the box.
    # The escape step was blocked at once there, 200 times over.
    rng = np.random.default_rng(0)
    Q = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    P = Q @ np.diag([-1e-7, 1.0, 2.0]) @ Q.T
    P = 0.5 * (P + P.T)
    if with_G:
        problem = qpsolvers.Problem(P, np.zeros(3), -np.eye(3), np.zeros(3), lb=-np.ones(3))
    else:
        problem = qpsolvers.Problem(P, np.zeros(3), lb=np.zeros(3), ub=np.ones(3))
    sol = solve(problem)
    assert sol.found and sol.extras["proximal_iterations"] <= 5
    assert np.abs(sol.x).max() <= 1e-15
    assert sol.extras["convexification"] == pytest.approx(1e-7, rel=1e-6)


def test_huge_data_does_not_overflow_the_certificate():
    rng = np.random.default_rng(1)
    Q = np.linalg.qr(rng.standard_normal((4, 4)))[0]
    P = Q @ np.diag([-1e-7, 1.0, 2.0, 3.0]) @ Q.T
    P = 1e200 * 0.5 * (P + P.T)
    problem = qpsolvers.Problem(P, 1e200 * rng.standard_normal(4), lb=-np.ones(4), ub=np.ones(4))
    sol = solve(problem)
    assert sol.found
    assert sol.extras["convexification"] <= NONCONVEX_TOL * np.abs(np.linalg.eigvalsh(P)).max()


def test_the_solver_object_keeps_the_analysis_of_a_weakly_nonconvex_P():
    problem = box_problem(3, 6, 1, 1e-7)
    solver = PartitionSolver()
    first = solver.solve(problem)
    analysis = solver._curvature
    second = solver.solve(problem)
    assert first.found and second.found
    assert analysis[3] > 0.0 and solver._curvature[3] == analysis[3]
    assert solver._curvature[1] is analysis[1]  # P analysed once, not copied again
    np.testing.assert_allclose(second.x, first.x, rtol=0, atol=1e-14)


@pytest.mark.parametrize("seed", range(4))
def test_a_small_sparse_A_gives_the_dense_answer(seed, monkeypatch):
    # Small problems are densified on the weakly convex path (no sparse
    # objects in its subproblems and polishes): a sparse A gives the dense
    # A's answer bit for bit, and reaches the subproblems dense.
    from qpsolvers_partition import _weakly_convex

    problem = box_problem(seed, 12, 3, 1e-7)
    sparse = qpsolvers.Problem(
        problem.P, problem.q, A=spa.csc_matrix(problem.A), b=problem.b,
        lb=problem.lb, ub=problem.ub,
    )  # fmt: skip
    seen = []
    original = _weakly_convex.solve_dual

    def recorded(qp, *args, **kwargs):
        seen.append(spa.issparse(qp.A))
        return original(qp, *args, **kwargs)

    monkeypatch.setattr(_weakly_convex, "solve_dual", recorded)
    a, b = solve(problem), solve(sparse)
    assert a.found and b.found and "weakly_convex" in b.extras["safeguards"]
    assert seen and not any(seen)
    assert np.array_equal(a.x, b.x)
