"""KKT residuals of a primal-dual point, as qpsolvers measures them, and relative forms."""

from __future__ import annotations

import math

import numpy as np

from ._box import Partition
from ._newton import _lean  # the compiled kernel, or None where it is not built
from ._sparse_products import times_transpose
from ._validation import BoxQP


def kkt_point(
    qp: BoxQP, x: np.ndarray, y: np.ndarray, fixed: np.ndarray, products: tuple | None = None
) -> tuple:
    """Bound multipliers of (x, y) with the given fixed set, and the KKT residuals.

    ``z_box = -(Px + q + A'y)`` on fixed variables, 0 on free ones (qpsolvers'
    sign convention). The residuals are qpsolvers' primal residual, dual
    residual and duality gap, absolute and relative to the largest of the
    terms each is made of (at least 1). ``products`` = (A x - b, |A| |x|, A'y)
    when the caller already has them.
    """
    if products is None:
        A, absA = qp.A, qp.abs_A
        products = (A @ x - qp.b, absA @ np.abs(x), times_transpose(A)(y))
    z_box, terms = _point_terms(qp, x, y, fixed, products)
    return z_box, _residuals_of(terms)


def _point_terms(qp: BoxQP, x, y, fixed: np.ndarray, products: tuple) -> tuple:
    """z_box and the terms of the residuals (see ``_lean.kkt_terms``)."""
    residual, absAx, ATy = products
    if _lean is None or not (qp.diag is not None or isinstance(qp.P, np.ndarray)):
        return _terms(qp, x, y, fixed, residual, absAx, ATy)
    # One compiled pass: the numpy terms took 20-25 us of a 0.3 ms solve of
    # qpsolvers' three-variable README example, each of the two calls.
    diagonal = qp.diag is not None
    curvature = qp.diag if diagonal else qp.P @ x
    return _lean.kkt_terms(
        curvature,
        diagonal,
        qp.q,
        qp.lb,
        qp.ub,
        qp.b,
        x,
        y,
        ATy,
        residual,
        absAx,
        fixed.view(np.uint8),
    )


def _residuals_of(terms: tuple) -> dict:
    """The objective and qpsolvers' residuals, absolute and relative, from the terms."""
    x_Px, q_x, b_y, low, up, primal, primal_scale, dual, dual_scale = terms
    gap = abs(x_Px + q_x + b_y + low + up)
    gap_scale = max(1.0, abs(x_Px), abs(q_x), abs(b_y), abs(low), abs(up))
    return {
        "objective": 0.5 * x_Px + q_x,
        "primal_residual": primal,
        "dual_residual": dual,
        "duality_gap": gap,
        "primal_residual_rel": _relative(primal, primal_scale),
        "dual_residual_rel": _relative(dual, dual_scale),
        "duality_gap_rel": _relative(gap, gap_scale),
    }


def _relative(value: float, scale: float) -> float:
    """value / scale; infinite where the scale is not positive.

    Scales are at least 1, but the compiled running maxima lose a NaN term
    (an overflow, b = 1e308) and can end at 0: Python's division then
    raised ZeroDivisionError out of the solve (a review).
    """
    return value / scale if scale > 0.0 else math.inf


def partition_residual(qp: BoxQP, x: np.ndarray, y: np.ndarray, part: Partition) -> float:
    """Largest relative KKT residual of the original problem at (x, y).

    Adds the sign condition of the bound multipliers, which qpsolvers'
    duality gap cannot see when the other bound is infinite, and each row's
    residual relative to its own terms (``row_residual``).
    """
    A, absA = qp.A, qp.abs_A
    products = (A @ x - qp.b, absA @ np.abs(x), times_transpose(A)(y))
    z_box, terms = _point_terms(qp, x, y, ~part.free, products)
    kkt = _residuals_of(terms)
    # The terms' dual scale, max(1, |Px|, |q|, |A'y|, |z_box|), is the sign test's.
    sign = _relative(float(np.max(wrong_sign(qp, part, z_box), initial=0.0)), terms[8])
    return max(
        kkt["primal_residual_rel"],
        kkt["dual_residual_rel"],
        kkt["duality_gap_rel"],
        sign,
        row_residual(absA, products[0], qp.b, x),
    )


def row_residual(absA, residual: np.ndarray, b: np.ndarray, x: np.ndarray) -> float:
    """max_i |A_i x - b_i| / (|A_i|_1 max(1, |x|_inf) + |b_i|), each row on its own scale.

    ``absA`` is |A| and ``residual`` A x - b.

    qpsolvers' primal residual is relative to the largest row term only: a
    row of terms 1e-5 beside one of 1e6 could then be off by 3% (a fuzzed
    semidefinite problem was reported optimal so, its objective -34.6
    against the true -30.7 of Clarabel, ProxSuite and DAQP). The scale is
    the row's size at the size of x, the cheap bound of the definite path's
    row test: against |A_i| |x| itself, a row whose variables sit within
    rounding of 0 has terms of 1e-30 (QSCSD8 then failed). At least 1, as
    qpsolvers' scales are: at x* = 0 with b = 0 the test was otherwise
    unreachable (a review: G x <= 0 active at the origin, 258 of 300
    stalled). As in the definite path's bound, x includes the slacks of
    lifted inequalities.
    """
    top = max(1.0, float(np.max(np.abs(x), initial=0.0)))
    size = np.asarray(absA.sum(axis=1)).ravel() * top
    scale = np.maximum(size + np.abs(b), np.finfo(float).tiny)
    return float(np.max(np.abs(residual) / scale, initial=0.0))


def rows_met(qp: BoxQP, x: np.ndarray, tol: float) -> bool:
    """Whether A x = b holds to ``tol`` relative to the rows' largest term."""
    absA = qp.abs_A
    size = max(1.0, float((absA @ np.abs(x) + np.abs(qp.b)).max(initial=0.0)))
    return float(np.abs(qp.A @ x - qp.b).max(initial=0.0)) <= tol * size


def stationarity_terms(qp: BoxQP, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """|(Px)_j| + |q_j| + |a_j'y| for each variable (never 0): the size of z_j's row."""
    Px = qp.diag * x if qp.diag is not None else qp.P @ x
    return np.abs(Px) + np.abs(qp.q) + np.abs(qp.A.T @ y) + np.finfo(float).tiny


def wrong_sign(qp: BoxQP, part: Partition, z_box: np.ndarray) -> np.ndarray:
    """How far each bound multiplier is on the wrong side of 0 (0 where right).

    z_box must be <= 0 at a lower bound and >= 0 at an upper one; a pinned
    variable (lb = ub) takes either sign.
    """
    movable = qp.lb < qp.ub
    return np.where(part.lower & movable, np.maximum(z_box, 0.0), 0.0) + np.where(
        part.upper & movable, np.maximum(-z_box, 0.0), 0.0
    )


def _terms(qp: BoxQP, x, y, fixed, residual, absAx, ATy) -> tuple:
    """z_box and the terms of the residuals (see ``_lean.kkt_terms``), with numpy."""
    Px = qp.diag * x if qp.diag is not None else qp.P @ x
    stationary = Px + qp.q + ATy
    z_box = np.where(fixed, -stationary, 0.0)
    primal = max(
        _max_abs(residual),
        float(np.maximum(qp.lb - x, 0.0).max(initial=0.0)),
        float(np.maximum(x - qp.ub, 0.0).max(initial=0.0)),
    )
    primal_scale = max(1.0, float((absAx + np.abs(qp.b)).max(initial=0.0)))
    dual = _max_abs(stationary + z_box)
    dual_scale = max(1.0, _max_abs(Px), _max_abs(qp.q), _max_abs(ATy), _max_abs(z_box))
    low = np.where(np.isfinite(qp.lb), qp.lb, 0.0) @ np.minimum(z_box, 0.0)
    up = np.where(np.isfinite(qp.ub), qp.ub, 0.0) @ np.maximum(z_box, 0.0)
    terms = (float(x @ Px), float(qp.q @ x), float(qp.b @ y), float(low), float(up))
    return z_box, (*terms, primal, primal_scale, dual, dual_scale)


def _max_abs(v: np.ndarray) -> float:
    return float(np.abs(v).max(initial=0.0))
