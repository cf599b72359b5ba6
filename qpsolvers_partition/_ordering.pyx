# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True
"""A fill-reducing order for the sparse factorisations: approximate minimum degree.

The compiled L D L' (``_sparse_ldl``) factors in an order chosen once per
pattern. SuperLU's multiple minimum degree chose it until session 23, by a
call that also factored (or, as an incomplete factor, pretended to): 15 of
the 22.5 ms of STCQP1's first factorisation, 21 s beside BOYD1's dense rows
(7 ms here). This is
the approximate minimum degree method of Amestoy, Davis and Duff (SIAM J.
Matrix Anal. Appl. 17(4), 1996), written here from the paper: elimination
on the quotient graph (variables and elements, an element standing for the
clique its pivot's elimination makes), the external degree of a variable
bounded instead of computed (|L_e \\ L_p| of each element e from one scan of
the new element L_p), indistinguishable variables merged into
supervariables (found by hashing their lists), variables whose only
neighbour is the new element eliminated with its pivot, and elements inside
the new one absorbed. Nodes with more than ``max(16, dense sqrt(n))``
neighbours (a dense row) go last, as in the paper's implementation.
"""

import numpy as np

from libc.math cimport sqrt

cdef enum:
    VARIABLE = 0
    ELEMENT = 1
    DEAD = 2  # absorbed element; merged, mass-eliminated or dense variable


cdef inline void _unlink(Py_ssize_t i, Py_ssize_t[::1] head, Py_ssize_t[::1] nxt,
                         Py_ssize_t[::1] prv, Py_ssize_t[::1] degree) noexcept:
    cdef Py_ssize_t a = prv[i], b = nxt[i]
    if b != -1:
        prv[b] = a
    if a != -1:
        nxt[a] = b
    else:
        head[degree[i]] = b


cdef inline void _link(Py_ssize_t i, Py_ssize_t d, Py_ssize_t[::1] head, Py_ssize_t[::1] nxt,
                       Py_ssize_t[::1] prv, Py_ssize_t[::1] degree) noexcept:
    cdef Py_ssize_t h = head[d]
    nxt[i], prv[i] = h, -1
    if h != -1:
        prv[h] = i
    head[d] = i
    degree[i] = d


cdef inline Py_ssize_t _emit(Py_ssize_t x, Py_ssize_t[::1] order, Py_ssize_t k,
                             Py_ssize_t[::1] chain_next) noexcept:
    """Put x and the variables merged into it at positions k, k + 1, ...; the next k."""
    while x != -1:
        order[k] = x
        k += 1
        x = chain_next[x]
    return k


def _grown(iw, Py_ssize_t used, Py_ssize_t size):
    """A workspace of ``size`` entries starting with the first ``used`` of ``iw``."""
    grown = np.empty(size, dtype=np.intp)
    grown[:used] = iw[:used]
    return grown


def _compacted(iw, pe, ln, kind):
    """(iw, pfree) with the live lists moved to the front, in their order."""
    live = np.flatnonzero((np.asarray(kind) != DEAD) & (np.asarray(pe) >= 0))
    starts = np.asarray(pe)[live]
    cdef Py_ssize_t[::1] objects = live[np.argsort(starts, kind="stable")]
    cdef Py_ssize_t[::1] w = iw, p = pe, length = ln
    cdef Py_ssize_t k, i, q, src, top = 0
    for k in range(objects.shape[0]):
        i = objects[k]
        src = p[i]
        p[i] = top
        for q in range(length[i]):
            w[top + q] = w[src + q]
        top += length[i]
    return iw, top


def approximate_minimum_degree(indptr, indices, double dense=10.0):
    """The elimination order (the node at each position) of a symmetric pattern.

    ``indptr``, ``indices``: the pattern's adjacency in CSC (or CSR) form,
    both triangles, each list without duplicates; the diagonal is ignored.
    """
    cdef Py_ssize_t n = np.asarray(indptr).shape[0] - 1
    cdef Py_ssize_t[::1] Ap = np.ascontiguousarray(indptr, dtype=np.intp)
    cdef Py_ssize_t[::1] Ai = np.ascontiguousarray(indices, dtype=np.intp)
    if n < 0 or Ap[0] != 0 or Ap[n] > Ai.shape[0]:
        raise ValueError("indptr must rise from 0 to at most the number of indices")
    cdef Py_ssize_t nnz = Ap[n]
    if nnz and (np.asarray(Ai[:nnz]).min() < 0 or np.asarray(Ai[:nnz]).max() >= n):
        raise ValueError(f"indices must lie in [0, {n})")
    if (np.diff(np.asarray(Ap)) < 0).any():
        raise ValueError("indptr must not decrease")

    cdef Py_ssize_t iwlen = nnz + nnz // 2 + 4 * n + 64
    iw_array = np.empty(iwlen, dtype=np.intp)
    cdef Py_ssize_t[::1] iw = iw_array
    pe_array = np.empty(n, dtype=np.intp)
    ln_array = np.zeros(n, dtype=np.intp)
    kind_array = np.zeros(n, dtype=np.intp)
    cdef Py_ssize_t[::1] pe = pe_array, ln = ln_array, kind = kind_array
    cdef Py_ssize_t[::1] elen = np.zeros(n, dtype=np.intp)
    cdef Py_ssize_t[::1] nv = np.ones(n, dtype=np.intp)
    cdef Py_ssize_t[::1] degree = np.zeros(n, dtype=np.intp)
    cdef Py_ssize_t[::1] head = np.full(n + 1, -1, dtype=np.intp)
    cdef Py_ssize_t[::1] nxt = np.full(n, -1, dtype=np.intp)
    cdef Py_ssize_t[::1] prv = np.full(n, -1, dtype=np.intp)
    cdef Py_ssize_t[::1] chain_next = np.full(n, -1, dtype=np.intp)
    cdef Py_ssize_t[::1] chain_tail = np.arange(n, dtype=np.intp)
    cdef Py_ssize_t[::1] bucket_head = np.full(n + 1, -1, dtype=np.intp)
    cdef Py_ssize_t[::1] bucket_next = np.full(n, -1, dtype=np.intp)
    cdef Py_ssize_t[::1] bucket = np.zeros(n, dtype=np.intp)
    cdef long long[::1] w = np.zeros(n, dtype=np.int64)
    cdef long long[::1] mark = np.zeros(n, dtype=np.int64)
    order_array = np.empty(n, dtype=np.intp)
    cdef Py_ssize_t[::1] order = order_array

    cdef Py_ssize_t i, j, e, p, q, kk, me, x, pfree = 0, nel = 0, k_out = 0, mindeg = 0
    cdef Py_ssize_t ndense = 0, nvpiv, nvi, degme, pme1, pme2, p1, p2, p3, pn, ne, nkept
    cdef Py_ssize_t deg, d2, nleft, b, need
    cdef long long wflg = 1, stamp = 0, we
    cdef size_t h
    cdef bint same
    cdef double threshold = max(16.0, dense * sqrt(<double>n))

    for i in range(n):
        pe[i] = pfree
        for p in range(Ap[i], Ap[i + 1]):
            j = Ai[p]
            if j != i and mark[j] != i + 1:  # duplicates once (a degree past n overran head)
                mark[j] = i + 1
                iw[pfree] = j
                pfree += 1
        ln[i] = pfree - pe[i]
    stamp = n + 1  # above every mark left here
    dense_nodes = []
    for i in range(n):
        if ln[i] > threshold:
            kind[i], nv[i] = DEAD, 0
            ndense += 1
            dense_nodes.append(i)
    for i in range(n):
        if kind[i] != VARIABLE:
            continue
        deg = 0
        for p in range(pe[i], pe[i] + ln[i]):
            if kind[iw[p]] == VARIABLE:
                deg += 1
        _link(i, deg, head, nxt, prv, degree)

    while nel < n - ndense:
        while mindeg < n and head[mindeg] == -1:
            mindeg += 1
        if head[mindeg] == -1:  # no variable left to eliminate: counts out of step (a bug)
            raise RuntimeError("approximate minimum degree lost count of its variables")
        me = head[mindeg]
        _unlink(me, head, nxt, prv, degree)
        nvpiv = nv[me]
        nel += nvpiv
        k_out = _emit(me, order, k_out, chain_next)
        nv[me] = -nvpiv

        # Room for the new element and for lists moved out of place.
        need = 2 * (n - nel) + n + 2
        if pfree + need > iwlen:
            iw_array, pfree = _compacted(iw_array, pe_array, ln_array, kind_array)
            if pfree + need > iwlen:
                iwlen = 2 * (pfree + need)
                iw_array = _grown(iw_array, pfree, iwlen)
            iw = iw_array

        # The new element L_me: me's variables and those of its elements,
        # which it absorbs. Members are marked by a negative nv.
        pme1 = pfree
        degme = 0
        p = pe[me]
        for kk in range(p, p + ln[me]):
            e = iw[kk]
            if kk < p + elen[me]:  # an element: its variables, and it is absorbed
                if kind[e] != ELEMENT:
                    continue
                p1, p2 = pe[e], pe[e] + ln[e]
                kind[e] = DEAD
            else:  # a variable: itself
                p1, p2 = kk, kk + 1
            for q in range(p1, p2):
                i = iw[q]
                if nv[i] > 0:
                    degme += nv[i]
                    nv[i] = -nv[i]
                    iw[pfree] = i
                    pfree += 1
                    _unlink(i, head, nxt, prv, degree)
        pme2 = pfree
        kind[me], pe[me], ln[me], elen[me] = ELEMENT, pme1, pme2 - pme1, 0

        # |L_e \ L_me| of every element next to L_me, as w[e] - wflg.
        for q in range(pme1, pme2):
            i = iw[q]
            nvi = -nv[i]
            for kk in range(pe[i], pe[i] + elen[i]):
                e = iw[kk]
                if kind[e] != ELEMENT or e == me:
                    continue
                if w[e] >= wflg:
                    w[e] -= nvi
                else:
                    w[e] = degree[e] + wflg - nvi

        # Degree bounds, pruned lists (me first), absorption, mass elimination.
        for q in range(pme1, pme2):
            i = iw[q]
            nvi = -nv[i]
            p1 = pe[i]
            p2 = p1 + elen[i]
            p3 = p1 + ln[i]
            pn = p1
            deg = 0
            h = 0
            for kk in range(p1, p2):
                e = iw[kk]
                if kind[e] != ELEMENT or e == me:
                    continue
                we = w[e] - wflg
                if we > 0:
                    deg += we
                    iw[pn] = e
                    pn += 1
                    h += <size_t>e
                else:  # L_e inside L_me: aggressive absorption
                    kind[e] = DEAD
            ne = pn - p1
            for kk in range(p2, p3):
                j = iw[kk]
                if nv[j] > 0 and kind[j] == VARIABLE:
                    deg += nv[j]
                    iw[pn] = j
                    pn += 1
                    h += <size_t>j
            nkept = pn - p1
            if nkept == 0:
                # Next to me alone: eliminated with it, at no fill.
                k_out = _emit(i, order, k_out, chain_next)
                nel += nvi
                degme -= nvi
                nv[i], kind[i], pe[i] = 0, DEAD, -1
                continue
            if deg < degree[i]:
                degree[i] = deg
            if pn >= p3:  # nothing dropped (only if unsymmetric): move the list out of place
                if pfree + nkept + 1 > iwlen:
                    iwlen = 2 * (pfree + nkept + 1)
                    iw_array = _grown(iw_array, pfree, iwlen)
                    iw = iw_array
                for kk in range(nkept):
                    iw[pfree + 1 + kk] = iw[p1 + kk]
                p1 = pfree
                pe[i] = p1
                pn = p1 + 1 + nkept
                pfree = pn
                iw[p1] = me
            else:
                if nkept > ne:
                    iw[pn] = iw[p1 + ne]
                if ne > 0:
                    iw[p1 + ne] = iw[p1]
                iw[p1] = me
            elen[i], ln[i] = ne + 1, nkept + 1
            b = <Py_ssize_t>(h % <size_t>n)
            bucket[i] = b
            bucket_next[i] = bucket_head[b]
            bucket_head[b] = i

        # Supervariables: members of L_me with the same lists.
        for q in range(pme1, pme2):
            i = iw[q]
            if nv[i] >= 0:
                continue
            b = bucket[i]
            x = bucket_head[b]
            bucket_head[b] = -1
            while x != -1:
                if nv[x] < 0:
                    stamp += 1
                    for kk in range(pe[x] + 1, pe[x] + ln[x]):
                        mark[iw[kk]] = stamp
                    j = bucket_next[x]
                    while j != -1:
                        if nv[j] < 0 and ln[j] == ln[x] and elen[j] == elen[x]:
                            same = True
                            for kk in range(pe[j] + 1, pe[j] + ln[j]):
                                if mark[iw[kk]] != stamp:
                                    same = False
                                    break
                            if same:
                                nv[x] += nv[j]
                                nv[j], kind[j], pe[j] = 0, DEAD, -1
                                chain_next[chain_tail[x]] = j
                                chain_tail[x] = chain_tail[j]
                        j = bucket_next[j]
                x = bucket_next[x]

        # Degrees of L_me's variables, and the element's final list.
        nleft = n - ndense - nel
        p = pme1
        for q in range(pme1, pme2):
            i = iw[q]
            if nv[i] >= 0:
                continue
            nvi = -nv[i]
            nv[i] = nvi
            deg = degree[i] + degme - nvi
            d2 = nleft - nvi
            if d2 < deg:
                deg = d2
            if deg < 0:
                deg = 0
            _link(i, deg, head, nxt, prv, degree)
            if deg < mindeg:
                mindeg = deg
            iw[p] = i
            p += 1
        ln[me] = p - pme1
        degree[me] = degme
        nv[me] = 0
        if pfree == pme2:
            pfree = p
        wflg += n + 1

    for i in dense_nodes:
        order[k_out] = i
        k_out += 1
    if k_out != n:
        raise RuntimeError(f"approximate minimum degree ordered {k_out} of {n} nodes")
    return order_array
