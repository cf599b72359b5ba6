"""The augmented Lagrangian first attempt for a non-diagonal P (``_alm``)."""

import dataclasses

import numpy as np
import pytest
import qpsolvers
import scipy.sparse as spa
import scipy.sparse.linalg as spla
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize_scalar

import qpsolvers_partition  # noqa: F401 - registers "partition"
from comparisons.corpora import maros
from qpsolvers_partition import _alm, _alm_system
from qpsolvers_partition._alm_system import NewtonSystem


@pytest.fixture(autouse=True)
def _augmented_lagrangian_reached(no_interior_point):
    """The interior point method runs before the augmented Lagrangian: it is off here."""


def _phi(qp, P, A, x, y, z, sigma, tau, rho, anchor):
    w = x + z / tau
    shifted = A @ x - qp.b + y / sigma
    return (
        0.5 * x @ (P @ x)
        + qp.q @ x
        + 0.5 * rho * np.sum((x - anchor) ** 2)
        + 0.5 * np.sum(sigma * shifted**2)
        + 0.5 * tau * np.sum((w - np.clip(w, qp.lb, qp.ub)) ** 2)
    )


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 12), m=st.integers(0, 5))
def test_exact_step_minimises_phi_along_the_direction(seed, n, m):
    rng = np.random.default_rng(seed)
    L = rng.standard_normal((n, max(1, n // 2)))
    P = spa.csc_matrix(L @ L.T)
    A = spa.csc_matrix(rng.standard_normal((m, n)))
    lb = np.where(rng.random(n) < 0.2, -np.inf, -rng.random(n))
    ub = np.where(rng.random(n) < 0.2, np.inf, rng.random(n))
    qp = dataclasses.make_dataclass("QP", ["q", "b", "lb", "ub"])(
        rng.standard_normal(n), rng.standard_normal(m), lb, ub
    )
    x, anchor = rng.standard_normal(n), rng.standard_normal(n)
    y, z = rng.standard_normal(m), rng.standard_normal(n)
    sigma, tau, rho = 10.0 ** rng.uniform(-1, 3, m), 10.0 ** rng.uniform(-1, 3), 1e-3
    d = rng.standard_normal(n)
    w = x + z / tau

    def smooth(s):  # phi without its bound terms, along d
        box = 0.5 * tau * np.sum((w + s * d - np.clip(w + s * d, lb, ub)) ** 2)
        return _phi(qp, P, A, x + s * d, y, z, sigma, tau, rho, anchor) - box

    h = 1e-2  # the smooth part is quadratic: central differences are exact
    slope = (smooth(h) - smooth(-h)) / (2 * h)
    curvature = (smooth(h) - 2 * smooth(0.0) + smooth(-h)) / h**2
    full_slope = (
        _phi(qp, P, A, x + 1e-7 * d, y, z, sigma, tau, rho, anchor)
        - _phi(qp, P, A, x - 1e-7 * d, y, z, sigma, tau, rho, anchor)
    ) / 2e-7
    if full_slope > 0:  # the Newton direction is one of descent
        d, slope = -d, -slope
    t = _alm._exact_step(w, d, lb, ub, tau, slope, curvature)

    def along(s):
        return _phi(qp, P, A, x + s * d, y, z, sigma, tau, rho, anchor)

    assert t >= 0.0
    best = minimize_scalar(along, bounds=(0.0, 10 * (1 + t)), method="bounded")
    scale = 1.0 + abs(along(0.0))
    assert along(t) <= best.fun + 1e-6 * scale


def _solve_maros(name: str) -> qpsolvers.Solution:
    (bp,) = maros.load(max_n=100_000, names={name})
    sol = qpsolvers.solve_problem(bp.problem, solver="partition")
    assert sol.found
    assert "alm" in sol.extras["safeguards"]
    return sol


@pytest.mark.parametrize("seed", range(5))
def test_newton_system_reuses_its_structure_exactly(seed):
    # Pattern and fill-reducing order are built at the first step; later
    # steps with other diagonals must solve the system they are given.
    rng = np.random.default_rng(seed)
    n, m = 40, 15
    F = spa.random(n, 8, density=0.3, random_state=seed, format="csc")
    P = spa.csc_matrix(F @ F.T)  # semidefinite, with some zero diagonal entries
    A = spa.random(m, n, density=0.15, random_state=seed + 100, format="csc")
    system = NewtonSystem(P, A)
    for _ in range(4):
        # Well conditioned, so that a wrong entry shows and rounding does not.
        shift = rng.uniform(1.0, 100.0, n)
        sigma = 10.0 ** rng.uniform(0, 3, m)
        grad = rng.standard_normal(n)
        d = system.direction(shift, sigma, grad)
        K = spa.bmat([[P + spa.diags(shift), A.T], [A, spa.diags(-1.0 / sigma)]], format="csc")
        expected = spla.spsolve(K, np.concatenate([-grad, np.zeros(m)]))[:n]
        assert np.abs(d - expected).max() <= 1e-12 * np.abs(expected).max()
    assert system.order is not None  # the later steps did reuse the order


@pytest.mark.parametrize("seed", range(3))
def test_newton_system_low_rank_steps_solve_their_system(seed):
    # A few diagonal entries change between steps (bounds entering or leaving
    # the active set): the last factor and Woodbury's formula must give the
    # same direction as a fresh factorisation of the new matrix.
    rng = np.random.default_rng(seed)
    n, m = 40, 15
    F = spa.random(n, 8, density=0.3, random_state=seed, format="csc")
    P = spa.csc_matrix(F @ F.T)
    A = spa.random(m, n, density=0.15, random_state=seed + 100, format="csc")
    system = NewtonSystem(P, A)
    shift = rng.uniform(1.0, 100.0, n)
    sigma = 10.0 ** rng.uniform(0, 3, m)
    factorisations = 0
    for step in range(8):
        if step:
            changed = rng.choice(n, size=int(rng.integers(1, 4)), replace=False)
            shift = shift.copy()
            shift[changed] += rng.choice([-1.0, 1.0], changed.size) * 0.5 * shift[changed]
        grad = rng.standard_normal(n)
        before = system._solve
        d = system.direction(shift, sigma, grad)
        factorisations += system._solve is not before
        K = spa.bmat([[P + spa.diags(shift), A.T], [A, spa.diags(-1.0 / sigma)]], format="csc")
        expected = spla.spsolve(K, np.concatenate([-grad, np.zeros(m)]))[:n]
        assert np.abs(d - expected).max() <= 1e-11 * np.abs(expected).max()
    assert factorisations < 8 and system._columns  # the later steps were updates


# Each solved by the augmented Lagrangian path, to qpbenchmark's high accuracy:
# - CVXQP2_M: P semidefinite with 6968 nonzeros in 1000 x 1000. The lifted
#   partitioning loop built a dense 1250-row Schur complement per dual step
#   and did not finish in 10 s; the sparse Newton steps take 0.4 s.
# - GOULDQP2: half the diagonal of P is zero. Its Newton solves need 100-300
#   steps (a few bounds change per step); with the inner tolerance shrinking
#   only with a stalled outer residual (5e-2), the iteration gave up and the
#   proximal loop took 9 s.
# - QSCSD8: its iterates reach a relative 3e-11, but 50-80 variables sit at a
#   bound with z = 0 and the polish of their partitions leaves the box; the
#   crossover's active-set steps on the original problem reach an exact one.
#   That is a knife edge: from the 4th iterate (2264 bounds fixed) the
#   crossover takes 20 steps, from the iterates that the compiled L D L'
#   rounds to (2262 and 2263 fixed) it runs out of its 50 steps (one bound
#   fixed per step, then 30-50 wrong signs freed at once, and back), and
#   the proximal loop solves it in 4.5 s instead of 0.8 s. The mechanism is
#   tested with SuperLU's factors, whose rounding reaches it.
@pytest.mark.parametrize(
    "name, how",
    [("CVXQP2_M", "exact_polish"), ("GOULDQP2", "exact_polish"), ("QSCSD8", "crossover")],
)
def test_maros_problems_solved_by_the_augmented_lagrangian(name, how, monkeypatch):
    if name == "QSCSD8":
        monkeypatch.setattr(_alm_system, "SymbolicLDL", None)
    sol = _solve_maros(name)
    assert how in sol.extras["safeguards"]
    assert max(sol.primal_residual(), sol.dual_residual(), sol.duality_gap()) <= 1e-9


def test_a_degenerate_vertex_is_polished_to_rounding():
    # CVXQP1_M: A_F has rank 495 for 500 rows at the solution, and |y| reaches
    # 2e5, so the gap is the primal residual times 2e5. Refinement with a
    # regularisation of 1e-8 (of max |K|) gained 0.85 a step and stopped at
    # 1.4e-12 (a gap of 1.3e-7, 6e-14 of its terms of 2e6); 1e-12 reaches
    # rounding in four steps. Rounding is measured against the terms: the
    # absolute gap is 2-3 units in the last place of 2e6, 0.7e-9 with two
    # BLAS threads and 1.17e-9 with one (an absolute 1e-9 failed on one core).
    sol = _solve_maros("CVXQP1_M")
    kkt = sol.extras["kkt"]
    assert sol.primal_residual() <= 1e-14
    assert max(kkt["dual_residual_rel"], kkt["duality_gap_rel"]) <= 5e-15
    assert np.isclose(kkt["duality_gap"], sol.duality_gap(), rtol=0.5, atol=1e-12)


def _dense_convex_problem(seed: int, n: int = 30, m: int = 8):
    rng = np.random.default_rng(seed)
    F = rng.standard_normal((n, n // 3))
    P = F @ F.T + 0.1 * np.eye(n)
    A = rng.standard_normal((m, n))
    b = A @ rng.uniform(0.2, 0.8, n)
    q = 3.0 * rng.standard_normal(n)
    return qpsolvers.Problem(P, q, A=A, b=b, lb=np.zeros(n), ub=np.ones(n))


def _perturbed_partition(seed: int):
    """A problem, its solution, and its exact partition with four variables moved."""
    from qpsolvers_partition._box import Partition

    problem = _dense_convex_problem(seed)
    exact = qpsolvers.solve_problem(problem, solver="daqp", primal_tol=1e-12)
    assert exact.found
    fixed = (exact.x <= 1e-9) | (exact.x >= 1 - 1e-9)
    lower, upper = fixed & (exact.x < 0.5), fixed & (exact.x >= 0.5)
    # Two fixed variables freed (their solve leaves the box: the primal
    # steps fix them again) and two free ones fixed at their nearer bound
    # (their multipliers get the wrong sign: the dual steps free them).
    rng = np.random.default_rng(seed)
    for i in rng.choice(np.flatnonzero(fixed), size=2, replace=False):
        lower[i] = upper[i] = False
    for i in rng.choice(np.flatnonzero(~fixed), size=2, replace=False):
        (lower if exact.x[i] < 0.5 else upper)[i] = True
    return problem, exact, Partition(lower, upper)


def test_crossover_reaches_the_exact_partition_from_a_few_bounds_away():
    from qpsolvers_partition._crossover import crossover
    from qpsolvers_partition._validation import normalize

    # Active-set steps can cycle or run into a partition without solution:
    # the crossover is a heuristic whose answers are checked, not a method
    # that always converges. Measured: 39 of these 40 (seed 21 fails).
    reached = 0
    for seed in range(40):
        problem, exact, start = _perturbed_partition(seed)
        qp = normalize(*problem.unpack())
        found = crossover(qp, exact.x, start, exact.y, 1e-12)
        if found is None:
            continue
        x, y, part, residual, _ = found
        assert residual <= 1e-12
        assert np.abs(x - exact.x).max() <= 1e-7
        reached += 1
    assert reached >= 36


def test_crossover_on_inconsistent_rows_stops_after_a_few_solves(monkeypatch):
    # A duplicated row whose b is off by 1e-6: no partition has a solution,
    # so every sign looks right; the weakest bound is freed only a few times
    # (without the cap a review measured 24-41 exact solves per crossover).
    # The one-free repair adds, once per crossover, direct solves (no
    # refinement, y not given; at most REPAIR_CANDIDATES from each of its
    # three orders) and REPAIR_REFINED refined ones.
    from qpsolvers_partition import _crossover
    from qpsolvers_partition._validation import normalize

    problem, exact, start = _perturbed_partition(0)
    A = np.vstack([problem.A, problem.A[:1]])
    b = np.concatenate([problem.b, problem.b[:1] + 1e-6 * (1.0 + abs(problem.b[0]))])
    qp = normalize(problem.P, problem.q, None, None, A, b, problem.lb, problem.ub)
    solves = []
    original = _crossover.solve_on_partition

    def counting(*args):
        solves.append(args[3] is not None)
        return original(*args)

    monkeypatch.setattr(_crossover, "solve_on_partition", counting)
    y = np.concatenate([exact.y, [0.0]])
    assert _crossover.crossover(qp, exact.x, start, y, 1e-12) is None
    assert sum(solves) <= 5 + _crossover.REPAIR_REFINED  # refined solves
    assert len(solves) - sum(solves) <= 3 * _crossover.REPAIR_CANDIDATES


def _cont050() -> qpsolvers.Problem:
    return next(iter(maros.load(max_n=5000, names={"CONT-050"}))).problem


def test_rank_deficient_first_step_leaves_the_dual_iteration():
    # CONT-050: m = 2401 sparse rows, n - m = 196, and the first dual step
    # fixes 421 variables: S is singular by its rank (deficit 225).
    from qpsolvers_partition._active_set import RANK_DEFICIENT, Settings, solve_dual
    from qpsolvers_partition._validation import normalize

    qp = normalize(*_cont050().unpack())
    assert solve_dual(qp, Settings(), rank_exit=True).status == RANK_DEFICIENT
    # Without the exit (a warm start, or the fallback) it goes on and solves.
    assert solve_dual(qp, Settings()).status == "optimal"


def test_rank_deficient_problem_solved_by_alm_matches_dual_iteration():
    problem = _cont050()
    sol = qpsolvers.solve_problem(problem, solver="partition")
    assert sol.found and "alm" in sol.extras["safeguards"]
    assert max(sol.primal_residual(), sol.dual_residual(), sol.duality_gap()) <= 1e-9
    # An empty active set seeds the dual iteration with its own cold start.
    dual = qpsolvers.solve_problem(problem, solver="partition", active_set=qpsolvers.ActiveSet())
    assert dual.found and "alm" not in dual.extras["safeguards"]
    np.testing.assert_allclose(sol.x, dual.x, rtol=0, atol=1e-10)
    np.testing.assert_allclose(sol.y, dual.y, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(sol.z_box, dual.z_box, rtol=1e-8, atol=1e-8)


def test_a_definite_accepted_partition_is_not_polished_again(monkeypatch):
    # With P definite, x is unique on a partition: while the iteration waits
    # for a polish at rounding level (EXACT = 0 here, so it always waits),
    # polishing the accepted partition again would only round it differently
    # (CONT-200: 1.8 s a polish). Partitions that failed may be tried again.
    monkeypatch.setattr(_alm, "EXACT", 0.0)
    polished = []
    original = _alm.polish

    def counting(qp, x, part, y):
        polished.append((part.lower.tobytes(), part.upper.tobytes()))
        return original(qp, x, part, y)

    monkeypatch.setattr(_alm, "polish", counting)
    sol = _solve_maros("CONT-050")
    n = sol.x.size
    lower, upper = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
    lower[sol.extras["active_set"].lb_indices] = True
    upper[sol.extras["active_set"].ub_indices] = True
    assert polished.count((lower.tobytes(), upper.tobytes())) == 1


def test_far_from_the_solution_only_a_repeated_partition_is_polished(monkeypatch):
    # Above POLISH_EARLY the iterate's own partition is polished only when it
    # is the previous outer iteration's (CONT-101 spent 2.5 s on two failed
    # polishes of changing partitions at residuals near 0.1).
    calls = []
    original = _alm.candidate_partitions

    def recording(qp, x, part, repeated, res):
        calls.append((res, repeated, part.lower.tobytes() + part.upper.tobytes()))
        return original(qp, x, part, repeated, res)

    monkeypatch.setattr(_alm, "candidate_partitions", recording)
    _solve_maros("CVXQP1_S")
    previous = None
    for res, repeated, key in calls:
        if res > _alm.POLISH_EARLY:
            assert repeated == (key == previous)
        previous = key
    assert any(res > _alm.POLISH_EARLY for res, _, _ in calls)


def test_unconverged_newton_goes_on_while_the_residual_falls():
    # CVXQP3_M: the inner Newton solve hits its cap (300 steps) at a residual
    # of 2.9e-5 that still fell tenfold an outer step. Leaving it to the
    # proximal loop there ran past 600 s; going on, the augmented Lagrangian
    # is polished exactly in 3-4 s. The limit bounds the old behaviour.
    (bp,) = maros.load(max_n=100_000, names={"CVXQP3_M"})
    sol = qpsolvers.solve_problem(bp.problem, solver="partition", time_limit=120)
    assert sol.found and sol.extras["safeguards"] == ["alm", "exact_polish"]
    kkt = sol.extras["kkt"]
    relative = ("primal_residual_rel", "dual_residual_rel", "duality_gap_rel")
    assert max(kkt[key] for key in relative) <= 1e-12
