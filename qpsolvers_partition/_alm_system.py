"""The Newton systems of the augmented Lagrangian (``_alm``), factored and updated.

Each semismooth Newton step of ``_alm`` solves the quasi-definite system

    [[P + diag(shift), A'], [A, -diag(1/sigma)]] [d; u] = [-grad; 0],

whose diagonal alone changes from step to step: ``shift`` with the bounds in
the active set, ``sigma`` with the row penalties. The interior point method
(``_interior``) factors the same matrices, its diagonal the barrier's
weights, and solves them for any right-hand side (``factor``, ``solve``).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as spa
import scipy.sparse.linalg as spla

from ._kkt import LDL_FIRST_MIN

# None where the kernels (the L D L' and its ordering) are not built: SuperLU alone.
from ._sparse_schur import SupernodalCholesky, SymbolicLDL, fill_reducing_order

# Changed diagonal entries up to which a step reuses the last factor, the
# residual (relative to the largest term of the system) such a solve must
# reach at least, and how far it may round worse than the factor did.
LOW_RANK_MAX = 16
LOW_RANK_TOL = 1e-13
LOW_RANK_SLACK = 2.0


class NewtonSystem:
    """The matrices [[P + diag(shift), A'], [A, -diag(1/sigma)]] of the Newton steps.

    Only the diagonal changes from step to step, so the structure is worked
    out once: the pattern (every diagonal entry stored), and the symmetric
    fill-reducing order that SuperLU's first factorisation chose, which
    later steps reuse. Measured on QBANDM, a step's assembly by ``bmat``
    took 2.3 ms of 5.6, and the order half of each 3.6 ms LU. The factors
    then round differently from fresh ones: that changed which of QGROW7,
    15 and 22 pass qpsolvers' gap test (see docs/results_maros.md), and
    QSCSD8's partition then needed its third crossover (``CROSSINGS``).

    Between factorisations a step whose diagonal differs from the factored
    one in at most ``LOW_RANK_MAX`` entries is solved with the last factor
    and the Sherman-Morrison-Woodbury formula: on LP-like problems one or two
    bounds change a step (median 1-5 on QGROW*, QSCSD*, GOULDQP2, QBANDM).
    A whole low-rank step (new columns of Z, the solve, the residual test)
    cost 0.3 to 1.1 factorisations in a review's measurement (GOULDQP2 0.83
    against 0.77 ms, QGROW22 1.67 against 5.2 ms), and fewer steps are
    needed overall. Such a solve (one refinement step allowed) is kept only
    if its relative residual is at most max(``LOW_RANK_TOL``,
    ``LOW_RANK_SLACK`` times the last factorisation's own; 1e-9 to 1e-7 of
    the largest term at large penalties); otherwise K is factored anew. The
    Newton directions only guide the iteration: answers are checked on the
    original problem. Measured (one core): QGROW22 3.6 -> 2.3 s, QGROW15
    1.8 -> 1.1 s, QSCSD6 1.05 -> 0.74 s, and 673 -> 106 factorisations on
    QGROW22.
    """

    def __init__(self, P, A):
        n, m = P.shape[0], A.shape[0]
        self.P, self.A = P, A
        # P + I: P's diagonal is >= 0 (semidefinite), so no entry cancels.
        pattern = spa.bmat([[P + spa.eye(n), A.T], [A, -spa.eye(m)]], format="csc")
        pattern.sort_indices()
        rows, columns = pattern.indices, outer_indices(pattern)
        self.diagonal = np.flatnonzero(rows == columns)
        self.base = pattern.data.copy()
        self.base[self.diagonal] = np.concatenate([P.diagonal(), np.zeros(m)])
        self.pattern = pattern
        # K = off + diag(base diagonal + extra): residuals without assembling K.
        self._off = spa.csc_matrix((self.base.copy(), pattern.indices, pattern.indptr))
        self._off.data[self.diagonal] = 0.0
        self._abs_off = abs(self._off)
        self._base_diagonal = np.concatenate([P.diagonal(), np.zeros(m)])
        # Once known: the order, and where each entry of the reordered matrix comes from.
        self.order: np.ndarray | None = None
        self.source: np.ndarray | None = None
        self.reordered: spa.csc_matrix | None = None
        # The compiled L D L' in that order: its analysis, the upper triangle's
        # pattern, and where each of its entries comes from.
        self._symbolic = None
        self._upper_pattern: tuple | None = None
        self._upper_source: np.ndarray | None = None
        # The last factorisation: its solve, its diagonal, and K^-1 e_i of updated entries.
        self._solve = None
        self._factored: np.ndarray | None = None
        self._columns: dict = {}
        self._accuracy = LOW_RANK_TOL

    def direction(self, shift: np.ndarray, sigma: np.ndarray, grad: np.ndarray):
        """d from [[P + diag(shift), A'], [A, -diag(1/sigma)]] [d; u] = [-grad; 0], or None."""
        n, m = grad.shape[0], sigma.shape[0]
        extra = np.concatenate([shift, -1.0 / sigma])
        rhs = np.concatenate([-grad, np.zeros(m)])
        if self._factored is not None:
            sol = self._low_rank_solve(extra, rhs)
            if sol is not None:
                return sol[:n]
        if not self.factor(extra):
            return None
        sol = self._solve(rhs)
        self._factored = extra
        # What a low-rank solve must match: this factor's own residual (the
        # systems of large penalties leave 1e-9 to 1e-7 of their terms).
        self._accuracy = max(
            LOW_RANK_TOL, LOW_RANK_SLACK * self._relative_residual(extra, sol, rhs)
        )
        return sol[:n]

    def _relative_residual(self, extra: np.ndarray, w: np.ndarray, rhs: np.ndarray) -> float:
        """max |K w - rhs| / max (|K| |w| + |rhs|), K's diagonal being base + extra."""
        diagonal = self._base_diagonal + extra
        error = np.abs(self._off @ w + diagonal * w - rhs).max(initial=0.0)
        size = (self._abs_off @ np.abs(w) + np.abs(diagonal * w) + np.abs(rhs)).max(initial=0.0)
        return float(error) / max(float(size), np.finfo(float).tiny)

    def factor(self, extra: np.ndarray) -> bool:
        """Factor K with diagonal ``base + extra`` for :meth:`solve`; False if exactly singular.

        The low-rank updates of :meth:`direction` start again from this factor.
        """
        data = self.base.copy()
        data[self.diagonal] += extra
        # Quasi-definite: diagonal pivots in a symmetric fill-reducing order.
        options = dict(diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        self._factored, self._columns = None, {}
        large = self.pattern.shape[0] >= LDL_FIRST_MIN
        if self.order is None and SymbolicLDL is not None and large:
            # Large: an order of the compiled factorisation's own, not
            # SuperLU's LU (STCQP1, order 6149: 22.5 ms, 15 of them its
            # minimum degree; CVXQP2_L: 0.27 s against 0.16 s). Outside the
            # try: a RuntimeError here is not a singular K.
            self._reorder(fill_reducing_order(self.pattern)[0])
        try:
            if self.order is None:
                K = spa.csc_matrix((data, self.pattern.indices, self.pattern.indptr))
                lu = spla.splu(K, permc_spec="MMD_AT_PLUS_A", **options)
                self._solve = lu.solve
                if np.array_equal(lu.perm_r, lu.perm_c):  # diagonal pivots: an order
                    self._reorder(np.argsort(lu.perm_c))
                return True
            lu = None
            if isinstance(self._symbolic, SupernodalCholesky):
                K = self.reordered
                lu = self._symbolic.factor(K.indptr, K.indices, data[self.source], True)
            elif self._symbolic is not None:
                lu = self._symbolic.factor(*self._upper_pattern, data[self._upper_source])
            if lu is None:  # a zero diagonal pivot, or no compiled L D L'
                K = self.reordered
                K.data = data[self.source]
                lu = spla.splu(K, permc_spec="NATURAL", **options)
        except RuntimeError:  # exactly singular
            self._solve = None
            return False
        order = self.order

        def solve(r: np.ndarray) -> np.ndarray:
            out = np.empty_like(r)
            out[order] = lu.solve(r[order])
            return out

        self._solve = solve
        return True

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """K^-1 rhs with the last factor of :meth:`factor`."""
        return self._solve(rhs)

    def _low_rank_solve(self, extra: np.ndarray, rhs: np.ndarray):
        """K^-1 rhs from the last factor K0 of K - U diag(delta) U', or None (refactor).

        Woodbury: with Z = K0^-1 U, K^-1 r = w - Z (diag(1/delta) + U'Z)^-1 U'w,
        w = K0^-1 r. The answer is kept only if its relative residual is at
        most max(LOW_RANK_TOL, LOW_RANK_SLACK times the last factorisation's).
        """
        delta = extra - self._factored
        changed = np.flatnonzero(delta)
        if changed.size > LOW_RANK_MAX:
            return None
        for i in changed:
            if i not in self._columns:
                unit = np.zeros(rhs.shape[0])
                unit[i] = 1.0
                self._columns[i] = self._solve(unit)
        Z = np.column_stack([self._columns[i] for i in changed]) if changed.size else None
        try:
            inverse = (
                np.linalg.inv(np.diag(1.0 / delta[changed]) + Z[changed]) if changed.size else None
            )
        except np.linalg.LinAlgError:
            return None

        def solve(r: np.ndarray) -> np.ndarray:
            w = self._solve(r)
            return w if Z is None else w - Z @ (inverse @ w[changed])

        w = solve(rhs)
        # One refinement step: the update rounds a little worse than a fresh factor.
        for refined in (False, True):
            if self._relative_residual(extra, w, rhs) <= self._accuracy:
                return w
            if not refined:
                residual = rhs - (self._off @ w + (self._base_diagonal + extra) * w)
                w = w + solve(residual)
        return None

    def _reorder(self, order: np.ndarray) -> None:
        """Keep a symmetric order, and the compiled analysis of K in it."""
        # Entry positions as data, offset by one: an explicit 0 could be dropped.
        tagged = spa.csc_matrix(
            (np.arange(1.0, self.base.size + 1.0), self.pattern.indices, self.pattern.indptr)
        )
        reordered = tagged[order][:, order].tocsc()
        reordered.sort_indices()
        self.source = reordered.data.astype(np.int64) - 1
        self.order, self.reordered = order, reordered
        if SymbolicLDL is not None:
            columns = outer_indices(reordered)
            upper = reordered.indices <= columns
            self._upper_source = self.source[upper]
            counts = np.bincount(columns[upper], minlength=order.size)
            indptr = np.concatenate([[0], np.cumsum(counts)])
            self._upper_pattern = (indptr, reordered.indices[upper])
            symbolic = SymbolicLDL(*self._upper_pattern)
            # A factor with long columns: its supernodes (BLAS) are the faster.
            if symbolic.supernodal:
                symbolic = SupernodalCholesky(symbolic, *self._upper_pattern)
            self._symbolic = symbolic


def outer_indices(M) -> np.ndarray:
    """The outer index of each stored entry of a CSC (column) or CSR (row) matrix."""
    return np.repeat(np.arange(M.indptr.size - 1), np.diff(M.indptr))
