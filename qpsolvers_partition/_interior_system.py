"""The Newton systems of the interior point method (``_interior``).

Each step factors the quasi-definite

    K = [[P + diag(w), A'], [A, -diag(c)]]      (w > 0, c >= 0)

once and solves it for two right-hand sides (and their refinement steps).
``newton_system`` picks the form:

- a small dense problem: K itself by LAPACK's LU (``DenseNewton``), or its
  Schur complement when P is diagonal;
- slack columns (the lifted G x + s = h) beside few other variables: the
  slacks and their rows eliminated (``SlackSchurNewton``);
- a diagonal P beside a dense A, or beside fewer than ``SPARSE_MIN_ROWS``
  rows: eliminated as in the dual iteration, (A H^-1 A' + C) y = A H^-1 t - u,
  x = H^-1 (t - A'y) with H = P + diag(w), an m x m Cholesky in
  O(nnz(A) m) instead of a factor of the (n + m) matrix (n = 100,000 with
  100 rows: 5 n-vectors, not the sparse factor of K) (``SchurNewton``);
  beside more sparse rows whose S pays, the same S sparse
  (``SparseSchurNewton``);
- anything else: ``_alm_system.NewtonSystem``, the sparse L D L' of K in a
  fill-reducing order computed once.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as spa
from scipy.linalg import lapack

from ._alm_system import NewtonSystem, outer_indices
from ._kkt import SPARSE_MIN_ROWS, cholesky, cholesky_solve, weighted_gram
from ._sparse_products import times, times_transpose
from ._sparse_schur import SparseGramPlan, SparseReducedSystem, ldl, sparse_gram, sparse_gram_plan

# Largest number of variables without a slack whose (dense) M is factored:
# 2000^3 / 3 flops, some 0.1 s a step on one core.
SLACK_SCHUR_MAX = 2000
# ... and the least fraction of M that A_X' A_X fills, for a sparse A: a
# banded G (n_X = 2000, 4000 rows) fills 0.15 % of it, and its dense M took
# 2.4 s where K's sparse L D L' takes 0.12 s. Random sparse rows (2000 on
# 1000 variables) that fill 0.9 %: 0.29 s against 0.27 s; 3.2 %: 0.32 s
# against 0.55 s; 9.4 %: 0.24 against 0.84 s.
SLACK_SCHUR_MIN_FILL = 0.01


class SchurNewton:
    """K with a diagonal P, solved through its m x m Schur complement A H^-1 A' + C."""

    def __init__(self, p: np.ndarray, A):
        self.p, self.A = p, A
        self._times, self._times_T = times(A), times_transpose(A)
        self._inverse: np.ndarray | None = None
        self._factor = None

    def factor(self, extra: np.ndarray) -> bool:
        """Factor K with diagonal (p + extra[:n], extra[n:] = -c); False if it fails."""
        n = self.p.shape[0]
        h = self.p + extra[:n]
        if not (h > 0.0).all():
            return False
        inverse = 1.0 / h
        factor = self._factor_S(inverse, -extra[n:])
        if factor is None:
            return False
        self._inverse, self._factor = inverse, factor
        return True

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """K^-1 rhs with the last factor."""
        n = self.p.shape[0]
        top, bottom = rhs[:n], rhs[n:]
        scaled = self._inverse * top
        y = self._solve_S(self._times(scaled) - bottom) if bottom.size else bottom
        x = scaled - self._inverse * self._times_T(y)
        return np.concatenate([x, y])

    def _factor_S(self, inverse: np.ndarray, c: np.ndarray):
        S = weighted_gram(self.A, inverse)
        S[np.diag_indices_from(S)] += c
        return cholesky(S) if S.shape[0] else np.zeros((0, 0))

    def _solve_S(self, g: np.ndarray) -> np.ndarray:
        return cholesky_solve(self._factor, g)


class SparseSchurNewton(SchurNewton):
    """K with a diagonal P and many sparse rows, through a sparse L D L' of A H^-1 A' + C.

    The elimination order is the dual iteration's (``_sparse_schur``,
    computed once per pattern of A and shared with it).
    """

    def __init__(self, p: np.ndarray, A, plan: SparseGramPlan):
        super().__init__(p, A)
        self.plan = plan

    def _factor_S(self, inverse: np.ndarray, c: np.ndarray):
        S = sparse_gram(self.plan, inverse).matrix
        lu = ldl(spa.csc_matrix(S + spa.diags(c[self.plan.order])), 0.0, self.plan.symbolic)
        return None if lu is None else SparseReducedSystem(lu, self.plan.order)

    def _solve_S(self, g: np.ndarray) -> np.ndarray:
        return self._factor.newton_step(g)


class SlackSchurNewton:
    """K with its slack columns eliminated, then the rows that hold them.

    A slack is a column of A with one entry a_j, in row r_j, and no P
    coupling (the lifted ``G x + s = h``). It folds into its row's diagonal,
    d_r = c_r + sum_j a_j^2 / h_j, and those rows (R) into the other
    variables (X): M = P_XX + diag(w_X) + A_RX' D^-1 A_RX, dense n_X x n_X.
    Rows without a slack (E, equalities) stay, through
    S_E = A_EX M^-1 A_EX' + C_E. Two Cholesky factors of order n_X and m_E
    where the other forms factor m rows or the whole K (2000 sparse
    inequalities on 1000 variables: 1000 against 2000 or 5000).
    """

    def __init__(self, P: spa.csc_matrix, A: spa.csc_matrix, slack: np.ndarray, dense_A: bool):
        self.m, self.n = A.shape
        self.slack, self.X = np.flatnonzero(slack), np.flatnonzero(~slack)
        self.p = P.diagonal()
        As = _without_zeros(A[:, self.slack])
        self.row, self.a = As.indices, As.data  # one entry per slack column
        has_slack = np.zeros(self.m, dtype=bool)
        has_slack[self.row] = True
        self.R, self.E = np.flatnonzero(has_slack), np.flatnonzero(~has_slack)
        A_X = spa.csr_matrix(A[:, self.X])
        self.A_RX, self.A_EX = A_X[self.R], A_X[self.E]
        if dense_A:
            self.A_RX, self.A_EX = self.A_RX.toarray(), self.A_EX.toarray()
        self._RX, self._RX_T = times(self.A_RX), times_transpose(self.A_RX)
        self._EX, self._EX_T = times(self.A_EX), times_transpose(self.A_EX)
        self.P_XX = P[self.X][:, self.X].toarray()
        self._state: tuple | None = None

    def factor(self, extra: np.ndarray) -> bool:
        """Factor K with diagonal (P + extra[:n], extra[n:] = -c); False if it fails."""
        n, X = self.n, self.X
        w, c = extra[:n], -extra[n:]
        h_slack = self.p[self.slack] + w[self.slack]
        if not (h_slack > 0.0).all() or not (c > 0.0).all():
            return False
        d = c + np.bincount(self.row, weights=self.a * self.a / h_slack, minlength=self.m)
        M = self.P_XX + weighted_gram(self.A_RX.T, 1.0 / d[self.R])
        M[np.diag_indices_from(M)] += w[X]
        M_factor = cholesky(M) if X.size else np.zeros((0, 0))
        if M_factor is None:
            return False
        E_factor = np.zeros((0, 0))
        if self.E.size:
            MinvT = _solve_or_empty(M_factor, _dense(self.A_EX.T))
            S = np.asarray(self.A_EX @ MinvT)
            S[np.diag_indices_from(S)] += c[self.E]
            E_factor = cholesky(S)
            if E_factor is None:
                return False
        self._state = (h_slack, d, M_factor, E_factor)
        return True

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """K^-1 rhs with the last factor."""
        h_slack, d, M_factor, E_factor = self._state
        n, X, R, E = self.n, self.X, self.R, self.E
        t, u = rhs[:n], rhs[n:]
        # u_R - sum_j a_j t_j / h_j (bincount: ufunc.at is 10x slower)
        folded = u - np.bincount(
            self.row, weights=self.a * t[self.slack] / h_slack, minlength=self.m
        )
        scaled = folded[R] / d[R]
        top = t[X] + self._RX_T(scaled)
        y = np.empty(self.m)
        if E.size:
            Minv_top = _solve_or_empty(M_factor, top)
            y[E] = cholesky_solve(E_factor, self._EX(Minv_top) - u[E])
            top = top - self._EX_T(y[E])
        x = np.empty(n)
        x[X] = _solve_or_empty(M_factor, top)
        y[R] = self._RX(x[X]) / d[R] - scaled
        x[self.slack] = (t[self.slack] - self.a * y[self.row]) / h_slack
        return np.concatenate([x, y])


def _dense(M) -> np.ndarray:
    return M.toarray() if spa.issparse(M) else np.asarray(M)


def _solve_or_empty(factor: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """M^-1 rhs from M's Cholesky factor; rhs itself when M has order 0 (no X)."""
    return cholesky_solve(factor, rhs) if factor.shape[0] else rhs


class DenseNewton:
    """K of a small dense problem, factored by LAPACK's LU (partial pivoting)."""

    def __init__(self, P: np.ndarray, A: np.ndarray):
        m = A.shape[0]
        self.K = np.block([[P, A.T], [A, np.zeros((m, m))]])
        self._lu: tuple | None = None

    def factor(self, extra: np.ndarray) -> bool:
        K = self.K.copy()
        K[np.diag_indices_from(K)] += extra
        lu, piv, info = lapack.dgetrf(K, overwrite_a=1)
        self._lu = (lu, piv)
        return info == 0

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        return lapack.dgetrs(*self._lu, rhs)[0]


def newton_system(P, A, dense_A: bool):
    """The factorisation for K: by its Schur complement when P is diagonal and S small or dense.

    ``P`` and ``A`` are dense arrays for a small problem (``DenseNewton``
    unless P is diagonal), else sparse.
    """
    if isinstance(P, np.ndarray):
        if np.count_nonzero(P - np.diag(P.diagonal())) == 0:
            return SchurNewton(P.diagonal(), A)
        return DenseNewton(P, A)
    slack = slack_columns(P, A)
    n_X, m_E = A.shape[1] - int(slack.sum()), _rows_without(A, slack)
    if (
        n_X <= SLACK_SCHUR_MAX
        and n_X + m_E < A.shape[0]
        and (dense_A or _fill(A, slack) >= SLACK_SCHUR_MIN_FILL)
    ):
        return SlackSchurNewton(P, A, slack, dense_A)
    diagonal = bool((P.indices == outer_indices(P)).all())
    if diagonal and (dense_A or A.shape[0] < SPARSE_MIN_ROWS):
        return SchurNewton(P.diagonal(), A.toarray() if dense_A else A)
    plan = sparse_gram_plan(A) if diagonal else None
    if plan is not None:
        return SparseSchurNewton(P.diagonal(), A, plan)
    return NewtonSystem(P, A)


def slack_columns(P: spa.csc_matrix, A: spa.csc_matrix) -> np.ndarray:
    """The columns of A with one entry whose column of P holds at most its diagonal."""
    single = np.asarray((A != 0.0).sum(axis=0)).ravel() == 1  # stored zeros aside
    off = np.zeros(P.shape[1], dtype=bool)
    off[outer_indices(P)[P.indices != outer_indices(P)]] = True
    return single & ~off


def _rows_without(A: spa.csc_matrix, slack: np.ndarray) -> int:
    """The number of rows of A without a slack column."""
    rows = np.zeros(A.shape[0], dtype=bool)
    rows[_without_zeros(A[:, np.flatnonzero(slack)]).indices] = True
    return int((~rows).sum())


def _fill(A: spa.csc_matrix, slack: np.ndarray) -> float:
    """The fraction of the n_X x n_X matrix A_X' A_X that is nonzero."""
    A_X = A[:, np.flatnonzero(~slack)]
    n_X = A_X.shape[1]
    return (A_X.T @ A_X).nnz / max(n_X * n_X, 1)


def _without_zeros(M: spa.csc_matrix) -> spa.csc_matrix:
    """M (a copy from slicing) without its stored zeros."""
    M = spa.csc_matrix(M)
    M.eliminate_zeros()
    return M
