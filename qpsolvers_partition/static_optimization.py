"""Static optimisation of muscle forces, one QP per frame of a motion.

Muscle ``i`` has activation ``a_i`` in ``[lb_i, ub_i]`` and tension (N, >= 0
when pulling)

    f_i = F_i a_i + p_i,      F_i = F0_i s_i,

with ``F0_i`` its maximal isometric force, ``s_i`` an optional
force-length-velocity factor at the frame's pose and ``p_i`` its passive
tension. With moment arms ``r_ji`` (m; positive when tension drives
coordinate ``j`` positive) and the joint torques ``tau_j`` the muscles must
produce, one frame is the QP (docs/static_optimization.md)

    min   sum_i w_i a_i^2 + sum_{j in J} c (u_j + v_j) + e (u_j^2 + v_j^2)
    s.t.  sum_i r_ji F_i a_i + [j in J] (u_j - v_j) = tau_j - sum_i r_ji p_i
          lb <= a <= ub,   0 <= u_j, v_j <= u_max

where ``u_j - v_j`` is the torque of an optional reserve actuator on row
``j`` in ``J``. NumPy and qpsolvers only; the MuJoCo adapter is
:mod:`qpsolvers_partition.mujoco_model`.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import qpsolvers

# Importing this module runs the package's __init__, which registers "partition".
_PARTITION = "partition"

#: Cost per unit (N m, or N on a slide joint) of reserve torque. A linear cost
#: is an exact penalty: a reserve stays exactly 0 while the muscles can produce
#: the torque at a marginal cost (the row's multiplier) below it. Feasible
#: myo-sim frames have multipliers below 3.1, so 100 leaves reserves idle
#: unless the muscles are too weak.
RESERVE_WEIGHT = 100.0
#: Quadratic cost per unit squared of reserve torque; there to keep P positive
#: definite (the partition solver needs it). Near the muscle weights (2 w) it
#: keeps P well scaled; 100 |r| still dominates r^2 for reserves below 100.
RESERVE_SMOOTHING = 1.0
#: Absolute equality tolerance (N m, or N) given to the partition solver by
#: solve_motion unless set. On a row with an active reserve the multiplier is
#: about -RESERVE_WEIGHT, so the solver's ``q + A'y`` cancels to about
#: 1e-14 N m; finger rows carry torques of mN m, where the default relative
#: tolerance alone (1e-12 of the row's terms) is below that rounding.
EPS_ABS = 1e-12
#: Certificate entries at least this fraction of the largest one name the
#: rows implicated in an infeasible frame.
IMPLICATED_FRACTION = 0.1


class InfeasibleFramesWarning(UserWarning):
    """Some frames of a motion have no activations that produce the torques."""


@dataclass(frozen=True)
class StaticOptimizationQP:
    """One frame's QP and the layout of its variables ``x = [a, u, v]``.

    Attributes
    ----------
    problem : qpsolvers.Problem
        The QP, ready for ``qpsolvers.solve_problem``.
    n_muscles : int
        Number of activations ``a`` (the first variables).
    reserve_rows : ndarray of int
        Rows ``J`` with a reserve actuator; ``u`` and ``v`` follow ``a`` in
        this order.
    max_forces : ndarray, shape (n,)
        ``F = F0 s``: tension at full activation (N), passive tension excluded.
    passive_forces : ndarray, shape (n,)
        ``p``: passive tension (N).
    """

    problem: qpsolvers.Problem
    n_muscles: int
    reserve_rows: np.ndarray
    max_forces: np.ndarray
    passive_forces: np.ndarray

    def activations(self, x: np.ndarray) -> np.ndarray:
        """Muscle activations ``a`` from a solution ``x``."""
        return x[: self.n_muscles]

    def forces(self, x: np.ndarray) -> np.ndarray:
        """Muscle tensions ``F a + p`` (N) from a solution ``x``."""
        return self.max_forces * x[: self.n_muscles] + self.passive_forces

    def reserves(self, x: np.ndarray) -> np.ndarray:
        """Reserve torque per row (0 on rows without a reserve)."""
        out = np.zeros(self.problem.A.shape[0])
        k, n = len(self.reserve_rows), self.n_muscles
        out[self.reserve_rows] = x[n : n + k] - x[n + k : n + 2 * k]
        return out


def _vector(value, n: int, name: str) -> np.ndarray:
    out = np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy()
    if np.isnan(out).any():
        raise ValueError(f"{name} contains NaN")
    return out


def _reserve_rows(reserves, m: int, joint_names: Sequence[str] | None) -> np.ndarray:
    """Row indices from ``None``/``False`` (none), ``True`` (all), indices or names."""
    if reserves is None or reserves is False:
        return np.zeros(0, dtype=int)
    if reserves is True:
        return np.arange(m)
    rows = []
    for r in reserves:
        if isinstance(r, str):
            if joint_names is None or r not in joint_names:
                raise ValueError(f"reserve row {r!r} is not among joint_names")
            rows.append(list(joint_names).index(r))
        else:
            rows.append(int(r))
    rows = np.unique(np.asarray(rows, dtype=int))
    if rows.size and (rows[0] < 0 or rows[-1] >= m):
        raise ValueError(f"reserve rows must lie in [0, {m})")
    return rows


def build_qp(
    moment_arms: np.ndarray,
    max_forces: np.ndarray,
    torques: np.ndarray,
    *,
    flv: np.ndarray | None = None,
    passive_forces: np.ndarray | None = None,
    weights: np.ndarray | float = 1.0,
    lb: np.ndarray | float = 0.0,
    ub: np.ndarray | float = 1.0,
    reserves: bool | Sequence[int | str] | None = None,
    joint_names: Sequence[str] | None = None,
    reserve_weight: float = RESERVE_WEIGHT,
    reserve_smoothing: float = RESERVE_SMOOTHING,
    max_reserve: float = np.inf,
) -> StaticOptimizationQP:
    """Build one frame's static-optimisation QP.

    Parameters
    ----------
    moment_arms : ndarray, shape (m, n)
        ``r_ji`` (m, or dimensionless on a slide joint): generalised force on
        coordinate ``j`` per newton of tension in muscle ``i``. Positive when
        the muscle drives the coordinate positive, i.e. ``r = -dL/dq``.
    max_forces : ndarray, shape (n,)
        Maximal isometric forces ``F0`` (N).
    torques : ndarray, shape (m,)
        Generalised forces the muscles must produce (N m, or N).
    flv : ndarray, shape (n,), optional
        Force-length-velocity factors ``s`` at the pose; ``F = F0 s``.
        Default 1 (rigid, isometric, optimal length).
    passive_forces : ndarray, shape (n,), optional
        Passive tensions ``p`` (N), moved to the right-hand side.
    weights : ndarray or float
        ``w_i`` in ``sum w_i a_i^2`` (for example muscle volumes). Positive.
    lb, ub : ndarray or float
        Activation bounds.
    reserves : bool or sequence of int or str, optional
        Rows with a reserve actuator: ``True`` for every row, or indices or
        names (``joint_names``).
    joint_names : sequence of str, optional
        Row names, needed only when ``reserves`` names rows.
    reserve_weight : float
        ``c``: cost per unit reserve torque (exact penalty, see module doc).
    reserve_smoothing : float
        ``e``: quadratic cost per unit squared of reserve torque (> 0).
    max_reserve : float
        Bound on each reserve's magnitude.

    Returns
    -------
    StaticOptimizationQP
        ``problem`` with ``P`` diagonal (the partition solver's fast path).

    Raises
    ------
    ValueError
        On mismatched shapes, non-finite data, non-positive weights or
        negative maximal forces.
    """
    R = np.asarray(moment_arms, dtype=float)
    if R.ndim != 2:
        raise ValueError(f"moment_arms must be 2-D (m, n), got shape {R.shape}")
    m, n = R.shape
    tau = np.asarray(torques, dtype=float)
    if tau.shape != (m,):
        raise ValueError(f"torques must have shape ({m},), got {tau.shape}")
    F = _vector(max_forces, n, "max_forces")
    if flv is not None:
        F = F * _vector(flv, n, "flv")
    p = np.zeros(n) if passive_forces is None else _vector(passive_forces, n, "passive_forces")
    w = _vector(weights, n, "weights")
    for name, arr in (("moment_arms", R), ("torques", tau), ("max forces", F), ("passive", p)):
        if not np.isfinite(arr).all():
            raise ValueError(f"{name} must be finite")
    if (F < 0).any():
        raise ValueError("max_forces * flv must be >= 0 (tension is positive when pulling)")
    if (w <= 0).any():
        raise ValueError("weights must be positive")
    if not (reserve_weight >= 0 and reserve_smoothing > 0):
        raise ValueError("need reserve_weight >= 0 and reserve_smoothing > 0")
    rows = _reserve_rows(reserves, m, joint_names)
    k = len(rows)
    E = np.zeros((m, k))
    E[rows, np.arange(k)] = 1.0
    A = np.hstack([R * F[None, :], E, -E])
    b = tau - R @ p
    P = np.diag(np.r_[2.0 * w, np.full(2 * k, 2.0 * reserve_smoothing)])
    q = np.r_[np.zeros(n), np.full(2 * k, float(reserve_weight))]
    lower = np.r_[_vector(lb, n, "lb"), np.zeros(2 * k)]
    upper = np.r_[_vector(ub, n, "ub"), np.full(2 * k, float(max_reserve))]
    return StaticOptimizationQP(
        problem=qpsolvers.Problem(P, q, A=A, b=b, lb=lower, ub=upper),
        n_muscles=n,
        reserve_rows=rows,
        max_forces=F,
        passive_forces=p,
    )


def implicated_rows(certificate: np.ndarray, fraction: float = IMPLICATED_FRACTION) -> np.ndarray:
    """Rows a Farkas certificate weighs most, largest first.

    Parameters
    ----------
    certificate : ndarray, shape (m,)
        ``w`` with ``min over the box of w'Ax > w'b`` (``extras["certificate"]``).
    fraction : float
        Keep rows with ``|w_j| >= fraction * max|w|``.

    Returns
    -------
    ndarray of int
    """
    w = np.abs(np.asarray(certificate, dtype=float))
    if not w.size or w.max() == 0:
        return np.zeros(0, dtype=int)
    rows = np.flatnonzero(w >= fraction * w.max())
    return rows[np.argsort(-w[rows], kind="stable")]


@dataclass
class MotionResult:
    """Static optimisation of every frame of a motion (arrays indexed by frame first).

    Frames without a solution hold NaN in ``activations``, ``forces`` and
    ``reserves``: never numbers that look like an answer.
    """

    activations: np.ndarray  #: (F, n)
    forces: np.ndarray  #: (F, n) muscle tension, N
    reserves: np.ndarray  #: (F, m) reserve torque per row (0 where none)
    found: np.ndarray  #: (F,) bool
    status: list[str]  #: per frame, the solver's status ("optimal", ...)
    iterations: np.ndarray  #: (F,) solver iterations (-1 if not reported)
    solve_time: np.ndarray  #: (F,) wall time of build + solve, s
    objective: np.ndarray  #: (F,) 1/2 x'Px + q'x
    joint_names: list[str]
    muscle_names: list[str]
    reserve_rows: np.ndarray  #: rows that had a reserve actuator
    implicated: dict[int, list[str]] = field(default_factory=dict)
    """Infeasible frame -> rows its certificate implicates (largest weight first)."""

    @property
    def infeasible_frames(self) -> np.ndarray:
        """Indices of the frames without a solution."""
        return np.flatnonzero(~self.found)

    @property
    def frames_per_second(self) -> float:
        """Frames over the summed build-and-solve time."""
        return float(len(self.found) / max(self.solve_time.sum(), 1e-300))

    def reserve_report(self, tol: float = 0.0) -> dict[str, dict[str, float]]:
        """Rows whose reserve was used: frames, largest and mean absolute torque.

        Parameters
        ----------
        tol : float
            A reserve counts as used in a frame when ``|torque| > tol``. The
            linear reserve cost keeps unused reserves at exactly 0.

        Returns
        -------
        dict
            ``{row name: {"frames": int, "max_abs": float, "mean_abs": float}}``,
            largest ``max_abs`` first; ``mean_abs`` over the frames used.
        """
        out = {}
        r = np.abs(self.reserves[self.found])
        for j in self.reserve_rows:
            used = r[:, j] > tol
            if used.any():
                out[self.joint_names[j]] = {
                    "frames": int(used.sum()),
                    "max_abs": float(r[used, j].max()),
                    "mean_abs": float(r[used, j].mean()),
                }
        return dict(sorted(out.items(), key=lambda kv: -kv[1]["max_abs"]))

    def summary(self) -> str:
        """A few lines: frames solved, speed, infeasible frames and remedies, reserves used."""
        nf = len(self.found)
        lines = [
            f"{int(self.found.sum())}/{nf} frames solved, "
            f"{self.frames_per_second:.0f} frames/s (build + solve), "
            f"median {np.median(self.iterations):.0f} iterations"
        ]
        bad = self.infeasible_frames
        if bad.size:
            lines.append(_infeasible_message(self, bad))
        used = self.reserve_report()
        if used:
            parts = [
                f"{k} ({v['frames']} frames, max {v['max_abs']:.3g})" for k, v in used.items()
            ]
            lines.append("reserves used: " + ", ".join(parts))
        elif self.reserve_rows.size:
            lines.append("reserves: none used")
        return "\n".join(lines)


def _frame_list(frames) -> str:
    return ", ".join(str(i) for i in frames[:10]) + (" ..." if len(frames) > 10 else "")


def _infeasible_message(result: MotionResult, bad: np.ndarray) -> str:
    statuses = sorted(set(result.status[i] for i in bad))
    joints: dict[str, int] = {}
    for i in bad:
        for name in result.implicated.get(int(i), []):
            joints[name] = joints.get(name, 0) + 1
    top = sorted(joints, key=lambda k: -joints[k])[:8]
    msg = (
        f"{bad.size}/{len(result.found)} frames have no solution ({', '.join(statuses)}): "
        f"frames {_frame_list(bad)}. "
    )
    if top:
        msg += f"Joints implicated (Farkas certificate): {', '.join(top)}. "
    proven = [i for i in bad if result.status[i] == "primal_infeasible"]
    # time_limit, max_iter, stalled: no answer, but no proof that none exists.
    unproven = [i for i in bad if result.status[i] != "primal_infeasible"]
    if proven:
        msg += (
            "The muscles cannot produce these torques within the activation bounds. Remedies: "
            "reserve actuators (reserves=True, or a list of joints) to see which joints need "
            "how much, or exclude the joints from the rows (their torques become residuals)."
        )
    if unproven:
        msg += (
            f"{' ' if proven else ''}Frames {_frame_list(unproven)} ended without an answer "
            "and without a proof that none exists: a larger time_limit or max_iter, or "
            "another solver, may find one."
        )
    return msg


def solve_motion(
    moment_arms: np.ndarray,
    max_forces: np.ndarray,
    torques: np.ndarray,
    *,
    flv: np.ndarray | None = None,
    passive_forces: np.ndarray | None = None,
    weights: np.ndarray | float = 1.0,
    lb: np.ndarray | float = 0.0,
    ub: np.ndarray | float = 1.0,
    reserves: bool | Sequence[int | str] | None = None,
    joint_names: Sequence[str] | None = None,
    muscle_names: Sequence[str] | None = None,
    reserve_weight: float = RESERVE_WEIGHT,
    reserve_smoothing: float = RESERVE_SMOOTHING,
    max_reserve: float = np.inf,
    solver: str = _PARTITION,
    warm_start: bool = True,
    warn: bool = True,
    **solver_settings,
) -> MotionResult:
    """Solve every frame of a motion in order, warm-starting from the previous frame.

    Parameters
    ----------
    moment_arms : ndarray, shape (F, m, n)
        Per-frame moment arms (see :func:`build_qp`).
    max_forces : ndarray, shape (n,) or (F, n)
        Maximal isometric forces ``F0``, constant or per frame.
    torques : ndarray, shape (F, m)
        Per-frame generalised forces.
    flv, passive_forces : ndarray, shape (F, n), optional
        Per-frame force-length-velocity factors and passive tensions.
    weights, lb, ub, reserves, joint_names, reserve_weight, reserve_smoothing, max_reserve
        As in :func:`build_qp`, the same for every frame.
    muscle_names : sequence of str, optional
        Column names for the result (default ``muscle0``, ...).
    solver : str
        A qpsolvers solver name; default the partition solver.
    warm_start : bool
        Seed each frame with the last solved frame: ``active_set=`` from its
        ``extras["active_set"]`` when the solver reports one (partition),
        otherwise ``initvals=`` its solution.
    warn : bool
        Issue an :class:`InfeasibleFramesWarning` naming the infeasible frames,
        the implicated joints and the remedies.
    **solver_settings
        Passed to ``qpsolvers.solve_problem``. For the partition solver
        ``eps_abs`` defaults to :data:`EPS_ABS`.

    Returns
    -------
    MotionResult
    """
    R = np.asarray(moment_arms, dtype=float)
    if R.ndim != 3:
        raise ValueError(f"moment_arms must be 3-D (frames, m, n), got shape {R.shape}")
    nf, m, n = R.shape
    if solver == _PARTITION:
        solver_settings.setdefault("eps_abs", EPS_ABS)
    tau = np.asarray(torques, dtype=float)
    if tau.shape != (nf, m):
        raise ValueError(f"torques must have shape ({nf}, {m}), got {tau.shape}")
    F0 = np.broadcast_to(np.asarray(max_forces, dtype=float), (nf, n))
    names = list(joint_names) if joint_names is not None else [f"row{j}" for j in range(m)]
    mnames = list(muscle_names) if muscle_names is not None else [f"muscle{i}" for i in range(n)]
    acts = np.full((nf, n), np.nan)
    forces = np.full((nf, n), np.nan)
    res = np.full((nf, m), np.nan)
    found = np.zeros(nf, dtype=bool)
    status, iters = [], np.full(nf, -1)
    times, objective = np.zeros(nf), np.full(nf, np.nan)
    implicated: dict[int, list[str]] = {}
    seed: dict = {}
    rows = np.zeros(0, dtype=int)
    for t in range(nf):
        start = time.perf_counter()
        qp = build_qp(
            R[t],
            F0[t],
            tau[t],
            flv=None if flv is None else flv[t],
            passive_forces=None if passive_forces is None else passive_forces[t],
            weights=weights,
            lb=lb,
            ub=ub,
            reserves=reserves,
            joint_names=names,
            reserve_weight=reserve_weight,
            reserve_smoothing=reserve_smoothing,
            max_reserve=max_reserve,
        )
        sol = qpsolvers.solve_problem(qp.problem, solver=solver, **seed, **solver_settings)
        times[t] = time.perf_counter() - start
        rows = qp.reserve_rows
        extras = sol.extras or {}
        status.append(str(extras.get("status", "optimal" if sol.found else "not found")))
        iters[t] = int(extras.get("iterations", -1))
        if sol.found and sol.x is not None:
            found[t] = True
            acts[t], forces[t], res[t] = (
                qp.activations(sol.x),
                qp.forces(sol.x),
                qp.reserves(sol.x),
            )
            objective[t] = float(sol.obj) if sol.obj is not None else np.nan
            if warm_start:
                active = extras.get("active_set")
                seed = {"active_set": active} if active is not None else {"initvals": sol.x}
        elif extras.get("certificate") is not None:
            implicated[t] = [names[j] for j in implicated_rows(extras["certificate"])]
    result = MotionResult(
        activations=acts,
        forces=forces,
        reserves=res,
        found=found,
        status=status,
        iterations=iters,
        solve_time=times,
        objective=objective,
        joint_names=names,
        muscle_names=mnames,
        reserve_rows=rows,
        implicated=implicated,
    )
    if warn and not found.all():
        warnings.warn(
            _infeasible_message(result, result.infeasible_frames),
            InfeasibleFramesWarning,
            stacklevel=2,
        )
    return result
