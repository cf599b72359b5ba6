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

Where the columns of L are long (``SymbolicLDL.supernodal``), the row-by-row
loop moves one entry at a time while the work is dense: there
``SupernodalCholesky`` (built from the same analysis) groups columns into
relaxed supernodes and factors dense panels with BLAS-3 (a Cholesky for
the positive definite Schur complements, an L D L' with diagonal pivots for
quasi-definite K), for any matrix whose pattern lies inside the analysed
one, as above.
"""

from libc.math cimport INFINITY
from scipy.linalg.cython_blas cimport dgemm, dgemv, dtrsm, dtrsv
from scipy.linalg.cython_lapack cimport dpotrf

import numpy as np

# The flop-weighted mean column count of L (flops / nnz(L)) from which the
# supernodal factorisation (:class:`SupernodalCholesky`, relaxed supernodes)
# is the faster, on one core, in minimum-degree orders. Its L D L' of
# Maros-Meszaros KKT matrices: QSCSD8 19 (1.54x the up-looking time),
# QGROW22 22 (1.23x), CVXQP2_M 138 (0.40x), STCQP1 149 (0.42x), CVXQP1_M 178
# (0.33x), STCQP2 200 (0.36x), CVXQP2_L 1156 (0.11x: 0.16 s, SuperLU's LU
# 0.71 s); its Cholesky of grid Laplacians: 40 x 40 23 (1.42x), 80 x 80 46
# (0.85x). Below, its BLAS calls per small supernode cost more (banded:
# 1.3-5.7x). The up-looking kernel alone ran up to 2x slower than SuperLU
# past 300 (a review's random KKT matrices).
SUPERNODAL_FROM = 40.0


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


def _right_hand_side(b, Py_ssize_t n):
    """A copy of b to solve in place, refused unless it has n entries."""
    x = np.array(b, dtype=np.double).ravel()
    if x.shape[0] != n:
        raise ValueError(f"b has {x.shape[0]} entries, the matrix {n} rows")
    return x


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

    def postorder(self):
        """A postorder of the elimination tree: each subtree's columns consecutive.

        Reordering the matrix by it changes neither L's fill nor its column
        counts, and puts a column's last child just before it, where
        :class:`SupernodalCholesky` can merge the two into one panel.
        """
        cdef Py_ssize_t n = self.n, j, k = 0, top, node, child
        cdef Py_ssize_t[::1] head = np.full(n, -1, dtype=np.intp)
        cdef Py_ssize_t[::1] nxt = np.full(n, -1, dtype=np.intp)
        cdef Py_ssize_t[::1] stack = np.empty(max(n, 1), dtype=np.intp)
        out = np.empty(n, dtype=np.intp)
        cdef Py_ssize_t[::1] post = out
        # Children lists in decreasing order, so that each is visited rising.
        for j in range(n - 1, -1, -1):
            if self.parent[j] != -1:
                nxt[j] = head[self.parent[j]]
                head[self.parent[j]] = j
        for j in range(n):
            if self.parent[j] != -1:
                continue
            top = 0
            stack[0] = j
            while top >= 0:
                node = stack[top]
                child = head[node]
                if child == -1:
                    post[k] = node
                    k += 1
                    top -= 1
                else:
                    head[node] = nxt[child]
                    top += 1
                    stack[top] = child
        return out

    @property
    def supernodal(self) -> bool:
        """Whether :class:`SupernodalCholesky` factors this pattern faster (``SUPERNODAL_FROM``)."""
        return self.flops >= SUPERNODAL_FROM * max(self.nnz, 1)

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
            if d == 0.0 or d != d:  # a zero pivot, or NaN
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
        x = _right_hand_side(b, self.n)
        cdef double[::1] xv = x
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


# Relaxed supernodes (CHOLMOD's defaults): a supernode joins the next one,
# its parent, while the merged panel has at most RELAX_COLUMNS[i] columns and
# less than RELAX_ZEROS[i] of its entries explicit zeros (any width under the
# last fraction). Wider panels, fewer BLAS calls.
cdef Py_ssize_t[3] RELAX_COLUMNS = [4, 16, 48]
cdef double[3] RELAX_ZEROS = [0.8, 0.1, 0.05]


def _relaxed(list starts, Py_ssize_t n, Py_ssize_t[::1] parent, Py_ssize_t[::1] counts) -> list:
    """The first columns of the supernodes after merging each into its parent where it pays.

    Only adjacent supernodes merge (the child's last column just before the
    parent's first), so each stays a range of columns. A child's rows below
    its columns lie in its parent's, so the merged panel has the child's
    columns plus the parent's rows; its true entries are the columns' own.
    """
    cdef Py_ssize_t ns = len(starts), s, f, l, width, merged_width
    cdef double stored, true_entries, merged_true, zeros
    if ns < 2:
        return starts
    bounds_array = np.array(starts + [n], dtype=np.intp)
    cdef Py_ssize_t[::1] bounds = bounds_array
    # entries[j]: the true entries of columns 0..j-1 (diagonal included).
    entries_array = np.concatenate([[0.0], np.cumsum(np.asarray(counts) + 1.0)])
    cdef double[::1] entries = entries_array
    out = [starts[0]]
    width = bounds[1] - bounds[0]
    true_entries = entries[bounds[1]] - entries[bounds[0]]
    for s in range(1, ns):
        f, l = bounds[s], bounds[s + 1]
        merged_width = width + (l - f)
        merged_true = true_entries + entries[l] - entries[f]
        stored = merged_width * (width + counts[f] + 1.0) - merged_width * (merged_width - 1) / 2.0
        zeros = 1.0 - merged_true / stored
        # The previous group's last column has this supernode's first as parent.
        if parent[f - 1] == f and (
            merged_width <= RELAX_COLUMNS[0]
            or (merged_width <= RELAX_COLUMNS[1] and zeros < RELAX_ZEROS[0])
            or (merged_width <= RELAX_COLUMNS[2] and zeros < RELAX_ZEROS[1])
            or zeros < RELAX_ZEROS[2]
        ):
            width, true_entries = merged_width, merged_true
        else:
            out.append(f)
            width, true_entries = l - f, entries[l] - entries[f]
    return out


cdef class SupernodalCholesky:
    """The supernodes of a positive definite matrix's Cholesky factor, for BLAS.

    Columns j and j + 1 share a supernode where j + 1 is j's only child's
    parent in the elimination tree and their columns of L have the same rows
    below it (fundamental supernodes): a supernode's columns form one dense
    panel, and the updates between supernodes are matrix products (left-looking,
    as CHOLMOD's supernodal factorisation). On factors with long columns
    (CONT-200's Schur complement: columns of about 200 entries on average)
    this runs at BLAS-3 speed where the up-looking loop of
    :class:`SymbolicLDL` moves one entry at a time.

    Built from the :class:`SymbolicLDL` of the same upper triangle's pattern;
    :meth:`factor` takes a matrix (CSC, both triangles or the lower one:
    entries above the diagonal are ignored) whose pattern lies inside it.
    """

    cdef Py_ssize_t n, ns, work, scaled, widest, below
    cdef Py_ssize_t[::1] start, rows_ptr, rows, x_ptr, owner

    def __init__(self, SymbolicLDL symbolic, indptr, indices):
        cdef Py_ssize_t n = symbolic.n, j, k, p, i, s, f
        checked = _checked_pattern(indptr, indices, n, np.intp)
        cdef Py_ssize_t[::1] Ap = checked[0]
        cdef Py_ssize_t[::1] Ai = checked[1]
        cdef Py_ssize_t[::1] parent = symbolic.parent
        counts_array = np.diff(np.asarray(symbolic.Lp))
        cdef Py_ssize_t[::1] counts = counts_array
        children_array = np.bincount(np.asarray(parent)[np.asarray(parent) >= 0], minlength=n)
        cdef Py_ssize_t[::1] children = children_array.astype(np.intp)
        starts = [0] if n else []
        for j in range(1, n):
            if not (parent[j - 1] == j and counts[j - 1] == counts[j] + 1 and children[j] == 1):
                starts.append(j)
        starts = _relaxed(starts, n, parent, counts)
        self.n, self.ns = n, len(starts)
        self.start = np.array(starts + [n], dtype=np.intp)
        self.owner = np.repeat(np.arange(self.ns), np.diff(np.asarray(self.start))).astype(np.intp)
        # A supernode's rows: its columns' rows together (the structure of
        # its first column alone where it is fundamental). Row k of L holds
        # the columns on the tree paths from the entries of column k of the
        # triangle up to k: counted first, then filled (k rising: sorted).
        cdef Py_ssize_t[::1] last = np.full(self.ns, -1, dtype=np.intp)
        cdef Py_ssize_t[::1] mark = np.full(n, -1, dtype=np.intp)
        sizes_array = np.zeros(self.ns, dtype=np.intp)
        cdef Py_ssize_t[::1] sizes = sizes_array
        cdef Py_ssize_t[::1] fill
        cdef int sweep
        for sweep in range(2):
            if sweep == 1:
                self.rows_ptr = np.concatenate([[0], np.cumsum(sizes_array)]).astype(np.intp)
                self.rows = np.empty(self.rows_ptr[self.ns], dtype=np.intp)
                fill = np.asarray(self.rows_ptr)[:-1].copy()
                last[:] = -1
                mark[:] = -1
            for k in range(n):
                s = self.owner[k]
                last[s] = k
                if sweep == 0:
                    sizes[s] += 1
                else:
                    self.rows[fill[s]] = k
                    fill[s] += 1
                mark[k] = k
                for p in range(Ap[k], Ap[k + 1]):
                    i = Ai[p]
                    while i != -1 and i < k and mark[i] != k:
                        mark[i] = k
                        s = self.owner[i]
                        if last[s] != k:
                            last[s] = k
                            if sweep == 0:
                                sizes[s] += 1
                            else:
                                self.rows[fill[s]] = k
                                fill[s] += 1
                        i = parent[i]
                    if i == -1 or i > k:  # the walk left the tree: another pattern's analysis
                        raise ValueError("the analysis does not match this pattern")
        widths = np.diff(np.asarray(self.start))
        self.x_ptr = np.concatenate([[0], np.cumsum(sizes_array * widths)]).astype(np.intp)
        below = sizes_array - widths
        self.widest = int(widths.max(initial=0))
        self.below = int(below.max(initial=0))
        # An update from K to J is (K's rows from J down) x (K's rows in J's
        # columns, at most J's width): below_K x min(below_K, widest), not
        # below_K^2 (a dense column of 20,000 rows: 3.2 GB).
        inside = np.minimum(below, self.widest).astype(np.int64)
        self.work = int((below.astype(np.int64) * inside).max(initial=0))
        self.scaled = int((inside * widths).max(initial=0))

    @property
    def supernodes(self) -> int:
        return int(self.ns)

    def factor(self, indptr, indices, data, bint ldl=False):
        """L L' of the matrix, or None where it is not numerically positive definite.

        With ``ldl``, L D L' (L unit lower triangular) with diagonal pivots, as
        :meth:`SymbolicLDL.factor`, for a quasi-definite matrix: None at a
        zero pivot. ValueError for an entry outside the analysed pattern.
        """
        checked = _checked_pattern(indptr, indices, self.n, np.intp)
        cdef Py_ssize_t[::1] Ap = checked[0]
        cdef Py_ssize_t[::1] Ai = checked[1]
        cdef const double[::1] Ax = np.ascontiguousarray(data, dtype=np.double)
        if Ax.shape[0] < Ap[self.n]:
            raise ValueError("data has fewer entries than indices")
        cdef CholeskyFactor out = CholeskyFactor.__new__(CholeskyFactor)
        out.n, out.ns, out.below = self.n, self.ns, self.below
        out.start, out.rows_ptr, out.rows, out.x_ptr = self.start, self.rows_ptr, self.rows, self.x_ptr
        out.X = np.zeros(self.x_ptr[self.ns], dtype=np.double)
        out.D = np.ones(self.n if ldl else 0, dtype=np.double)
        out.ldl = ldl
        cdef Py_ssize_t[::1] head = np.full(self.ns, -1, dtype=np.intp)
        cdef Py_ssize_t[::1] link = np.full(self.ns, -1, dtype=np.intp)
        cdef Py_ssize_t[::1] position = np.zeros(self.ns, dtype=np.intp)
        cdef Py_ssize_t[::1] local = np.zeros(self.n, dtype=np.intp)
        cdef Py_ssize_t[::1] stamp = np.full(self.n, -1, dtype=np.intp)
        cdef double[::1] U = np.empty(max(self.work, 1), dtype=np.double)
        cdef double[::1] W = np.empty(max(self.scaled if ldl else 0, 1), dtype=np.double)
        cdef double[::1] P = np.empty(max(self.widest * PANEL_BLOCK if ldl else 0, 1), dtype=np.double)
        cdef int status
        with nogil:
            status = self._factor(Ap, Ai, Ax, out, head, link, position, local, stamp, U, W, P, ldl)
        if status < 0:
            raise ValueError("the matrix does not match the analysed pattern")
        return out if status == 1 else None

    cdef int _factor(
        self,
        Py_ssize_t[::1] Ap,
        Py_ssize_t[::1] Ai,
        const double[::1] Ax,
        CholeskyFactor out,
        Py_ssize_t[::1] head,
        Py_ssize_t[::1] link,
        Py_ssize_t[::1] position,
        Py_ssize_t[::1] local,
        Py_ssize_t[::1] stamp,
        double[::1] U,
        double[::1] W,
        double[::1] P,
        bint ldl,
    ) noexcept nogil:
        # 1: factored; 0: not positive definite (a zero pivot with ldl); -1:
        # an entry outside the pattern.
        cdef Py_ssize_t J, K, nextK, f, l, r0, rK, p, p0, p1, c, r, ii, jj, col, t
        cdef int w, nr, wK, nrK, nR, nC, below
        cdef double one = 1.0, zero = 0.0, pivot, scale
        cdef double* X
        cdef double* XK
        cdef double* L
        out.smallest = INFINITY
        out.positive = 0
        for J in range(self.ns):
            f, l = self.start[J], self.start[J + 1]
            w = <int>(l - f)
            r0 = self.rows_ptr[J]
            nr = <int>(self.rows_ptr[J + 1] - r0)
            X = &out.X[self.x_ptr[J]]
            for ii in range(nr):
                local[self.rows[r0 + ii]] = ii
                stamp[self.rows[r0 + ii]] = J
            for c in range(f, l):
                for p in range(Ap[c], Ap[c + 1]):
                    r = Ai[p]
                    if r < c:
                        continue
                    if stamp[r] != J:
                        return -1
                    X[local[r] + (c - f) * nr] += Ax[p]
            # Each supernode K below with rows in J's columns: X_J -= L_K[R] L_K[C]'.
            K = head[J]
            head[J] = -1
            while K != -1:
                nextK = link[K]
                rK = self.rows_ptr[K]
                nrK = <int>(self.rows_ptr[K + 1] - rK)
                wK = <int>(self.start[K + 1] - self.start[K])
                p0 = position[K]
                p1 = p0
                while p1 < nrK and self.rows[rK + p1] < l:
                    p1 += 1
                nC = <int>(p1 - p0)
                nR = <int>(nrK - p0)
                XK = &out.X[self.x_ptr[K]]
                L = &XK[p0]
                if ldl:  # L_K[C] D_K, then L_K[R] (L_K[C] D_K)'
                    for t in range(wK):
                        scale = out.D[self.start[K] + t]
                        for jj in range(nC):
                            W[jj + t * nC] = XK[p0 + jj + t * nrK] * scale
                    L = &W[0]
                dgemm(b"N", b"T", &nR, &nC, &wK, &one, &XK[p0], &nrK, L,
                      &nrK if not ldl else &nC, &zero, &U[0], &nR)
                for jj in range(nC):
                    col = self.rows[rK + p0 + jj] - f
                    for ii in range(jj, nR):
                        r = self.rows[rK + p0 + ii]
                        if stamp[r] != J:
                            return -1
                        X[local[r] + col * nr] -= U[ii + jj * nR]
                position[K] = p1
                if p1 < nrK:
                    t = self.owner[self.rows[rK + p1]]
                    link[K] = head[t]
                    head[t] = K
                K = nextK
            below = nr - w
            if ldl:
                if not _ldl_panel(X, w, nr, &out.D[f], &P[0]):
                    return 0
                for ii in range(w):
                    pivot = out.D[f + ii]
                    out.positive += pivot > 0.0
                    if pivot < out.smallest:
                        out.smallest = pivot
            else:
                if not _cholesky_panel(X, w, nr):
                    return 0
                for ii in range(w):
                    pivot = X[ii + ii * nr] * X[ii + ii * nr]
                    if not pivot > 0.0:  # NaN: dpotrf does not refuse it
                        return 0
                    if pivot < out.smallest:
                        out.smallest = pivot
                out.positive += w
            if below > 0:
                position[J] = w
                t = self.owner[self.rows[r0 + w]]
                link[J] = head[t]
                head[t] = J
        return 1


# Columns per block of a panel's L D L': within a block plain loops, the
# rest of the panel updated by one matrix product per block.
cdef enum:
    PANEL_BLOCK = 32
# Columns from which a panel's triangular solves go through BLAS.
cdef enum:
    BLAS_SOLVE_FROM = 8


# Columns per dpotrf call of a panel's Cholesky: OpenBLAS's dpotrf crashed on
# a 20,000-column matrix here (8000 and, on one thread, 12,000 went through).
cdef enum:
    CHOLESKY_BLOCK = 256


cdef bint _cholesky_panel(double* X, int w, int nr) noexcept nogil:
    """L L' of a panel's diagonal block, and its rows below solved through.

    Blocked right-looking: dpotrf on CHOLESKY_BLOCK columns, dtrsm for the
    rows below them, dgemm for the rest of the panel. False when the block
    is not positive definite.
    """
    cdef Py_ssize_t b0 = 0, b1
    cdef int nb, rows, cols, info
    cdef double one = 1.0, minus = -1.0
    while b0 < w:
        b1 = min(b0 + CHOLESKY_BLOCK, w)
        nb = <int>(b1 - b0)
        dpotrf(b"L", &nb, &X[b0 + b0 * nr], &nr, &info)
        if info != 0:
            return False
        rows = <int>(nr - b1)
        if rows > 0:
            dtrsm(b"R", b"L", b"T", b"N", &rows, &nb, &one, &X[b0 + b0 * nr], &nr,
                  &X[b1 + b0 * nr], &nr)
        cols = <int>(w - b1)
        if cols > 0:
            # X[b1:, b1:w] -= L[b1:, b0:b1] L[b1:w, b0:b1]'
            dgemm(b"N", b"T", &rows, &cols, &nb, &minus, &X[b1 + b0 * nr], &nr,
                  &X[b1 + b0 * nr], &nr, &one, &X[b1 + b1 * nr], &nr)
        b0 = b1
    return True


cdef bint _ldl_panel(double* X, int w, int nr, double* D, double* W) noexcept nogil:
    """L D L' of a panel's diagonal block, and its rows below divided through.

    Diagonal pivots (quasi-definite: none needed), blocked: the columns of a
    block by loops, then the panel's later columns at once by ``dgemm`` with
    ``W`` (nr x PANEL_BLOCK) holding the block's L D. False at a zero pivot.
    """
    cdef Py_ssize_t j, c, i, b0, b1
    cdef int nb, rows, cols
    cdef double d, t, one = 1.0, minus = -1.0
    b0 = 0
    while b0 < w:
        b1 = min(b0 + PANEL_BLOCK, w)
        for j in range(b0, b1):
            d = X[j + j * nr]
            if d == 0.0 or d != d:
                return False
            D[j] = d
            X[j + j * nr] = 1.0
            for i in range(j + 1, nr):
                X[i + j * nr] /= d
            for c in range(j + 1, b1):
                t = X[c + j * nr] * d
                if t != 0.0:
                    for i in range(c, nr):
                        X[i + c * nr] -= X[i + j * nr] * t
        if b1 < w:
            # X[b1:, b1:w] -= L[b1:, b0:b1] D L[b1:w, b0:b1]'
            nb = <int>(b1 - b0)
            rows = <int>(nr - b1)
            cols = <int>(w - b1)
            for j in range(b0, b1):
                for i in range(b1, w):
                    W[(i - b1) + (j - b0) * cols] = X[i + j * nr] * D[j]
            dgemm(b"N", b"T", &rows, &cols, &nb, &minus, &X[b1 + b0 * nr], &nr, W, &cols,
                  &one, &X[b1 + b1 * nr], &nr)
        b0 = b1
    return True


cdef class CholeskyFactor:
    """L L' (or L D L') from :meth:`SupernodalCholesky.factor` (a dense panel per supernode)."""

    cdef Py_ssize_t n, ns, below
    cdef Py_ssize_t[::1] start, rows_ptr, rows, x_ptr
    cdef double[::1] X, D
    cdef bint ldl
    #: Number of positive pivots, and the smallest (L_jj^2; with ldl, D's).
    cdef public Py_ssize_t positive
    cdef public double smallest

    def solve(self, b):
        """(L L')^-1 b (with ldl, (L D L')^-1 b)."""
        x = _right_hand_side(b, self.n)
        cdef double[::1] xv = x
        cdef double[::1] tmp = np.empty(max(self.below, 1), dtype=np.double)
        if self.n:
            with nogil:
                self._solve(&xv[0], &tmp[0])
        return x

    cdef inline double* _panel(self, Py_ssize_t J, Py_ssize_t* f, int* w, Py_ssize_t* r0,
                               int* nr) noexcept nogil:
        """Supernode J's panel (column-major, nr rows): first column f, w columns, rows r0 on."""
        f[0] = self.start[J]
        w[0] = <int>(self.start[J + 1] - f[0])
        r0[0] = self.rows_ptr[J]
        nr[0] = <int>(self.rows_ptr[J + 1] - r0[0])
        return &self.X[self.x_ptr[J]]

    cdef void _solve(self, double* x, double* tmp) noexcept nogil:
        # Panels of BLAS_SOLVE_FROM columns or more by BLAS-2 (dtrsv, dgemv);
        # narrower ones, most of them, by plain loops: a BLAS call costs more
        # than a column's work.
        cdef Py_ssize_t J, f, r0, i, c
        cdef int w, nr, below, inc = 1
        cdef double v, one = 1.0, zero = 0.0, minus = -1.0
        cdef double* X
        cdef char* diag = b"U" if self.ldl else b"N"
        for J in range(self.ns):
            X = self._panel(J, &f, &w, &r0, &nr)
            below = nr - w
            if w >= BLAS_SOLVE_FROM:
                dtrsv(b"L", b"N", diag, &w, X, &nr, &x[f], &inc)
                if below > 0:
                    dgemv(b"N", &below, &w, &one, &X[w], &nr, &x[f], &inc, &zero, tmp, &inc)
                    for i in range(below):
                        x[self.rows[r0 + w + i]] -= tmp[i]
                continue
            for c in range(w):
                v = x[f + c] if self.ldl else x[f + c] / X[c + c * nr]
                x[f + c] = v
                if v != 0.0:
                    for i in range(c + 1, nr):
                        x[self.rows[r0 + i]] -= X[i + c * nr] * v
        if self.ldl:
            for i in range(self.n):
                x[i] /= self.D[i]
        for J in range(self.ns - 1, -1, -1):
            X = self._panel(J, &f, &w, &r0, &nr)
            below = nr - w
            if w >= BLAS_SOLVE_FROM:
                if below > 0:
                    for i in range(below):
                        tmp[i] = x[self.rows[r0 + w + i]]
                    dgemv(b"T", &below, &w, &minus, &X[w], &nr, tmp, &inc, &one, &x[f], &inc)
                dtrsv(b"L", b"T", diag, &w, X, &nr, &x[f], &inc)
                continue
            for c in range(w - 1, -1, -1):
                v = x[f + c]
                for i in range(c + 1, nr):
                    v -= X[i + c * nr] * x[self.rows[r0 + i]]
                x[f + c] = v if self.ldl else v / X[c + c * nr]
