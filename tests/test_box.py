"""The inner box QP of a non-diagonal P: x(y) = argmin over the box of 1/2 x'Px + c'x.

And, for a diagonal P, the maximiser of the dual along a line (the exact line search).
"""

import numpy as np
import pytest
import qpsolvers
from hypothesis import given, settings
from hypothesis import strategies as st
from problems import PEERS

from qpsolvers_partition._box import DenseCurvature


def ill_conditioned_box_qp(seed: int, n: int = 40, cond: float = 1e9):
    """A dense P with eigenvalues log-uniform in [1e3 / cond, 1e3], and a box [0, 1]."""
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    P = (Q * np.logspace(3.0 - np.log10(cond), 3.0, n)) @ Q.T
    return 0.5 * (P + P.T), 10.0 * rng.standard_normal(n), np.zeros(n), np.ones(n)


class CountingCurvature(DenseCurvature):
    """DenseCurvature counting its solves on a partition (one Cholesky each)."""

    solves = 0

    def on_partition(self, c, part):
        self.solves += 1
        return super().on_partition(c, part)


@pytest.mark.parametrize("seed", range(5))
def test_ill_conditioned_box_qp_is_solved_by_the_primal_fallback(seed):
    # Block principal pivoting stalls on these from a cold start. Murty's
    # single pivots, the fallback until session 9, took 490-1,283 solves on
    # seeds 0, 1, 2 and 4 (24 on seed 3), and up to 4,600 (a minute) on one
    # such box QP inside a dual iteration (n = 60); the primal active-set
    # method takes 35-47 solves here in all.
    P, c, lb, ub = ill_conditioned_box_qp(seed)
    curvature = CountingCurvature(P, lb, ub, np.zeros((0, c.size)))
    point = curvature.minimize(c)
    assert point.primal_steps > 0 and curvature.solves <= 2 * c.size
    x = point.x
    assert ((lb <= x) & (x <= ub)).all()
    grad = P @ x + c
    scale = np.abs(P) @ np.abs(x) + np.abs(c)
    free = point.partition.free
    assert np.all(np.abs(grad[free]) <= 1e-12 * scale[free])
    assert np.all(grad[point.partition.lower] >= -1e-12 * scale[point.partition.lower])
    assert np.all(grad[point.partition.upper] <= 1e-12 * scale[point.partition.upper])
    if "daqp" in qpsolvers.available_solvers:
        peer = qpsolvers.solve_qp(P, c, lb=lb, ub=ub, solver="daqp", **PEERS["daqp"])
        objective = lambda v: 0.5 * v @ P @ v + c @ v  # noqa: E731
        assert objective(x) <= objective(peer) + 1e-12 * max(1.0, abs(objective(peer)))


@settings(deadline=None)
@given(st.integers(0, 10_000), st.sampled_from([0.0, 1e-6, 1.0]))
def test_the_maximiser_on_a_line_is_where_the_slope_vanishes(seed, mu):
    # The dual of a diagonal P along a step: concave, piecewise quadratic.
    from qpsolvers_partition._active_set import maximiser_on_line

    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 40))
    p = 10.0 ** rng.uniform(-3, 3, n)
    lb = np.where(rng.random(n) < 0.1, -np.inf, -rng.random(n))
    ub = np.where(rng.random(n) < 0.1, np.inf, rng.random(n))
    pinned = rng.random(n) < 0.1
    ub[pinned] = lb[pinned] = np.where(np.isfinite(lb[pinned]), lb[pinned], 0.0)
    c, w = rng.standard_normal(n), rng.standard_normal(n)
    w[rng.random(n) < 0.2] = 0.0
    db, r, dd = float(rng.standard_normal()), float(rng.standard_normal()), 1.0 + rng.random()

    def slope(t):
        return float(w @ np.clip(-(c + t * w) / p, lb, ub)) - db - mu * (r + t * dd)

    t = maximiser_on_line(c, w, p, lb, ub, db, mu, r, dd)
    if not slope(0.0) > 0.0:
        assert t is None
        return
    if t is None:  # unbounded: the slope stays positive however far
        assert mu == 0.0 and slope(1e12) > 0.0
        return
    size = float(np.abs(w) @ np.abs(np.clip(-(c + t * w) / p, lb, ub))) + abs(db)
    size += mu * (abs(r) + t * dd)
    assert t > 0.0 and abs(slope(t)) <= 1e-11 * max(1.0, size)
