# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True
"""Compiled form of the lean Newton loop of ``_newton.py`` (diagonal P, dense A).

At muscle sizes (m ~ 30 rows, n ~ 500 variables) one Newton step is about
40k flops, a few microseconds, while the same step written with numpy costs
some 40 calls of 2-5 microseconds each. This kernel runs the steps of
``_newton.numpy_steps`` without returning to Python, with the same tests,
plus the line search and the proximal steps of ``_active_set`` where the
numpy loop would stop; ``tests/test_lean.py`` checks that both give the same
answers. The Cholesky factorisation and the products are scipy's LAPACK and BLAS (no
new library): measured at 508 x 30, BLAS's matrix-vector products take a
third of the time of plain compiled loops and its symmetric rank-k update
half (its matrix product less still, up to 48 rows), on a quiet machine and
with both cores busy alike.

The kernel works on the row-scaled A, column-major (m, n), so that a column
a_j is contiguous, or, where at most ``SPARSE_DENSITY`` of A is nonzero (the
muscle matrices: 7-30 %), on its compressed columns (``Columns``). The Schur
complement S = A_F diag(1/p_F) A_F' is kept in the lower triangle of a
C-ordered (m, m) array, which is the upper triangle of the same memory in
LAPACK's column-major view; it is factored by LAPACK, or from 48 rows with A
compressed by a sparse Cholesky in a fill-reducing order (``Factor``,
``_newton._sparse_factor``).
"""

from libc.float cimport DBL_EPSILON, DBL_MIN
from libc.math cimport INFINITY, fabs, sqrt
from libc.stdint cimport uint32_t, uint64_t
from libc.stdlib cimport qsort
from libc.string cimport memcpy
from scipy.linalg.cython_blas cimport dgemm, dgemv, dsyrk, dtrsv
from scipy.linalg.cython_lapack cimport dpotf2, dpotrf

from time import perf_counter

import numpy as np

# Why the loop stopped without converging (the last item it returns).
STOPS = ("converged or max_steps", "nearly linear", "line search without increase",
         "rounding on one piece", "infeasible", "not an ascent direction", "time limit")
# Must match _kkt.RANK_TOL (the other constants are passed in by _newton).
cdef double RANK_TOL = 1e-14
# All bits of a double but its sign.
cdef uint64_t MAGNITUDE = 0x7FFFFFFFFFFFFFFF
# Columns per symmetric rank-k update of S (measured: 10% faster Schur
# updates at 508 x 30 than 32 columns).
cdef enum:
    CHUNK = 128
# Rows up to which S's updates are full matrix products, not rank-k updates
# of its triangle: OpenBLAS's dsyrk is slow at these sizes (measured, one
# core, 128 columns: 12.3 against 7.9 us at m = 30, 16.6 against 14.3 at
# m = 45; at m = 71 dsyrk wins, 32.7 against 34.8, and at m = 100 by 1.6x).
cdef enum:
    GEMM_MAX_ROWS = 48
# Entries per BLAS matrix-vector product. OpenBLAS splits a product of more
# than 2304 x 4 = 9216 entries (its default threshold) over threads, which
# wait for a busy core: measured at 5,000 x 100 with both cores busy, 80 ms
# per solve threaded against 10 ms in blocks of this size (17 ms with
# OPENBLAS_NUM_THREADS=1 unblocked); on a quiet machine blocks cost nothing.
cdef enum:
    SERIAL_ENTRIES = 8192
# Below this order LAPACK's unblocked Cholesky is faster than the blocked one
# (measured: 3.0 against 4.3 us at m = 31, 44 against 68 us at m = 100; at
# m = 128 the blocked one wins).
cdef enum:
    UNBLOCKED_MAX = 112
# Refinement steps of :func:`_refined_on_piece` (rate cond(S) eps a step).
cdef enum:
    PIECE_REFINEMENTS = 3

# A's density (nonzeros over m n) up to which the loop works on its
# compressed columns instead of BLAS on the dense array: MyoSuite's full body
# at capacity (71 x 416, 7.5 % nonzero) spent 45 % of its time in dense
# products and rank updates.
SPARSE_DENSITY = 0.3


cdef struct Columns:
    # The row-scaled A: column-major dense (``dense`` not NULL), or its
    # compressed columns (rows ascending within a column).
    int m
    int n
    const double* dense
    const int* start
    const int* index
    const double* value


cdef inline double _smaller(double a, double b) noexcept nogil:
    return a if a < b else b


cdef inline double _larger(double a, double b) noexcept nogil:
    """max(a, b) for numbers (libm's fmax, NaN-aware, is a call: 7x slower, measured)."""
    return a if a > b else b


cdef double _max_abs(const double* v, Py_ssize_t n) noexcept nogil:
    """max_j |v_j|, with four partial maxima (one chain is latency-bound)."""
    cdef Py_ssize_t j = 0
    cdef double t0 = 0.0, t1 = 0.0, t2 = 0.0, t3 = 0.0
    while j + 3 < n:
        t0 = _larger(t0, fabs(v[j]))
        t1 = _larger(t1, fabs(v[j + 1]))
        t2 = _larger(t2, fabs(v[j + 2]))
        t3 = _larger(t3, fabs(v[j + 3]))
        j += 4
    while j < n:
        t0 = _larger(t0, fabs(v[j]))
        j += 1
    return _larger(_larger(t0, t1), _larger(t2, t3))


def offdiagonal_nonzero(const double[:, ::1] P) -> bool:
    """Whether a square C-ordered array has a nonzero or NaN entry off its diagonal.

    The O(n^2) test that tells a diagonal P given as a dense array. In the
    flat array the off-diagonal entries are n - 1 runs of n, between
    consecutive diagonal entries; the bits of each run are OR-ed together
    (sign bit aside: -0.0 is zero), branch-free with four partial results,
    stopping after the first run with such an entry. A single OR chain
    (the earlier scan) ran at about an entry per cycle, below the speed of
    memory: 80 against 60 us at 508 x 508, 48 against 29 at 416 x 416
    (measured, one core).
    """
    cdef Py_ssize_t n = P.shape[0], i
    cdef uint64_t acc = 0
    cdef const uint64_t* flat
    if P.shape[1] != n:
        # The runs would read past the buffer (callers check the shape first).
        raise ValueError(f"P must be square, got shape {tuple(P.shape)[:2]}")
    if n < 2:
        return False
    flat = <const uint64_t*> &P[0, 0]
    with nogil:
        for i in range(n - 1):
            acc |= _bits_of_run(flat + i * (n + 1) + 1, n)
            if acc:
                break
    return acc != 0


cdef uint64_t _bits_of_run(const uint64_t* v, Py_ssize_t k) noexcept nogil:
    """The OR of the bits of k entries, sign bits cleared."""
    cdef uint64_t a0 = 0, a1 = 0, a2 = 0, a3 = 0
    cdef Py_ssize_t j = 0
    while j + 3 < k:
        a0 |= v[j]
        a1 |= v[j + 1]
        a2 |= v[j + 2]
        a3 |= v[j + 3]
        j += 4
    while j < k:
        a0 |= v[j]
        j += 1
    return (a0 | a1 | a2 | a3) & MAGNITUDE


def extremes(const double[::1] v):
    """(min, max) of v in one pass; both NaN when v has a NaN or an infinite entry."""
    cdef Py_ssize_t n = v.shape[0], j
    cdef double low, high, total = 0.0
    if n == 0:
        return 0.0, 0.0
    low = high = v[0]
    with nogil:
        for j in range(n):
            low = v[j] if v[j] < low else low
            high = v[j] if v[j] > high else high
            total += v[j] * 0.0
    if total != 0.0:
        return float("nan"), float("nan")
    return low, high


cdef double _update_schur(const Columns* A, const double[::1] inv_p, unsigned char[::1] to,
                          unsigned char[::1] since, double[:, ::1] S,
                          double[::1] buf) noexcept nogil:
    """S += sum of +-inv_p_j a_j a_j' over the j whose free state differs.

    ``to`` is the new free set and ``since`` the one S was built for; with
    ``since`` all False, this builds S for ``to`` from S = 0. Returns the
    mass of the downdates, the sum of inv_p_j |a_j|^2 over the removed j:
    the scale of the cancellation they cause in S.

    Dense columns sqrt(inv_p_j) a_j are gathered, added ones and removed ones
    apart, ``CHUNK`` at a time into ``buf`` (2 CHUNK m) for BLAS's symmetric
    rank-k update: measured at m = 30, twice as fast as a loop of rank-one
    updates, and the same speed as a rebuild by matrix product. Compressed
    columns update the lower triangle entry by entry (nnz_j^2 / 2 each).
    """
    cdef Py_ssize_t m = A.m, n = A.n, i, j, k, l
    cdef int k_add = 0, k_drop = 0
    cdef double mass = 0.0, root, sign, a
    cdef double* add = &buf[0]
    cdef double* drop = &buf[CHUNK * m]
    cdef const double* column
    if A.dense == NULL:
        for j in range(n):
            if to[j] == since[j]:
                continue
            root = sqrt(inv_p[j])
            sign = 1.0 if to[j] else -1.0
            for k in range(A.start[j], A.start[j + 1]):
                a = root * A.value[k]
                if not to[j]:
                    mass += a * a
                for l in range(A.start[j], k + 1):
                    S[A.index[k], A.index[l]] += sign * (a * (root * A.value[l]))
        return mass
    for j in range(n):
        if to[j] == since[j]:
            continue
        root = sqrt(inv_p[j])
        column = A.dense + j * m
        if to[j]:
            for i in range(m):
                add[k_add * m + i] = root * column[i]
            k_add += 1
            if k_add == CHUNK:
                _symmetric_update(S, add, k_add, 1.0)
                k_add = 0
        else:
            for i in range(m):
                drop[k_drop * m + i] = root * column[i]
                mass += drop[k_drop * m + i] * drop[k_drop * m + i]
            k_drop += 1
            if k_drop == CHUNK:
                _symmetric_update(S, drop, k_drop, -1.0)
                k_drop = 0
    _symmetric_update(S, add, k_add, 1.0)
    _symmetric_update(S, drop, k_drop, -1.0)
    return mass


cdef void _symmetric_update(double[:, ::1] S, double* G, int k, double sign) noexcept nogil:
    """S += sign G'G for the k gathered columns in G (C-ordered k x m).

    G is LAPACK's column-major m x k, and S's C-ordered lower triangle its
    column-major upper one, the triangle the Cholesky reads. Up to
    ``GEMM_MAX_ROWS`` rows the full product is cheaper than the triangle.
    """
    cdef int m = <int>S.shape[0]
    cdef double one = 1.0
    if k == 0:
        return
    if m <= GEMM_MAX_ROWS:
        dgemm(b"N", b"T", &m, &m, &k, &sign, G, &m, G, &m, &one, &S[0, 0], &m)
    else:
        dsyrk(b"U", b"N", &m, &k, &sign, G, &m, &one, &S[0, 0], &m)


cdef int _block_columns(int m) noexcept nogil:
    """Columns per matrix-vector product: at most ``SERIAL_ENTRIES`` entries."""
    cdef int width = SERIAL_ENTRIES // m
    return width if width > 0 else 1


cdef void _times(const Columns* A, const double[::1] x, double beta,
                 double[::1] out) noexcept nogil:
    """out = A x + beta out: BLAS on dense columns (3x a plain loop at muscle
    sizes, measured), a scatter of the compressed ones.

    Dense columns in blocks small enough that OpenBLAS runs them on the
    calling thread (see ``SERIAL_ENTRIES``).
    """
    cdef int m = A.m, n = A.n, one = 1, j = 0, width
    cdef int block = _block_columns(m)
    cdef double alpha = 1.0, scale = beta, xj
    cdef Py_ssize_t i, k
    if n == 0 or A.dense == NULL:
        for i in range(m):
            out[i] = beta * out[i]
    if A.dense == NULL:
        for j in range(n):
            xj = x[j]
            if xj != 0.0:
                for k in range(A.start[j], A.start[j + 1]):
                    out[A.index[k]] += A.value[k] * xj
        return
    while j < n:
        width = block if n - j > block else n - j
        dgemv(b"N", &m, &width, &alpha, <double*>A.dense + <Py_ssize_t>j * m, &m,
              <double*>&x[j], &one, &scale, &out[0], &one)
        scale = 1.0
        j += width


cdef void _times_transpose(const Columns* A, const double[::1] y, double[::1] out) noexcept nogil:
    """out += A'y: BLAS in blocks of columns as :func:`_times`, or column by column."""
    cdef int m = A.m, n = A.n, one = 1, j = 0, width
    cdef int block = _block_columns(m)
    cdef double alpha = 1.0, total
    cdef Py_ssize_t k
    if A.dense == NULL:
        for j in range(n):
            total = 0.0
            for k in range(A.start[j], A.start[j + 1]):
                total += A.value[k] * y[A.index[k]]
            out[j] += total
        return
    while j < n:
        width = block if n - j > block else n - j
        dgemv(b"T", &m, &width, &alpha, <double*>A.dense + <Py_ssize_t>j * m, &m,
              <double*>&y[0], &one, &alpha, &out[j], &one)
        j += width


cdef double _abs_column_dot(const Columns* A, Py_ssize_t j, const double[::1] v) noexcept nogil:
    """sum_i |A_ij| |v_i|."""
    cdef Py_ssize_t i
    cdef double total = 0.0
    cdef const double* column
    if A.dense == NULL:
        for i in range(A.start[j], A.start[j + 1]):
            total += fabs(A.value[i]) * fabs(v[A.index[i]])
        return total
    column = A.dense + j * A.m
    for i in range(A.m):
        total += fabs(column[i]) * fabs(v[i])
    return total


cdef struct Factor:
    # The Cholesky factor of S (or of S + mu I): dense, in ``dense`` (an
    # m x m array whose C-ordered lower triangle is LAPACK's upper one), or,
    # when ``dense`` is NULL, sparse in the order ``perm`` of
    # :func:`cholesky_pattern`, whose other arrays these are: the permuted
    # S's upper triangle by columns (column k: rows ``Ci[Cp[k]:Cp[k + 1]]``,
    # k last, read at the offsets ``Coff`` of the C-ordered S's lower
    # triangle), L by columns (column j: rows ``Li[Lp[j]:Lp[j + 1]]``, its
    # diagonal first) and L's rows left of the diagonal (row k: columns
    # ``Rs[Rp[k]:Rp[k + 1]]``, in the order in which each is complete
    # before it is used). ``Lx``, ``x`` and ``slot`` are work space.
    int m
    double* dense
    const int* perm
    const int* Cp
    const int* Ci
    const int* Coff
    const int* Lp
    const int* Li
    const int* Rp
    const int* Rs
    double* Lx
    double* x
    int* slot


cdef int _cholesky(double* L, int m) noexcept nogil:
    """LAPACK's Cholesky of the m x m L in place; nonzero when L is not positive definite.

    The C-ordered lower triangle is LAPACK's (column-major) upper one.
    """
    cdef int info = 0
    if m < UNBLOCKED_MAX:
        dpotf2(b"U", &m, L, &m, &info)
    else:
        dpotrf(b"U", &m, L, &m, &info)
    return info


cdef int _sparse_cholesky(const Factor* F, double[:, ::1] S, double mu,
                          double* low) noexcept nogil:
    """Up-looking Cholesky of P (S + mu I) P' into F (CSparse's cs_chol); 1 if not definite.

    S is read in its lower triangle at the entries of the analysed pattern
    (that of every column free, which holds each free set's), whose rows
    of L were found once (:func:`cholesky_pattern`). ``low``: the smallest
    pivot L_kk.
    """
    cdef int m = F.m, k, p, q, i
    cdef double d, lki
    cdef const double* values = &S[0, 0]
    low[0] = INFINITY
    for k in range(m):
        F.slot[k] = F.Lp[k] + 1
        F.x[k] = 0.0
    for k in range(m):
        for p in range(F.Cp[k], F.Cp[k + 1]):
            F.x[F.Ci[p]] = values[F.Coff[p]]
        d = F.x[k] + mu
        F.x[k] = 0.0
        for q in range(F.Rp[k], F.Rp[k + 1]):
            i = F.Rs[q]
            lki = F.x[i] / F.Lx[F.Lp[i]]
            F.x[i] = 0.0
            for p in range(F.Lp[i] + 1, F.slot[i]):
                F.x[F.Li[p]] -= F.Lx[p] * lki
            d -= lki * lki
            F.Lx[F.slot[i]] = lki
            F.slot[i] += 1
        if not d > 0.0:
            return 1
        F.Lx[F.Lp[k]] = sqrt(d)
        low[0] = _smaller(low[0], F.Lx[F.Lp[k]])
    return 0


cdef int _factor_into(double[:, ::1] S, const Factor* F, double mu, double* low) noexcept nogil:
    """Cholesky of S + mu I into F, dense or sparse; nonzero if not definite.

    ``low``: the smallest pivot L_kk.
    """
    cdef int m = <int>S.shape[0], i
    cdef double* L = F.dense
    if L == NULL:
        return _sparse_cholesky(F, S, mu, low)
    memcpy(L, &S[0, 0], m * m * sizeof(double))
    if mu != 0.0:
        for i in range(m):
            L[i * m + i] += mu
    if _cholesky(L, m) != 0:
        return 1
    low[0] = L[0]
    for i in range(m):
        low[0] = _smaller(low[0], L[i * m + i])
    return 0


cdef int _factor(double[:, ::1] S, const Factor* F, int n_free) noexcept nogil:
    """Cholesky of S into F; 1 when S is numerically singular (A_F lost rank).

    With fewer free variables (``n_free``) than rows S is singular whatever
    its computed pivots, which the rounding of downdates (up to eps times
    their mass, 1e6 times S) can lift above the rank test (measured: a
    9 x 6 problem whose y then went to 1e12); ``_kkt.factor_reduced``.
    """
    cdef int m = <int>S.shape[0], i
    cdef double top = _top(S), low
    if n_free < m or not top > 0.0:
        return 1
    for i in range(m):
        # A pivot is at most its diagonal entry: a row of A_F at zero (a
        # joint whose muscles all sit on bounds) fails the test below
        # without the factorisation. At capacity (71 x 416) this left 216 of
        # 747 Cholesky factorisations undone, the same steps and answers.
        if not S[i, i] > RANK_TOL * top:
            return 1
    if _factor_into(S, F, 0.0, &low) != 0:
        return 1
    if low * low <= RANK_TOL * top:
        return 1
    return 0


cdef double _top(double[:, ::1] S) noexcept nogil:
    cdef Py_ssize_t i
    cdef double top = 0.0
    for i in range(S.shape[0]):
        if S[i, i] > top:
            top = S[i, i]
    return top


cdef double _scale_of(double[:, ::1] S) noexcept nogil:
    """The largest diagonal entry of S, or 1 when there is none (``_active_set._top``)."""
    cdef double top = _top(S)
    return top if top > 0.0 else 1.0


cdef double _factor_shifted(double[:, ::1] S, const Factor* F, double mu) noexcept nogil:
    """Cholesky of S + mu I into F, mu raised until rounding in S cannot defeat it.

    ``_kkt.factor_shifted``; returns the shift used.
    """
    cdef double top = _top(S), low
    if not top > 0.0:
        top = 2.2250738585072014e-308
    if mu < RANK_TOL * top:
        mu = RANK_TOL * top
    while _factor_into(S, F, mu, &low) != 0:
        mu *= 10.0
    return mu


cdef void _solve(const Factor* F, double[::1] g, double[::1] step) noexcept nogil:
    """step = S^-1 g through the factor."""
    # Two triangular solves of one vector (BLAS-2): LAPACK's dpotrs goes
    # through dtrsm, whose packing copies cost a third of it at m = 71.
    cdef int m = F.m, one = 1, j, p
    cdef double v
    if F.dense != NULL:
        memcpy(&step[0], &g[0], m * sizeof(double))
        dtrsv(b"U", b"T", b"N", &m, F.dense, &m, &step[0], &one)
        dtrsv(b"U", b"N", b"N", &m, F.dense, &m, &step[0], &one)
        return
    for j in range(m):
        F.x[j] = g[F.perm[j]]
    for j in range(m):
        v = F.x[j] / F.Lx[F.Lp[j]]
        F.x[j] = v
        for p in range(F.Lp[j] + 1, F.Lp[j + 1]):
            F.x[F.Li[p]] -= F.Lx[p] * v
    for j in range(m - 1, -1, -1):
        v = F.x[j]
        for p in range(F.Lp[j] + 1, F.Lp[j + 1]):
            v -= F.Lx[p] * F.x[F.Li[p]]
        F.x[j] = v / F.Lx[F.Lp[j]]
    for j in range(m):
        step[F.perm[j]] = F.x[j]


def schur_pattern(const int[::1] start, const int[::1] index, int m):
    """The pattern of A A' from A's compressed columns: (indptr, indices), both
    triangles, no diagonal, in :func:`_ordering.approximate_minimum_degree`'s form."""
    cdef Py_ssize_t n = start.shape[0] - 1, j, p, q, i, k, count = 0
    linked_arr = np.zeros((m, m), dtype=np.uint8)
    indptr_arr = np.zeros(m + 1, dtype=np.intp)
    cdef unsigned char[:, ::1] linked = linked_arr
    cdef Py_ssize_t[::1] indptr = indptr_arr
    with nogil:
        for j in range(n):
            for p in range(start[j], start[j + 1]):
                for q in range(start[j], start[j + 1]):
                    linked[index[p], index[q]] = 1
        for i in range(m):
            linked[i, i] = 0
            for k in range(m):
                count += linked[i, k]
            indptr[i + 1] = count
    indices_arr = np.empty(count, dtype=np.intp)
    cdef Py_ssize_t[::1] indices = indices_arr
    with nogil:
        count = 0
        for i in range(m):
            for k in range(m):
                if linked[i, k]:
                    indices[count] = k
                    count += 1
    return indptr_arr, indices_arr


def cholesky_pattern(const Py_ssize_t[::1] indptr, const Py_ssize_t[::1] indices, order):
    """The analysis of :class:`Factor` for a pattern and an elimination order.

    ``indptr``, ``indices``: a symmetric pattern as :func:`schur_pattern`
    gives; ``order[k]``: the row eliminated k-th. Returns ``(perm, Cp, Ci,
    Coff, Lp, Li, Rp, Rs)`` (int arrays; see ``Factor``); L has ``Lp[m]``
    entries.
    """
    cdef Py_ssize_t m = indptr.shape[0] - 1, k, p, i, nxt, node, count = 0, length, top
    cdef int a, b
    perm_arr = np.ascontiguousarray(order, dtype=np.intc)
    position_arr = np.empty(m, dtype=np.intc)
    Cp_arr = np.zeros(m + 1, dtype=np.intc)
    Ci_arr = np.empty(indptr[m] // 2 + m + 1, dtype=np.intc)
    Coff_arr = np.empty(indptr[m] // 2 + m + 1, dtype=np.intc)
    parent_arr = np.full(m, -1, dtype=np.intc)
    ancestor_arr = np.full(m, -1, dtype=np.intc)
    counts_arr = np.ones(m, dtype=np.intc)
    mark_arr = np.full(m, -1, dtype=np.intc)
    stack_arr = np.empty(m + 1, dtype=np.intc)
    Lp_arr = np.zeros(m + 1, dtype=np.intc)
    Rp_arr = np.zeros(m + 1, dtype=np.intc)
    cdef int[::1] perm = perm_arr, position = position_arr, Cp = Cp_arr, Ci = Ci_arr
    cdef int[::1] Coff = Coff_arr, parent = parent_arr, ancestor = ancestor_arr
    cdef int[::1] counts = counts_arr, mark = mark_arr, stack = stack_arr
    cdef int[::1] Lp = Lp_arr, Rp = Rp_arr
    with nogil:
        for k in range(m):
            position[perm[k]] = <int>k
        # Column k of the permuted pattern's upper triangle, k itself last
        # (rows within a column in any order: only the tree walks read them).
        for k in range(m):
            node = perm[k]
            for p in range(indptr[node], indptr[node + 1]):
                i = position[indices[p]]
                if i < k:
                    Ci[count] = <int>i
                    count += 1
            Ci[count] = <int>k
            count += 1
            Cp[k + 1] = <int>count
        # The elimination tree (CSparse's cs_etree, with path compression).
        for k in range(m):
            for p in range(Cp[k], Cp[k + 1] - 1):
                i = Ci[p]
                while i != -1 and i < k:
                    nxt = ancestor[i]
                    ancestor[i] = <int>k
                    if nxt == -1:
                        parent[i] = <int>k
                    i = nxt
        # Row k of L: the tree's paths from column k's entries (counted here).
        for k in range(m):
            mark[k] = <int>k
            for p in range(Cp[k], Cp[k + 1] - 1):
                i = Ci[p]
                while mark[i] != k:
                    mark[i] = <int>k
                    counts[i] += 1
                    i = parent[i]
        for k in range(m):
            Lp[k + 1] = Lp[k] + counts[k]
    Rs_arr = np.empty(max(Lp_arr[m] - m, 1), dtype=np.intc)
    Li_arr = np.empty(max(Lp_arr[m], 1), dtype=np.intc)
    cdef int[::1] Rs = Rs_arr, Li = Li_arr
    with nogil:
        # The rows of L in topological order (CSparse's ereach) and, from
        # them, L's row indices column by column (rows ascending).
        for k in range(m):
            mark[k] = -1
            counts[k] = Lp[k] + 1
            Li[Lp[k]] = <int>k
        for k in range(m):
            a = perm[k]
            for p in range(Cp[k], Cp[k + 1]):
                b = perm[Ci[p]]
                Coff[p] = a * <int>m + b if a >= b else b * <int>m + a
            mark[k] = <int>k
            top = m
            for p in range(Cp[k], Cp[k + 1] - 1):
                i = Ci[p]
                length = 0
                while mark[i] != k:
                    stack[length] = <int>i
                    length += 1
                    mark[i] = <int>k
                    i = parent[i]
                while length > 0:
                    length -= 1
                    top -= 1
                    stack[top] = stack[length]
            Rp[k + 1] = Rp[k] + <int>(m - top)
            for p in range(top, m):
                i = stack[p]
                Rs[Rp[k] + p - top] = <int>i
                Li[counts[i]] = <int>k
                counts[i] += 1
    return perm_arr, Cp_arr, Ci_arr, Coff_arr, Lp_arr, Li_arr, Rp_arr, Rs_arr


def prepare(const double[:, ::1] A, const double[::1] b_in):
    """Rows of A and b scaled to unit max-norm, and the data the loop needs.

    The same scaling as ``_active_set.DualProblem`` (1 / max_j |A_ij|, rows
    of zeros left alone), so that the globalised iteration can continue from
    the loop's y. Returns ``(As, start, index, value, rows)``: the scaled A,
    column-major (the Schur updates gather its columns), or, when at most
    ``SPARSE_DENSITY`` of its entries are nonzero, an (m, 0) array and its
    compressed columns ``start``, ``index`` and ``value`` (else those are
    empty); and the (4, m) rows of the scales, sum_j |As_ij|, the scaled b
    and its |b|.
    """
    cdef Py_ssize_t m = A.shape[0], n = A.shape[1], i, j, k, e, nz, nnz = 0
    vec = np.zeros((4, m))
    counts_arr = np.zeros(n + 1, dtype=np.intc)
    cdef double[:, ::1] v = vec
    cdef int[::1] counts = counts_arr
    cdef double* scale = &v[0, 0]
    cdef double* total = &v[1, 0]
    cdef double* column
    cdef const uint64_t* row
    cdef const uint32_t* half
    cdef int* count = &counts[1]
    cdef double top, a
    with nogil:
        # Row by row (A is C-ordered): the scales and each column's nonzeros.
        # An entry is nonzero where its bits are, sign aside (-0.0 is zero,
        # NaN is not, as for != 0.0): integer tests, which the compiler
        # vectorises, where the float comparison took a parity test and a
        # conditional move an entry, half of this function (measured).
        for i in range(m):
            top = _max_abs(&A[i, 0], n)
            scale[i] = 1.0 / top if top > 0.0 else 1.0
            v[2, i] = b_in[i] * scale[i]
            v[3, i] = fabs(v[2, i])
            half = <const uint32_t*> &A[i, 0]
            for j in range(n):
                count[j] += (half[2 * j] | (half[2 * j + 1] & 0x7FFFFFFF)) != 0
        for j in range(n):
            nnz += counts[j + 1]
            counts[j + 1] += counts[j]
    if nnz > SPARSE_DENSITY * m * n:
        As_arr = np.empty((m, n), order="F")
        start_arr = index_arr = np.zeros(0, dtype=np.intc)
        value_arr = np.zeros(0)
    else:
        As_arr = np.empty((m, 0), order="F")
        start_arr = counts_arr.copy()
        index_arr = np.empty(max(nnz, 1), dtype=np.intc)
        value_arr = np.empty(max(nnz, 1))
    cdef double[::1, :] As = As_arr
    cdef int[::1] index = index_arr
    cdef double[::1] value = value_arr
    cdef int[::1] row_nonzeros = np.empty(n + 1, dtype=np.intc)
    with nogil:
        if As.shape[1] == n:
            for j in range(n):
                column = &As[0, j]
                for i in range(m):
                    a = A[i, j] * scale[i]
                    column[i] = a
                    total[i] += fabs(a)
        else:
            # Row by row again, each entry to its column's next slot (rows
            # ascending within a column); ``counts`` ends as the next start.
            # A row's nonzeros are first listed without a branch (a branch
            # an entry, mispredicted at each nonzero, took a third more).
            for i in range(m):
                nz = 0
                row = <const uint64_t*> &A[i, 0]
                for j in range(n):
                    row_nonzeros[nz] = <int>j
                    nz += (row[j] & MAGNITUDE) != 0
                for e in range(nz):
                    j = row_nonzeros[e]
                    a = A[i, j] * scale[i]
                    k = counts[j]
                    counts[j] += 1
                    index[k] = <int>i
                    value[k] = a
                    total[i] += fabs(a)
    return As_arr, start_arr, index_arr, value_arr, vec


cdef Columns _columns(const double[::1, :] As, const int[::1] start, const int[::1] index,
                      const double[::1] value, int m, int n) noexcept nogil:
    """The matrix :func:`prepare` made, dense or compressed."""
    cdef Columns A
    A.m = m
    A.n = n
    A.dense = NULL
    A.start = NULL
    A.index = NULL
    A.value = NULL
    if start.shape[0] == n + 1:
        A.start = &start[0]
        A.index = &index[0]
        A.value = &value[0]
    elif m > 0 and n > 0:
        A.dense = &As[0, 0]
    return A


cdef double _evaluate(const Columns* A, const double[::1] q,
                      const double[::1] p, const double[::1] inv_p, const double[::1] lb,
                      const double[::1] ub, const double[::1] b, const double[::1] y,
                      const double[::1] step, double t, double[::1] y_new, double[::1] c,
                      double[::1] u, double[::1] x, double[::1] g, double* xmax) noexcept nogil:
    """x(y + t step) and g = A x - b there; returns the dual value d(y + t step)."""
    cdef Py_ssize_t m = A.m, n = A.n, i
    for i in range(m):
        y_new[i] = y[i] + t * step[i]
    memcpy(&c[0], &q[0], n * sizeof(double))
    _times_transpose(A, y_new, c)
    return _point(A, p, inv_p, lb, ub, b, y_new, c, u, x, g, xmax)


cdef double _evaluate_on_line(const Columns* A, const double[::1] c0,
                              const double[::1] w, const double[::1] p,
                              const double[::1] inv_p, const double[::1] lb,
                              const double[::1] ub, const double[::1] b, const double[::1] y,
                              const double[::1] step, double t, double[::1] y_new,
                              double[::1] c, double[::1] u, double[::1] x, double[::1] g,
                              double* xmax) noexcept nogil:
    """:func:`_evaluate` with c = c0 + t w: the line search's point without a product with A'.

    w is the unit trial's c less c0 (``_line_from_trial``), so c is the
    convex combination (1 - t) c0 + t c1 of two points' c: its rounding does
    not grow from step to step. g comes from A itself, as in _evaluate.
    """
    cdef Py_ssize_t m = A.m, n = A.n, i, j
    for i in range(m):
        y_new[i] = y[i] + t * step[i]
    for j in range(n):
        c[j] = c0[j] + t * w[j]
    return _point(A, p, inv_p, lb, ub, b, y_new, c, u, x, g, xmax)


cdef double _point(const Columns* A, const double[::1] p, const double[::1] inv_p,
                   const double[::1] lb, const double[::1] ub, const double[::1] b,
                   const double[::1] y_new, const double[::1] c, double[::1] u, double[::1] x,
                   double[::1] g, double* xmax) noexcept nogil:
    """x = clip(-c / p), g = A x - b and the dual value at y_new, whose c = q + A'y_new."""
    cdef Py_ssize_t m = A.m, n = A.n, i, j
    cdef double value = 0.0
    xmax[0] = 0.0
    for j in range(n):
        u[j] = -c[j] * inv_p[j]
        x[j] = u[j]
        if x[j] < lb[j]:
            x[j] = lb[j]
        if x[j] > ub[j]:
            x[j] = ub[j]
        if fabs(x[j]) > xmax[0]:
            xmax[0] = fabs(x[j])
        value += (0.5 * p[j] * x[j] + c[j]) * x[j]
    memcpy(&g[0], &b[0], m * sizeof(double))
    _times(A, x, -1.0, g)
    for i in range(m):
        value -= y_new[i] * b[i]
    return value


cdef double _value_on_line(const double[::1] c0, const double[::1] w, const double[::1] p,
                          const double[::1] inv_p, const double[::1] lb, const double[::1] ub,
                          const double[::1] b, const double[::1] y, const double[::1] step,
                          double t, double db, double[::1] y_new, double* slope) noexcept nogil:
    """d(y + t step) and its slope step'(A x - b) in O(n + m), from c0 = q + A'y, w = A' step.

    Along the line c = c0 + t w, so x(t) is a clip of -c / p and
    step'A x = w'x: no product with A. The same value as :func:`_evaluate`
    up to rounding; that one gives the accepted point.
    """
    cdef Py_ssize_t m = y.shape[0], n = c0.shape[0], i, j
    cdef double value = 0.0, s = 0.0, cj, xj
    for i in range(m):
        y_new[i] = y[i] + t * step[i]
        value -= y_new[i] * b[i]
    for j in range(n):
        cj = c0[j] + t * w[j]
        xj = -cj * inv_p[j]
        if xj < lb[j]:
            xj = lb[j]
        if xj > ub[j]:
            xj = ub[j]
        value += (0.5 * p[j] * xj + cj) * xj
        s += w[j] * xj
    slope[0] = s - db
    return value


cdef double _line_from_trial(const double[::1] c0, const double[::1] c1,
                             const double[::1] step, const double[::1] b,
                             double[::1] w) noexcept nogil:
    """w = c1 - c0 = A' step, from c at the start and at the unit trial; returns step'b.

    For the O(n) trial points of :func:`_value_on_line` and the accepted
    point (:func:`_evaluate_on_line`): the unit trial has already paid for
    A'(y + step), so a line search costs one product with A (for g at its
    point) instead of three (measured: 71 x 416 at capacity, five of a
    line-searched step's products).
    """
    cdef Py_ssize_t j
    for j in range(w.shape[0]):
        w[j] = c1[j] - c0[j]
    return _dot(step, b)


cdef bint _illinois(const double[::1] c0, const double[::1] w, const double[::1] p,
                    const double[::1] inv_p, const double[::1] lb, const double[::1] ub,
                    const double[::1] b, const double[::1] y, const double[::1] step,
                    double db, double[::1] y_new, const double[::1] anchor, double mu,
                    double ta, double sa, double tb, double sb, double s0, double obj0,
                    double best_t, double best_v, int max_evals, double* t_out) noexcept nogil:
    """Illinois on the slope inside [ta, tb] (sa > 0 > sb), as ``_active_set._bracketed``.

    Whether a point above obj0 (the value at t = 0) was found, its t in
    ``t_out``: the root to 1e-3 of s0, or else the best point tried
    (``best_t``, ``best_v`` to start: the bracket's lower end).
    """
    cdef int e, side = 0
    cdef double t, v, sc
    for e in range(max_evals):
        t = tb - sb * (tb - ta) / (sb - sa)
        if not ta < t < tb:
            t = 0.5 * (ta + tb)
        v = _value_on_line(c0, w, p, inv_p, lb, ub, b, y, step, t, db, y_new,
                           &sc) - _penalty(y_new, anchor, mu)
        sc -= _penalty_slope(step, y_new, anchor, mu)
        if v > best_v:
            best_t, best_v = t, v
        if fabs(sc) <= 1e-3 * s0:
            if v >= obj0:
                t_out[0] = t
                return True
            break
        if sc > 0.0:
            ta, sa = t, sc
            if side == 1:
                sb *= 0.5
            side = 1
        else:
            tb, sb = t, sc
            if side == -1:
                sa *= 0.5
            side = -1
        if tb - ta <= 1e-15 * tb:
            break
    if best_t > 0.0 and best_v > obj0:
        t_out[0] = best_t
        return True
    return False


cdef struct Event:
    double t
    double change


cdef int _by_time(const void* a, const void* b) noexcept nogil:
    cdef double ta = (<const Event*>a).t, tb = (<const Event*>b).t
    return (ta > tb) - (ta < tb)


cdef double _slope_at(const double[::1] c0, const double[::1] w, const double[::1] inv_p,
                      const double[::1] lb, const double[::1] ub, double t) noexcept nogil:
    """w'x(t), x(t) = clip(-(c0 + t w) / p)."""
    cdef Py_ssize_t j
    cdef double s = 0.0, xj
    for j in range(c0.shape[0]):
        xj = -(c0[j] + t * w[j]) * inv_p[j]
        if xj < lb[j]:
            xj = lb[j]
        if xj > ub[j]:
            xj = ub[j]
        s += w[j] * xj
    return s


cdef inline void _free_interval(const double[::1] c0, const double[::1] w,
                                const double[::1] p, const double[::1] lb,
                                const double[::1] ub, Py_ssize_t j, double* start,
                                double* end) noexcept nogil:
    """The t between which x_j(t) = clip(-(c0_j + t w_j) / p_j) is free (w_j not 0)."""
    # One division a variable, not two (a third of the search's time).
    cdef double inv_w = -1.0 / w[j]
    cdef double a = (c0[j] + lb[j] * p[j]) * inv_w, z = (c0[j] + ub[j] * p[j]) * inv_w
    start[0] = _smaller(a, z)
    end[0] = _larger(a, z)


cdef double _maximiser_on_line(const double[::1] c0, const double[::1] w, const double[::1] p,
                               const double[::1] inv_p, const double[::1] lb,
                               const double[::1] ub, double db, double mu, double r, double dd,
                               double lo, double hi, Event* events) noexcept nogil:
    """``_active_set.maximiser_on_line`` inside a bracket: the t where the slope vanishes, or -1.

    The slope is positive at ``lo`` and not at ``hi``; only the breakpoints
    between are sorted (a few, against 2n over the whole line). ``events``
    holds 2n. -1 when rounding contradicts the bracket.
    """
    cdef Py_ssize_t n = c0.shape[0], j, e, count = 0
    cdef double start, end, kink, left, right, value, nxt, t
    # The rate on the first piece, from the variables free just past lo.
    cdef double rate = -mu * dd
    for j in range(n):
        # A pinned variable is never free; its two events (qsort keeps no
        # order among ties) would add and take away a kink that can drown
        # the rate beneath (p = 1e-10, w = 1e6: 1e22; a review).
        # Below DBL_MIN (subnormal) 1 / w overflows, and such a variable
        # moves by nothing along the line: no events, as for w = 0.
        if fabs(w[j]) < DBL_MIN or lb[j] == ub[j]:
            continue
        _free_interval(c0, w, p, lb, ub, j, &start, &end)
        kink = w[j] * w[j] * inv_p[j]
        if start <= lo < end:
            rate -= kink
        # Infinite bounds give NaN or infinite times: no event.
        if lo < start < hi:
            events[count].t = start
            events[count].change = -kink
            count += 1
        if lo < end < hi:
            events[count].t = end
            events[count].change = kink
            count += 1
    qsort(events, count, sizeof(Event), _by_time)
    left = lo
    right = hi
    value = _slope_at(c0, w, inv_p, lb, ub, lo) - db - mu * (r + lo * dd)
    for e in range(count):
        nxt = value + rate * (events[e].t - left)
        if nxt <= 0.0:
            right = events[e].t
            break
        value = nxt
        rate += events[e].change
        left = events[e].t
    if left > lo:
        # Past the first piece, its slope and rate afresh: the sums above
        # carry the rounding of every earlier piece.
        rate = _rate_at(c0, w, p, inv_p, lb, ub, 0.5 * (left + right), mu, dd)
        value = _slope_at(c0, w, inv_p, lb, ub, left) - db - mu * (r + left * dd)
    if not rate < 0.0:
        return -1.0
    t = left - value / rate
    return _smaller(_larger(t, left), right)


cdef double _rate_at(const double[::1] c0, const double[::1] w, const double[::1] p,
                     const double[::1] inv_p, const double[::1] lb, const double[::1] ub,
                     double t, double mu, double dd) noexcept nogil:
    """The slope's derivative at t: minus w_j^2 / p_j over the variables free there, minus mu s's."""
    cdef Py_ssize_t j
    cdef double rate = -mu * dd, start, end
    for j in range(c0.shape[0]):
        if fabs(w[j]) < DBL_MIN:
            continue
        _free_interval(c0, w, p, lb, ub, j, &start, &end)
        if start < t < end:
            rate -= w[j] * w[j] * inv_p[j]
    return rate


cdef double _exact_t(const double[::1] c0, const double[::1] w, const double[::1] p,
                     const double[::1] inv_p, const double[::1] lb, const double[::1] ub,
                     const double[::1] b, const double[::1] y, const double[::1] step,
                     double db, double[::1] y_new, const double[::1] anchor, double mu,
                     double obj0, double lo, double hi, Event* events) noexcept nogil:
    """The maximiser along the step in [lo, hi] if its value is at least obj0 (that at t = 0), else -1."""
    cdef Py_ssize_t i
    cdef double r = 0.0, t, v, sc
    if mu > 0.0:
        for i in range(y.shape[0]):
            r += step[i] * (y[i] - anchor[i])
    t = _maximiser_on_line(c0, w, p, inv_p, lb, ub, db, mu, r, _dot(step, step), lo, hi, events)
    if not t > 0.0:
        return -1.0
    v = _value_on_line(c0, w, p, inv_p, lb, ub, b, y, step, t, db, y_new,
                       &sc) - _penalty(y_new, anchor, mu)
    return t if v >= obj0 else -1.0


cdef double _penalty_slope(const double[::1] step, const double[::1] y_new,
                           const double[::1] anchor, double mu) noexcept nogil:
    """mu step'(y_new - anchor): the proximal term's share of the slope."""
    cdef Py_ssize_t i
    cdef double s = 0.0
    if mu == 0.0:
        return 0.0
    for i in range(step.shape[0]):
        s += step[i] * (y_new[i] - anchor[i])
    return mu * s


cdef bint _converged(const Columns* A, const double[::1] x, const double[::1] g,
                     double xmax, double tol, const double[::1] row_sum,
                     const double[::1] abs_b, const double[::1] floor, double[::1] abs_ax,
                     double* residual) noexcept nogil:
    """|g_i| <= tol (|A_i| |x| + |b_i|) + floor_i on every row (cheap bound first)."""
    cdef Py_ssize_t m = A.m, i, j, k
    cdef double bound, xj
    cdef const double* column
    for i in range(m):
        if not fabs(g[i]) <= tol * (row_sum[i] * xmax + abs_b[i]) + floor[i]:
            return False
    residual[0] = 0.0
    for i in range(m):
        abs_ax[i] = 0.0
    for j in range(A.n):
        xj = fabs(x[j])
        if A.dense == NULL:
            for k in range(A.start[j], A.start[j + 1]):
                abs_ax[A.index[k]] += fabs(A.value[k]) * xj
        else:
            column = A.dense + j * m
            for i in range(m):
                abs_ax[i] += fabs(column[i]) * xj
    for i in range(m):
        bound = tol * (abs_ax[i] + abs_b[i]) + floor[i]
        if not fabs(g[i]) <= bound:
            return False
        if fabs(g[i]) / bound > residual[0]:
            residual[0] = fabs(g[i]) / bound
    return True


cdef double _certificate_margin(const Columns* A, const double[::1] lb,
                               const double[::1] ub, const double[::1] b,
                               const double[::1] w, double[::1] v) noexcept nogil:
    """``_active_set.DualProblem.certificate_margin``: > 0 proves infeasibility."""
    cdef Py_ssize_t m = A.m, n = A.n, i, j
    cdef double vj, term, gap = 0.0, scale = 0.0
    cdef double w_sum = 0.0
    for i in range(m):
        w_sum += fabs(w[i])
    for j in range(n):
        v[j] = 0.0
    _times_transpose(A, w, v)
    for j in range(n):
        vj = v[j]
        if vj == 0.0:
            continue
        # Entries of A'w at rounding level are zeros (w in a left null space).
        # Rows have max-norm 1 (or 0), so sum_i |A_ij| |w_i| <= |w|_1: most
        # entries pass without that sum.
        if fabs(vj) <= 1e-13 * w_sum and fabs(vj) <= 1e-13 * _abs_column_dot(A, j, w):
            continue
        term = vj * (lb[j] if vj > 0.0 else ub[j])
        if not fabs(term) < INFINITY:
            return -INFINITY
        gap += term
        scale += fabs(term)
    for i in range(m):
        gap -= w[i] * b[i]
        scale += fabs(w[i]) * fabs(b[i])
    return gap / scale if scale > 0.0 else 0.0


cdef bint _refined_on_piece(const Columns* A, const double[::1] q, const double[::1] p,
                            const double[::1] inv_p, const double[::1] lb, const double[::1] ub,
                            const double[::1] b, const unsigned char[::1] free,
                            const Factor* L, double[::1] y, double[::1] c, double[::1] x,
                            double[::1] g, double[::1] r, double[::1] w, double[::1] rhs,
                            double[::1] dy, double tol, const double[::1] row_sum,
                            const double[::1] abs_b, const double[::1] floor,
                            double[::1] abs_ax, double* residual) noexcept nogil:
    """Iterative refinement of the KKT system of one piece, x_F apart from y; True if solved.

    A unit Newton step that keeps its free set lands on the piece's
    maximiser, up to rounding: x_F = -(q_F + A_F'y) / p_F loses the digits
    that q + A'y cancels (|y| 3e3 against |x| <= 1 at capacity), and its row
    residual then stays above the tolerance. Here x_F is an unknown of its
    own, as in the augmented system: with r = P_F x_F + q_F + A_F'y and
    g = A x - b, S dy = g - A_F P_F^-1 r and dx_F = -P_F^-1 (r + A_F'dy),
    with S's factor L of this free set (``_polish`` in numpy, whose
    handoff cost 0.6 ms of a 2 ms solve). Solved: the rows meet the
    tolerance (:func:`_converged`), the free x_F stay in the box to rounding
    (then clipped), the free rows are stationary and the fixed multipliers
    keep their signs, to ``_active_set._polish``'s tolerances. On return y,
    c = q + A'y, x, g and ``abs_ax`` describe the refined point.
    """
    cdef Py_ssize_t m = A.m, n = A.n, i, j
    cdef int it
    cdef double xmax, grad, slack, scale, worst, unit
    for it in range(PIECE_REFINEMENTS):
        for j in range(n):
            r[j] = (p[j] * x[j] + c[j]) * inv_p[j] if free[j] else 0.0
        memcpy(&rhs[0], &g[0], m * sizeof(double))
        _times(A, r, -1.0, rhs)
        _solve(L, rhs, dy)
        for j in range(n):
            w[j] = 0.0
        _times_transpose(A, dy, w)
        for i in range(m):
            y[i] -= dy[i]
        xmax = 0.0
        for j in range(n):
            if free[j]:
                x[j] -= r[j] - inv_p[j] * w[j]
                slack = 1e-12 * (1.0 + fabs(x[j]))
                if x[j] < lb[j] - slack or x[j] > ub[j] + slack:
                    return False
                x[j] = _larger(lb[j], _smaller(x[j], ub[j]))
            xmax = _larger(xmax, fabs(x[j]))
        memcpy(&c[0], &q[0], n * sizeof(double))
        _times_transpose(A, y, c)
        memcpy(&g[0], &b[0], m * sizeof(double))
        _times(A, x, -1.0, g)
        if not _converged(A, x, g, xmax, tol, row_sum, abs_b, floor, abs_ax, residual):
            continue
        # ``_active_set._polish``'s tests: against the terms' size where it
        # is below 1, not 1 (which passed every piece of a problem whose
        # objective is 1e-9: a review's, a fixed multiplier of the wrong
        # sign, x 0.3 from the minimiser, reported optimal).
        scale = 0.0
        for j in range(n):
            scale = _larger(scale, _larger(fabs(p[j] * x[j]), _larger(fabs(q[j]), fabs(c[j] - q[j]))))
        unit = _smaller(1.0, scale)
        worst = 0.0
        for j in range(n):
            grad = p[j] * x[j] + c[j]
            if free[j]:
                worst = _larger(worst, fabs(grad))
            elif lb[j] != ub[j]:
                # Fixed at lb needs grad >= 0, at ub grad <= 0.
                if (x[j] == lb[j] and grad < 0.0) or (x[j] == ub[j] and grad > 0.0):
                    if fabs(grad) > 1e-9 * (fabs(c[j]) + unit):
                        return False
        return worst <= 1e-9 * scale
    return False


cdef double _dot(const double[::1] a, const double[::1] b) noexcept nogil:
    cdef Py_ssize_t i
    cdef double s = 0.0
    for i in range(a.shape[0]):
        s += a[i] * b[i]
    return s


cdef double _slope(const double[::1] step, const double[::1] g, const double[::1] y,
                   const double[::1] anchor, double mu) noexcept nogil:
    """d'(g - mu (y - anchor)): the slope of d - mu/2 |y - anchor|^2 along d."""
    cdef Py_ssize_t i
    cdef double s = 0.0
    for i in range(g.shape[0]):
        s += step[i] * (g[i] - mu * (y[i] - anchor[i]))
    return s


cdef double _penalty(const double[::1] y, const double[::1] anchor, double mu) noexcept nogil:
    """mu/2 |y - anchor|^2."""
    cdef Py_ssize_t i
    cdef double s = 0.0
    if mu == 0.0:
        return 0.0
    for i in range(y.shape[0]):
        s += (y[i] - anchor[i]) * (y[i] - anchor[i])
    return 0.5 * mu * s


def newton_loop(
    const double[::1, :] As,
    const int[::1] col_start,
    const int[::1] col_index,
    const double[::1] col_value,
    tuple pattern,
    const double[:, ::1] rows,
    double eps_abs,
    const double[::1] q,
    const double[::1] p,
    const double[::1] lb,
    const double[::1] ub,
    double tol,
    const unsigned char[::1] lower_in,
    const unsigned char[::1] upper_in,
    int max_steps,
    double armijo,
    double linear,
    double extension,
    int max_brackets,
    int max_evals,
    int rebuild_every,
    double drift_ratio,
    double prox_start,
    double prox_solved,
    double prox_retry,
    double certificate_margin,
    double deadline,
    bint exact=True,
):
    """Globalised Newton steps on the dual; see ``_newton`` and ``_active_set``.

    The first step goes from the KKT point of the seeded partition
    (``lower_in``, ``upper_in``; variables with lb = ub are fixed whatever
    the seed) at y = 0. As in ``_active_set.solve_dual``: a unit step without
    sufficient increase goes through the line search (with ``exact``, the
    maximiser on [0, 1] from the slope's breakpoints; else, or when rounding
    refuses it, geometric bracketing, then Illinois); on a singular S the iteration maximises d - mu/2 |y - anchor|^2
    (``prox_start`` times the largest diagonal entry of S at first) and moves
    the anchor, dividing mu by 10, whenever |ascent| <= ``prox_solved`` |g|.
    A nearly linear piece gets a longer step (geometric extension, then the
    maximiser inside the last interval, or Illinois), as in the globalised
    iteration. A proximal step whose line
    search finds no increase, though it predicted one above d's rounding, is
    retried from the same point with mu ``prox_retry`` times larger
    (anchored there), up to ``prox_start`` times S's largest diagonal entry.
    A nearly linear piece whose step proves infeasibility, a line search
    without increase, a Newton step on one piece that leaves a residual
    (rounding) or ``max_steps`` stop the loop.

    ``As``, ``col_start``, ``col_index``, ``col_value`` and ``rows`` are
    what :func:`prepare` returns; ``pattern`` what
    :func:`cholesky_pattern` returns for the pattern of A A' (S is then
    factored sparse), or () (dense); ``eps_abs`` is the absolute tolerance
    of the caller's rows. Past ``deadline`` (a ``time.perf_counter`` value;
    infinite: none), checked after each step's convergence test, the loop
    stops. A must have rows (m > 0: LAPACK's
    leading dimensions are m); ``_newton.compiled`` sees to it.

    Returns ``(converged, steps, y, x, lower, upper, g, abs_Ax, ATy, residual,
    searched, singular, mu, anchor, stop, extended, retries)``, ``lower`` and ``upper`` the
    partition of x as uint8 masks; when not converged only ``steps``,
    ``y``, ``mu`` and ``anchor`` are meaningful (the last accepted point, and
    the proximal term there: mu = 0 when none, else the smallest mu of the
    proximal episode, not a retry's larger one). ``searched``,
    ``singular``, ``extended``: whether a line search ran, whether S was
    singular at some step, whether a step was extended past its unit length;
    ``retries``: how many proximal steps were retried. ``steps`` counts the
    loop's passes up to the last accepted step, retries included.
    """
    cdef int m = <int>rows.shape[1], n = <int>q.shape[0]
    cdef Columns columns = _columns(As, col_start, col_index, col_value, m, n)
    cdef const Columns* A = &columns
    cdef int j, i, k, e, updates = 0, changed, first = 1, steps = 0, n_free = 0
    cdef double xmax, s0, s1, value = 0.0, new_value, change, residual = 0.0
    cdef double obj = 0.0, new_obj, mu = 0.0, big_g, big_a, big_y, last_g = 0.0, last_y = 0.0
    cdef double mass = 0.0
    cdef bint rebuild
    cdef int stop = 0
    cdef double t, ta, tb, sa, sb, sc, v, te
    cdef double eps = DBL_EPSILON
    cdef bint ok, converged = False, searched = False, singular = False, unit, prox = False
    cdef bint extended = False, bracketed
    cdef double va
    cdef bint late = False
    # Whether the loop converged by :func:`_refined_on_piece`: the partition
    # is then the piece's (x_F is no longer clip(-c / p)).
    cdef bint on_piece = False
    # Whether L is the factor of S itself (not of S + mu I).
    cdef bint plain = False
    # The smallest proximal weight of the current proximal episode, which a
    # handoff passes on: a retry's larger weight (below) is the kernel's
    # safeguard, in force until solved subproblems bring it down again.
    # Handed on, it made the globalised iteration crawl: two wide-curvature
    # problems 1e-9 inside capacity went from optimal to stalled and max_iter.
    cdef double mu_low = 0.0
    cdef int retries = 0
    # One allocation for every work vector: at muscle sizes each numpy
    # allocation and memoryview costs as much as a step's arithmetic.
    work_arr = np.empty(5 * n + (8 + 2 * CHUNK) * m + 2 * m * m + 6 * n)
    flags_arr = np.empty(3 * n, dtype=np.uint8)
    cdef double[::1] work = work_arr
    cdef unsigned char[::1] flags = flags_arr
    cdef double[::1] x = work[0:n], u = work[n:2 * n], c = work[2 * n:3 * n]
    cdef double[::1] scratch = work[3 * n:4 * n], inv_p = work[4 * n:5 * n]
    cdef Py_ssize_t o = 5 * n
    cdef double[::1] y = work[o:o + m], y_new = work[o + m:o + 2 * m]
    cdef double[::1] g = work[o + 2 * m:o + 3 * m], asc = work[o + 3 * m:o + 4 * m]
    cdef double[::1] step = work[o + 4 * m:o + 5 * m], anchor = work[o + 5 * m:o + 6 * m]
    cdef double[::1] abs_ax = work[o + 6 * m:o + 7 * m], floor = work[o + 7 * m:o + 8 * m]
    cdef double[::1] buf = work[o + 8 * m:o + (8 + 2 * CHUNK) * m]
    o += (8 + 2 * CHUNK) * m
    cdef const double[::1] row_sum = rows[1], b = rows[2], abs_b = rows[3]
    cdef double[:, ::1] S = <double[:m, :m]> &work[o]
    cdef double[:, ::1] L_dense = <double[:m, :m]> &work[o + m * m]
    # The factor of S: sparse where :func:`cholesky_pattern` was given.
    cdef int[::1] perm, Cp, Ci, Coff, Lp, Li, Rp, Rs, slot
    cdef double[::1] Lx
    cdef Factor factor
    factor.m = m
    factor.dense = &L_dense[0, 0]
    if pattern:
        perm, Cp, Ci, Coff, Lp, Li, Rp, Rs = pattern
        Lx = np.zeros(Lp[m] + m)
        slot = np.empty(m, dtype=np.intc)
        factor.dense = NULL
        factor.perm = &perm[0]
        factor.Cp = &Cp[0]
        factor.Ci = &Ci[0]
        factor.Coff = &Coff[0]
        factor.Lp = &Lp[0]
        factor.Li = &Li[0]
        factor.Rp = &Rp[0]
        factor.Rs = &Rs[0]
        factor.Lx = &Lx[0]
        factor.x = &Lx[Lp[m]]
        factor.slot = &slot[0]
    cdef const Factor* L = &factor
    # Where a step starts, c = q + A'y, and A' step: the line search's trial
    # points cost O(n) each, not two products with A.
    cdef double[::1] c0 = work[o + 2 * m * m:o + 2 * m * m + n]
    cdef double[::1] w = work[o + 2 * m * m + n:o + 2 * m * m + 2 * n]
    # The breakpoints of the exact line search (two doubles an event).
    cdef Event* events = <Event*> &work[o + 2 * m * m + 2 * n]
    cdef double db, obj0
    cdef unsigned char[::1] free = flags[0:n], new_free = flags[n:2 * n], none = flags[2 * n:3 * n]
    with nogil:
        for i in range(m):
            y[i] = 0.0
            anchor[i] = 0.0
            # The absolute tolerance in scaled rows; tiny keeps the bound positive.
            floor[i] = eps_abs * rows[0, i] + 2.2250738585072014e-308
            for j in range(m):
                S[i, j] = 0.0
        memcpy(&c[0], &q[0], n * sizeof(double))
        for j in range(n):
            inv_p[j] = 1.0 / p[j]
            none[j] = 0
            if lb[j] == ub[j] or lower_in[j]:
                x[j] = lb[j]
                free[j] = 0
            elif upper_in[j]:
                x[j] = ub[j]
                free[j] = 0
            else:
                x[j] = -q[j] * inv_p[j]
                free[j] = 1
                n_free += 1
        _update_schur(A, inv_p, free, none, S, buf)
        memcpy(&g[0], &b[0], m * sizeof(double))
        _times(A, x, -1.0, g)
        for i in range(m):
            asc[i] = g[i]
        k = 1
        # The first step: the seeded partition's KKT point (regularised when
        # its S is singular, like _active_set's first step).
        plain = _factor(S, L, n_free) == 0
        if not plain:
            singular = True
            _factor_shifted(S, L, prox_start * _scale_of(S))
        _solve(L, g, step)
        while k <= max_steps:
            # asc: ascent where the step starts; s0 = d'asc there.
            s0 = _dot(step, asc)
            unit = True
            memcpy(&c0[0], &c[0], n * sizeof(double))
            new_value = _evaluate(A, q, p, inv_p, lb, ub, b, y, step, 1.0, y_new, c, u, x,
                                  g, &xmax)
            if _converged(A, x, g, xmax, tol, row_sum, abs_b, floor, abs_ax, &residual):
                converged = True
                break
            if deadline < INFINITY:
                # After the convergence test, which the step already paid for.
                # The next step costs m^2 to m^3: seconds at m = 2000 (a review).
                with gil:
                    late = perf_counter() > deadline
                if late:
                    stop = 6
                    break
            new_obj = new_value - _penalty(y_new, anchor, mu)
            s1 = _slope(step, g, y_new, anchor, mu)
            if first or (s1 >= 0.0 and s1 <= linear * s0):
                ok = True
            elif s1 >= 0.0:
                # Nearly linear: a certificate is the globalised iteration's
                # business; otherwise a longer step, as _active_set._line_search
                # takes (full-body problems at capacity handed off here, and
                # each step in numpy cost 1 ms against 80 us here).
                ok = False
                if prox or not (_certificate_margin(A, lb, ub, b, step, scratch)
                                > certificate_margin):
                    unit = False
                    db = _line_from_trial(c0, c, step, b, w)
                    obj0 = _value_on_line(c0, w, p, inv_p, lb, ub, b, y, step, 0.0, db,
                                          y_new, &sc) - _penalty(y_new, anchor, mu)
                    va = _value_on_line(c0, w, p, inv_p, lb, ub, b, y, step, 1.0, db,
                                        y_new, &sc) - _penalty(y_new, anchor, mu)
                    ta, sa, t = 1.0, s1, 1.0
                    bracketed = False
                    for e in range(max_brackets):
                        t = ta * extension
                        v = _value_on_line(c0, w, p, inv_p, lb, ub, b, y, step, t, db, y_new,
                                           &sc) - _penalty(y_new, anchor, mu)
                        sc -= _penalty_slope(step, y_new, anchor, mu)
                        if sc <= linear * s0:
                            bracketed = True
                            if sc >= 0.0:
                                ok = extended = True
                            else:
                                searched = True
                                # The maximiser in [ta, t] from its breakpoints;
                                # failing that (rounding), Illinois.
                                te = -1.0
                                if exact:
                                    te = _exact_t(c0, w, p, inv_p, lb, ub, b, y, step, db,
                                                  y_new, anchor, mu, obj0, ta, t, events)
                                ok = te > 0.0
                                if ok:
                                    t = te
                                else:
                                    ok = _illinois(c0, w, p, inv_p, lb, ub, b, y, step, db,
                                                   y_new, anchor, mu, ta, sa, t, sc, s0, obj0,
                                                   ta, va, max_evals, &t)
                            break
                        ta, sa, va = t, sc, v
                    if not bracketed:
                        ok = extended = True
                        t = ta
            else:
                change = new_obj - obj
                if fabs(change) <= 1e3 * eps * fabs(obj):
                    change = 0.5 * (s0 + s1)
                ok = change >= armijo * s0
                if not ok:
                    # The maximiser on [0, 1] from its breakpoints, as
                    # _active_set._line_search finds it; failing that
                    # (rounding), geometric bracketing, then Illinois.
                    searched = True
                    unit = False
                    db = _line_from_trial(c0, c, step, b, w)
                    # Trial values compare with the start's value computed
                    # the same way, not with obj: no rounding-level ties.
                    obj0 = _value_on_line(c0, w, p, inv_p, lb, ub, b, y, step, 0.0, db,
                                          y_new, &sc) - _penalty(y_new, anchor, mu)
                    tb, sb = 1.0, s1
                    ta, sa = 0.0, s0
                    t = -1.0
                    if exact:
                        t = _exact_t(c0, w, p, inv_p, lb, ub, b, y, step, db, y_new, anchor,
                                     mu, obj0, 0.0, 1.0, events)
                    ok = t > 0.0
                    if not ok:
                        t = 1.0
                    for e in range(0 if ok else max_brackets):
                        t = tb / extension
                        v = _value_on_line(c0, w, p, inv_p, lb, ub, b, y, step, t, db, y_new,
                                           &sc) - _penalty(y_new, anchor, mu)
                        sc -= _penalty_slope(step, y_new, anchor, mu)
                        if sc >= 0.0:
                            ta, sa = t, sc
                            if sc <= linear * s0:
                                ok = True
                            break
                        tb, sb = t, sc
                    if not ok:
                        ok = _illinois(c0, w, p, inv_p, lb, ub, b, y, step, db, y_new, anchor,
                                       mu, ta, sa, tb, sb, s0, obj0, ta,
                                       obj0 if ta == 0.0 else v, max_evals, &t)
            if ok and not unit:
                # The accepted point of a line search in full: g and the value
                # with a product with A, c on the line (two products with A'
                # fewer a step) or, for an extended step, from A' itself.
                if t <= 1.0:
                    new_obj = _evaluate_on_line(A, c0, w, p, inv_p, lb, ub, b, y, step, t,
                                                y_new, c, u, x, g, &xmax)
                else:  # an extended step: c0 + t w would scale w's rounding by t
                    new_obj = _evaluate(A, q, p, inv_p, lb, ub, b, y, step, t, y_new, c, u, x,
                                        g, &xmax)
                new_obj -= _penalty(y_new, anchor, mu)
                if _converged(A, x, g, xmax, tol, row_sum, abs_b, floor, abs_ax, &residual):
                    converged = True
                    break
            if (not ok and prox and s1 < 0.0 and s0 > 1e3 * eps * fabs(obj)
                    and mu < prox_start * _scale_of(S)):
                # A proximal step whose increase drowns in the rounding of d:
                # with mu tiny the step runs far along the null space of S,
                # where variables about to leave their bounds bend d within a
                # rounding-sized stretch. A stronger proximal term anchored
                # here gives a shorter step that the slopes can judge
                # (Levenberg-Marquardt's rule); y has not moved.
                for i in range(m):
                    asc[i] += mu * (y[i] - anchor[i])
                obj += _penalty(y, anchor, mu)
                memcpy(&anchor[0], &y[0], m * sizeof(double))
                mu = _smaller(prox_retry * mu, prox_start * _scale_of(S))
                memcpy(&c[0], &c0[0], n * sizeof(double))
                _factor_shifted(S, L, mu)
                plain = False
                _solve(L, asc, step)
                if not _dot(step, asc) > 0.0:
                    stop = 5
                    break
                retries += 1
                k += 1
                continue
            if not ok:
                # steps is that of the last accepted step (retries count).
                stop = 1 if s1 >= 0.0 else 2
                break
            first = 0
            changed = 0
            n_free = 0
            for j in range(n):
                # Bitwise, not short-circuit: no branch to mispredict per variable.
                new_free[j] = (u[j] >= lb[j]) & (u[j] <= ub[j]) & (lb[j] != ub[j])
                n_free += new_free[j]
                changed += new_free[j] != free[j]
            memcpy(&y[0], &y_new[0], m * sizeof(double))
            obj = new_obj
            steps = k
            if changed == 0 and unit and not prox:
                # Newton's full step is exact on one quadratic piece: what is
                # left is rounding, which a refinement with x_F apart from y
                # removes (through S's own factor, not a shifted one: the
                # first step's on a singular S); else it is the globalised
                # iteration's business.
                if plain and _refined_on_piece(A, q, p, inv_p, lb, ub, b, free, L, y_new, c,
                                               x, g, scratch, w, asc, step, tol, row_sum,
                                               abs_b, floor, abs_ax, &residual):
                    converged = on_piece = True
                    break
                stop = 3
                break
            # The residual measure of _active_set: |g_i| over the cheap row
            # tolerance (xmax is that of the accepted point).
            big_g = 0.0
            big_y = 0.0
            for i in range(m):
                big_g = _larger(big_g, fabs(g[i]) / (tol * (row_sum[i] * xmax + abs_b[i]) + floor[i]))
                big_y = _larger(big_y, fabs(y[i]))
            if k > 1 and big_g >= 0.5 * last_g and big_y > 2.0 * last_y and (
                _certificate_margin(A, lb, ub, b, y, scratch) > certificate_margin
                or _certificate_margin(A, lb, ub, b, g, scratch) > certificate_margin
            ):
                # y grows while the residual does not contract, and y or g
                # proves infeasibility: the globalised iteration returns it.
                stop = 4
                break
            last_g, last_y = big_g, big_y
            if prox:
                big_g = 0.0
                big_a = 0.0
                for i in range(m):
                    big_g = _larger(big_g, fabs(g[i]))
                    big_a = _larger(big_a, fabs(g[i] - mu * (y[i] - anchor[i])))
                if big_a <= prox_solved * big_g:
                    # Subproblem solved: move the anchor (the penalty is then
                    # 0 and the objective d itself), trust the model more.
                    obj += _penalty(y, anchor, mu)
                    mu *= 0.1
                    mu_low = _smaller(mu_low, mu)
                    memcpy(&anchor[0], &y[0], m * sizeof(double))
            if changed > 0:
                # Updates of S by the changed columns, or a rebuild from its
                # free columns when fewer. Downdates cancel: their rounding, eps times
                # their mass, must stay far below S itself (curvatures 1e16
                # apart, as in the proximal subproblems of LP-like problems,
                # made an updated S garbage), and a rebuild every
                # ``rebuild_every`` updates bounds the rest of the drift.
                rebuild = not (changed <= n_free and updates < rebuild_every)
                if not rebuild:
                    mass += _update_schur(A, inv_p, new_free, free, S, buf)
                    updates += 1
                    rebuild = mass > drift_ratio * _top(S)
                if rebuild:
                    for i in range(m):
                        for j in range(m):
                            S[i, j] = 0.0
                    _update_schur(A, inv_p, new_free, none, S, buf)
                    updates = 0
                    mass = 0.0
                memcpy(&free[0], &new_free[0], n * sizeof(unsigned char))
            plain = _factor(S, L, n_free) == 0
            if plain:
                if prox:
                    # A nonsingular piece: plain Newton again, on d itself.
                    obj += _penalty(y, anchor, mu)
                    prox = False
                    mu = 0.0
            else:
                singular = True
                if not prox:
                    prox = True
                    mu = prox_start * _scale_of(S)
                    mu_low = mu
                    memcpy(&anchor[0], &y[0], m * sizeof(double))
                _factor_shifted(S, L, mu)
            for i in range(m):
                asc[i] = g[i] - mu * (y[i] - anchor[i])
            _solve(L, asc, step)
            if not _dot(step, asc) > 0.0:
                stop = 5
                break
            k += 1
        if converged:
            memcpy(&y[0], &y_new[0], m * sizeof(double))
            steps = k
            # The partition of x = clip(u): its fixed sets, pinned ones
            # (lb = ub) lower, in the flags the loop no longer needs.
            for j in range(n):
                c[j] -= q[j]
                if on_piece:
                    new_free[j] = (free[j] == 0) & (x[j] == lb[j])
                    none[j] = (free[j] == 0) & (new_free[j] == 0)
                else:
                    new_free[j] = (u[j] < lb[j]) | (lb[j] == ub[j])
                    none[j] = (u[j] > ub[j]) & (new_free[j] == 0)
    o = 5 * n
    # Views of the work arrays: they are not reused after this call.
    return (converged, steps, work_arr[o:o + m], work_arr[0:n],
            flags_arr[n:2 * n], flags_arr[2 * n:3 * n], work_arr[o + 2 * m:o + 3 * m],
            work_arr[o + 6 * m:o + 7 * m], work_arr[2 * n:3 * n], residual, searched, singular,
            mu_low if prox else 0.0, work_arr[o + 5 * m:o + 6 * m], STOPS[stop], extended,
            retries)


def kkt_terms(
    const double[::1] curvature,
    bint diagonal,
    const double[::1] q,
    const double[::1] lb,
    const double[::1] ub,
    const double[::1] b,
    const double[::1] x,
    const double[::1] y,
    const double[::1] ATy,
    const double[::1] residual,
    const double[::1] abs_Ax,
    const unsigned char[::1] fixed,
):
    """``_residuals.kkt_point`` in one pass over the variables.

    ``curvature`` is P's diagonal when ``diagonal``, else the product P x.
    Returns ``(z_box, terms)`` with ``terms`` the tuple (x'Px, q'x, b'y, low,
    up, primal, primal_scale, dual, dual_scale): what ``kkt_point`` combines.
    """
    cdef Py_ssize_t n = x.shape[0], m = y.shape[0], i, j
    z_arr = np.empty(n)
    cdef double[::1] z = z_arr
    cdef double px, st, xpx = 0.0, qx = 0.0, by = 0.0, low = 0.0, up = 0.0
    cdef double primal = 0.0, primal_scale = 1.0, dual = 0.0, dual_scale = 1.0, t
    with nogil:
        for j in range(n):
            px = curvature[j] * x[j] if diagonal else curvature[j]
            st = px + q[j] + ATy[j]
            z[j] = -st if fixed[j] else 0.0
            t = fabs(st + z[j])
            if t > dual:
                dual = t
            dual_scale = _larger(_larger(_larger(dual_scale, fabs(px)), _larger(fabs(q[j]), fabs(ATy[j]))),
                              fabs(z[j]))
            primal = _larger(primal, _larger(lb[j] - x[j], x[j] - ub[j]))
            xpx += x[j] * px
            qx += q[j] * x[j]
            if z[j] < 0.0 and lb[j] > -INFINITY:
                low += lb[j] * z[j]
            if z[j] > 0.0 and ub[j] < INFINITY:
                up += ub[j] * z[j]
        for i in range(m):
            primal = _larger(primal, fabs(residual[i]))
            primal_scale = _larger(primal_scale, abs_Ax[i] + fabs(b[i]))
            by += b[i] * y[i]
    return z_arr, (xpx, qx, by, low, up, primal, primal_scale, dual, dual_scale)


def vectors_valid(const double[::1] q, const double[::1] b, const double[::1] lb,
                  const double[::1] ub, const double[:, ::1] A) -> bool:
    """Whether q, b and A are finite, lb and ub free of NaN, lb < +inf,
    ub > -inf and lb <= ub: the checks of ``_validation.normalize``, in one pass.

    On False the caller runs the numpy checks, which name the argument.
    """
    cdef Py_ssize_t n = q.shape[0], i, j
    cdef bint ok = True
    with nogil:
        for j in range(n):
            # NaN fails every comparison, so each test is written to pass only
            # for a valid value.
            if not (fabs(q[j]) < INFINITY and lb[j] <= ub[j] and lb[j] < INFINITY
                    and ub[j] > -INFINITY):
                ok = False
                break
        for i in range(b.shape[0]):
            if not fabs(b[i]) < INFINITY:
                ok = False
        for i in range(A.shape[0]):
            if not _all_finite(&A[i, 0], A.shape[1]):
                ok = False
    return ok


cdef bint _all_finite(const double* v, Py_ssize_t n) noexcept nogil:
    """Whether no entry is NaN or infinite.

    v_j * 0 is 0 for a finite entry and NaN otherwise: four sums of those
    take no branch per entry (3x faster than a comparison each, measured).
    """
    cdef Py_ssize_t j = 0
    cdef double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0
    while j + 3 < n:
        s0 += v[j] * 0.0
        s1 += v[j + 1] * 0.0
        s2 += v[j + 2] * 0.0
        s3 += v[j + 3] * 0.0
        j += 4
    while j < n:
        s0 += v[j] * 0.0
        j += 1
    return (s0 + s1) + (s2 + s3) == 0.0
