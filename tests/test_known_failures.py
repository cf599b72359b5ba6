"""Problems the solver does not solve yet.

Each entry is an honest ``found=False`` (never a wrong answer), recorded as a
strict xfail so that a fix shows up as an unexpected pass and the entry moves
to the regular tests. The LP-like stall of session 1
(``psd_problem(0, 16, 11, 0, False)``) is solved since the proximal loop
became the proximal method of multipliers, and is now
``test_semidefinite.test_linear_program_16x11_matches_highs``. The
narrow staircases of session 7 (n - m = 2, small P, large q) are solved
since session 8 and are in ``test_sparse.py``. Since session 17 the interior
point method (``_interior``), the last resort before the augmented
Lagrangian, solves ``wide_curvature_problem(9)`` and the degenerate vertex
``dense_problem(22904, 6, 5, 6, True, True)`` found by the stress profile in
session 16; both are in ``test_interior.py``, and since session 21 (the
interior point method's polish by refinement on its own factorisation)
so is ``wide_curvature_problem(32)``, the last entry here.
"""

import numpy as np
import pytest
import qpsolvers
from problems import PEERS, qpsolvers_kkt_rel, random_problem, solve

from qpsolvers_partition import partition_


def wide_curvature_problem(seed: int, exponent: float = 8.0) -> qpsolvers.Problem:
    """A diagonal P with entries 10^-e, 1 and 10^e (cond(P) = 10^2e), n = 40, m = 6.

    Found by an ad-hoc sweep in session 2. At cond(P) = 1e16, 38 of 60 such
    problems first ended ``stalled``: curvatures of 1e-8 were taken for zeros
    and sent to the proximal loop. Since a diagonal entry counts as zero only
    below 1e-24 of the largest, the dual iteration fails 17 of 60 (``max_iter``
    or ``stalled`` after proximal steps on singular pieces of the dual), where
    DAQP solves them all. Since session 7 the augmented Lagrangian is the last
    resort there (``partition_._solve_definite``) and solves 15 of the 17 to
    relative KKT residuals near 1e-16; seeds 9 and 32 still end ``max_iter``.
    Since session 9 the dual iteration goes on after a stall whose polish
    fails (up to ``_active_set.STALLS``): it fails 12 of 60 alone, and the
    last resort solves 10 of those 12. Since session 17 the interior point
    method runs first in the last resort: 59 of 60 are solved, and since
    session 21 all 60.
    """
    base = random_problem(seed, 40, 6, load=3.0)
    p = 10.0 ** np.random.default_rng(seed).choice([-exponent, 0.0, exponent], 40)
    return qpsolvers.Problem(
        np.diag(p), base.q * np.sqrt(p), A=base.A, b=base.b, lb=base.lb, ub=base.ub
    )


@pytest.mark.parametrize(
    "seed, safeguard", [(2, "primal_repair"), (9, "interior_point"), (55, "primal_repair")]
)
def test_wide_curvature_solved_by_a_fallback(seed, safeguard):
    # The dual iteration ends max_iter on 2 (seed 8, stalled until it went
    # on after its first stalls, is now solved by the iteration itself, and
    # so is 36 since session 19's exact line search; the interior point
    # method solved it before). It stalls on 55. The augmented Lagrangian
    # solved 2 and 55 until session 12; the crossover's primal repair now
    # solves 55 after the stall and 2 after max_iter (a default max_iter is
    # not a budget), and the interior point method 9.
    problem = wide_curvature_problem(seed)
    sol = solve(problem)
    assert sol.found and safeguard in sol.extras["safeguards"]
    assert qpsolvers_kkt_rel(sol) <= 1e-9
    if "daqp" in qpsolvers.available_solvers:
        peer = qpsolvers.solve_problem(problem, solver="daqp", **PEERS["daqp"])
        assert peer.found
        objective = 0.5 * sol.x @ (problem.P @ sol.x) + problem.q @ sol.x
        peer_objective = 0.5 * peer.x @ (problem.P @ peer.x) + problem.q @ peer.x
        assert abs(objective - peer_objective) <= 1e-9 * max(1.0, abs(peer_objective))


@pytest.mark.parametrize("seed", [2, 55])
def test_a_lowered_max_iter_is_a_budget(seed, monkeypatch):
    # Below its default, max_iter is the caller's budget: no last resort,
    # whether the dual iteration runs out (seed 2) or stalls before (seed
    # 55, which the stalled iteration's crossover solves since session 12).
    def last_resort(*args):
        raise AssertionError("the augmented Lagrangian ran")

    monkeypatch.setattr(partition_, "solve_alm", last_resort)
    monkeypatch.setattr(partition_, "solve_interior", last_resort)
    sol = solve(wide_curvature_problem(seed), max_iter=150)
    if seed == 2:
        assert not sol.found and sol.extras["status"] == "max_iter"
    else:
        assert sol.found and "crossover" in sol.extras["safeguards"]


@pytest.mark.parametrize("seed, safeguard", [(2, "primal_repair"), (9, "interior_point")])
def test_max_iter_of_200_keeps_the_last_resort(seed, safeguard):
    # 200 was the default before it grew with n: given explicitly it is not
    # a budget, and the exact solves after max_iter (seed 2: the crossover's
    # primal repair) and the last resort (seed 9; 36 until session 19's
    # exact line search, which solves it in the dual iteration) still run.
    sol = solve(wide_curvature_problem(seed), max_iter=200)
    assert sol.found and safeguard in sol.extras["safeguards"]
