"""Speed benchmark: every ratio of the speed targets, measured side by side in one run.

``python -m comparisons bench [--repeats N] [--frames N] [--quick]``

1. Muscle instances (seed size 508 x 30; MyoSuite full body; OpenSim-sized
   90 x 17 and MyoSuite legs; full body at capacity: torques 1e-6 to 1e-2
   of the box inside what the muscles can produce): median time of
   ``qpsolvers.solve_problem`` for partition and each peer at high-accuracy
   settings, on the same Problem objects (PIQP and ProxQP, which pick a
   dense or a sparse backend by the type of P and A, in both formats, the
   faster counting: ``solvers.variants``), solvers taking turns problem by
   problem. Prints t_peer /
   t_partition (above 1: partition is faster), the geometric mean against the
   fastest peer, and the slowest comparison (partition must never be slower).
2. The linear-algebra limit: one Schur complement build, its Cholesky
   factorisation and one solve (numpy/scipy), on the same instance; also
   with P passed as ``scipy.sparse.diags`` (no O(n^2) scan of a dense P).
3. A smooth 100 Hz motion of a 508-muscle model whose moment arms change with
   the pose: cold frames, warm frames (``PartitionSolver``), frames per second,
   against the fastest peer's per-frame time; then (3b) a maximal effort of
   the bundled full-body pose, torques 1e-4 inside capacity whose direction
   turns from frame to frame (:func:`motion_at_capacity`).
4. Peak memory (tracemalloc) of a 5,000-muscle x 100-torque solve.

Timing is wall time on a shared machine: ratios are what count, and they are
measured in one process, the solvers taking turns problem by problem.
"""

from __future__ import annotations

import argparse
import time
import tracemalloc
import warnings

import numpy as np
import qpsolvers
import scipy.linalg as sla
import scipy.sparse as spa

from . import environment, solvers
from .corpora.synthetic import moment_arm_matrix, muscle_problem


def _problem(A, T, lb, ub, P=None) -> qpsolvers.Problem:
    n = A.shape[1]
    P = 2.0 * np.eye(n) if P is None else P
    return qpsolvers.Problem(P, np.zeros(n), A=A, b=T, lb=lb, ub=ub)


def instances() -> dict[str, list[qpsolvers.Problem]]:
    """Problem families of the speed targets (feasible instances only)."""
    from .corpora.myosim import load_bundled

    families = {
        "seed 508x30": [
            _problem(mp.A, mp.T, mp.lb, mp.ub)
            for mp in (
                muscle_problem(s, load)
                for s in range(3)
                for load in ("light", "heavy", "near_limit")
            )
        ],
        "opensim-size 90x17": [
            _problem(mp.A, mp.T, mp.lb, mp.ub)
            for mp in (muscle_problem(s, "heavy", 90, 17) for s in range(5))
        ],
    }
    poses = load_bundled()
    bundled = [inst for inst in poses if inst.get("feasible", True)]
    for label, prefix in (("myosim full body", "fullbody"), ("myosim legs", "legs")):
        chosen = [i for i in bundled if i["name"].startswith(prefix)]
        if chosen:
            families[label] = [_problem(i["A"], i["T"], i["lb"], i["ub"]) for i in chosen]
    # Any full-body pose with all 71 rows: the torques are made feasible here.
    body = [i for i in poses if i["name"].startswith("fullbody") and i["A"].shape[0] > 60]
    if body:
        families["full body at capacity"] = [
            at_capacity(i, delta, seed)
            for seed, i in enumerate(body[:3])
            for delta in CAPACITY_DISTANCES
        ]
    return families


# How far inside what the muscles can produce the "at capacity" torques lie,
# as a fraction of the box (maximal efforts: most muscles saturate).
CAPACITY_DISTANCES = (1e-6, 1e-4, 1e-2)


def at_capacity(instance: dict, delta: float, seed: int) -> qpsolvers.Problem:
    """Torques ``delta`` inside the edge of what the instance's muscles can produce.

    b = A x*, x* = (1 - delta) v + delta u, with v the vertex of the box that
    maximises w'Ax for a random w and u a random point of the box.
    """
    A, lb, ub = instance["A"], instance["lb"], instance["ub"]
    return _problem(A, torques_at_capacity(A, lb, ub, delta, np.random.default_rng(seed)), lb, ub)


def torques_at_capacity(A, lb, ub, delta: float, rng: np.random.Generator) -> np.ndarray:
    """A x*, x* = (1 - delta) v + delta u (see :func:`at_capacity`), drawn from ``rng``."""
    vertex = np.where(A.T @ rng.standard_normal(A.shape[0]) > 0.0, ub, lb)
    return A @ ((1.0 - delta) * vertex + delta * rng.uniform(lb, ub))


# An untimed call above this many seconds: the solver is timed once there;
# and the seconds after which a peer's pass over a motion's frames stops.
SLOW_CALL = 0.5
SLOW_PASS = 2.0


def median_times(
    problems, names, repeats: int, formats: dict | None = None
) -> dict[str, np.ndarray]:
    """Median time per problem and solver (seconds); NaN where a solver failed.

    Problem by problem, each solver makes one untimed call and then
    ``repeats`` timed calls in a row. Interleaving single calls would charge
    each solver for the others' leftovers: some peers leave worker threads
    spinning after they return (HiGHS, for one), which on a 2-core machine
    slowed the next solver's call 2-3x whoever it was. A solver whose
    untimed call fails is not timed on that problem, and one whose untimed
    call took more than ``SLOW_CALL`` seconds is timed once (at capacity,
    OSQP runs 10 s to its iteration limit). A peer with a dense and a sparse
    backend (``solvers.TWO_BACKENDS``) is timed on both formats and keeps
    the faster median; ``formats``, when given, collects the format that won
    per solver (one entry a problem).
    """
    times = {name: np.full(len(problems), np.nan) for name in names}
    for i, problem in enumerate(problems):
        for name in names:
            kwargs = solvers.settings_for(
                name, solvers.HIGH if name != "partition" else solvers.DEFAULT
            )
            for fmt, prepared in solvers.variants(problem, name):
                elapsed = _median_time(prepared, name, kwargs, repeats)
                # A format that fails does not erase the other's time.
                if np.isfinite(elapsed) and not elapsed >= times[name][i]:
                    times[name][i] = elapsed
                    if formats is not None:
                        formats.setdefault(name, {})[i] = fmt
    return times


def _median_time(problem: qpsolvers.Problem, name: str, kwargs: dict, repeats: int) -> float:
    """Median seconds of ``repeats`` calls after an untimed one; NaN when a call fails."""
    start = time.perf_counter()
    sol = qpsolvers.solve_problem(problem, solver=name, **kwargs)
    if not sol.found:
        return np.nan
    slow = time.perf_counter() - start > SLOW_CALL
    samples = []
    for _ in range(1 if slow else repeats):
        start = time.perf_counter()
        sol = qpsolvers.solve_problem(problem, solver=name, **kwargs)
        elapsed = time.perf_counter() - start
        if sol.found:
            samples.append(elapsed)
    return float(np.median(samples)) if samples else np.nan


def limit_time(problem: qpsolvers.Problem, repeats: int) -> float:
    """One Schur complement build + Cholesky + solve, numpy/scipy, median seconds."""
    A = problem.A
    w = np.full(A.shape[1], 0.5)
    rhs = A @ w
    samples = []
    for _ in range(max(repeats, 20)):
        start = time.perf_counter()
        S = (A * w) @ A.T
        sla.cho_solve(sla.cho_factor(S), rhs)
        samples.append(time.perf_counter() - start)
    return float(np.median(samples))


def _sparse_diagonal(problem: qpsolvers.Problem) -> qpsolvers.Problem:
    """The problem with its (dense, diagonal) P as a scipy.sparse DIA matrix."""
    P = spa.diags(np.diag(problem.P))
    return qpsolvers.Problem(
        P, problem.q, problem.G, problem.h, problem.A, problem.b, problem.lb, problem.ub
    )


def geometric_mean(values) -> float:
    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values) & (values > 0)]
    return float(np.exp(np.log(values).mean())) if values.size else float("nan")


def report_families(families, names, repeats: int) -> None:
    print("\n== 1-2. Per-instance speed (t_peer / t_partition; > 1 means partition is faster)")
    for label, problems in families.items():
        won: dict = {}
        med = median_times(problems, names, repeats, won)
        part = med["partition"]
        peers = [n for n in names if n != "partition"]
        ratios = {n: med[n] / part for n in peers}
        fastest = np.nanmin(np.vstack([med[n] for n in peers]), axis=0)
        limit = np.array([limit_time(p, repeats) for p in problems])
        # The same problems with P given as scipy.sparse.diags: what reading
        # a dense P (an O(n^2) scan to find it is diagonal) costs partition.
        sparse_p = median_times([_sparse_diagonal(p) for p in problems], ["partition"], repeats)
        cells = "  ".join(f"{_label(n, won)} {geometric_mean(r):.1f}x" for n, r in ratios.items())
        worst = min(((np.nanmin(r), n) for n, r in ratios.items() if np.isfinite(r).any()))
        print(
            f"{label:20s} n={problems[0].A.shape[1]:4d} m={problems[0].A.shape[0]:3d}  "
            f"partition median {1e3 * np.median(part):.3f} ms  vs fastest peer "
            f"{geometric_mean(fastest / part):.1f}x (geo. mean)  slowest case {worst[0]:.2f}x "
            f"({_label(worst[1], won)})  partition / limit {geometric_mean(part / limit):.1f}x "
            f"(P sparse: {geometric_mean(sparse_p['partition'] / limit):.1f}x)"
        )
        print(f"{'':20s} {cells}")


def _label(name: str, won: dict) -> str:
    """The solver's name, with the format(s) it was fastest in when it has two backends."""
    if name not in solvers.TWO_BACKENDS or not won.get(name):
        return name
    return f"{name}[{'/'.join(sorted(set(won[name].values())))}]"


def motion(n_frames: int, n_muscles: int = 508, n_joints: int = 30, seed: int = 0):
    """Smooth 100 Hz frames: moment arms and activations vary with a slow pose."""
    rng = np.random.default_rng(seed)
    A0 = moment_arm_matrix(rng, n_muscles, n_joints)
    phase = rng.uniform(0, 2 * np.pi, A0.shape)
    a_phase = rng.uniform(0, 2 * np.pi, n_muscles)
    lb, ub = np.zeros(n_muscles), np.ones(n_muscles)
    # The weights do not change during a motion: one P for every frame, as a
    # user would write it (PartitionSolver then analyses P once).
    P = 2.0 * np.eye(n_muscles)
    frames = []
    for k in range(n_frames):
        t = k / 100.0
        A = A0 * (1.0 + 0.2 * np.sin(2 * np.pi * 0.5 * t + phase))
        a_star = 0.45 + 0.4 * np.sin(2 * np.pi * 1.0 * t + a_phase)
        frames.append(_problem(A, A @ a_star, lb, ub, P))
    return frames


# Frames over which the maximal effort's direction parameter grows by 0.5.
CAPACITY_MOTION_FRAMES = 200


def motion_at_capacity(n_frames: int, delta: float = 1e-4, seed: int = 0):
    """A maximal effort: a full-body pose's torques ``delta`` inside capacity, turning slowly.

    b = A x*, x* = (1 - delta) v + delta u as in :func:`at_capacity`, with v
    the vertex of the box that maximises w'Ax for w = cos(a) w0 + sin(a) w1,
    a growing by 0.5 over each ``CAPACITY_MOTION_FRAMES`` frames (2 s at 100
    Hz; v changes every frame or two), and u moving from u0 to u1 over the
    first of them, then staying (a point of the box: every frame feasible):
    fewer frames (``--quick``) are the start of the same motion. None
    without the bundled full-body poses.
    """
    from .corpora.myosim import load_bundled

    body = [i for i in load_bundled() if i["name"].startswith("fullbody") and i["A"].shape[0] > 60]
    if not body:
        return None
    A, lb, ub = body[0]["A"], body[0]["lb"], body[0]["ub"]
    rng = np.random.default_rng(seed)
    w0, w1 = rng.standard_normal(A.shape[0]), rng.standard_normal(A.shape[0])
    u0, u1 = rng.uniform(lb, ub), rng.uniform(lb, ub)
    P = 2.0 * np.eye(A.shape[1])
    frames = []
    for k in range(n_frames):
        s = k / (CAPACITY_MOTION_FRAMES - 1)
        vertex = np.where(A.T @ (np.cos(0.5 * s) * w0 + np.sin(0.5 * s) * w1) > 0.0, ub, lb)
        u = u0 + min(s, 1.0) * (u1 - u0)
        x_star = (1.0 - delta) * vertex + delta * u
        frames.append(_problem(A, A @ x_star, lb, ub, P))
    return frames


def report_motion(frames, title: str, names) -> None:
    from qpsolvers_partition.sequence import PartitionSolver

    n_frames = len(frames)
    print(f"\n== {title}, {n_frames} frames")
    # Each pass runs the frames back to back, as a real-time loop would and
    # as the peers are timed below (a mean over a back-to-back pass); until
    # session 6 cold and warm solves alternated frame by frame.
    cold_t, cold_x, iterations = [], [], [[], []]
    for problem in frames:
        start = time.perf_counter()
        cold = qpsolvers.solve_problem(problem, solver="partition")
        cold_t.append(time.perf_counter() - start)
        assert cold.found
        cold_x.append(cold.x)
        iterations[0].append(cold.extras["iterations"])
    warm_solver = PartitionSolver()
    warm_t, warm_x = [], []
    pass_start = time.perf_counter()
    for problem in frames:
        start = time.perf_counter()
        warm = warm_solver.solve(problem)
        warm_t.append(time.perf_counter() - start)
        warm_x.append(warm.x if warm.found else None)
        iterations[1].append(warm.extras["iterations"])
    warm_pass = (time.perf_counter() - pass_start) / n_frames
    for x_cold, x_warm in zip(cold_x, warm_x, strict=True):
        assert x_warm is not None and np.abs(x_cold - x_warm).max() <= 1e-9
    peers = {}
    sample = frames[:: max(1, n_frames // 10)]
    for name in (n for n in names if n != "partition"):
        kwargs = solvers.settings_for(name, solvers.HIGH)
        # A peer with two backends: the faster format's pass. A pass stops
        # after SLOW_PASS seconds (OSQP at capacity: 9 s a frame).
        per_frame = [solvers.variants(p, name) for p in sample]
        for fmt in range(len(per_frame[0])):
            prepared = [variants[fmt][1] for variants in per_frame]
            start, done, found = time.perf_counter(), 0, True
            for p in prepared:
                # A format that fails a frame does not count (it could fail fast).
                found = qpsolvers.solve_problem(p, solver=name, **kwargs).found
                done += 1
                if not found or time.perf_counter() - start > SLOW_PASS:
                    break
            elapsed = (time.perf_counter() - start) / done if found else np.inf
            peers[name] = min(peers.get(name, np.inf), elapsed)
    fastest_name = min(peers, key=peers.get)
    cold_med, warm_med = np.median(cold_t), np.median(warm_t)
    print(
        f"cold {1e3 * cold_med:.3f} ms/frame (median {np.median(iterations[0]):.0f} iterations), "
        f"warm {1e3 * warm_med:.3f} ms/frame (median {np.median(iterations[1]):.0f} iterations): "
        f"warm is {cold_med / warm_med:.2f}x faster (medians)"
    )
    print(
        f"warm pass {1e3 * warm_pass:.3f} ms/frame, {1.0 / warm_pass:.0f} frames/s; fastest peer "
        f"{fastest_name} {1e3 * peers[fastest_name]:.3f} ms/frame: warm partition throughput "
        f"is {peers[fastest_name] / warm_pass:.1f}x (means of back-to-back passes); "
        + "  ".join(f"{n} {1e3 * t:.2f} ms" for n, t in peers.items())
    )


def report_memory() -> None:
    print("\n== 4. Memory: 5,000 muscles x 100 torques, diagonal P (passed sparse)")

    mp = muscle_problem(0, "heavy", 5000, 100)
    problem = qpsolvers.Problem(
        spa.diags(np.full(5000, 2.0)), mp.q, A=mp.A, b=mp.T, lb=mp.lb, ub=mp.ub
    )
    tracemalloc.start()
    start = time.perf_counter()
    sol = qpsolvers.solve_problem(problem, solver="partition")
    elapsed = time.perf_counter() - start
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    dense_kkt = (5000 + 100) ** 2 * 8
    print(
        f"found {sol.found} in {1e3 * elapsed:.1f} ms, {sol.extras['iterations']} iterations; "
        f"peak traced memory {peak / 2**20:.1f} MiB (A itself is {mp.A.nbytes / 2**20:.1f} MiB; "
        f"a dense KKT matrix would be {dense_kkt / 2**20:.0f} MiB)"
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m comparisons bench", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--quick", action="store_true", help="fewer repeats and frames")
    args = parser.parse_args(argv)
    if args.quick:
        args.repeats, args.frames = 3, 50
    warnings.simplefilter("ignore")
    names = solvers.select(verbose=False)
    names = [n for n in names if n != "quadprog"]  # no tolerances: not a high-accuracy peer
    env = environment.describe()
    print("environment: " + ", ".join(f"{k}={v}" for k, v in env.items()))
    print(f"solvers: {names} (peers at the 'high' settings of comparisons/solvers.py)")
    report_families(instances(), names, args.repeats)
    report_motion(motion(args.frames), "3. Smooth 100 Hz motion, 508 muscles x 30 torques", names)
    at_capacity_frames = motion_at_capacity(args.frames)
    if at_capacity_frames is not None:
        report_motion(
            at_capacity_frames,
            "3b. A maximal effort: full body 416 x 71, torques 1e-4 inside capacity",
            names,
        )
    report_memory()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
