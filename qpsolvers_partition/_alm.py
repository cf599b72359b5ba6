"""Proximal augmented Lagrangian with semismooth Newton steps (non-diagonal P, or rank lost).

The method of QPALM (Hermans, Themelis and Patrinos, "QPALM: A Newton-type
Proximal Augmented Lagrangian Method for Quadratic Programs", 58th IEEE CDC,
2019), without its factorisation updates and penalty rules, here for
a convex P and the rows Ax = b, lb <= x <= ub. Each outer iteration minimises
over x, without constraints,

    phi(x) = 1/2 x'Px + q'x + rho/2 |x - x_k|^2
             + sigma/2 |Ax - b + y_k/sigma|^2 + tau/2 dist(x + z_k/tau, box)^2,

a convex piecewise quadratic that is once differentiable. Its semismooth
Newton step solves the sparse quasi-definite system

    [[P + rho I + tau D_J, A'], [A, -I/sigma]] [d; u] = [-grad phi; 0]

(D_J: the bounds whose shifted point x + z_k/tau lies outside the box), and
an exact line search along d finds the root of the piecewise linear, monotone
derivative of phi. The multipliers are then y = y_k + sigma(Ax - b) and
z = tau (w - clip(w)), w = x + z_k/tau: z_box in qpsolvers' sign convention.

The iteration runs on the Ruiz-equilibrated problem (D P D, E A D); the
polish and the acceptance test on the original one.

Unlike the dual partitioning iteration on a lifted problem (``_proximal``),
nothing here densifies P: a step costs one sparse LU of an (n + m) matrix with
the nonzeros of P and A, or a low-rank update of the last one
(``_alm_system.NewtonSystem``). It is a first attempt only: its answer is the exact
KKT solution of a partition it identifies (``_polish.polish``, or the
active-set steps of ``_crossover`` from there), accepted only when the
original problem's relative residuals meet ``Settings.tol``. When it does
not get there (its Newton steps stop converging twice in a row, or the
residual stops halving), the caller falls back to the proximal partitioning
loop (or, for a diagonal P whose dual iteration lost rank at its first step,
see ``partition_._solve_definite``, to the dual iteration), which also gives
the infeasibility certificates. Measured on the
Maros-Meszaros problems with a non-diagonal P: CVXQP2_M 0.4 s (the lifted
loop did not finish in 10 s), GOULDQP3 0.2 s (4 s), CVXQP*_S 2-20x faster;
the LP-like GOULDQP2 (half the diagonal of P zero), QSCSD6 and QBANDM in
2-3 s, with 100-300 Newton steps per inner solve (9 s, a stall, and 0.7 s in
the fallback); QSCSD8 and QGROW7/15/22, whose partitions are a few bounds
from exact at degenerate faces, through the crossover in 1-7 s.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as spa

from . import _deadline
from ._active_set import Result, Settings
from ._alm_system import NewtonSystem, outer_indices
from ._box import Partition
from ._crossover import crossover
from ._polish import POLISH_BELOW, candidate_partitions, polish
from ._residuals import partition_residual

try:
    from ._equilibration import ruiz_scales
except ImportError:  # not built: the numpy loop
    ruiz_scales = None

# Penalties relative to the largest diagonal entry of P: the bound penalty
# tau and the row penalty sigma start at SIGMA_START and grow by
# SIGMA_GROWTH while a residual does not shrink by SIGMA_CONTRACTION, up to
# SIGMA_MAX; the proximal weight rho stays at RHO (it only makes the Newton
# systems nonsingular where P is).
SIGMA_START = 1e2
SIGMA_GROWTH = 10.0
SIGMA_CONTRACTION = 0.25
SIGMA_MAX = 1e8
RHO = 1e-8
MAX_OUTER = 60
# Newton steps per inner solve: on LP-like problems the active set changes by
# a few bounds a step, and GOULDQP2 and QSCSD6 needed 100-300 (at 40 both
# fell back to the proximal loop: 9 s and a stall, against 2.4 s and 2.8 s).
MAX_NEWTON = 300
# Once the residual is below NEAR_SOLUTION, the steps start next to the
# answer, where semismooth Newton converges in a few: hundreds there mean a
# degenerate vertex (QGROW*: 300 and 300 again at 5e-8), left to the fallback
# after MAX_NEWTON_NEAR.
NEAR_SOLUTION = 1e-6
MAX_NEWTON_NEAR = 40
MAX_UNCONVERGED = 2
# Inner tolerance on |grad phi| relative to the largest gradient term: starts
# at INNER_START and shrinks by INNER_DECREASE each outer iteration (and to
# a tenth of the outer residual), as in QPALM; shrinking with the residual
# alone, it stayed put when the residual did (GOULDQP2 at 5e-2).
INNER_START = 1e-2
INNER_FLOOR = 1e-9
INNER_DECREASE = 0.1
# Outer iterations without halving the best residual before giving up.
STALL_ITERATIONS = 5
# A polished point this close to rounding (relative KKT residual) is taken at
# once; one within tol only after EXTRA_ITERATIONS more tries.
EXACT = 1e-14
EXTRA_ITERATIONS = 3
# Crossovers (``_crossover.crossover``, up to 50 exact solves each) per solve:
# once the residual is below POLISH_BELOW and no polish meets tol. QSCSD8's
# iterates, rounded one way, needed a third (at a residual of 3e-11); with
# two, the augmented Lagrangian gave up and the fallback took 15 s, not 5.
CROSSINGS = 4
# Residual above which the iterate's partition is polished only if it repeats.
POLISH_EARLY = 1e-2
# The closest iterate's residual below which a failing iteration still tries
# one crossover from it (above POLISH_BELOW, where none was tried).
LAST_CROSSOVER_BELOW = 1e-4


def solve_alm(qp, settings: Settings, x0: np.ndarray) -> Result | None:
    """The exact solution found by the augmented Lagrangian iteration, or None.

    Parameters
    ----------
    qp :
        Validated problem (P diagonal, ``qp.diag``, or not, ``qp.P``).
    settings :
        Solver settings (``tol``).
    x0 :
        Starting point (clipped to the box).
    """
    P = spa.csc_matrix(spa.diags(qp.diag) if qp.diag is not None else qp.P)
    original = _with_sparse_P(qp, P)
    P, A, D, E = _equilibrated(P, spa.csc_matrix(qp.A))
    n, m = qp.n, qp.m
    system = NewtonSystem(P, A)
    qp = dataclasses.replace(
        qp, P=None, diag=None, q=D * qp.q, A=A, b=E * qp.b, lb=qp.lb / D, ub=qp.ub / D
    )
    scale = max(float(np.abs(P.diagonal()).max(initial=0.0)), 1.0)
    sigma = np.full(m, SIGMA_START * scale)
    tau = SIGMA_START * scale
    rho = RHO * scale
    x = np.clip(x0 / D, qp.lb, qp.ub)
    y, z = np.zeros(m), np.zeros(n)
    previous_rows = np.full(m, np.inf)
    previous_bounds = np.inf
    accepted, deadline = None, MAX_OUTER
    newton = 0
    inner_tol = INNER_START
    best, stalls, unconverged = np.inf, 0, 0
    crossings = 0
    closest = (np.inf, None, None, None)
    definite = not original.singular
    previous_part = Partition(np.zeros(n, dtype=bool), np.zeros(n, dtype=bool))
    try:
        for k in range(1, MAX_OUTER + 1):
            _deadline.check()
            limit = MAX_NEWTON if best > NEAR_SOLUTION else MAX_NEWTON_NEAR
            x, steps = _minimise(qp, system, x, y, z, sigma, tau, rho, inner_tol, limit)
            if x is None:
                return None
            newton += steps
            # Semismooth Newton that does not converge (LP-like rows of P, steps
            # that cross one bound at a time) is better left to the fallback,
            # unless the last outer step still halved the residual: CVXQP3_M
            # (300 steps at 2.9e-5, the residual falling tenfold an outer step)
            # then went to the proximal loop and ran past 600 s; going on, it
            # is polished exactly in 4 s.
            unconverged = unconverged + 1 if steps == limit and stalls > 0 else 0
            if unconverged >= MAX_UNCONVERGED:
                break
            rows = A @ x - qp.b
            w = x + z / tau
            y = y + sigma * rows
            z = tau * (w - np.clip(w, qp.lb, qp.ub))
            new_part = Partition(z < 0.0, z > 0.0)
            x_orig, y_orig = D * x, E * y
            res = partition_residual(original, x_orig, y_orig, new_part)
            # LP-like variables sit at a bound with z = 0 (QSCSD8: 80 of them);
            # left free, the polish moves them along the face, out of the box.
            found = []
            # Far from the solution (res above POLISH_EARLY) the iterate's own
            # partition is polished only once it repeats: on CONT-101 the two
            # polishes of changing partitions at res 0.1 failed at 1.2 s each.
            repeated = res <= POLISH_EARLY or _same(new_part, previous_part)
            previous_part = new_part
            candidates = candidate_partitions(original, x_orig, new_part, repeated, res)
            for candidate in candidates:
                if definite and accepted is not None and _same(candidate, accepted[3]):
                    # x is unique on a partition when P is definite: polished
                    # again it would only round differently (CONT-200: 1.1e-14,
                    # 1.05e-14, 8.8e-15, at 1.8 s each).
                    continue
                polished = polish(original, x_orig, candidate, y_orig)
                if polished is not None:
                    pres = partition_residual(original, *polished, candidate)
                    found.append((pres, *polished, candidate, ("exact_polish",)))
            # Several bounds away from an exact partition (degenerate faces), a
            # few active-set steps on the original problem finish the job.
            exact = any(f[0] <= settings.tol for f in found)
            if accepted is None and not exact and res <= POLISH_BELOW and crossings < CROSSINGS:
                crossings += 1
                crossed = crossover(original, x_orig, candidates[-1], y_orig, settings.tol)
                if crossed is not None:
                    found.append((crossed[3], *crossed[:3], crossed[4]))
            for pres, px, py, candidate, how in found:
                if pres <= settings.tol and (accepted is None or pres < accepted[0]):
                    deadline = k + EXTRA_ITERATIONS if accepted is None else deadline
                    accepted = (pres, px, py, candidate, how)
            # A polish within tol but above rounding (a slightly wrong partition
            # at a degenerate vertex: 7e-13 of terms of 2e6 seen) may give way to
            # the exact partition a few iterations later.
            if accepted is not None and (accepted[0] <= EXACT or k >= deadline):
                return _found(accepted, newton)
            if settings.verbose:
                sigmas = f"sigma {sigma.max():.1e} tau {tau:.1e}"
                print(f"alm {k}: res {res:.1e} newton {steps} {sigmas}")
            # Rows (and bounds) that did not contract get a larger penalty.
            slow = np.abs(rows) > SIGMA_CONTRACTION * previous_rows
            sigma = np.where(slow, np.minimum(sigma * SIGMA_GROWTH, SIGMA_MAX * scale), sigma)
            bounds = float(np.abs(z).max(initial=0.0)) / tau  # how far w is outside the box
            if bounds > SIGMA_CONTRACTION * previous_bounds:
                tau = min(tau * SIGMA_GROWTH, SIGMA_MAX * scale)
            previous_rows, previous_bounds = np.abs(rows), bounds
            # The polish, not the inner solve, gives the digits: past INNER_FLOOR
            # a semismooth Newton step at a large penalty only meets rounding.
            inner_tol = max(min(INNER_DECREASE * inner_tol, 0.1 * res), INNER_FLOOR)
            if res < closest[0]:
                closest = (res, x_orig, y_orig, candidates[-1] if candidates else new_part)
            best, stalls = (res, 0) if res < 0.5 * best else (best, stalls + 1)
            if stalls >= STALL_ITERATIONS:
                break
    except _deadline.OutOfTime:
        # An answer within tol that was waiting for a better one is an answer.
        if accepted is None:
            raise
        return _found(accepted, newton)
    if accepted is None:
        accepted = _last_crossover(original, closest, crossings, settings.tol)
    return None if accepted is None else _found(accepted, newton)


def _last_crossover(qp, closest: tuple, crossings: int, tol: float) -> tuple | None:
    """A crossover from the closest iterate, when the iteration gives up short of POLISH_BELOW.

    With its penalties at their cap the iteration can stop a few bounds from
    the exact partition and drift away again (a sparse staircase with n - m
    = 2: one bound wrong at a residual of 4e-5, then 2e-3).
    """
    res, x, y, part = closest
    if res > LAST_CROSSOVER_BELOW or res <= POLISH_BELOW or crossings >= CROSSINGS:
        return None
    crossed = crossover(qp, x, part, y, tol)
    if crossed is None:
        return None
    return (crossed[3], *crossed[:3], crossed[4])


# Largest density of a dense-stored P that the polish and crossover get as sparse.
SPARSE_P_DENSITY = 0.1


def _with_sparse_P(qp, P: spa.csc_matrix):
    """The problem with a sparse P for the polish and crossover, if P is dense but sparse.

    Validation stores a small or doubtful semidefinite P dense (until
    session 16, every one); each exact solve of the polish and crossover then
    indexed and converted that dense P: 11 ms a solve on QSCSD8 (n = 2750,
    4880 nonzeros, then dense), 2.2 s of its 6.8 s.
    """
    if qp.P is None or spa.issparse(qp.P) or P.nnz > SPARSE_P_DENSITY * qp.n**2:
        return qp
    return dataclasses.replace(qp, P=P)


def _same(a: Partition, b: Partition) -> bool:
    return np.array_equal(a.lower, b.lower) and np.array_equal(a.upper, b.upper)


def _found(accepted: tuple, newton: int) -> Result:
    pres, x, y, part, how = accepted
    return Result("optimal", x, y, newton, part, ["alm", *how], residual=pres)


def _minimise(qp, system, x, y, z, sigma, tau, rho, inner_tol, limit: int):
    """Semismooth Newton with exact line search on phi; (x, Newton steps) or (None, steps)."""
    P, A = system.P, system.A
    anchor = x.copy()
    for step in range(limit):
        _deadline.check()
        rows = A @ x - qp.b
        w = x + z / tau
        outside = tau * (w - np.clip(w, qp.lb, qp.ub))
        Px = P @ x
        ATy = A.T @ (y + sigma * rows)
        smooth = Px + qp.q + rho * (x - anchor) + ATy
        grad = smooth + outside
        size = max(1.0, *(float(np.abs(v).max(initial=0.0)) for v in (Px, qp.q, ATy, outside)))
        if float(np.abs(grad).max(initial=0.0)) <= inner_tol * size:
            return x, step
        active = (w < qp.lb) | (w > qp.ub)
        d = system.direction(rho + tau * active, sigma, grad)
        if d is None or not np.isfinite(d).all():
            return None, step
        Ad = A @ d
        curvature = float(d @ (P @ d) + rho * (d @ d) + Ad @ (sigma * Ad))
        x = x + _exact_step(w, d, qp.lb, qp.ub, tau, float(smooth @ d), curvature) * d
    return x, limit


def _exact_step(w, d, lb, ub, tau: float, slope: float, curvature: float) -> float:
    """The minimiser t > 0 of phi(x + t d): the root of its monotone, piecewise linear slope.

    The smooth part of phi contributes ``slope + t curvature``; a bound term
    tau/2 dist(w + t d, box)^2 contributes tau d_i (w_i + t d_i - clip(w_i +
    t d_i)), which changes slope where w_i + t d_i crosses lb_i or ub_i.
    """
    const = slope
    # Bound terms active at t = 0+.
    low_now = (w < lb) | ((w == lb) & (d < 0))
    up_now = (w > ub) | ((w == ub) & (d > 0))
    now = low_now | up_now
    bound_now = np.where(low_now, lb, ub)
    const += float(tau * (d[now] @ (w[now] - bound_now[now])))
    slope = curvature + float(tau * (d[now] @ d[now]))
    # Events: a bound term starts (+) or stops (-) at t = (bound - w)/d.
    times, dconst, dslope = [], [], []
    with np.errstate(divide="ignore", invalid="ignore"):
        for bound, entering in ((lb, d < 0), (ub, d > 0)):
            t = (bound - w) / d
            ok = np.isfinite(t) & (t > 0) & (d != 0)
            sign = np.where(entering, 1.0, -1.0)[ok]
            times.append(t[ok])
            dconst.append(sign * tau * d[ok] * (w[ok] - bound[ok]))
            dslope.append(sign * tau * d[ok] ** 2)
    times = np.concatenate(times)
    if times.size == 0:
        return -const / slope
    order = np.argsort(times)
    times = times[order]
    consts = const + np.concatenate([[0.0], np.cumsum(np.concatenate(dconst)[order])])
    slopes = slope + np.concatenate([[0.0], np.cumsum(np.concatenate(dslope)[order])])
    # Slope of phi just before each event, with the state before it.
    before = consts[:-1] + slopes[:-1] * times
    hit = np.flatnonzero(before >= 0.0)
    j = int(hit[0]) if hit.size else times.size
    if slopes[j] > 0.0:
        return float(-consts[j] / slopes[j])
    return float(times[min(j, times.size - 1)])


RUIZ_STEPS = 10


def _equilibrated(P, A):
    """Ruiz equilibration of [[P, A'], [A, 0]]: (D P D, E A D, D, E).

    Rows and columns of the scaled matrix have max-norms near 1: QGROW's x
    reaches 1e6, and unscaled its semismooth Newton steps crossed one bound
    at a time. The steps scale the entries' magnitudes in place, in the
    order of the matrix products (so D and E are the same to the last bit):
    with a product of sparse matrices per step they took 20 ms of a 29 ms
    solve of TAME (n = 2). The steps run in the compiled kernel where it is
    built (``_equilibration.pyx``; with ``_scaled``, STCQP1 7.4 -> 3.0 ms), else
    in numpy.
    """
    n, m = P.shape[0], A.shape[0]
    D, E = np.ones(n), np.ones(m)
    # Duplicates summed, as the products did (validation may keep them).
    P, A = spa.csc_matrix(P, copy=True), spa.csc_matrix(A, copy=True)
    P.sum_duplicates()
    A.sum_duplicates()
    rows_of_A = spa.csr_matrix(A)
    if ruiz_scales is not None:
        ruiz_scales(*_magnitudes(P), *_magnitudes(A), *_magnitudes(rows_of_A), D, E, RUIZ_STEPS)
    else:
        _ruiz_steps(P, A, rows_of_A, D, E)
    return _scaled(P, D, D), _scaled(A, E, D), D, E


def _scaled(M: spa.csc_matrix, left: np.ndarray, right: np.ndarray) -> spa.csc_matrix:
    """diag(left) M diag(right) as the products of sparse matrices give it, without them.

    Each entry (left_i M_ij) right_j, sorted, entries that round to zero
    dropped (as the products drop them): 1.5 of STCQP1's 3.4 ms.
    """
    scaled = spa.csc_matrix((M.data.copy(), M.indices.copy(), M.indptr.copy()), shape=M.shape)
    scaled.data = (left[M.indices] * M.data) * right[outer_indices(M)]
    scaled.eliminate_zeros()
    scaled.sort_indices()
    return scaled


def _magnitudes(M) -> tuple:
    """(indptr, indices, |data|) of a compressed matrix, the indices as the kernel's np.intp."""
    return M.indptr.astype(np.intp), M.indices.astype(np.intp), np.abs(M.data)


def _ruiz_steps(P, A, rows_of_A, D: np.ndarray, E: np.ndarray) -> None:
    """``RUIZ_STEPS`` steps on D and E in place, in numpy (``_equilibration.ruiz_scales``)."""
    p_rows, p_cols, p_abs = P.indices, outer_indices(P), np.abs(P.data)
    a_rows, a_cols, a_abs = A.indices, outer_indices(A), np.abs(A.data)
    r_rows, r_cols, r_abs = outer_indices(rows_of_A), rows_of_A.indices, np.abs(rows_of_A.data)
    for _ in range(RUIZ_STEPS):
        cols = np.maximum(
            _segment_max((D[p_rows] * p_abs) * D[p_cols], P.indptr),
            _segment_max((E[a_rows] * a_abs) * D[a_cols], A.indptr),
        )
        rows = _segment_max((E[r_rows] * r_abs) * D[r_cols], rows_of_A.indptr)
        D /= np.sqrt(np.where(cols > 0.0, cols, 1.0))
        E /= np.sqrt(np.where(rows > 0.0, rows, 1.0))


def dense_equilibrated(P: np.ndarray, A: np.ndarray):
    """:func:`_equilibrated` for dense P and A (small problems: no sparse objects)."""
    D, E = np.ones(P.shape[0]), np.ones(A.shape[0])
    absP, absA = np.abs(P), np.abs(A)
    for _ in range(RUIZ_STEPS):
        scaled = absA * E[:, None] * D
        cols = np.maximum((absP * D[:, None] * D).max(axis=0), scaled.max(axis=0, initial=0.0))
        rows = scaled.max(axis=1, initial=0.0)
        D /= np.sqrt(np.where(cols > 0.0, cols, 1.0))
        E /= np.sqrt(np.where(rows > 0.0, rows, 1.0))
    return P * D[:, None] * D, A * E[:, None] * D, D, E


def _segment_max(values: np.ndarray, indptr: np.ndarray) -> np.ndarray:
    """max of values[indptr[j]:indptr[j + 1]] for each j (0 where empty)."""
    out = np.zeros(indptr.size - 1)
    nonempty = np.flatnonzero(np.diff(indptr) > 0)
    if nonempty.size:
        out[nonempty] = np.maximum.reduceat(values, indptr[nonempty])
    return out
