"""Inequalities G x <= h as equalities with nonnegative slacks.

    G x <= h    <=>    G x + s = h,   s >= 0.

The lifted problem in (x, s) has equality rows [A 0; G W], the bound s >= 0
and no curvature on s, so its P is singular and it goes through the proximal
outer loop (``_proximal.py``). W weighs each slack as its row of G weighs (a
power of 2 near the row's max-norm, :func:`slack_weights`): with unit
weights a row of norm 8e7 beside one of 6e-7 kept its slack fixed with a
multiplier of -6e-10, within every sign test's rounding, which in x's
stationarity is 8e7 times larger (a review's LP returned optimal with a
dual residual of 0.46); weighed, that multiplier is the slack column's
-0.05. The rows themselves keep their scale (scaling them instead cured
that LP too, but left the duality gap of 81 of 300 problems with
variables scaled by 1e+-4 at 1e-9, a review's invariance test). The
multipliers map back exactly: the stationarity row of s_i reads
w_i y_Gi + z_si = 0, so the qpsolvers multiplier of row i is
z_i = y_Gi = -z_si / w_i >= 0 (z_si <= 0 at the active lower bound
s_i = 0, and 0 when the row is inactive); the slack of row i is w_i s_i.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as spa

# Above this many lifted variables the [A 0; G I] matrix is built sparse even
# from dense blocks: the identity block alone would be mostly zeros.
DENSE_MAX = 2000


@dataclass
class Inequalities:
    """Where the rows of G x <= h went in the lifted problem.

    Attributes
    ----------
    G, h :
        The validated rows (all of them, including ``h = +inf`` ones).
    kept :
        Indices of the rows with finite h: their slacks are the last
        ``kept.size`` variables and their rows the last ``kept.size`` rows.
    n :
        Number of original variables x.
    weights :
        The slack weights w of the kept rows in the lifted problem.
    rows :
        The kept rows of G (those of the lifted problem).
    empty :
        Which kept rows have no nonzero entry.
    """

    G: np.ndarray | spa.csr_matrix
    h: np.ndarray
    kept: np.ndarray
    n: int
    weights: np.ndarray
    rows: np.ndarray | spa.csr_matrix
    empty: np.ndarray

    @property
    def p(self) -> int:
        return self.h.shape[0]


def lift_matrix(A, G, n: int, weights: np.ndarray):
    """Equality matrix [A 0; G W] of the lifted problem (sparse if any input is)."""
    p = G.shape[0]
    if spa.issparse(A) or spa.issparse(G) or n + p > DENSE_MAX:
        top = spa.hstack([spa.csr_matrix(A), spa.csr_matrix((A.shape[0], p))])
        bottom = spa.hstack([spa.csr_matrix(G), spa.diags(weights, format="csr")])
        return spa.csr_matrix(spa.vstack([top, bottom]))
    # Filled in place: np.block took 13 us against 5 (6 + 20 rows, 30
    # variables), on solves of a few hundred.
    m = A.shape[0]
    lifted = np.zeros((m + p, n + p))
    lifted[:m, :n] = A
    lifted[m:, :n] = G
    lifted[m + np.arange(p), n + np.arange(p)] = weights
    return lifted


def lift_curvature(diag, P, p: int):
    """Curvature of (x, s): P on x, zero on the slacks."""
    if diag is not None:
        return np.concatenate([diag, np.zeros(p)]), None
    if spa.issparse(P):  # the semidefinite paths take a sparse P as it is
        return None, spa.block_diag([P, spa.csc_matrix((p, p))], format="csc")
    n = P.shape[0]
    lifted = np.zeros((n + p, n + p))
    lifted[:n, :n] = P
    return None, lifted


def row_norms(G) -> np.ndarray:
    """The max-norm of each row of G (dense or sparse)."""
    if spa.issparse(G):
        return abs(G).max(axis=1).toarray().ravel()
    return np.abs(G).max(axis=1, initial=0.0)


def slack_weights(norms: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Powers of 2 within a factor 2 of each row's max-norm (exact: no rounding).

    1 for a zero row, and wherever the weight or the slack h / w would leave
    the float range (a row of subnormal entries).
    """
    _, exponent = np.frexp(norms)
    weights = np.ldexp(1.0, np.clip(exponent, -1000, 1000))
    usable = (norms > 0.0) & (np.abs(h) <= 1e300 * weights)
    return np.where(usable, weights, 1.0)


def lift_point(x: np.ndarray, G, h: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(x, s) with the slacks s = max(h - Gx, 0) / w of a warm-start point x."""
    return np.concatenate([x, np.maximum(h - G @ x, 0.0) / weights])


def row_multipliers(y_G: np.ndarray, ineq: Inequalities) -> np.ndarray:
    """qpsolvers' z (length p) from the multipliers of the slack rows.

    Rounding can leave an inactive row at -1e-17: z >= 0 is part of the
    answer's contract, so such values are clipped (the change is far below
    the residual tolerance, each slack weighing as its row).
    """
    z = np.zeros(ineq.p)
    z[ineq.kept] = np.maximum(y_G, 0.0)
    return z


def original_kkt(P_x: np.ndarray, q, A, b, ineq: Inequalities, lb, ub, x, y, z, z_box) -> dict:
    """qpsolvers' residuals of the answer in the original variables, each relative to its terms.

    The lifted problem's own tests measure the slacks in its variables; this
    measures what qpsolvers will: P x + q + A'y + G'z + z_box, the rows
    (G x <= h included) and the duality gap with h'z, each against the
    largest of its terms (at least 1). Rows with h = +inf have z = 0 and
    cannot be violated: only the kept rows count.
    """
    G, h, z = ineq.rows, ineq.h[ineq.kept], z[ineq.kept]
    GTz = G.T @ z
    has_rows = y.size > 0
    ATy = A.T @ y if has_rows else 0.0 * x
    dual = float(np.abs(P_x + q + ATy + GTz + z_box).max(initial=0.0))
    dual_terms = max(1.0, *(float(np.abs(v).max(initial=0.0)) for v in (P_x, q, ATy, GTz, z_box)))
    bounds = float(np.maximum(np.maximum(lb - x, x - ub), 0.0).max(initial=0.0))
    primal = max(float(np.maximum(G @ x - h, 0.0).max(initial=0.0)), bounds)
    primal_terms = max(1.0, float((abs(G) @ np.abs(x) + np.abs(h)).max(initial=0.0)))
    if has_rows:
        primal = max(primal, float(np.abs(A @ x - b).max(initial=0.0)))
        primal_terms = max(primal_terms, float((abs(A) @ np.abs(x) + np.abs(b)).max(initial=0.0)))
    low = np.where(np.isfinite(lb), lb, 0.0) @ np.minimum(z_box, 0.0)
    up = np.where(np.isfinite(ub), ub, 0.0) @ np.maximum(z_box, 0.0)
    terms = (x @ P_x, q @ x, b @ y if has_rows else 0.0, h @ z, low, up)
    gap = abs(sum(terms))
    return {
        "primal_residual": primal,
        "dual_residual": dual,
        "duality_gap": float(gap),
        "primal_residual_rel": primal / primal_terms,
        "dual_residual_rel": dual / dual_terms,
        "duality_gap_rel": float(gap) / max(1.0, *(abs(float(t)) for t in terms)),
    }
