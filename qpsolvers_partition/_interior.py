"""Mehrotra's predictor-corrector interior point method, as a partition finder.

For min 1/2 x'Px + q'x s.t. Ax = b, lb <= x <= ub with bound slacks
x - s_l = lb and x + s_u = ub (finite bounds only) and multipliers
z_l, z_u >= 0, each step solves the Newton system of the perturbed KKT
conditions

    P x + q + A'y - z_l + z_u = 0,   A x = b,   s_l z_l = s_u z_u = mu,

which after eliminating the slacks and bound multipliers is the quasi-definite

    [[P + Z_l S_l^-1 + Z_u S_u^-1 + reg I, A'], [A, -reg I]] [dx; dy] = [r_x; r_y],

factored once per iteration (``_interior_system``: by the structure of P
and A, a sparse L D L' of K, a Schur complement, or the elimination of the
slacks of G x <= h) and solved twice, for Mehrotra's
affine-scaling predictor and his corrector (centring sigma = (mu_aff/mu)^3),
each with two steps of iterative refinement against the unregularised matrix.
The start is Mehrotra's: the least-squares point of the unit-weighted system,
slacks and multipliers shifted positive and balanced.

Like the augmented Lagrangian (``_alm``), it only identifies a partition:
once mu is small, each new partition read off the iterate (a bound is active
where its multiplier exceeds its slack) is polished (``_polish.polish``, the
exact KKT solve of the original problem on it), and the answer is accepted
only when ``partition_residual`` meets ``Settings.tol``. Where no polish does
(degenerate faces), ``_crossover`` steps start from the closest iterate.
An interior point method needs no rank, takes no bound at a time and its
iteration count hardly grows with n: on the 34 Maros-Meszaros problems with
n <= 4100 it took 5-23 iterations, where the augmented Lagrangian's
semismooth Newton steps crossed one or two bounds a step (640 on GOULDQP2).
When it stalls, its multipliers may prove the problem infeasible and its x
unbounded, by the other paths' certificate tests (``_farkas_near``,
``_ray_near``); otherwise, or when it diverges or runs out of iterations, it
returns None and the caller's iteration runs.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import scipy.sparse as spa

from . import _deadline
from ._active_set import Result, Settings
from ._alm import _equilibrated, _with_sparse_P, dense_equilibrated
from ._box import Partition
from ._crossover import crossover
from ._interior_system import newton_system
from ._kkt import cholesky, cholesky_solve, clip_to_box
from ._polish import _free_slacks, candidate_partitions, refine_on_partition, solve_on_partition
from ._proximal import _farkas, recession_direction
from ._residuals import partition_residual
from ._sparse_products import times
from ._validation import DENSE_MAX, densified

try:
    from . import _interior_steps as _steps
except ImportError:  # not built: numpy
    _steps = None

MAX_ITER = 100
# Iterations without halving the largest relative residual (primal, dual,
# bounds or mu) after which the method gives up: an infeasible or unbounded
# problem, or the rounding floor of the Newton systems.
STALL_ITERATIONS = 10
# Fraction of the step to the boundary of the positive orthant.
TO_BOUNDARY = 0.99
# Regularisation of both diagonal blocks, relative to P's largest diagonal
# entry (at least 1) after equilibration: it makes the system quasi-definite
# where P has no curvature or A loses rank; refinement removes its bias.
REGULARISATION = 1e-9
REFINEMENT_STEPS = 2
# mu (relative to the dual terms) below which a partition is polished once it
# repeats, and below which every new one is. Each polish is an LU of the
# partition's KKT matrix with refinement: on CONT-200 (n = 40,397) 1.3 s,
# against 0.3 s an iteration; polishing every new partition below 1e-6
# took 5 polishes there, 6.7 s of 11.
POLISH_BELOW_MU = 1e-6
POLISH_ANY_BELOW_MU = 1e-10
# A polished point this close to rounding is taken at once; one within tol
# only after EXTRA_ITERATIONS more (a nearly right partition at a degenerate
# vertex may give way to the exact one), as in ``_alm``.
EXACT = 1e-14
EXTRA_ITERATIONS = 3
# Free variables up to which a stalled iteration's y is projected for its
# Farkas test (a dense Cholesky of that order), and the shift of that
# Cholesky (A_F may lack column rank), relative to its largest entry.
FARKAS_MAX_FREE = 2000
FARKAS_SHIFT = 1e-14
# Entries of a diverging x, relative to its largest, taken as noise in its ray.
RAY_NOISE = 1e-8
# A polish's residual above tol up to which it is retried on the method's
# own factorisation (``_partition_inverse``).
NEAR_MISS = 1e-6
# The closest iterate's residual below which a crossover is tried from it.
CROSSOVER_BELOW = 1e-4


@dataclasses.dataclass
class _Scaled:
    """The Ruiz-equilibrated problem (D P D, E A D) and its finite bounds."""

    P: spa.csc_matrix
    A: spa.csc_matrix | np.ndarray
    AT: spa.csr_matrix | np.ndarray
    q: np.ndarray
    b: np.ndarray
    lb: np.ndarray  # 0 where infinite
    ub: np.ndarray
    L: np.ndarray  # finite lower bounds
    U: np.ndarray
    D: np.ndarray
    E: np.ndarray
    #: P = 0 (an LP): the primal and dual steps may differ in length.
    linear: bool = False

    # Each step takes a dozen products with P, A and A': closures without
    # scipy.sparse's dispatch (``_sparse_products``), the same bits.
    @functools.cached_property
    def times_P(self):
        return times(self.P)

    @functools.cached_property
    def times_A(self):
        return times(self.A)

    @functools.cached_property
    def times_AT(self):
        return times(self.AT)

    @property
    def bounds(self) -> int:
        return max(int(self.L.sum() + self.U.sum()), 1)


@dataclasses.dataclass
class _Point:
    x: np.ndarray
    y: np.ndarray
    sl: np.ndarray  # 0 where the bound is infinite, as zl, su, zu
    su: np.ndarray
    zl: np.ndarray
    zu: np.ndarray


def solve_interior(qp, settings: Settings) -> Result | None:
    """The exact solution on the partition the interior point method identifies, or None."""
    dense_A = not spa.issparse(qp.A)
    if qp.n + qp.m <= DENSE_MAX:
        # Small: dense arrays throughout, for the polish too (no sparse
        # objects, whose overhead is milliseconds: HS51, n = 5, 3.9 -> 1.2 ms).
        original = densified(qp)
        P = np.diag(qp.diag) if qp.diag is not None else original.P
        P, A, D, E = dense_equilibrated(P, original.A)
        dense_A = True
        system = newton_system(P, A, dense_A)
    else:
        P = spa.csc_matrix(spa.diags(qp.diag) if qp.diag is not None else qp.P)
        original = _with_sparse_P(qp, P)
        P, A, D, E = _equilibrated(P, spa.csc_matrix(qp.A))
        system = newton_system(P, A, dense_A)
        if dense_A:
            A = A.toarray()
    lb, ub = qp.lb / D, qp.ub / D
    L, U = np.isfinite(lb), np.isfinite(ub)
    s = _Scaled(
        P, A, A.T if dense_A else spa.csr_matrix(A.T), D * qp.q, E * qp.b,
        np.where(L, lb, 0.0), np.where(U, ub, 0.0), L, U, D, E,
        linear=not (P.any() if isinstance(P, np.ndarray) else P.count_nonzero()),
    )  # fmt: skip
    reg = REGULARISATION * max(1.0, float(np.abs(P.diagonal()).max(initial=0.0)))
    point = _start(s, system, reg)
    if point is None:
        return None
    accepted, closest, k = _identify(s, system, reg, point, original, settings)
    if accepted is None and closest[0] <= CROSSOVER_BELOW:
        x, y, part = closest[1]
        crossed = crossover(original, x, part, y, settings.tol)
        if crossed is not None:
            x, y, part, res, how = crossed
            return Result("optimal", x, y, k, part, ["interior_point", *how], residual=res)
    if accepted is None:
        # A stalled iteration: its multipliers may prove infeasibility, its
        # x unboundedness, by the other paths' tests; else they decide.
        farkas = _farkas_near(original, E * point.y)
        if farkas is not None:
            return Result("primal_infeasible", None, None, k, None, ["interior_point"], farkas)
        ray = _ray_near(original, D * point.x)
        if ray is not None:
            return Result("dual_infeasible", None, None, k, None, ["interior_point"], ray)
        return None
    res, x, y, part = accepted
    return Result("optimal", x, y, k, part, ["interior_point", "exact_polish"], residual=res)


def _identify(s: _Scaled, system, reg: float, point: _Point, qp, settings: Settings):
    """Interior point steps, polishing each new partition once mu is small.

    Returns (accepted, closest, iterations): the best polish within tol,
    ``(residual, x, y, partition)`` or None, and the closest iterate's
    ``(residual, (x, y, partition))`` in the original problem's variables.
    """
    D, E = s.D, s.E
    pinned = qp.lb == qp.ub
    accepted, deadline = None, MAX_ITER
    tried: set = set()
    previous = None
    best, stalls = np.inf, 0
    closest: tuple = (np.inf, None)
    k = 0
    try:
        for k in range(MAX_ITER):
            _deadline.check()
            r = _residuals(s, point)
            merit = max(r.primal, r.dual, r.bounds, r.mu)
            if settings.verbose:
                print(
                    f"interior {k}: mu {r.mu:.1e} primal {r.primal:.1e} "
                    f"dual {r.dual:.1e} bounds {r.bounds:.1e}"
                )
            if not np.isfinite(merit):
                break
            part = _partition(s, point, pinned)
            key = part.lower.tobytes() + part.upper.tobytes()
            stable, previous = key == previous, key
            if r.mu <= POLISH_BELOW_MU and (stable or r.mu <= POLISH_ANY_BELOW_MU):
                if key not in tried:
                    tried.add(key)
                    x, y = D * point.x, E * point.y
                    found, res = _polished(qp, x, y, part, settings.tol, s, system, reg)
                    if res < closest[0]:
                        closest = (res, (x, y, part))
                    if found is not None and (accepted is None or found[0] < accepted[0]):
                        deadline = k + EXTRA_ITERATIONS if accepted is None else deadline
                        accepted = found
            # The wait is for another partition: one that repeats at a mu
            # this small is the accepted one's (CONT-200: 3 steps, 1.3 s).
            settled = stable and key in tried and r.mu <= POLISH_ANY_BELOW_MU
            if accepted is not None and (accepted[0] <= EXACT or k >= deadline or settled):
                break
            best, stalls = (merit, 0) if merit < 0.5 * best else (best, stalls + 1)
            if stalls >= STALL_ITERATIONS:
                break
            point = _step(s, system, reg, point, r)
            if point is None:
                break
    except _deadline.OutOfTime:
        # An answer within tol that was waiting for a better one is an answer.
        if accepted is None:
            raise
    return accepted, closest, k


def _farkas_near(qp, y: np.ndarray) -> np.ndarray | None:
    """A verified Farkas vector from the multipliers of a stalled iteration, or None.

    On an infeasible problem y grows along a Farkas direction w, but A'w is
    zero on the free variables only to the iteration's accuracy (8e-7 of its
    terms on 2000 sparse inequalities, where the test needs rounding): w is
    projected onto A_F'w = 0 first (one Cholesky of A_F'A_F, for at most
    ``FARKAS_MAX_FREE`` free variables). The test is the other paths'
    (``_proximal._farkas``): what it refuses is left to them. The proximal
    loop took 122 s to prove that problem infeasible, the projected w of
    the stalled iteration 0.5 s.
    """
    size = float(np.abs(y).max(initial=0.0))
    if not np.isfinite(size) or size == 0.0:
        return None
    w = y / size
    free = ~np.isfinite(qp.lb) & ~np.isfinite(qp.ub)
    if free.any() and free.sum() <= FARKAS_MAX_FREE:
        A_F = spa.csc_matrix(qp.A)[:, np.flatnonzero(free)]
        M = np.asarray((A_F.T @ A_F).todense())
        M[np.diag_indices_from(M)] += FARKAS_SHIFT * max(float(M.diagonal().max()), 1.0)
        factor = cholesky(M)
        if factor is not None:
            w = w - A_F @ cholesky_solve(factor, A_F.T @ w)
    return _farkas(qp, w)


def _ray_near(qp, x: np.ndarray) -> np.ndarray | None:
    """A verified ray of an unbounded problem from a stalled iteration's x, or None.

    On an unbounded problem x grows along a direction d with P d = 0,
    A d = 0, q'd < 0 that no bound stops; its entries at the iteration's
    noise (curved variables, which stay bounded: 1e-10 of the largest)
    are zeroed. The test is the other paths' (``_proximal.recession_direction``).
    An unbounded LP with 5000 variables: 0.59 s through the paths behind.
    """
    size = float(np.abs(x).max(initial=0.0))
    if not np.isfinite(size) or size == 0.0:
        return None
    d = x / size
    for candidate in (d, np.where(np.abs(d) <= RAY_NOISE, 0.0, d)):
        ray = recession_direction(qp, candidate)
        if ray is not None:
            return ray
    return None


def _polished(qp, x: np.ndarray, y: np.ndarray, part: Partition, tol: float, s, system, reg):
    """((residual, x, y, partition) of the best polish within tol or None, iterate's residual).

    Each candidate partition's KKT system is solved twice at most, in the
    order of :func:`_partition_solves`, the second only where the first
    misses tol by less than ``NEAR_MISS``, or where the refinement on the
    method's own factor fails (it may be that factor's fault). A solution
    that leaves the box, or that converges and misses tol by more, ends the
    candidate: the other solve's differs by rounding (GOULDQP2: 8 wrong
    partitions, each dismissed by the first); so does a fresh factor that
    refines to no solution (in the Maros and wide-curvature problems the
    retry never found one, 13 of 13).
    """
    res = partition_residual(qp, x, y, part)
    found = None
    for candidate in candidate_partitions(qp, x, part, True, res):
        best = None
        for solve in _partition_solves(qp, candidate, s, system, reg):
            solved = solve(qp, x, candidate, y)
            if solved is None and solve is solve_on_partition:
                break  # a singular, inconsistent system (QBANDM, QSCSD6): refined, no better
            if solved is None:
                continue
            x_box = clip_to_box(solved[0], qp.lb, qp.ub)
            if x_box is None:
                break
            pres = partition_residual(qp, x_box, solved[1], candidate)
            if pres <= tol:
                best = (pres, x_box, solved[1], candidate)
            if pres <= tol or pres > NEAR_MISS:
                break
        if best is not None and (found is None or best[0] < found[0]):
            found = best
            if best[0] <= EXACT:  # the other candidates cannot do better than rounding
                break
    return found, res


def _partition_solves(qp, part: Partition, s: _Scaled, system, reg: float) -> tuple:
    """The two solves of the KKT system on ``part``, box aside: the one to try first first.

    Refinement on the Newton system refactored with the partition's weights
    (``_partition_inverse``: the order and analysis the method already has)
    costs one factorisation of K; a fresh factorisation of the partition's
    own system (``solve_on_partition``) an ordering and an LU as well:
    STCQP1 5.6 against 35 ms. The fresh one comes first on small (dense)
    problems, where its LU costs microseconds and the refinement on a
    regularised K can creep (HS51: 50 steps, 0.8 against 1.7 ms a solve),
    and where free slacks leave its system (their rows' multipliers from one
    division, the rest solved without them: QGROW7, 15 and 22 pass
    qpbenchmark's absolute gap of terms of 1e8 with its answers, not with
    the refined ones). Each
    rounds differently where the other rounds worse (cond(P) = 1e16:
    ``wide_curvature_problem(32)``, 4e-12 against 2e-16 by refinement).
    """

    def refined(qp, x: np.ndarray, part: Partition, y: np.ndarray):
        inverse = _partition_inverse(s, system, reg, part)
        return None if inverse is None else refine_on_partition(qp, x, part, y, inverse)

    if qp.n + qp.m <= DENSE_MAX or _free_slacks(qp, part.free) is not None:
        return solve_on_partition, refined
    return refined, solve_on_partition


def _partition_inverse(s: _Scaled, system, reg: float, part: Partition):
    """r -> K^-1 r for the original problem's KKT matrix on ``part``, roughly, or None.

    The Newton system factored with weight ``reg`` on the free variables and
    ``reg / REGULARISATION**2`` (1e9 times the largest curvature) on the
    fixed ones, which leave it: the partition's matrix regularised by
    ``reg``, in the scaled variables (hence the scaling of r and of the
    answer by D and E). The next step factors the system again with its own
    weights.
    """
    weights = np.where(part.free, 0.0, reg / REGULARISATION**2)
    if not _factor(s, system, reg, weights):
        return None
    scale = np.concatenate([s.D, s.E])
    return lambda r: scale * system.solve(scale * r)


def _partition(s: _Scaled, p: _Point, pinned: np.ndarray) -> Partition:
    """The bounds whose multiplier exceeds their slack (pinned variables at their lower)."""
    lower = pinned | (s.L & (p.zl > p.sl))
    upper = s.U & (p.zu > p.su) & ~lower
    return Partition(lower, upper)


@dataclasses.dataclass
class _Residuals:
    rd: np.ndarray  # P x + q + A'y - zl + zu
    rp: np.ndarray  # A x - b
    rl: np.ndarray  # x - sl - lb on finite lower bounds
    ru: np.ndarray  # x + su - ub on finite upper bounds
    mu: float  # relative to the dual terms, as are the others below
    primal: float
    dual: float
    bounds: float
    mu_abs: float


def _residuals(s: _Scaled, p: _Point) -> _Residuals:
    Px, ATy = s.times_P(p.x), s.times_AT(p.y)
    rd = Px + s.q + ATy - p.zl + p.zu
    rp = s.times_A(p.x) - s.b
    rl = np.where(s.L, p.x - p.sl - s.lb, 0.0)
    ru = np.where(s.U, p.x + p.su - s.ub, 0.0)
    mu = float(p.sl @ p.zl + p.su @ p.zu) / s.bounds
    dual_size = max(1.0, *(float(np.abs(v).max(initial=0.0)) for v in (Px, s.q, ATy)))
    primal_size = max(1.0, float(np.abs(s.b).max(initial=0.0)))
    bound_size = max(1.0, float(np.abs(p.x).max(initial=0.0)))
    return _Residuals(
        rd, rp, rl, ru,
        mu / dual_size,
        float(np.abs(rp).max(initial=0.0)) / primal_size,
        float(np.abs(rd).max(initial=0.0)) / dual_size,
        max(float(np.abs(rl).max(initial=0.0)), float(np.abs(ru).max(initial=0.0))) / bound_size,
        mu,
    )  # fmt: skip


def _refined_solver(s: _Scaled, system, weights: np.ndarray):
    """[dx; dy] from the factored system, refined against the one without regularisation."""

    def solve(top: np.ndarray, bottom: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = top.shape[0]
        sol = system.solve(np.concatenate([top, bottom]))
        for _ in range(REFINEMENT_STEPS):
            dx, dy = sol[:n], sol[n:]
            r_top = top - (s.times_P(dx) + weights * dx + s.times_AT(dy))
            r_bottom = bottom - s.times_A(dx)
            sol = sol + system.solve(np.concatenate([r_top, r_bottom]))
        return sol[:n], sol[n:]

    return solve


def _factor(s: _Scaled, system, reg: float, weights: np.ndarray) -> bool:
    m = s.b.shape[0]
    return system.factor(np.concatenate([weights + reg, np.full(m, -reg)]))


def _start(s: _Scaled, system, reg: float) -> _Point | None:
    """Mehrotra's starting point: unit-weighted least squares, shifted inside and balanced."""
    n = s.q.shape[0]
    ones = np.ones(n)
    if not _factor(s, system, reg, ones):
        return None
    x, y = _refined_solver(s, system, ones)(-s.q, s.b)
    L, U = s.L, s.U
    sl = np.where(L, x - s.lb, 0.0)
    su = np.where(U, s.ub - x, 0.0)
    # Multipliers from the dual residual, split between the two sides of a box.
    r = s.times_P(x) + s.q + s.times_AT(y)
    zl = np.where(L, np.where(U, np.maximum(r, 0.0), r), 0.0)
    zu = np.where(U, np.where(L, np.maximum(-r, 0.0), -r), 0.0)
    slacks = np.concatenate([sl[L], su[U]])
    multipliers = np.concatenate([zl[L], zu[U]])
    if slacks.size:
        slacks = slacks + max(-1.5 * slacks.min(), 0.0)
        multipliers = multipliers + max(-1.5 * multipliers.min(), 0.0)
        product = float(slacks @ multipliers)
        if product <= 0.0:  # all zero: the least-squares point is a vertex
            slacks, multipliers = slacks + 1.0, multipliers + 1.0
            product = float(slacks @ multipliers)
        slacks = slacks + 0.5 * product / multipliers.sum()
        multipliers = multipliers + 0.5 * product / slacks.sum()
        k = int(L.sum())
        sl[L], su[U] = slacks[:k], slacks[k:]
        zl[L], zu[U] = multipliers[:k], multipliers[k:]
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        return None
    return _Point(x, y, sl, su, zl, zu)


def _step(s: _Scaled, system, reg: float, p: _Point, r: _Residuals):
    """The next iterate (Mehrotra's predictor and corrector, one factorisation), or None."""
    sl, su, weights = _barrier_weights(s, p)
    if not _factor(s, system, reg, weights):
        return None
    solve = _refined_solver(s, system, weights)
    products = p.sl * p.zl, p.su * p.zu
    zero = np.zeros(p.x.shape[0])

    def direction(target: float, cl: np.ndarray, cu: np.ndarray) -> tuple:
        rest_l, rest_u, top = _complementarity_rhs(s, p, r, products, target, cl, cu, sl, su)
        dx, dy = solve(top, -r.rp)
        return dx, dy, *_bound_steps(s, p, r, dx, rest_l, rest_u, sl, su)

    _, _, dsl, dsu, dzl, dzu = direction(0.0, zero, zero)
    a, b = _step_lengths(s, (dsl, dsu, dzl, dzu), p, 1.0)
    mu_aff = float((p.sl + a * dsl) @ (p.zl + b * dzl) + (p.su + a * dsu) @ (p.zu + b * dzu))
    mu_aff /= s.bounds
    centring = (mu_aff / r.mu_abs) ** 3 if r.mu_abs > 0.0 else 0.0
    # The predictor's vectors go before the corrector's come (n = 100,000:
    # the iteration's peak memory is some 40 n-vectors).
    cl, cu = dsl * dzl, dsu * dzu
    del dsl, dsu, dzl, dzu
    step = direction(centring * r.mu_abs, cl, cu)
    del cl, cu
    a, b = _step_lengths(s, step[2:], p, TO_BOUNDARY)
    # In place: the caller's point is replaced by this one.
    for v, dv, t in zip((p.x, p.y, p.sl, p.su, p.zl, p.zu), step, (a, b, a, a, b, b), strict=True):
        v += t * dv
    if not (np.isfinite(p.x).all() and np.isfinite(p.y).all()):
        return None
    # Absent bounds keep slack and multiplier 0 (their steps are 0).
    return p


# The step's vector arithmetic: by the compiled loops where they are built
# (``_interior_steps.pyx``, the same numbers to the last bit), else in numpy.
# Each numpy expression below is the reference for its loop.


def _barrier_weights(s: _Scaled, p: _Point) -> tuple:
    """(sl, su, weights): the slacks, 1 where a bound is absent, and zl / sl + zu / su."""
    if _steps is not None:
        sl, su, weights = (np.empty_like(p.sl) for _ in range(3))
        _steps.barrier_weights(_mask(s.L), _mask(s.U), p.sl, p.su, p.zl, p.zu, sl, su, weights)
        return sl, su, weights
    sl = np.where(s.L, p.sl, 1.0)  # 1 where absent: no division by zero
    su = np.where(s.U, p.su, 1.0)
    return sl, su, np.where(s.L, p.zl / sl, 0.0) + np.where(s.U, p.zu / su, 0.0)


def _complementarity_rhs(s: _Scaled, p: _Point, r, products, target, cl, cu, sl, su):
    """(rest_l, rest_u, top) of the complementarity rows s z + ds z + s dz = target - c.

    ``products`` = (sl zl, su zu); rest = target - s z - c (each computed
    once, in the order of its terms); top, the Newton system's first block
    with the bound rows eliminated.
    """
    comp_l, comp_u = products
    if _steps is not None:
        rest_l, rest_u, top = (np.empty_like(p.sl) for _ in range(3))
        _steps.complementarity_rhs(
            _mask(s.L), _mask(s.U), target, comp_l, comp_u, cl, cu, p.zl, p.zu,
            r.rl, r.ru, r.rd, sl, su, rest_l, rest_u, top,
        )  # fmt: skip
        return rest_l, rest_u, top
    rest_l, rest_u = target - comp_l - cl, target - comp_u - cu
    tl = np.where(s.L, (rest_l - p.zl * r.rl) / sl, 0.0)
    tu = np.where(s.U, (rest_u + p.zu * r.ru) / su, 0.0)
    return rest_l, rest_u, -r.rd + tl - tu


def _bound_steps(s: _Scaled, p: _Point, r, dx, rest_l, rest_u, sl, su) -> tuple:
    """(dsl, dsu, dzl, dzu) from dx, 0 where the bound is absent."""
    if _steps is not None:
        dsl, dsu, dzl, dzu = (np.empty_like(dx) for _ in range(4))
        _steps.bound_steps(
            _mask(s.L), _mask(s.U), dx, r.rl, r.ru, rest_l, rest_u, p.zl, p.zu, sl, su,
            dsl, dsu, dzl, dzu,
        )  # fmt: skip
        return dsl, dsu, dzl, dzu
    dsl = np.where(s.L, dx + r.rl, 0.0)
    dsu = np.where(s.U, -dx - r.ru, 0.0)
    dzl = np.where(s.L, (rest_l - p.zl * dsl) / sl, 0.0)
    dzu = np.where(s.U, (rest_u - p.zu * dsu) / su, 0.0)
    return dsl, dsu, dzl, dzu


def _mask(mask: np.ndarray) -> np.ndarray:
    return mask.view(np.uint8)


def _step_lengths(s: _Scaled, d: tuple, p: _Point, fraction: float) -> tuple[float, float]:
    """(primal, dual) step lengths: one for both, or each its own for an LP.

    With P = 0 the dual residual P x + q + A'y - z_l + z_u does not involve
    x, so the primal (x, s) and dual (y, z) steps may differ, as in
    Mehrotra's LP method: the LP family of ``comparisons families``
    (n = 1000, 50 rows) took 15 iterations with one length.
    """
    dsl, dsu, dzl, dzu = d
    if not s.linear:
        a = _max_step(((p.sl, dsl), (p.su, dsu), (p.zl, dzl), (p.zu, dzu)), fraction)
        return a, a
    return (
        _max_step(((p.sl, dsl), (p.su, dsu)), fraction),
        _max_step(((p.zl, dzl), (p.zu, dzu)), fraction),
    )


def _max_step(pairs, fraction: float) -> float:
    """The largest step in (0, 1] keeping each v + t dv >= 0, times ``fraction`` when blocked."""
    step = 1.0
    for v, dv in pairs:
        # min(-v / dv) over the falling entries, as -max(v / dv): the same
        # numbers (IEEE division is odd in each argument); + 0.0 makes a
        # zero step +0 whichever zero the maximum's tie between +0 and -0
        # gave (numpy's and the kernel's break it differently).
        if _steps is not None:
            top = _steps.largest_ratio(v, dv)
            if top != -np.inf:
                step = min(step, fraction * -top + 0.0)
            continue
        falling = dv < 0.0
        if falling.any():
            ratio = np.divide(v, dv, out=np.full(v.shape, -np.inf), where=falling)
            step = min(step, fraction * -float(ratio.max()) + 0.0)
    return step
