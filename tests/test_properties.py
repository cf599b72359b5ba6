"""Property tests: random problems against peer solvers at tight tolerances."""

import numpy as np
import pytest
import qpsolvers
from hypothesis import example, given
from hypothesis import strategies as st
from problems import PEERS, kkt_rel, qpsolvers_kkt_rel, random_problem, solve

PEER_NAMES = [name for name in PEERS if name in qpsolvers.available_solvers]

problems = st.builds(
    random_problem,
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 40),
    m=st.integers(0, 12),
    dense_P=st.booleans(),
    redundant=st.integers(0, 2),
    fixed=st.integers(0, 3),
    infinite=st.sampled_from([0.0, 0.3, 1.0]),
    load=st.sampled_from([0.1, 1.0, 10.0, 100.0]),
    column_scale=st.sampled_from([0.0, 0.0, 2.0]),
).filter(lambda p: p.A is None or p.A.shape[0] < p.A.shape[1])


def is_tight(peer) -> bool:
    """Whether a peer's x can serve as a reference at 1e-8.

    Interior-point peers asked for 1e-10 stop with duality gaps near 1e-10 and
    x up to 2e-8 away (seen with Clarabel at cond(P) = 39, where DAQP and OSQP
    agree with partition to 1e-15): a gap bounds the error in x only through
    its square root. So a reference must have all three residuals at 1e-12.
    """
    if not peer.found:
        return False
    scale = max(1.0, np.abs(peer.x).max())
    return max(peer.primal_residual(), peer.dual_residual(), peer.duality_gap()) <= 1e-12 * scale


@given(problems)
@example(random_problem(304, 1, 0, infinite=0.3, column_scale=2.0))  # P = 6.4e-4 (below)
@example(random_problem(53, 4, 1, redundant=1, infinite=0.3, load=0.1))  # see the next test
def test_feasible_problems_agree_with_peers(problem):
    sol = solve(problem)
    assert sol.found, sol.extras
    assert kkt_rel(sol) <= 1e-9, sol.extras["kkt"]
    assert qpsolvers_kkt_rel(sol) <= 1e-9
    # Small KKT residuals bound the error in x only up to the conditioning of
    # P: on badly scaled problems the first-order and interior-point peers stop
    # at residuals of 1e-10 with x still 1e-7 away (seen with OSQP at cond 2e7,
    # and Clarabel 1e-6 away from OSQP, ProxSuite and partition at cond 1e8).
    # There only DAQP, an active-set method that solves its final KKT system
    # exactly, must agree; otherwise some peer must. The same holds for a
    # nearly flat objective: with P = 6.4e-4 (n = 1, x at its bound) Clarabel
    # stopped 1e-5 away with a duality gap of 2.8e-12, where DAQP, PIQP and
    # partition agree to 1e-15 (stress profile): a gap bounds the error in x
    # by sqrt(2 gap / lambda_min(P)).
    eigenvalues = np.linalg.eigvalsh(problem.P)
    well_conditioned = eigenvalues[0] >= 1e-2 and eigenvalues[-1] <= 1e4 * eigenvalues[0]
    agreements = []
    for name in PEER_NAMES:
        peer = qpsolvers.solve_problem(problem, solver=name, **PEERS[name])
        if not peer.found:
            continue
        scale = max(1.0, np.abs(peer.x).max())
        agrees = np.abs(sol.x - peer.x).max() <= 1e-8 * scale
        if is_tight(peer) and (well_conditioned or name == "daqp"):
            assert agrees, name
        agreements.append(agrees)
    assert not agreements or any(agreements)


@pytest.mark.parametrize(
    "seed, n, redundant, fixed, load, column_scale",
    [
        (53, 4, 1, 0, 0.1, 0.0),
        (699946582, 6, 1, 3, 100.0, 2.0),
        (1620701157, 5, 1, 2, 1.0, 0.0),
        (2070779094, 4, 2, 0, 0.1, 2.0),
        (1588336696, 4, 1, 0, 10.0, 0.0),
    ],
)
def test_dependent_rows_never_give_a_wrong_answer(seed, n, redundant, fixed, load, column_scale):
    """One row and its multiples, a diagonal P: the polish must keep x stationary.

    Until session 15 the augmented polish of the dual iteration accepted an
    LU solution whose y had grown to 1e13 along null(A_F'): A x = b held, but
    x solved its stationarity rows only to the rounding of A'y at that size,
    and these were reported optimal with relative dual residuals of 9e-3 to
    2.3 (16 of 6,000 such draws; the first was found by the stress profile).
    """
    problem = random_problem(
        seed,
        n,
        1,
        redundant=redundant,
        fixed=fixed,
        infinite=1.0 if seed != 53 else 0.3,
        load=load,
        column_scale=column_scale,
    )
    sol = solve(problem)
    assert sol.found
    assert qpsolvers_kkt_rel(sol) <= 1e-9
    reference = qpsolvers.solve_problem(problem, solver="daqp", **PEERS["daqp"])
    assert reference.found
    np.testing.assert_allclose(sol.x, reference.x, rtol=0, atol=1e-8)


def test_rows_that_fix_x_beside_curvatures_far_apart():
    """Four consistent rows fix x (two of them 1e-3 apart in scale); curvatures 42 and 7e7.

    ``python -m comparisons fuzz --exponent 8``, seed 559 (session 15): the
    dual iteration bounced at 10x its row tolerance and every polish failed,
    because the least squares of the augmented matrix cut the rows' singular
    values beside the curvature 7e7; the rows alone fix x to 2e-16.
    """
    P = np.diag([4.177203172741030e01, 6.812625513119695e07])
    q = np.array([-5.394117036209398, -0.5680193971467937])
    A = np.array(
        [
            [-1.8407242566901669e-01, 4.3331991167288203e-01],
            [-1.8407242566901669e-04, 4.3331991167288203e-04],
            [4.7262820895675717e-01, -2.0688703874253704e00],
            [4.2996651749602754e-01, -1.1927917743475336e00],
        ]
    )
    b = np.array(
        [
            -2.3561369471835658e-01,
            -2.3561369471835659e-04,
            1.3771334582316326e00,
            6.9620561849891405e-01,
        ]
    )
    lb = np.array([-2.2739164897678292, -1.685659743377879])
    ub = np.array([0.6603363610179942, 0.5559347223650359])
    sol = solve(qpsolvers.Problem(P, q, A=A, b=b, lb=lb, ub=ub))
    assert sol.found, sol.extras
    np.testing.assert_allclose(sol.x, np.linalg.lstsq(A, b, rcond=None)[0], rtol=0, atol=1e-14)
    assert qpsolvers_kkt_rel(sol) <= 1e-12


def infeasible_problem(seed: int, n: int, m: int, inconsistent: bool):
    rng = np.random.default_rng(seed)
    P = np.diag(rng.uniform(0.1, 10.0, n))
    A = rng.standard_normal((m, n))
    lb, ub = -np.ones(n), np.ones(n)
    if inconsistent:
        A = np.vstack([A, A[0]])
        b = np.concatenate([A[:-1] @ rng.uniform(-1, 1, n), [0.0]])
        b[-1] = b[0] + 1.0
    else:
        # w'b beyond the largest w'Ax over the box.
        w = rng.standard_normal(m)
        x_vertex = np.where(A.T @ w > 0, ub, lb)
        b = A @ x_vertex + 1e-3 * w
    return qpsolvers.Problem(P, rng.standard_normal(n), A=A, b=b, lb=lb, ub=ub), A, b


@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(2, 40),
    m=st.integers(1, 10),
    inconsistent=st.booleans(),
)
# Found by the stress profile: a proximal iteration whose y grew too slowly
# to trigger the certificate test (200 steps before the fix, 8 after).
@example(seed=22684, n=9, m=10, inconsistent=False)
def test_infeasible_problems_are_reported(seed, n, m, inconsistent):
    problem, A, b = infeasible_problem(seed, n, m, inconsistent)
    sol = solve(problem)
    assert not sol.found
    assert sol.x is None
    assert sol.extras["status"] == "primal_infeasible"
    assert sol.extras["iterations"] < 50
    w = sol.extras["certificate"]
    v = A.T @ w
    lowest = np.sum(np.minimum(v * problem.lb, v * problem.ub))
    assert lowest > w @ b  # no x in the box has w'Ax = w'b


@pytest.mark.parametrize("gap", [1e-3, 1e-6])
def test_inconsistent_copies_of_a_row_without_bounds_are_reported(gap):
    # No box: the certificate is a null vector of A' with w'b < 0, along
    # which y grows geometrically; y itself keeps its first steps' part in
    # A's range and passed the test only after 200 steps at gap 1e-3. The
    # last step is that null vector to rounding.
    A = np.array([[1.0, 2.0], [1.0, 2.0]])
    b = np.array([1.0, 1.0 + gap])
    sol = solve(qpsolvers.Problem(np.eye(2), np.ones(2), A=A, b=b))
    assert sol.extras["status"] == "primal_infeasible" and sol.extras["iterations"] < 10
    w = sol.extras["certificate"]
    assert np.abs(A.T @ w).max() <= 1e-12 * np.abs(w).max() and w @ b < 0


@pytest.mark.parametrize("peer", PEER_NAMES)
def test_peers_also_reject_an_infeasible_problem(peer):
    problem, _, _ = infeasible_problem(0, 20, 4, inconsistent=False)
    assert not solve(problem).found
    assert not qpsolvers.solve_problem(problem, solver=peer, **PEERS[peer]).found
