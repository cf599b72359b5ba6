# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True
"""Sparse L D L' of a quasi-definite matrix in a fixed order (``_alm_system``).

The augmented Lagrangian and the interior point method factor matrices
[[P + D1, A'], [A, -D2]] (D1 >= 0, D2 > 0) whose pattern never changes and
whose order is chosen once. SuperLU's LU factors them with diagonal pivots
(a quasi-definite matrix needs no others) but does an LU's work, twice an
L D L's, and pays its own set-up at every call. This is the up-looking
L D L' of QDLDL (Stellato, Banjac, Goulart et al., the factorisation of
OSQP): the elimination tree and the column counts of L once from the upper
triangle's pattern, then for each new set of values a numeric pass that
builds L row by row along the tree. ``SymbolicLDL.factor`` reports a
zero pivot (the caller falls back to SuperLU, which may pivot off the
diagonal).

A matrix whose pattern lies inside the analysed one is factored by the same
object: a Schur complement A_F diag(w) A_F' of any free set F has its
pattern inside that of A A'. Every entry of its L is then an entry of the
analysed L, and a column's ancestors in its own elimination tree are
ancestors in the analysed tree (an entry L(j, i) puts j on i's path to the
root), so walking the analysed tree finds every nonzero of a row, in an
order in which each column is complete before it is used; the entries
found in excess are zeros. Columns of L then end before their reserved
space does (``LDLFactor.ends``).
"""

from libc.math cimport INFINITY

import numpy as np

# The flop-weighted mean column count of L (flops / nnz(L)) above which
# SuperLU's supernodal LU is the faster, measured against this kernel on one
# core: QSCSD8 19 (kernel 0.19x SuperLU's time), QGROW22 22 (0.32x), STCQP2
# 200 (0.86x), CONT-200's Schur complement 211 (1.0x); a review's random
# sparse KKT matrices psd_2025 581 (1.83x), lp_like_4079 630 (1.77x),
# psd_2196 807 (2.0x), spd_1136 826 (1.54x).
DENSE_COLUMNS = 300.0


def _checked_pattern(indptr, indices, n: int, dtype):
    """indptr and indices as contiguous ``dtype`` arrays, after the checks that
    keep every read and write in bounds: indptr from 0, non-decreasing, within
    indices; every index in [0, n)."""
    indptr, indices = np.asarray(indptr), np.asarray(indices)
    if indptr.ndim != 1 or indices.ndim != 1 or indptr.shape[0] != n + 1:
        raise ValueError("the upper triangle does not match the analysed pattern")
    if indptr[0] != 0 or (np.diff(indptr) < 0).any() or indptr[n] > indices.shape[0]:
        raise ValueError("indptr must rise from 0 to at most the number of indices")
    used = indices[: indptr[n]]
    if used.size and (used.min() < 0 or used.max() >= n):
        raise ValueError(f"indices must lie in [0, {n})")
    return np.ascontiguousarray(indptr, dtype=dtype), np.ascontiguousarray(used, dtype=dtype)


cdef class SymbolicLDL:
    """The elimination tree and column counts of L for an upper triangle's pattern.

    ``indptr``, ``indices``: a CSC upper triangle (diagonal included). Its
    :meth:`factor` factors any matrix whose pattern lies inside this one.
    """

    cdef Py_ssize_t n
    cdef Py_ssize_t[::1] parent, Lp

    def __init__(self, indptr, indices):
        cdef Py_ssize_t n = np.asarray(indptr).shape[0] - 1, j, p, i
        if n < 0:
            raise ValueError("indptr must have n + 1 entries")
        checked = _checked_pattern(indptr, indices, n, np.intp)
        cdef Py_ssize_t[::1] Ap = checked[0]
        cdef Py_ssize_t[::1] Ai = checked[1]
        self.n = n
        self.parent = np.full(n, -1, dtype=np.intp)
        counts = np.zeros(n, dtype=np.intp)
        cdef Py_ssize_t[::1] Lnz = counts
        cdef Py_ssize_t[::1] mark = np.full(n, -1, dtype=np.intp)
        # Each entry (i, j) above the diagonal: L has entries in column i's
        # path up the tree to j (row j of L is that path).
        for j in range(n):
            mark[j] = j
            for p in range(Ap[j], Ap[j + 1]):
                i = Ai[p]
                while i < j and mark[i] != j:
                    if self.parent[i] == -1:
                        self.parent[i] = j
                    Lnz[i] += 1
                    mark[i] = j
                    i = self.parent[i]
        self.Lp = np.concatenate([[0], np.cumsum(counts)]).astype(np.intp)

    @property
    def nnz(self) -> int:
        """Entries reserved for L below the diagonal."""
        return int(self.Lp[self.n])

    @property
    def flops(self) -> float:
        """sum_j |L_j|^2 over the columns of L: the factorisation's arithmetic."""
        counts = np.diff(np.asarray(self.Lp)).astype(float)
        return float(counts @ counts)

    @property
    def pays(self) -> bool:
        """Whether this kernel beats SuperLU here (``DENSE_COLUMNS``)."""
        return self.flops <= DENSE_COLUMNS * max(self.nnz, 1)

    def factor(self, indptr, indices, data):
        """L D L' of the matrix of this upper triangle, or None at a zero pivot.

        The triangle is CSC; its pattern must lie inside the analysed one
        (ValueError otherwise); duplicate entries are summed.
        """
        checked = _checked_pattern(indptr, indices, self.n, np.intc)
        cdef const int[::1] Ap = checked[0]
        cdef const int[::1] Ai = checked[1]
        cdef const double[::1] Ax = np.ascontiguousarray(data, dtype=np.double)
        if Ax.shape[0] < Ap[self.n]:
            raise ValueError("data has fewer entries than indices")
        cdef LDLFactor out = LDLFactor.__new__(LDLFactor)
        out.n, out.Lp = self.n, self.Lp
        out.Li = np.empty(self.Lp[self.n], dtype=np.intp)
        out.Lx = np.empty(self.Lp[self.n], dtype=np.double)
        out.Dinv = np.empty(self.n, dtype=np.double)
        out.ends = np.empty(self.n, dtype=np.intp)
        # Workspace of each call's own: plans are shared (cached by pattern).
        cdef Py_ssize_t[::1] flags = np.full(self.n, -1, dtype=np.intp)
        cdef Py_ssize_t[::1] stack = np.empty(2 * self.n, dtype=np.intp)
        cdef double[::1] values = np.zeros(self.n, dtype=np.double)
        cdef int status
        with nogil:
            status = self._factor(Ap, Ai, Ax, out, flags, stack, values)
        if status < 0:
            raise ValueError("the upper triangle does not match the analysed pattern")
        return out if status == 1 else None

    cdef int _factor(
        self,
        const int[::1] Ap,
        const int[::1] Ai,
        const double[::1] Ax,
        LDLFactor out,
        Py_ssize_t[::1] flags,
        Py_ssize_t[::1] stack,
        double[::1] values,
    ) noexcept nogil:
        # 1: factored; 0: a zero pivot; -1: an entry outside the analysed pattern.
        cdef Py_ssize_t n = self.n, k, p, i, top, depth, c, j, end
        cdef double d, yc, lkc
        cdef Py_ssize_t[::1] Li = out.Li, ends = out.ends
        cdef double[::1] Lx = out.Lx, Dinv = out.Dinv
        out.positive = 0
        out.smallest = INFINITY
        for k in range(n):
            ends[k] = self.Lp[k]
        for k in range(n):
            # Row k of L: the nonzeros of L^-1 A[:k, k], found along the tree.
            d = 0.0
            top = 0
            for p in range(Ap[k], Ap[k + 1]):
                i = Ai[p]
                if i == k:
                    d += Ax[p]
                    continue
                if i > k:
                    return -1
                values[i] += Ax[p]
                depth = 0
                while i != -1 and i < k and flags[i] != k:
                    flags[i] = k
                    stack[n + depth] = i
                    depth += 1
                    i = self.parent[i]
                # Inside the analysed pattern, k is an ancestor of every
                # entry's row: a walk that passes k or leaves the tree
                # would give a wrong factor.
                if i != k and (i == -1 or flags[i] != k):
                    return -1
                while depth > 0:
                    depth -= 1
                    stack[top] = stack[n + depth]
                    top += 1
            # Columns in topological order (the last found first).
            for j in range(top - 1, -1, -1):
                c = stack[j]
                yc = values[c]
                end = ends[c]
                if end >= self.Lp[c + 1]:
                    return -1
                for p in range(self.Lp[c], end):
                    values[Li[p]] -= Lx[p] * yc
                lkc = yc * Dinv[c]
                Li[end] = k
                Lx[end] = lkc
                d -= yc * lkc
                ends[c] = end + 1
                values[c] = 0.0
            if d == 0.0:
                return 0
            if d > 0.0:
                out.positive += 1
            if d < out.smallest:
                out.smallest = d
            Dinv[k] = 1.0 / d
        return 1


cdef class LDLFactor:
    """L D L' from :meth:`SymbolicLDL.factor` (L unit lower triangular, CSC)."""

    cdef Py_ssize_t n
    cdef Py_ssize_t[::1] Lp, Li, ends
    cdef double[::1] Lx, Dinv
    #: Number of positive pivots, and the smallest pivot.
    cdef public Py_ssize_t positive
    cdef public double smallest

    def solve(self, b):
        """(L D L')^-1 b."""
        x = np.array(b, dtype=np.double).ravel()
        cdef double[::1] xv = x
        if xv.shape[0] != self.n:
            raise ValueError(f"b has {xv.shape[0]} entries, the matrix {self.n} rows")
        if self.n:
            with nogil:
                self._solve(&xv[0])
        return x

    cdef void _solve(self, double* x) noexcept nogil:
        cdef Py_ssize_t n = self.n, i, p
        cdef double s
        for i in range(n):
            s = x[i]
            if s != 0.0:
                for p in range(self.Lp[i], self.ends[i]):
                    x[self.Li[p]] -= self.Lx[p] * s
        for i in range(n):
            x[i] *= self.Dinv[i]
        for i in range(n - 1, -1, -1):
            s = x[i]
            for p in range(self.Lp[i], self.ends[i]):
                s -= self.Lx[p] * x[self.Li[p]]
            x[i] = s
