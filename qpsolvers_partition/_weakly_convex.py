"""A weakly nonconvex P: proximal point iterations and a convexity certificate.

A P whose smallest eigenvalue -nu is negative but tiny (down to
``NONCONVEX_TOL`` of the largest) is usually a convex model whose data were
rounded: VALUES of the Maros-Meszaros set, a Gaussian kernel truncated and
printed to six digits, has -1.3e-5 of 10.8. Such a problem is solved, not
refused, and an answer comes with what makes it trustworthy.

*Iteration.* Proximal point steps x_{k+1} = argmin f(x) + tau/2 |x - x_k|^2
over the feasible set, tau >= 2 nu: every subproblem has curvature
P + tau I >= nu I, so :func:`solve_dual` solves it exactly. f decreases
along the iterates, whose fixed points are the KKT points of the given
problem. Each iterate's partition is polished on the given problem
(``_polish.polish``).

*Escape.* At a polished (x, y) meeting ``Settings.tol``, P restricted to
the face of the variables inside the box, {d : d_i = 0 unless x_i is free
and not within ``NEAR_BOUND`` of a bound, A d = 0}, is checked for an
eigenvalue below -``SINGULAR_TOL`` of the largest. At such a saddle point
f falls as t^2 along the eigenvector d: the iteration restarts from the
farthest point of the box along it (none: unbounded, status
``dual_infeasible``, d the certificate). Where the box blocks d at once
the certificate below decides.

*Acceptance*, the convexification: with x_hat = x / |x|, the matrix
E = eps (I - x_hat x_hat') makes P + E positive semidefinite for
eps = max(0, -lambda_min(M)), M = P - P x x' P / (x' P x), and an answer is
returned only with eps <= ``NONCONVEX_TOL`` of the largest eigenvalue of P.
As E x = 0, the residuals of (x, y, z) are the same for P + E as for P, so
x is a global minimiser of the *convex* problem with P + E, a change of eps
in 2-norm. (For v = a x_hat + w, w orthogonal to x_hat, the smallest v'Pv
over a is w'Mw; at x = 0, E = eps I.) The given problem's global minimum
can be lower by at most eps/2 max |x'|^2 over feasible x': nonconvex QP is
NP-hard, and that is not certified. At degenerate points (q = 0 and x = 0,
or a stationary vertex) answers are seen to be such local minima.

eps is returned as ``extras["convexification"]``. Iterates that stop
without an answer end ``found=False`` with status ``nonconvex``, or
``max_iter``; a step of negative curvature (or Pd = 0, q'd < 0) that no
bound stops, ``dual_infeasible``.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
import scipy.sparse as spa

from . import _deadline
from ._active_set import Result, Settings, solve_dual
from ._box import Partition
from ._polish import NEAR_BOUND, polish
from ._proximal import feasible_ray, recession_direction, shifted
from ._residuals import partition_residual
from ._validation import DENSE_MAX, NONCONVEX_TOL, SINGULAR_TOL, BoxQP, densified

# tau starts at PROX_START of the largest eigenvalue and falls tenfold per
# outer iteration to PROX_SHIFT nu, so that the subproblems' curvature stays
# at least nu. A subproblem that fails (a dual too ill-conditioned: at
# tau = 2 nu = 2.4e-8 of 7.6 the dual iteration did not converge) raises
# the floor to ten times its tau. A large tau alone converges slowly: VALUES
# took 200 outer iterations at 1e-2, 4 with the decrease.
PROX_START = 1e-2
PROX_DECREASE = 10.0
PROX_SHIFT = 2.0
MAX_OUTER = 200
# A step below this fraction of max |x| is a fixed point of the iteration.
STATIONARY = 1e-14


def solve_weakly_convex(
    qp: BoxQP, settings: Settings, seed: Partition | None = None, x0: np.ndarray | None = None
) -> tuple[Result, dict]:
    """Solve a QP whose P is weakly nonconvex (``qp.nonconvexity`` > 0).

    Returns
    -------
    :
        The result, in the shape :func:`solve_dual` returns, and extras:
        ``proximal_iterations`` and, when found, ``convexification`` (eps).
    """
    if qp.n + qp.m <= DENSE_MAX:
        # P is dense here; a small sparse A too, so that the subproblems and
        # polishes make no sparse objects.
        qp = densified(qp)
    P = qp.P
    top = float(np.abs(np.linalg.eigvalsh(P)).max(initial=0.0))
    floor = PROX_SHIFT * qp.nonconvexity
    tau = max(floor, PROX_START * top)
    anchor = np.clip(np.zeros(qp.n) if x0 is None else x0, qp.lb, qp.ub)
    part = seed
    inner = 0
    status = "max_iter"
    for k in range(1, MAX_OUTER + 1):
        _deadline.check()
        info = {"proximal_iterations": k}
        sub = solve_dual(shifted(qp, tau, anchor), settings, part)
        inner += sub.iterations
        if sub.status == "primal_infeasible" or (sub.status != "optimal" and tau >= top):
            # Feasibility does not depend on P: a certificate stands as it is.
            return Result(sub.status, None, None, inner, None, certificate=sub.certificate), info
        if sub.status != "optimal":
            floor = tau = PROX_DECREASE * tau
            part = None
            continue
        part = sub.partition
        point = _kkt_point(qp, sub, settings.tol)
        if point is not None:
            x, y, res = point
            # Free variables within rounding of a bound (z = 0) block a step
            # at once: the face is that of the variables inside the box.
            near = NEAR_BOUND * max(1.0, float(np.abs(x).max(initial=0.0)))
            inside = part.free & (x > qp.lb + near) & (x < qp.ub - near)
            low, d = face_curvature(P, qp.A, inside)
            if low < -SINGULAR_TOL * top:
                # A saddle point of its face: f falls as t^2 along d, to the box.
                t = _longest_step(qp, x, d)
                if not np.isfinite(t):
                    ray = np.sign(t) * d / np.abs(d).max()
                    failed = Result("dual_infeasible", None, None, inner, None, certificate=ray)
                    return failed, info
                if abs(t) * np.abs(d).max() > near:
                    anchor, part = x + t * d, None
                    continue
            # No escape (or none needed): the certificate decides.
            eps = convexification(P, x)
            if eps <= NONCONVEX_TOL * top:
                result = Result("optimal", x, y, inner, part, ["weakly_convex"], residual=res)
                return result, {**info, "convexification": eps}
        step = sub.x - anchor
        ray = _unbounded_along(qp, step, top)
        if ray is not None:
            return Result("dual_infeasible", None, None, inner, None, certificate=ray), info
        scale = max(1.0, float(np.abs(sub.x).max(initial=0.0)))
        if np.abs(step).max(initial=0.0) <= STATIONARY * scale:
            status = "nonconvex"
            break
        anchor = sub.x
        tau = max(floor, tau / PROX_DECREASE)
    return Result(status, None, None, inner, None), info


def _unbounded_along(qp: BoxQP, d: np.ndarray, top: float) -> np.ndarray | None:
    """d (unit max-norm) if f falls without limit along it from any feasible point, else None.

    Either d is a ray of the convex kind (Pd = 0, q'd < 0: ``_proximal``'s
    test) or of negative curvature, d'Pd < 0 beyond rounding, with Ad = 0 and
    no finite bound in its way (the iterates run off along it).
    """
    ray = recession_direction(qp, d)
    if ray is not None:
        return ray
    d = feasible_ray(qp, d)
    if d is None or float(d @ (qp.P @ d)) >= -SINGULAR_TOL * top * float(d @ d):
        return None
    return d


def _kkt_point(qp: BoxQP, sub: Result, tol: float) -> tuple | None:
    """(x, y, residual) of a KKT point of the given problem on the iterate's partition, or None.

    The polish, else the iterate itself: at a vertex (nothing free) there is
    nothing to polish, and once the steps stop the iterate is the answer.
    """
    polished = polish(qp, sub.x, sub.partition, sub.y)
    for x, y in ([polished] if polished is not None else []) + [(sub.x, sub.y)]:
        res = partition_residual(qp, x, y, sub.partition)
        if res <= tol:
            return x, y, res
    return None


def face_curvature(P: np.ndarray, A, free: np.ndarray) -> tuple[float, np.ndarray | None]:
    """Smallest eigenvalue of P on {d : d = 0 off ``free``, A d = 0}, and its unit d.

    ``(inf, None)`` when that subspace is {0}.
    """
    A_F = A[:, free]
    A_F = A_F.toarray() if spa.issparse(A_F) else A_F
    Z = sla.null_space(A_F) if A_F.shape[0] else np.eye(int(free.sum()))
    if Z.shape[1] == 0:
        return np.inf, None
    w, V = np.linalg.eigh(Z.T @ P[np.ix_(free, free)] @ Z)
    d = np.zeros(free.shape[0])
    d[free] = Z @ V[:, 0]
    return float(w[0]), d


def _longest_step(qp: BoxQP, x: np.ndarray, d: np.ndarray) -> float:
    """Signed t of largest |t| with x + t d in the box (inf if unbounded either way)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        up = np.where(d > 0, (qp.ub - x) / d, np.where(d < 0, (qp.lb - x) / d, np.inf))
        down = np.where(d < 0, (qp.ub - x) / d, np.where(d > 0, (qp.lb - x) / d, -np.inf))
    forward, backward = float(up.min()), float(down.max())
    return forward if forward >= -backward else backward


def convexification(P: np.ndarray, x: np.ndarray) -> float:
    """The smallest eps with P + eps (I - x x'/|x|^2) positive semidefinite (inf if none).

    Zero curvature along x (x'Px = 0 with Px = 0) leaves M = P; at x = 0,
    where I - x x'/|x|^2 is undefined, eps I serves (Ex = 0 all the same).
    """
    Px = P @ x
    curvature = float(x @ Px)
    if curvature > 0.0:
        u = Px / np.sqrt(curvature)  # M = P - uu', without squaring Px
        M = P - np.outer(u, u)
    elif not Px.any():
        M = P
    else:
        return np.inf
    if not np.isfinite(M).all():
        return np.inf
    return max(0.0, -float(np.linalg.eigvalsh(M).min(initial=0.0)))
