"""The seed paper's size: 508 muscles, 30 joint torques, activations in [0, 1]."""

import functools

import numpy as np
import pytest
import qpsolvers
from problems import PEERS, edge_load_problem, kkt_rel, qpsolvers_kkt_rel, solve

from comparisons.bench import at_capacity
from comparisons.corpora.myosim import load_bundled
from comparisons.corpora.synthetic import muscle_problem
from qpsolvers_partition import COMPILED, _active_set, _newton, partition_
from qpsolvers_partition.partition_ import default_max_iter


@pytest.fixture
def illinois(monkeypatch):
    """The inexact line search (Illinois on the slope), the rerun of a failed exact one.

    The kernel's handoffs below were found with it (sessions 10-18); with the
    exact maximiser along each step the same problems converge in the kernel.
    """
    inexact = functools.partial(_active_set.solve_dual, exact_steps=False)
    monkeypatch.setattr(partition_, "solve_dual", inexact)


def as_problem(mp):
    return qpsolvers.Problem(mp.P, mp.q, A=mp.A, b=mp.T, lb=mp.lb, ub=mp.ub)


@pytest.mark.parametrize("load", ["light", "heavy", "near_limit"])
@pytest.mark.parametrize("seed", range(3))
def test_seed_size_matches_daqp(load, seed):
    problem = as_problem(muscle_problem(seed, load))
    sol = solve(problem)
    assert sol.found and kkt_rel(sol) <= 1e-12
    reference = qpsolvers.solve_problem(problem, solver="daqp", **PEERS["daqp"])
    assert reference.found
    assert np.abs(sol.x - reference.x).max() <= 1e-8
    assert sol.extras["iterations"] <= 30


def test_near_limit_saturates_most_muscles():
    sol = solve(as_problem(muscle_problem(0, "near_limit")))
    saturated = len(sol.extras["active_set"].ub_indices) + len(sol.extras["active_set"].lb_indices)
    assert saturated > 0.7 * 508


@pytest.mark.parametrize("seed", range(5))
def test_torque_beyond_capacity_is_infeasible(seed):
    mp = muscle_problem(seed, "infeasible")
    sol = solve(as_problem(mp))
    assert not sol.found and sol.extras["status"] == "primal_infeasible"
    w = sol.extras["certificate"]
    v = mp.A.T @ w
    assert np.minimum(v * mp.lb, v * mp.ub).sum() > w @ mp.T


def test_joint_with_every_muscle_saturated():
    # Joint 0 needs exactly the torque of all its agonists at full activation:
    # the free muscles no longer span that row (singular reduced system).
    mp = muscle_problem(1, "light")
    A, T = mp.A.copy(), mp.T.copy()
    agonists = A[0] > 0
    A[0, ~agonists] = 0.0
    T[0] = A[0, agonists].sum()
    problem = qpsolvers.Problem(mp.P, mp.q, A=A, b=T, lb=mp.lb, ub=mp.ub)
    sol = solve(problem)
    assert sol.found and kkt_rel(sol) <= 1e-12
    np.testing.assert_allclose(sol.x[agonists], 1.0, atol=1e-12)
    # The interior-point peers stop 1e-6 away on this degenerate face; DAQP is exact.
    reference = qpsolvers.solve_problem(problem, solver="daqp", **PEERS["daqp"])
    assert reference.found
    assert np.abs(sol.x - reference.x).max() <= 1e-8


@pytest.mark.parametrize("seed", [16, 50, 93])
def test_torques_at_the_edge_of_capacity(seed):
    # Torques within 1e-6 of the edge of what the box allows: the dual
    # iteration stands still for a few steps at a time (singular S on most
    # partitions) and ended stalled at its first stall; it now goes on.
    problem = edge_load_problem(seed)
    sol = solve(problem)
    assert sol.found and qpsolvers_kkt_rel(sol) <= 1e-11
    # Clarabel stops short of its tolerances here; PIQP solves them.
    _assert_piqp_objective(problem, sol.obj)


@pytest.mark.parametrize("seed", [31, 71, 104, 167, 170])
def test_edge_of_capacity_one_bound_from_the_exact_partition(seed):
    # The dual iteration stalls one bound from the exact partition (44 free
    # variables for 45 rows at seed 104, so no solution on it); the
    # crossover frees single bounds, in three orders, and keeps the exact
    # solve that meets tol (the right one: 20th weakest at seed 104, 18th
    # by the residual at the least-squares point at 71, 29th by the
    # residual at the point at 116). From session 12 to 18 the compiled
    # steps ended 104 and 116 at the exact partition's polish; since session
    # 19's exact line search 110 and 116 end there, 104 at the crossover.
    problem = edge_load_problem(seed)
    sol = solve(problem)
    assert sol.found and "crossover" in sol.extras["safeguards"]
    assert qpsolvers_kkt_rel(sol) <= 1e-11
    _assert_piqp_objective(problem, sol.obj)


@pytest.mark.parametrize("seed", [31, 104, 110])
def test_edge_of_capacity_with_rows_in_other_units(seed):
    # The same problems with each row scaled by 10^u, u uniform in [-3, 3]
    # (the exact solves balance rows by powers of 2; the repair's residual
    # orders see the rows as given). Each stalled before the repair.
    base = edge_load_problem(seed)
    r = 10 ** np.random.default_rng(1000 + seed).uniform(-3, 3, base.A.shape[0])
    problem = qpsolvers.Problem(
        base.P, base.q, A=r[:, None] * base.A, b=r * base.b, lb=base.lb, ub=base.ub
    )
    sol = solve(problem)
    assert sol.found and qpsolvers_kkt_rel(sol) <= 1e-11
    _assert_piqp_objective(base, sol.obj)  # the same objective as the unscaled rows'


def _assert_piqp_objective(problem, objective: float) -> None:
    """PIQP at 1e-10 solves the problem, to the same objective within 1e-8 (relative)."""
    if "piqp" not in qpsolvers.available_solvers:
        return
    peer = qpsolvers.solve_problem(problem, solver="piqp", eps_abs=1e-10, eps_rel=1e-10)
    assert peer.found
    peer_obj = 0.5 * peer.x @ (problem.P @ peer.x) + problem.q @ peer.x  # PIQP leaves obj None
    assert abs(objective - peer_obj) <= 1e-8 * max(1.0, abs(peer_obj))


def test_one_in_a_billion_inside_capacity_needs_no_crossover():
    # A full-body pose (71 x 416) with torques 1e-9 of the box inside what
    # the muscles can produce. With the Illinois line search the dual
    # iteration stalled after 113 steps and the crossover's primal repair
    # finished (0.3-0.45 s); with the exact maximiser along each step it
    # converges itself, in 83 steps and about 10 ms (session 19).
    problem = at_capacity(_full_body_poses()[0], 1e-9, 0)
    sol = solve(problem)
    assert sol.found and qpsolvers_kkt_rel(sol) <= 1e-12
    assert "crossover" not in sol.extras["safeguards"] and sol.extras["iterations"] < 100
    _assert_daqp_x(problem, sol)


@pytest.mark.skipif(not COMPILED, reason="the compiled kernel is not built")
def test_at_capacity_the_kernel_refines_the_last_piece(monkeypatch):
    # A full-body pose (71 x 416) with torques 1e-6 of the box inside what
    # the muscles can produce: 55 compiled steps end on the exact partition
    # with a residual of rounding (q + A'y cancels: |y| ~ 1e3, |x| <= 1).
    # Until session 12 the kernel stopped at 50 steps, and the numpy
    # iteration's stall test, reset by the residual's rounding noise, took
    # 10-26 more; until session 25 the kernel handed that partition to the
    # numpy polish (0.6 ms of a 2 ms solve). Now the kernel refines the
    # piece's KKT system itself, x_F apart from y.
    problem = at_capacity(_full_body_poses()[2], 1e-6, 2)
    sol, lean = _solve_recording(monkeypatch, problem)
    assert isinstance(lean, _newton.Converged) and lean.steps > 50
    assert "augmented_polish" not in sol.extras["safeguards"]
    assert sol.extras["iterations"] == lean.steps - 1
    _assert_daqp_x(problem, sol)


@pytest.mark.skipif(not COMPILED, reason="the compiled kernel is not built")
def test_at_capacity_nearly_linear_steps_are_extended_in_the_kernel(monkeypatch):
    # Muscle weights from 0.1 to 10 at capacity: a step along a nearly
    # linear piece, where the maximiser lies beyond the unit step. Until
    # session 12 the kernel handed such a step to the numpy iteration (1 ms
    # a step against 80 us); it now extends it itself, as that one does.
    # With S factored dense: the sparse factor's rounding (the default at
    # 71 rows since session 25) takes this problem along another path,
    # without such a step.
    monkeypatch.setattr(_newton, "SPARSE_FACTOR_ROWS", 10**9)
    body = _full_body_poses()
    base = at_capacity(body[21 % len(body)], 1e-6, 21)
    p = 10.0 ** np.random.default_rng(21).uniform(-1, 1, base.q.size)
    problem = qpsolvers.Problem(np.diag(p), base.q, A=base.A, b=base.b, lb=base.lb, ub=base.ub)
    sol, result = _solve_recording(monkeypatch, problem)
    assert isinstance(result, _newton.Converged) and "extended_step" in result.safeguards
    assert "extended_step" in sol.extras["safeguards"]
    _assert_daqp_x(problem, sol)


@pytest.mark.skipif(not COMPILED, reason="the compiled kernel is not built")
@pytest.mark.usefixtures("illinois")
def test_at_capacity_a_unit_step_on_one_piece_is_polished(monkeypatch):
    # A full-body pose at capacity with random muscle weights (`python -m
    # comparisons capacity`, problem 141; 133 until session 22, whose line
    # searches take c on the line and now end that one in the kernel): the
    # kernel stops after a line search without increase, and the numpy
    # iteration's unit Newton steps then keep the free set with a residual
    # of rounding. Until session 13 its stall test, reset by that rounding,
    # took 17 more steps (1 ms each) before the polish; the polish now
    # follows the first such step.
    problem = _sweep_problem(141)
    sol, handoff = _solve_recording(monkeypatch, problem)
    assert handoff.reason == "line search without increase"
    assert "augmented_polish" in sol.extras["safeguards"]
    assert sol.extras["iterations"] - handoff.steps <= 3
    _assert_daqp_x(problem, sol)


@pytest.mark.skipif(not COMPILED, reason="the compiled kernel is not built")
@pytest.mark.usefixtures("illinois")
def test_at_capacity_a_proximal_step_without_increase_is_retried(monkeypatch):
    # Capacity problem 145 (random muscle weights, 1e-6 inside capacity):
    # fewer muscles are free than there are torques for most steps, so S is
    # singular and the steps are proximal. With mu down to 1e-10 of S the
    # step ran far along S's null space, where muscles about to leave their
    # bounds bend d within a rounding-sized stretch, and its line search
    # found no increase. Until session 14 the kernel stopped there after 76
    # steps and the numpy iteration took 22 more (1 ms each); the kernel now
    # retries with a 100x stronger proximal term and reaches the final
    # partition itself, whose rounding it refines (since session 25; until
    # then the numpy polish did).
    problem = _sweep_problem(145)
    sol, lean = _solve_recording(monkeypatch, problem)
    assert isinstance(lean, _newton.Converged) and lean.retries > 0
    assert "augmented_polish" not in sol.extras["safeguards"]
    assert sol.extras["iterations"] == lean.steps - 1
    _assert_daqp_x(problem, sol)


@pytest.mark.skipif(not COMPILED, reason="the compiled kernel is not built")
@pytest.mark.parametrize("seed", [128, 153])
@pytest.mark.usefixtures("illinois")
def test_after_retries_the_kernel_hands_on_the_smaller_proximal_weight(monkeypatch, seed):
    # Wide curvatures at capacity, 1e-9 inside a vertex of what the muscles
    # can produce: the kernel retried proximal steps (above) and then
    # stopped after a line search without increase. Handed the retries'
    # 1e5 times larger mu, the numpy iteration crawled to a stall (seed
    # 128) and to max_iter (153); with the episode's smallest it goes on to
    # the crossover, as before the retries existed (session 13's code).
    problem = _wide_at_capacity_inside(seed)
    sol, handoff = _solve_recording(monkeypatch, problem)
    assert handoff.reason == "line search without increase" and handoff.retries > 0
    assert 0.0 < handoff.mu
    # Not DAQP: at its tight tolerance it leaves the box by 4e-8 on seed 153.
    _assert_piqp_objective(problem, sol.obj)


def _sweep_problem(index: int) -> qpsolvers.Problem:
    """Problem ``index`` of ``python -m comparisons capacity``, a full-body pose at 1e-6."""
    from comparisons.capacity import problems

    (_, _, delta), problem = problems(3, 0)[index]
    assert delta == 1e-6 and problem.A.shape == (71, 416)
    return problem


def _assert_daqp_x(problem: qpsolvers.Problem, sol) -> None:
    """DAQP at its tight tolerance finds the problem, x within 1e-8 of sol.x."""
    reference = qpsolvers.solve_problem(problem, solver="daqp", **PEERS["daqp"])
    assert reference.found and np.abs(sol.x - reference.x).max() <= 1e-8


def _full_body_poses() -> list[dict]:
    """The bundled full-body poses with all 71 rows."""
    return [i for i in load_bundled() if i["name"].startswith("fullbody") and i["A"].shape[0] > 60]


def _solve_recording(monkeypatch, problem: qpsolvers.Problem):
    """``(sol, result)``: sol found to a KKT residual of 1e-12, result the kernel's one call's."""
    lean = _record_compiled_steps(monkeypatch)
    sol = solve(problem)
    assert sol.found and qpsolvers_kkt_rel(sol) <= 1e-12
    (result,) = lean
    return sol, result


def _record_compiled_steps(monkeypatch) -> list:
    """The results of the compiled kernel's calls, appended as they come."""
    results = []
    original = _newton.compiled_steps

    def recording(*args):
        results.append(original(*args))
        return results[-1]

    monkeypatch.setattr(_newton, "compiled_steps", recording)
    return results


def _wide_at_capacity(seed: int) -> qpsolvers.Problem:
    """A bundled pose at capacity with curvatures 1e-3 to 1e3 and a random q (a review's sweep)."""
    rng = np.random.default_rng(5000 + seed)
    poses = load_bundled()
    delta = float(rng.choice([1e-8, 1e-6, 1e-4, 1e-2, 0.1]))
    base = at_capacity(poses[seed % len(poses)], delta, seed)
    n = base.q.size
    p = 10.0 ** rng.uniform(-3, 3, n)
    q = rng.standard_normal(n) * float(rng.choice([0, 0.01, 1, 100]))
    return qpsolvers.Problem(np.diag(p), q, A=base.A, b=base.b, lb=base.lb, ub=base.ub)


def _wide_at_capacity_inside(seed: int) -> qpsolvers.Problem:
    """``_wide_at_capacity`` with b = A x, x 1e-9 of the box inside a random vertex."""
    base = _wide_at_capacity(seed)
    rng = np.random.default_rng(4300 + seed)
    w = rng.standard_normal(base.A.shape[0])
    vertex = np.where(base.A.T @ w > 0, base.ub, base.lb)
    x = (1 - 1e-9) * vertex + 1e-9 * np.clip(rng.uniform(0, 1, vertex.size), base.lb, base.ub)
    return qpsolvers.Problem(base.P, base.q, A=base.A, b=base.A @ x, lb=base.lb, ub=base.ub)


def test_out_of_steps_the_exact_solves_still_run():
    # All 200 dual steps (the default max_iter at n = 63) without a stall:
    # the crossover from the last point finds the solution, as after a
    # stall. A review found such problems when the kernel's cap went from 50
    # to 500 steps (seed 185 then ran 1248 steps, 3n; since session 13's
    # triangular solves it converges in 116: rounding decides the path;
    # seed 490 did until session 19's exact line search, with which it
    # converges). Under a budget (max_iter below 200) nothing runs after it.
    problem = _wide_at_capacity(1725)
    sol = solve(problem)
    assert sol.found and qpsolvers_kkt_rel(sol) <= 1e-12
    assert sol.extras["iterations"] == default_max_iter(problem.q.size)
    assert "crossover" in sol.extras["safeguards"]
    # DAQP (active set, exact); PIQP at 1e-10 is 1e-7 above the optimum here.
    peer = qpsolvers.solve_problem(problem, solver="daqp", **PEERS["daqp"])
    assert peer.found
    peer_obj = 0.5 * peer.x @ (problem.P @ peer.x) + problem.q @ peer.x
    assert abs(sol.obj - peer_obj) <= 1e-10 * max(1.0, abs(peer_obj))
    budget = solve(problem, max_iter=150)
    assert not budget.found and budget.extras["status"] == "max_iter"
    assert "crossover" not in budget.extras["safeguards"]
