"""Static-optimisation QPs (NumPy only): layout, reserves, motions, agreement with peers."""

import warnings

import numpy as np
import pytest
import qpsolvers
from problems import PEERS

from comparisons.corpora.myosim import load_bundled
from qpsolvers_partition.static_optimization import (
    InfeasibleFramesWarning,
    build_qp,
    implicated_rows,
    solve_motion,
)


def arm_like(seed: int, m: int = 4, n: int = 24, frames: int = 6, load: float = 0.3):
    """Moment arms (m), F0 (N), FLV factors, passive forces and torques reachable at ``load``."""
    rng = np.random.default_rng(seed)
    R = rng.normal(0.0, 0.03, (m, n)) * (rng.random((m, n)) < 0.6)
    F0 = rng.uniform(200.0, 1500.0, n)
    R = np.broadcast_to(R, (frames, m, n)) * rng.uniform(0.8, 1.2, (frames, 1, n))
    flv = rng.uniform(0.6, 1.0, (frames, n))
    passive = rng.uniform(0.0, 20.0, (frames, n))
    a = rng.uniform(0.0, 2 * load, (frames, n)).clip(0, 1)
    tau = np.einsum("tmn,tn->tm", R, F0 * flv * a + passive)
    return R, F0, flv, passive, tau


def test_layout_flv_passive_and_weights():
    R, F0, flv, passive, tau = arm_like(0)
    w = np.linspace(0.5, 2.0, R.shape[2])
    qp = build_qp(R[0], F0, tau[0], flv=flv[0], passive_forces=passive[0], weights=w)
    np.testing.assert_array_equal(qp.problem.A, R[0] * (F0 * flv[0]))
    np.testing.assert_allclose(qp.problem.b, tau[0] - R[0] @ passive[0])
    np.testing.assert_array_equal(np.diag(qp.problem.P), 2 * w)
    assert qp.reserve_rows.size == 0 and qp.problem.A.shape == R[0].shape
    qp = build_qp(R[0], F0, tau[0], reserves=["b", "d"], joint_names=list("abcd"))
    np.testing.assert_array_equal(qp.reserve_rows, [1, 3])
    assert qp.problem.A.shape == (4, R.shape[2] + 4)


@pytest.mark.parametrize("peer", ["daqp", "clarabel"])
@pytest.mark.parametrize("seed", range(3))
def test_frames_agree_with_peers(seed, peer):
    R, F0, flv, passive, tau = arm_like(seed)
    qp = build_qp(R[0], F0, tau[0], flv=flv[0], passive_forces=passive[0], reserves=True)
    sol = qpsolvers.solve_problem(qp.problem, solver="partition")
    ref = qpsolvers.solve_problem(qp.problem, solver=peer, **PEERS[peer])
    assert sol.found and ref.found
    tol = 1e-8 if peer == "daqp" else 1e-5  # interior point stops short of the faces
    assert np.abs(sol.x - ref.x).max() <= tol
    np.testing.assert_array_equal(qp.reserves(sol.x), 0.0)  # exact penalty: idle reserves


def test_reserve_takes_exactly_the_excess():
    # One joint, every muscle an agonist: 1.5 x capacity needs 0.5 x capacity of reserve.
    r = np.array([[0.02, 0.03, 0.05]])
    F0 = np.array([500.0, 800.0, 300.0])
    capacity = float(r[0] @ F0)
    qp = build_qp(r, F0, np.array([1.5 * capacity]), reserves=True)
    sol = qpsolvers.solve_problem(qp.problem, solver="partition")
    assert sol.found
    np.testing.assert_allclose(qp.activations(sol.x), 1.0, atol=1e-12)
    np.testing.assert_allclose(qp.reserves(sol.x), [0.5 * capacity], rtol=1e-12)
    np.testing.assert_allclose(qp.forces(sol.x), F0, rtol=1e-12)


def overloaded_motion(seed: int = 1):
    R, F0, flv, passive, tau = arm_like(seed, frames=8)
    tau = tau.copy()
    # Frames 2 and 5 ask joint 0 for twice what all its agonists can give.
    for t in (2, 5):
        F = F0 * flv[t]
        tau[t, 0] = 2.0 * (np.clip(R[t, 0], 0, None) @ F) + R[t, 0] @ passive[t]
    return R, F0, flv, passive, tau


def test_motion_without_reserves_reports_infeasible_frames():
    R, F0, flv, passive, tau = overloaded_motion()
    names = ["hip", "knee", "ankle", "toe"]
    with pytest.warns(InfeasibleFramesWarning, match="reserves=True") as record:
        res = solve_motion(R, F0, tau, flv=flv, passive_forces=passive, joint_names=names)
    assert "hip" in str(record[0].message)
    np.testing.assert_array_equal(res.infeasible_frames, [2, 5])
    assert all(res.status[t] == "primal_infeasible" for t in (2, 5))
    assert np.isnan(res.activations[[2, 5]]).all() and np.isnan(res.forces[[2, 5]]).all()
    assert np.isfinite(res.activations[res.found]).all()
    assert res.implicated[2][0] == "hip" and res.implicated[5][0] == "hip"
    assert "2/8 frames have no solution" in res.summary()


def test_reserves_make_every_frame_feasible_and_report_the_joint():
    R, F0, flv, passive, tau = overloaded_motion()
    names = ["hip", "knee", "ankle", "toe"]
    with warnings.catch_warnings():
        warnings.simplefilter("error", InfeasibleFramesWarning)
        res = solve_motion(
            R, F0, tau, flv=flv, passive_forces=passive, joint_names=names, reserves=True
        )
    assert res.found.all()
    report = res.reserve_report()
    assert list(report) == ["hip"] and report["hip"]["frames"] == 2
    assert np.count_nonzero(res.reserves) == 2 and np.all(res.reserves[[2, 5], 0] > 0)
    # Frames the muscles manage alone are the same as without reserves.
    plain = solve_motion(R, F0, tau, flv=flv, passive_forces=passive, warn=False)
    ok = plain.found
    assert np.abs(res.activations[ok] - plain.activations[ok]).max() <= 1e-10


def test_warm_start_same_answer_fewer_iterations():
    R, F0, flv, passive, tau = arm_like(3, m=6, n=60, frames=12, load=0.45)
    # A smooth motion: interpolate between two frames, so consecutive active sets are close.
    s = np.linspace(0.0, 1.0, 12)[:, None]
    tau = (1 - s) * tau[0] + s * tau[1]
    R = np.broadcast_to(R[0], R.shape)
    warm = solve_motion(R, F0, tau, flv=flv[0], passive_forces=passive[0])
    cold = solve_motion(R, F0, tau, flv=flv[0], passive_forces=passive[0], warm_start=False)
    assert warm.found.all() and cold.found.all()
    assert np.abs(warm.activations - cold.activations).max() <= 1e-10
    assert warm.iterations[1:].sum() < cold.iterations[1:].sum()
    peer = solve_motion(R, F0, tau, flv=flv[0], passive_forces=passive[0], solver="daqp")
    assert np.abs(warm.activations - peer.activations).max() <= 1e-8


@pytest.mark.parametrize("inst", load_bundled(), ids=lambda i: i["name"])
def test_bundled_myosim_frames(inst):
    # A already holds moment arm x peak force: F0 = 1, so activations are the QP's x.
    A, T = inst["A"][None], inst["T"][None]
    n = A.shape[2]
    res = solve_motion(A, np.ones(n), T, joint_names=inst["dof_names"], warn=False)
    assert bool(res.found[0]) == inst["feasible"]
    if inst["feasible"]:
        ref = qpsolvers.solve_problem(
            build_qp(A[0], np.ones(n), T[0]).problem, solver="daqp", **PEERS["daqp"]
        )
        assert np.abs(res.activations[0] - ref.x).max() <= 1e-7
    else:
        with_reserves = solve_motion(
            A, np.ones(n), T, joint_names=inst["dof_names"], reserves=True
        )
        assert with_reserves.found.all()
        # Close to the LP's minimal L1 slack: the linear reserve cost dominates,
        # but reserves also relieve muscles whose marginal cost exceeds it.
        used = np.abs(with_reserves.reserves[0]).sum()
        assert inst["min_slack_l1"] * (1 - 1e-9) <= used <= 1.1 * inst["min_slack_l1"]


def test_input_checks():
    R, F0, _, _, tau = arm_like(0)
    with pytest.raises(ValueError, match="torques"):
        build_qp(R[0], F0, tau[0, :-1])
    with pytest.raises(ValueError, match="weights"):
        build_qp(R[0], F0, tau[0], weights=0.0)
    with pytest.raises(ValueError, match="joint_names"):
        build_qp(R[0], F0, tau[0], reserves=["hip"])
    with pytest.raises(ValueError, match=">= 0"):
        build_qp(R[0], -F0, tau[0])
    with pytest.raises(ValueError, match="3-D"):
        solve_motion(R[0], F0, tau[0])
    assert implicated_rows(np.zeros(3)).size == 0


def test_frames_out_of_time_are_not_called_infeasible():
    R, F0, flv, passive, tau = overloaded_motion()
    with pytest.warns(InfeasibleFramesWarning, match="without a proof") as record:
        res = solve_motion(R, F0, tau, flv=flv, passive_forces=passive, time_limit=1e-12)
    assert set(res.status) == {"time_limit"}
    message = str(record[0].message)
    assert "8/8 frames have no solution (time_limit)" in message
    assert "cannot produce" not in message
