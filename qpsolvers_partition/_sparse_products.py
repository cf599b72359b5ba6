"""Products of a matrix with a vector, without scipy.sparse's per-call dispatch.

``M @ x`` on a scipy.sparse matrix spends 3-5 us in format and dtype checks
before its compiled loop runs, and ``M.T @ y`` another 15 us building the
transpose. The interior point method and the polish pay that thousands of
times a solve (the 33 Maros-Meszaros problems both partition and PIQP solve:
about 5,000 products). The functions below return the product as a closure
over the matrix's arrays, calling the loop scipy itself calls: the same
arithmetic in the same order, so the same bits. The matrix must not change
after the closure is made.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.sparse as spa

try:  # scipy's private module: where it moves, scipy's own dispatch below
    from scipy.sparse._sparsetools import csc_matvec, csr_matvec
except ImportError:
    csc_matvec = csr_matvec = None

_LOOPS = {"csr": csr_matvec, "csc": csc_matvec}
# The transpose of a CSR matrix is the CSC matrix of the same arrays, and back.
_TRANSPOSED = {"csr": "csc", "csc": "csr"}


def times(M) -> Callable[[np.ndarray], np.ndarray]:
    """x -> M @ x for a float vector x (M dense or scipy.sparse)."""
    if not _direct(M):
        return M.__matmul__
    return _product(_LOOPS[M.format], M.shape[0], M.shape[1], M.indptr, M.indices, M.data)


def times_transpose(M) -> Callable[[np.ndarray], np.ndarray]:
    """y -> M' @ y for a float vector y (M dense or scipy.sparse)."""
    if not _direct(M):
        return M.T.__matmul__
    loop = _LOOPS[_TRANSPOSED[M.format]]
    return _product(loop, M.shape[1], M.shape[0], M.indptr, M.indices, M.data)


def _direct(M) -> bool:
    return (
        spa.issparse(M)
        and M.format in _LOOPS
        and _LOOPS[M.format] is not None
        and M.dtype == np.float64
    )


def _product(loop, rows: int, cols: int, indptr, indices, data):
    def product(x: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=np.float64)
        if x.shape != (cols,):
            raise ValueError(f"a vector of {cols} entries expected, got shape {x.shape}")
        out = np.zeros(rows)
        loop(rows, cols, indptr, indices, data, x, out)
        return out

    return product
