"""Input validation and normalisation.

Every check runs before any numerical work, so bad input fails with an error
naming the argument instead of a numpy traceback from inside the iteration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
import scipy.sparse as spa
from qpsolvers import ParamError, ProblemError
from scipy.linalg import lapack

from ._inequalities import Inequalities, lift_curvature, lift_matrix, row_norms, slack_weights
from ._kkt import cholesky
from ._newton import _lean  # the compiled kernel, or None where it is not built
from ._sparse_curvature import definite_part, semidefinite_part

Matrix = np.ndarray | spa.spmatrix | spa.sparray

# Relative size of |P - P'| still treated as rounding noise of a symmetric P.
SYMMETRY_TOL = 1e-12
# Eigenvalues below this fraction of the largest one make P singular.
SINGULAR_TOL = 1e-13
# A smallest eigenvalue down to -NONCONVEX_TOL of the largest makes P weakly
# nonconvex: solved with a convexity certificate (``_weakly_convex.py``),
# not refused. Data rounded to six significant digits is indefinite at this
# level: VALUES (Maros-Meszaros, a truncated Gaussian kernel) has -1.2e-6.
NONCONVEX_TOL = 1e-5
# A diagonal entry is data, not a computed eigenvalue: only one below this
# fraction of the largest (or zero) makes P singular. The dual iteration works
# with 1/p_j exactly; measured: curvatures 1e-8..1e8 (cond 1e16) solve on the
# definite path, and stalled in the proximal loop when taken for zeros.
DIAGONAL_SINGULAR_TOL = 1e-24


@dataclass
class BoxQP:
    """min 1/2 x'Px + q'x  s.t.  Ax = b, lb <= x <= ub, in canonical form.

    Attributes
    ----------
    diag :
        Diagonal of P when P is diagonal, else ``None``.
    P :
        Dense symmetric P when P is not diagonal, else ``None``.
    q, b, lb, ub :
        Float vectors; absent bounds are infinite.
    A :
        Equality matrix, dense ``(m, n)`` array or CSR matrix (``m`` may be 0).
    has_lb, has_ub :
        Whether the caller gave that kind of bound (it decides which entries
        of ``z_box`` qpsolvers expects).
    singular :
        Whether P is only positive semidefinite (some directions without
        curvature): such problems go through the proximal outer loop.
    nonconvexity :
        ``-lambda_min(P)`` when P is weakly nonconvex (see ``NONCONVEX_TOL``),
        else 0: such problems go through ``_weakly_convex``.
    ineq :
        When the caller gave G x <= h: the problem is the lifted one in
        (x, s) (see ``_inequalities.py``) and this says how to map back.
    """

    diag: np.ndarray | None
    P: np.ndarray | None
    q: np.ndarray
    A: np.ndarray | spa.csr_matrix
    b: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    has_lb: bool
    has_ub: bool
    singular: bool = False
    ineq: Inequalities | None = None
    nonconvexity: float = 0.0

    @property
    def n(self) -> int:
        return self.q.shape[0]

    @property
    def m(self) -> int:
        return self.b.shape[0]

    # The structure below is the problem's, not a partition's: the polish
    # and its residual tests took it afresh per candidate (QBANDM: 3 ms of a
    # failed candidate's 11). Fields are never reassigned, nor their arrays
    # written (``dataclasses.replace`` makes a new problem, with its own
    # structure). Not ``frozen``: a frozen dataclass's __init__ costs 2 us
    # against 0.4, a few percent of a 50 us muscle solve.

    @cached_property
    def abs_A(self):
        """|A|, dense or sparse as A."""
        return abs(self.A) if spa.issparse(self.A) else np.abs(self.A)

    @cached_property
    def lone_entries(self) -> tuple[np.ndarray, np.ndarray]:
        """(row, entry) of each column of A with one entry; -1 and 0 for the others.

        Stored zeros are not entries (an entry of 0 would divide).
        """
        rows, entries = np.full(self.n, -1), np.zeros(self.n)
        counts = np.asarray((self.A != 0.0).sum(axis=0)).ravel()
        cols = np.flatnonzero(counts == 1)
        if cols.size and spa.issparse(self.A):
            A_c = spa.csc_matrix(self.A[:, cols])
            A_c.eliminate_zeros()
            rows[cols], entries[cols] = A_c.indices, A_c.data
        elif cols.size:
            rows[cols] = np.argmax(self.A[:, cols] != 0.0, axis=0)
            entries[cols] = self.A[rows[cols], cols]
        return rows, entries

    @cached_property
    def flat(self) -> np.ndarray:
        """Variables whose column of P is zero."""
        if self.diag is not None:
            return self.diag == 0.0
        flat = np.ones(self.n, dtype=bool)
        flat[curved_variables(self.P)] = False
        return flat


# Largest n + m solved with dense arrays throughout (sparse inputs densified):
# below it sparse objects cost milliseconds where the arithmetic costs
# microseconds (HS51, n = 5: 3.9 -> 1.2 ms; VALUES, n = 202: 17 -> 10 ms).
DENSE_MAX = 300


def densified(qp: BoxQP) -> BoxQP:
    """The problem with P (unless diagonal) and A as dense arrays."""
    P = qp.P.toarray() if spa.issparse(qp.P) else qp.P
    A = qp.A.toarray() if spa.issparse(qp.A) else qp.A
    return replace(qp, P=P, A=A)


def curved_variables(P) -> np.ndarray:
    """The curved variables: rows of P (dense or sparse) that are not zero."""
    if spa.issparse(P):
        return np.flatnonzero(abs(P).max(axis=1).toarray().ravel() > 0.0)
    return np.flatnonzero(np.abs(P).max(axis=1, initial=0.0) > 0.0)


def refuse_complex(v, name: str) -> None:
    """Refuse what numpy would turn into floats silently or with a numpy error.

    Complex entries (numpy drops the imaginary part with only a warning),
    strings, dates and times (cast to numbers), masked entries (the mask
    ignored), and ragged nested lists (numpy's own message, naming no
    argument). An array's dtype first: the general test takes 1.5 us, 7
    times a frame.
    """
    if type(v) is np.ndarray and v.dtype.kind in "fiub":
        return  # the common case, in one test
    if not (isinstance(v, np.ndarray) or spa.issparse(v)):
        try:
            v = np.asarray(v)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{name} must be a real array: {e}") from None
    # Every scipy.sparse format has a dtype; not all have .data (DOK).
    kind = v.dtype.kind
    if kind == "c":
        raise ValueError(f"{name} must be real, got complex entries")
    if kind in "USVMm":
        raise ValueError(f"{name} must be real numbers, got dtype {v.dtype}")
    if isinstance(v, np.ma.MaskedArray) and np.ma.is_masked(v):
        raise ValueError(f"{name} has masked entries: pass an array without a mask")


def _as_vector(v, name: str, n: int | None) -> np.ndarray:
    refuse_complex(v, name)
    try:
        # Contiguous, as the compiled kernel wants its vectors (no copy if already).
        v = np.ascontiguousarray(v, dtype=float)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be a real vector: {e}") from None
    if v.ndim == 2 and 1 in v.shape:
        v = v.ravel()
    if v.ndim != 1:
        raise ValueError(f"{name} must be a vector, got shape {v.shape}")
    if n is not None and v.shape[0] != n:
        raise ValueError(f"{name} has length {v.shape[0]}, expected {n}")
    return v


def _as_matrix(M, name: str, shape: tuple, check_finite: bool = True) -> Matrix:
    refuse_complex(M, name)
    if spa.issparse(M):
        M = spa.csr_matrix(M, dtype=float)
        values = M.data
    else:
        try:
            M = np.asarray(M, dtype=float)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{name} must be a real matrix: {e}") from None
        if M.ndim == 1:
            M = M.reshape(1, -1)
        values = M
    if M.ndim != 2 or M.shape[1] != shape[1] or (shape[0] is not None and M.shape[0] != shape[0]):
        expected = f"({'m' if shape[0] is None else shape[0]}, {shape[1]})"
        raise ValueError(f"{name} has shape {M.shape}, expected {expected}")
    if check_finite and not np.isfinite(values).all():
        raise ValueError(f"{name} contains NaN or infinite entries")
    return M


def _check_finite(values: np.ndarray, name: str) -> None:
    if not np.isfinite(values).all():
        raise ValueError(f"{name} contains NaN or infinite entries")


def _offdiagonal_nonzero(P: np.ndarray) -> bool:
    """Whether a square array has a nonzero (or NaN) entry off its diagonal.

    The compiled scan reads each entry once and stops at the first such row;
    the numpy fallback reads a strided view of the off-diagonal entries.
    """
    P = np.ascontiguousarray(P)
    if _lean is not None:
        return _lean.offdiagonal_nonzero(P)
    n = P.shape[0]
    flat = P.reshape(-1)
    return bool(flat[1:].reshape(n - 1, n + 1)[:, :n].any()) if n > 1 else False


def _stored_diagonal(P, n: int) -> np.ndarray | None:
    """The diagonal of an (n, n) scipy.sparse DIA, CSC or CSR P that stores only it, else None.

    CSC is what qpsolvers recommends for sparse inputs: converting it to CSR
    to find it diagonal cost 70 us at n = 416 (85 against 14 us for the
    whole normalize, measured), a quarter of a muscle solve.
    """
    if not spa.issparse(P) or P.shape != (n, n):
        return None
    if P.format == "dia":
        return P.diagonal() if bool((np.asarray(P.offsets) == 0).all()) else None
    if P.format in ("csc", "csr"):
        # One stored entry per row (column), on the diagonal: P.data in order.
        steps = np.arange(n + 1)
        if np.array_equal(P.indptr, steps) and np.array_equal(P.indices, steps[:n]):
            return P.data
    return None


def _stored_offdiagonal_nonzero(P: spa.csr_matrix) -> bool:
    """Whether a CSR matrix stores a nonzero entry off its diagonal, in O(nnz)."""
    rows = np.repeat(np.arange(P.shape[0]), np.diff(P.indptr))
    return bool(P.data[P.indices != rows].any())


# A scipy.sparse A beside a diagonal P (and no G) is read dense up to this
# many entries, m n, when at least this fraction of them is nonzero: the
# compiled kernel needs a dense A, and at muscle sizes the sparse path took
# 20-80x its time (measured, at-capacity poses, A in CSC as qpsolvers
# recommends: 31 x 416 with 16% nonzeros 6.6 against 0.32 ms, 27 x 63 12.4
# against 0.15 ms). Random box QPs, sparse over dense time: 30 x 500 at 20%
# 10.9x, 100 x 2000 at 5% 2.3x, 100 x 2600 at 1% 1.0x, 200 x 1300 at 1%
# 1.2x, but 300 x 3000 at 1% 0.6x, and below 1% from 0.3x (500 x 500 at
# 0.4%, where the dense m^3 factors dominate) to 1.4x.
DENSE_A_MAX_ENTRIES = 2**18
DENSE_A_MIN_DENSITY = 0.01

# Largest sparse, non-diagonal P analysed and factored dense: the sparse
# factorisations' overhead dominates below (measured, random sparse definite
# P with m = n/4: dense 4x faster at n = 100, 1.7x at 400, even at 800;
# Maros DUAL1-4, n = 75-111: 13-19 ms sparse, 2-4 ms dense).
DENSE_P_MAX_N = 400


def _curvature(P: Matrix) -> tuple[np.ndarray | None, np.ndarray | None, bool, float]:
    """Split P into its diagonal (when diagonal) or a symmetric matrix.

    A sparse P that is definite and larger than ``DENSE_P_MAX_N`` stays
    sparse (CSC); any other P is returned as a dense array.

    The diagonal test reads each off-diagonal entry once and comes first: NaN
    is nonzero, so a diagonal verdict leaves only the diagonal to check.

    Returns
    -------
    :
        ``(diag, dense, singular, nonconvexity)``: one of the first two is
        ``None``; ``singular`` tells a semidefinite P from a definite one,
        ``nonconvexity`` is ``-lambda_min(P)`` for a weakly nonconvex P, else 0.
    """
    if spa.issparse(P):
        _check_finite(P.data, "P")
        if not _stored_offdiagonal_nonzero(P):
            return _diagonal_curvature(P.diagonal().copy())
        # A definite P stays sparse (its box QPs factor sparse P_FF), unless
        # it is small, and so does a clearly semidefinite one: densified, an
        # LP-like P of n = 12,000 took 1.1 GB a copy, 3.3 GB at the peak. Any
        # other gets the dense analysis below.
        if P.shape[0] > DENSE_P_MAX_N:
            definite = definite_part(P, SYMMETRY_TOL, SINGULAR_TOL)
            if definite is not None:
                return None, definite, False, 0.0
            semidefinite = semidefinite_part(P, SYMMETRY_TOL, SINGULAR_TOL)
            if semidefinite is not None:
                return None, semidefinite, True, 0.0
        P = P.toarray()
    if not _offdiagonal_nonzero(P):
        return _diagonal_curvature(P.diagonal().copy())
    _check_finite(P, "P")
    scale = max(1.0, np.abs(P).max())
    asym = np.abs(P - P.T).max()
    if asym > SYMMETRY_TOL * scale:
        raise ValueError(
            f"P is not symmetric (max |P - P.T| = {asym:.3g}); pass its "
            "symmetric part (P + P.T) / 2, which has the same objective"
        )
    P = 0.5 * (P + P.T)
    return None, P, *_singular_dense(P)


def _definiteness(eig: np.ndarray) -> tuple[bool, float]:
    """``(singular, nonconvexity)`` of a P with eigenvalues ``eig``; raise when too indefinite.

    Eigenvalues within ``SINGULAR_TOL`` of zero, relative to the largest, are
    rounding noise of a semidefinite P (the proximal subproblems add a shift
    far larger); down to ``-NONCONVEX_TOL`` P is weakly nonconvex; anything
    more negative is refused.
    """
    low, high = float(eig.min(initial=1.0)), float(eig.max(initial=0.0))
    top = max(abs(low), high, 1e-300)
    if low < -SINGULAR_TOL * top:
        _refuse_indefinite(low, top, NONCONVEX_TOL)
        return False, -low
    return _singular_range(low, high, SINGULAR_TOL), 0.0


def _singular_range(low: float, high: float, tol: float) -> bool:
    """Whether P is singular from its smallest and largest eigenvalue; raise when indefinite."""
    top = max(abs(low), high, 1e-300)
    _refuse_indefinite(low, top, SINGULAR_TOL)
    return low <= tol * top


def _refuse_indefinite(low: float, top: float, allowed: float) -> None:
    if low < -allowed * top:
        raise ValueError(
            f"P is not positive semidefinite (eigenvalue {low:.3g} of {top:.3g}, beyond "
            f"{allowed:.0e} of the largest); the problem is not convex"
        )


def _diagonal_curvature(diag: np.ndarray) -> tuple[np.ndarray, None, bool, float]:
    """The analysis of a diagonal P: finite entries, then definite or semidefinite.

    A negative diagonal entry is data, not a rounded eigenvalue: refused.
    """
    if diag.size == 0:
        return diag, None, False, 0.0
    if _lean is not None:
        low, high = _lean.extremes(diag)
    else:  # min and max propagate NaN
        low, high = float(diag.min()), float(diag.max())
    if not (math.isfinite(low) and math.isfinite(high)):
        raise ValueError("P contains NaN or infinite entries")
    return diag, None, _singular_range(low, high, DIAGONAL_SINGULAR_TOL), 0.0


def _singular_dense(P: np.ndarray) -> tuple[bool, float]:
    """Cholesky with a condition estimate; eigenvalues only when in doubt.

    Rows that are exactly zero (variables without curvature) only add zero
    eigenvalues: those of the other rows decide. LP-like problems are mostly
    such rows: QSCSD8's eigenvalues took 2.1 s for n = 2750, its 140 curved
    variables take milliseconds.

    Where the Cholesky of P fails (P singular to rounding) but that of
    P + SINGULAR_TOL max_i P_ii I succeeds, no eigenvalue is below
    -SINGULAR_TOL times the largest: P is semidefinite, the eigenvalues'
    verdict, at the price of a Cholesky. CVXQP1-3_M (n = 1000, no zero rows):
    0.13-0.14 s of eigenvalues against 0.02-0.03 s, most of the analysis.
    """
    factor, info = lapack.dpotrf(P, lower=1)
    cholesky_failed = info > 0
    if info == 0:
        anorm = np.abs(P).sum(axis=0).max()
        rcond, info = lapack.dpocon(factor, anorm, uplo="L")
        if info == 0 and rcond > SINGULAR_TOL:
            return False, 0.0
    zero = ~P.any(axis=1)
    if zero.any():
        curved = np.flatnonzero(~zero)
        return True, _definiteness(np.linalg.eigvalsh(P[np.ix_(curved, curved)]))[1]
    if cholesky_failed and _definite_when_shifted(P, SINGULAR_TOL):
        return True, 0.0
    return _definiteness(np.linalg.eigvalsh(P))


def _definite_when_shifted(P: np.ndarray, relative: float) -> bool:
    """Whether P + relative max_i P_ii I has a Cholesky factor (max_i P_ii <= lambda_max)."""
    shift = relative * float(P.diagonal().max(initial=0.0))
    return shift > 0.0 and cholesky(P + shift * np.eye(P.shape[0])) is not None


def normalize(
    P,
    q,
    G=None,
    h=None,
    A=None,
    b=None,
    lb=None,
    ub=None,
    curvature: tuple | None = None,
) -> BoxQP:
    """Check the arguments of a QP and return its canonical form.

    ``curvature`` is ``(qp.diag, qp.P, qp.singular, qp.nonconvexity)`` of an earlier result for
    the very same P: the analysis of P (an O(n^2) scan when it is dense) is
    then skipped.

    Raises
    ------
    ValueError
        Naming the argument, for NaN or inf in P, q, A, b or G, NaN in lb, ub
        or h, -inf in h, lb > ub, mismatched shapes, a non-symmetric or
        indefinite P.
    qpsolvers.ProblemError
        When only one of A and b (or G and h) is given.
    """
    if (A is None) != (b is None):
        raise ProblemError("A and b must be given together")
    if (G is None) != (h is None):
        raise ProblemError("G and h must be given together")
    q = _as_vector(q, "q", None)
    n = q.shape[0]
    if P is None:
        raise ValueError(f"P must be a matrix of shape ({n}, {n}), got None")
    shape = np.shape(P) if spa.issparse(P) or isinstance(P, np.ndarray) else None
    if shape is not None and len(shape) == 2 and shape[0] == shape[1] != n:
        # n is q's length: a P of another size is more likely q's mistake.
        raise ValueError(f"q has length {n}, but P has shape {shape}")
    stored = _stored_diagonal(P, n) if curvature is None else None
    if stored is not None:
        refuse_complex(P, "P")
        # The usual sparse diagonals, scipy.sparse.diags(p) in any of these
        # formats: no conversion.
        curvature = _diagonal_curvature(np.array(stored, dtype=float))
    else:
        P = _as_matrix(P, "P", (n, n), check_finite=False)
    if A is None:
        A = np.zeros((0, n))
        b = np.zeros(0)
    else:
        A = _as_matrix(A, "A", (None, n), check_finite=False)
        b = _as_vector(b, "b", A.shape[0])
    lb_ = _bound(lb, "lb", n, -np.inf)
    ub_ = _bound(ub, "ub", n, np.inf)
    fused = _lean is not None and isinstance(A, np.ndarray) and A.flags.c_contiguous
    if not (fused and _lean.vectors_valid(q, b, lb_, ub_, A)):
        _check_vectors(q, A, b, lb_, ub_)
    diag, dense, singular, nonconvexity = _curvature(P) if curvature is None else curvature
    if diag is not None and G is None and spa.issparse(A):
        entries = A.shape[0] * A.shape[1]
        if entries <= DENSE_A_MAX_ENTRIES and A.nnz >= DENSE_A_MIN_DENSITY * entries:
            A = A.toarray()
    given = (lb is not None, ub is not None)
    qp = BoxQP(diag, dense, q, A, b, lb_, ub_, *given, singular, nonconvexity=nonconvexity)
    return qp if G is None else _lift(qp, G, h)


def check_settings(settings: dict) -> None:
    """Raise ParamError for a setting of the wrong type or range, naming it.

    ``max_iter`` an integer of at least 1, ``tol`` a finite number above 0,
    ``eps_abs`` a finite number of at least 0 (NaN and infinity passed
    silently before: a NaN ``tol`` ended stalled, an infinite ``eps_abs``
    accepted any x), ``time_limit`` a number above 0 (infinity or None: no
    limit).
    """
    checks = (
        ("max_iter", 1, False, True),
        ("tol", 0.0, True, True),
        ("eps_abs", 0.0, False, True),
        ("time_limit", 0.0, True, False),
    )
    for name, low, strict, finite in checks:
        if name not in settings or (name == "time_limit" and settings[name] is None):
            continue
        value = settings[name]
        integral = name == "max_iter"
        kinds = (int, np.integer) if integral else (int, float, np.integer, np.floating)
        if isinstance(value, bool) or not isinstance(value, kinds):
            kind = "an integer" if integral else "a real number"
            raise ParamError(f"{name} must be {kind}, got {value!r}")
        try:
            is_finite = math.isfinite(value)
        except OverflowError:  # an int beyond float range
            raise ParamError(f"{name} must be within float range") from None
        in_range = value > low if strict else value >= low
        if not ((is_finite or not finite) and in_range):
            finite_ = "finite and " if finite and not integral else ""
            bound = f"{finite_}{'>' if strict else '>='} {low}"
            raise ParamError(f"{name} must be {bound}, got {value!r}")


def _check_vectors(q, A, b, lb, ub) -> None:
    """The value checks of :func:`normalize`, each naming its argument."""
    if not np.isfinite(q).all():
        raise ValueError("q contains NaN or infinite entries")
    _check_finite(A.data if spa.issparse(A) else A, "A")
    if not np.isfinite(b).all():
        raise ValueError("b contains NaN or infinite entries")
    for v, name in ((lb, "lb"), (ub, "ub")):
        if np.isnan(v).any():
            raise ValueError(f"{name} contains NaN")
    if np.isposinf(lb).any():
        raise ValueError("lb contains +inf")
    if np.isneginf(ub).any():
        raise ValueError("ub contains -inf")
    if (lb > ub).any():
        i = int(np.argmax(lb > ub))
        raise ValueError(f"lb > ub at index {i} ({lb[i]} > {ub[i]})")


def _lift(qp: BoxQP, G, h) -> BoxQP:
    """The problem in (x, s) with G x + W s = h, s >= 0 (rows with h = +inf dropped)."""
    n = qp.n
    G = _as_matrix(G, "G", (None, n))
    h = _as_vector(h, "h", G.shape[0])
    if np.isnan(h).any():
        raise ValueError("h contains NaN")
    if np.isneginf(h).any():
        raise ValueError("h contains -inf (an inequality no x satisfies)")
    kept = np.flatnonzero(np.isfinite(h))
    p = kept.size
    diag, dense = lift_curvature(qp.diag, qp.P, p)
    rows = G[kept]
    norms = row_norms(rows)
    weights = slack_weights(norms, h[kept])
    return BoxQP(
        diag,
        dense,
        np.concatenate([qp.q, np.zeros(p)]),
        lift_matrix(qp.A, rows, n, weights),
        np.concatenate([qp.b, h[kept]]),
        np.concatenate([qp.lb, np.zeros(p)]),
        np.concatenate([qp.ub, np.full(p, np.inf)]),
        qp.has_lb,
        qp.has_ub,
        singular=qp.singular or p > 0,
        ineq=Inequalities(G, h, kept, n, weights, rows, norms == 0.0),
        nonconvexity=qp.nonconvexity,
    )


def _bound(v, name: str, n: int, default: float) -> np.ndarray:
    return np.full(n, default) if v is None else _as_vector(v, name, n)
