"""The crossover's last repair: primal active-set steps from a feasible point (``_primal``)."""

import numpy as np
import pytest
import qpsolvers
import scipy.sparse as spa
from problems import PEERS, edge_load_problem, qpsolvers_kkt_rel, random_problem, solve

from qpsolvers_partition import _crossover, _primal
from qpsolvers_partition._box import Partition
from qpsolvers_partition._validation import normalize


def _partition(n: int, lower=(), upper=()) -> Partition:
    lo, up = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
    lo[list(lower)], up[list(upper)] = True, True
    return Partition(lo, up)


def test_edge_of_capacity_three_bounds_from_the_exact_partition():
    # Solutions with exactly m free variables, some 1e-7 from a bound with
    # z = 0: the dual iteration, the augmented Lagrangian and the
    # primal-dual steps all ended three bounds or more from the exact
    # partition, without a solution on it (seeds 12 and 161 "stalled"
    # until session 12; with the compiled steps going on to 500, 161 ends
    # at the polish). Seed 124 needs the repair with one BLAS thread and
    # not with two (CI): rounding decides; seed 12 needs it with both.
    problem = edge_load_problem(12)
    sol = solve(problem)
    assert sol.found and {"crossover", "primal_repair"} <= set(sol.extras["safeguards"])
    assert qpsolvers_kkt_rel(sol) <= 1e-11
    peer = qpsolvers.solve_problem(problem, solver="piqp", eps_abs=1e-10, eps_rel=1e-10)
    assert peer.found
    peer_obj = 0.5 * peer.x @ (problem.P @ peer.x) + problem.q @ peer.x
    assert abs(sol.obj - peer_obj) <= 1e-9 * abs(peer_obj)


@pytest.mark.usefixtures("no_interior_point")
def test_the_repair_is_what_solves_them(monkeypatch):
    monkeypatch.setattr(_crossover, "primal_repair", lambda *args: None)
    sol = solve(edge_load_problem(12))
    assert not sol.found and sol.extras["status"] == "stalled"


def test_without_the_repair_the_interior_point_method_solves_them(monkeypatch):
    # The last resort after a stall: the interior point method, then the
    # augmented Lagrangian.
    monkeypatch.setattr(_crossover, "primal_repair", lambda *args: None)
    problem = edge_load_problem(12)
    sol = solve(problem)
    assert sol.found and "interior_point" in sol.extras["safeguards"]
    assert qpsolvers_kkt_rel(sol) <= 1e-11
    peer = qpsolvers.solve_problem(problem, solver="piqp", eps_abs=1e-10, eps_rel=1e-10)
    assert peer.found
    peer_obj = 0.5 * peer.x @ (problem.P @ peer.x) + problem.q @ peer.x
    assert abs(sol.obj - peer_obj) <= 1e-9 * abs(peer_obj)


def test_primal_steps_from_a_feasible_point_reach_the_optimum():
    problem = random_problem(3, 30, 8, load=5.0)
    qp = normalize(*problem.unpack())
    reference = qpsolvers.solve_problem(problem, solver="daqp", **PEERS["daqp"])
    assert reference.found
    # A feasible point far from the solution: the feasible point of the
    # generator's draw, every variable free.
    start = _primal.feasible_point(qp, np.clip(np.zeros(30), qp.lb, qp.ub), _partition(30))
    assert start is not None
    x0, part0 = start
    assert np.abs(qp.A @ x0 - qp.b).max() <= 1e-10 and (x0 >= qp.lb).all() and (x0 <= qp.ub).all()
    found = _primal.primal_active_set(qp, x0, part0, np.zeros(8), 1e-12)
    assert found is not None
    x, _, _, res = found
    assert res <= 1e-12
    assert np.abs(x - reference.x).max() <= 1e-8


def test_rows_no_box_point_meets_give_no_feasible_point():
    # x1 + x2 = 3 with both in [0, 1].
    qp = normalize(
        np.eye(2), np.zeros(2), A=np.ones((1, 2)), b=np.array([3.0]), lb=np.zeros(2), ub=np.ones(2)
    )
    assert _primal.feasible_point(qp, np.zeros(2), _partition(2)) is None
    assert _primal.primal_repair(qp, np.zeros(2), _partition(2), np.zeros(1), 1e-12) is None


def test_pinned_variables_stay_pinned():
    # lb = ub on variable 0: the least-squares move leaves it where it is.
    lb, ub = np.array([0.5, 0.0, 0.0]), np.array([0.5, 1.0, 1.0])
    qp = normalize(np.eye(3), np.ones(3), A=np.ones((1, 3)), b=np.array([1.5]), lb=lb, ub=ub)
    x, part = _primal.feasible_point(qp, np.array([0.5, 0.0, 0.0]), _partition(3, lower=[0, 1, 2]))
    assert x[0] == 0.5 and abs(x.sum() - 1.5) <= 1e-14
    found = _primal.primal_active_set(qp, x, part, np.zeros(1), 1e-12)
    assert found is not None
    np.testing.assert_allclose(found[0], [0.5, 0.5, 0.5], atol=1e-14)


def test_only_small_dense_problems_with_a_diagonal_P_are_repaired(monkeypatch):
    # scipy's BVLS from a vertex of the box took 66 s at 500 x 4000: the
    # repair is bounded in size, and never tried for a sparse A or dense P.
    calls = []
    monkeypatch.setattr(_primal, "feasible_point", lambda *args: calls.append(args))
    problem = random_problem(0, 30, 8)
    for P, A in [
        (problem.P, spa.csr_matrix(problem.A)),
        (problem.P + 0.1, problem.A),
        (problem.P, np.vstack([problem.A] * 13)),  # 104 rows
    ]:
        qp = normalize(P, problem.q, A=A, b=A @ np.zeros(30), lb=problem.lb, ub=problem.ub)
        part = _partition(30)
        assert _primal.primal_repair(qp, np.zeros(30), part, np.zeros(qp.m), 1e-12) is None
    assert calls == []
    qp = normalize(*problem.unpack())
    _primal.primal_repair(qp, np.zeros(30), _partition(30), np.zeros(8), 1e-12)
    assert len(calls) >= 1


def test_only_the_dual_iterations_crossover_repairs():
    # The exact partition of edge seed 12 with its three free variables
    # nearest a bound fixed there (38 free variables for 41 rows), and no
    # dual point (y = 0): the primal-dual steps alone fail from it (with
    # the exact y they succeed). The augmented Lagrangian's crossovers (up
    # to five a solve) call it so, without the repair.
    problem = edge_load_problem(12)
    sol = solve(problem)
    assert sol.found
    qp = normalize(*problem.unpack())
    x = sol.x
    lower, upper = x <= 0.0, x >= 1.0
    free = np.flatnonzero(~lower & ~upper)
    nearest = free[np.argsort(np.minimum(x[free], 1.0 - x[free]))[:3]]
    lower[nearest[x[nearest] < 0.5]] = True
    upper[nearest[x[nearest] >= 0.5]] = True
    part = Partition(lower, upper)
    y = np.zeros(qp.m)
    assert _crossover.crossover(qp, x, part, y, 1e-12) is None
    found = _crossover.crossover(qp, x, part, y, 1e-12, repair=True)
    assert found is not None and found[4] == ("crossover", "primal_repair")
    assert np.abs(found[0] - x).max() <= 1e-10


def test_the_free_variables_meet_the_rows_first():
    # The fixed variables at their bounds and rows 1e-3 off: 10 free
    # variables can meet 8 rows, and the fixed ones stay at their bounds
    # (BVLS over all of them leaves most a rounding off their bounds); 3
    # free ones cannot, and the rest move too.
    problem = random_problem(3, 30, 8, load=1.0)
    qp = normalize(*problem.unpack())
    rng = np.random.default_rng(0)
    for n_fixed in (20, 27):
        part = _partition(30, lower=range(0, n_fixed, 2), upper=range(1, n_fixed, 2))
        x0 = np.where(part.lower, qp.lb, np.where(part.upper, qp.ub, 0.5 * (qp.lb + qp.ub)))
        qp.b[:] = qp.A @ x0 + 1e-3 * rng.standard_normal(8)
        x, found = _primal.feasible_point(qp, x0, part, (part.free, qp.lb < qp.ub))
        assert np.abs(qp.A @ x - qp.b).max() <= 1e-10 * max(1.0, np.abs(qp.b).max())
        kept = (found.lower == part.lower) & (found.upper == part.upper)
        assert kept[:n_fixed].all() == (n_fixed == 20)
