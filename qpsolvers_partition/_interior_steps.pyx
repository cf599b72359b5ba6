# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True
"""The interior point step's vector arithmetic, for ``_interior._step``.

A Mehrotra step is one factorisation, six solves and some ninety passes of
numpy over n-vectors (the barrier weights, the complementarity right-hand
sides, the slack and multiplier steps, the steps to the boundary), each a
call of a few microseconds: on the LP-like Maros-Meszaros problems (n of
300-3000, 20-24 steps) about a fifth of a step. These loops do the same
arithmetic entry by entry, each operation in the numpy expression's order
(no operation is fused: the build turns off floating-point contraction), so
every iterate is the numpy path's to the last bit
(``tests/test_interior.py`` compares them). Reductions (dot products) stay
in numpy, whose summation order is its own.
"""

from libc.math cimport INFINITY


def barrier_weights(const unsigned char[::1] L, const unsigned char[::1] U,
                    const double[::1] sl_in, const double[::1] su_in,
                    const double[::1] zl, const double[::1] zu,
                    double[::1] sl, double[::1] su, double[::1] weights):
    """sl, su: the slacks, 1 where the bound is absent; weights = zl / sl + zu / su there."""
    cdef Py_ssize_t i, n = L.shape[0]
    cdef double a, b
    with nogil:
        for i in range(n):
            sl[i] = sl_in[i] if L[i] else 1.0
            su[i] = su_in[i] if U[i] else 1.0
            a = zl[i] / sl[i] if L[i] else 0.0
            b = zu[i] / su[i] if U[i] else 0.0
            weights[i] = a + b


def complementarity_rhs(const unsigned char[::1] L, const unsigned char[::1] U, double target,
                        const double[::1] comp_l, const double[::1] comp_u,
                        const double[::1] cl, const double[::1] cu,
                        const double[::1] zl, const double[::1] zu,
                        const double[::1] rl, const double[::1] ru, const double[::1] rd,
                        const double[::1] sl, const double[::1] su,
                        double[::1] rest_l, double[::1] rest_u, double[::1] top):
    """rest = target - s z - corrections; top = -rd + tl - tu, t the rows' eliminated terms."""
    cdef Py_ssize_t i, n = L.shape[0]
    cdef double tl, tu
    with nogil:
        for i in range(n):
            rest_l[i] = (target - comp_l[i]) - cl[i]
            rest_u[i] = (target - comp_u[i]) - cu[i]
            tl = (rest_l[i] - zl[i] * rl[i]) / sl[i] if L[i] else 0.0
            tu = (rest_u[i] + zu[i] * ru[i]) / su[i] if U[i] else 0.0
            top[i] = (-rd[i] + tl) - tu


def bound_steps(const unsigned char[::1] L, const unsigned char[::1] U,
                const double[::1] dx, const double[::1] rl, const double[::1] ru,
                const double[::1] rest_l, const double[::1] rest_u,
                const double[::1] zl, const double[::1] zu,
                const double[::1] sl, const double[::1] su,
                double[::1] dsl, double[::1] dsu, double[::1] dzl, double[::1] dzu):
    """The slacks' and multipliers' steps from dx (0 where the bound is absent)."""
    cdef Py_ssize_t i, n = L.shape[0]
    with nogil:
        for i in range(n):
            dsl[i] = dx[i] + rl[i] if L[i] else 0.0
            dsu[i] = -dx[i] - ru[i] if U[i] else 0.0
            dzl[i] = (rest_l[i] - zl[i] * dsl[i]) / sl[i] if L[i] else 0.0
            dzu[i] = (rest_u[i] - zu[i] * dsu[i]) / su[i] if U[i] else 0.0


def largest_ratio(const double[::1] v, const double[::1] dv) -> float:
    """max of v / dv over the entries with dv < 0; -inf when there is none."""
    cdef Py_ssize_t i, n = v.shape[0]
    cdef double top = -INFINITY, ratio
    with nogil:
        for i in range(n):
            if dv[i] < 0.0:
                ratio = v[i] / dv[i]
                # np.max: NaN wins (validated data gives none).
                if ratio > top or ratio != ratio:
                    top = ratio
    return top
