# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True
"""Ruiz equilibration's scaling vectors, for ``_alm._equilibrated``.

numpy's loop gathers D and E at every stored entry, ten times, in temporary
arrays: with the scaled matrices' products, 7.4 of STCQP1's 80 ms (n = 4097,
62,000 entries; 3.0 ms with this kernel), 1-3 ms on the mid-sized
Maros-Meszaros problems. This is the same arithmetic entry by entry: each
scaled magnitude is (left scale * |entry|) * right scale, as the numpy loop
multiplies, a maximum rounds nothing, and each scale is divided by the
correctly rounded square root, so D and E are the numpy loop's to the
last bit (``tests/test_interior.py`` compares them).
"""

import numpy as np

from libc.math cimport sqrt


cdef inline double _larger(double a, double b) noexcept nogil:
    # np.maximum: the larger, NaN when either is (validated data has none).
    if a != a or b != b:
        return a + b
    return a if a >= b else b


def ruiz_scales(const Py_ssize_t[::1] p_indptr, const Py_ssize_t[::1] p_indices,
                const double[::1] p_abs, const Py_ssize_t[::1] a_indptr,
                const Py_ssize_t[::1] a_indices, const double[::1] a_abs,
                const Py_ssize_t[::1] r_indptr, const Py_ssize_t[::1] r_indices,
                const double[::1] r_abs, double[::1] D, double[::1] E, int steps):
    """Ruiz steps on D (columns) and E (rows), in place.

    P's and A's columns are CSC (indptr, row indices, magnitudes), A's rows
    CSR (indptr, column indices, magnitudes), indices as ``np.intp``. Each step takes the largest
    scaled magnitude of every column of [P; A] and of every row of A with
    the scales it starts from, then divides each scale by the square root of
    its maximum (1 where the maximum is 0).
    """
    cdef Py_ssize_t n = D.shape[0], m = E.shape[0], j, i, k, step
    cdef double top, value
    cdef double[::1] cols = np.empty(n)
    cdef double[::1] rows = np.empty(m)
    with nogil:
        for step in range(steps):
            for j in range(n):
                top = 0.0
                if p_indptr[j + 1] > p_indptr[j]:
                    top = (D[p_indices[p_indptr[j]]] * p_abs[p_indptr[j]]) * D[j]
                    for k in range(p_indptr[j] + 1, p_indptr[j + 1]):
                        top = _larger(top, (D[p_indices[k]] * p_abs[k]) * D[j])
                if a_indptr[j + 1] > a_indptr[j]:
                    value = (E[a_indices[a_indptr[j]]] * a_abs[a_indptr[j]]) * D[j]
                    for k in range(a_indptr[j] + 1, a_indptr[j + 1]):
                        value = _larger(value, (E[a_indices[k]] * a_abs[k]) * D[j])
                    top = _larger(top, value)
                cols[j] = top
            for i in range(m):
                top = 0.0
                if r_indptr[i + 1] > r_indptr[i]:
                    top = (E[i] * r_abs[r_indptr[i]]) * D[r_indices[r_indptr[i]]]
                    for k in range(r_indptr[i] + 1, r_indptr[i + 1]):
                        top = _larger(top, (E[i] * r_abs[k]) * D[r_indices[k]])
                rows[i] = top
            for j in range(n):
                D[j] = D[j] / sqrt(cols[j] if cols[j] > 0.0 else 1.0)
            for i in range(m):
                E[i] = E[i] / sqrt(rows[i] if rows[i] > 0.0 else 1.0)
