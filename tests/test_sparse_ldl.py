"""The compiled sparse L D L' (``_sparse_ldl``) against dense solves, and its users."""

import numpy as np
import pytest
import scipy.sparse as spa
from hypothesis import given, settings
from hypothesis import strategies as st

from qpsolvers_partition import _alm_system, _sparse_schur
from qpsolvers_partition._alm_system import NewtonSystem
from qpsolvers_partition._sparse_schur import SparseGram, sparse_gram, sparse_gram_plan

_sparse_ldl = pytest.importorskip("qpsolvers_partition._sparse_ldl")


def upper(M) -> spa.csc_matrix:
    U = spa.triu(M, format="csc")
    U.sort_indices()
    return U


def quasi_definite(seed: int, n: int, m: int, density: float):
    """[[P + I, A'], [A, -I]] with a sparse P >= 0 and A."""
    P = spa.random(n, n, density, random_state=seed)
    P = P @ P.T + spa.eye(n)
    A = spa.random(m, n, density, random_state=seed + 1)
    return spa.csc_matrix(spa.bmat([[P, A.T], [A, -spa.eye(m)]]))


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 60),
    m=st.integers(0, 40),
    density=st.floats(0.0, 0.3),
)
def test_quasi_definite_solves_match_dense(seed, n, m, density):
    # Both kernels: the up-looking L D L' and the supernodal one.
    K = quasi_definite(seed, n, m, density)
    U = upper(K)
    b = np.random.default_rng(seed).standard_normal(n + m)
    expected = np.linalg.solve(K.toarray(), b)
    for factor in (
        _sparse_ldl.SymbolicLDL(U.indptr, U.indices).factor(U.indptr, U.indices, U.data),
        _supernodal(K).factor(K.indptr, K.indices, K.data, ldl=True),
    ):
        assert factor is not None
        # Inertia of a quasi-definite matrix: n positive pivots, m negative.
        assert factor.positive == n
        x = factor.solve(b)
        assert np.abs(x - expected).max() <= 1e-9 * (1.0 + np.abs(expected).max())


@pytest.mark.parametrize("seed", range(8))
def test_one_analysis_factors_every_free_set(seed):
    """S = A_F diag(w) A_F' for any free set F, from the analysis of A A'."""
    rng = np.random.default_rng(seed)
    m, n = 80, 240
    A = spa.random(m, n, 0.03, random_state=seed, format="csc")
    pattern = upper(abs(A) @ abs(A).T + spa.eye(m))
    symbolic = _sparse_ldl.SymbolicLDL(pattern.indptr, pattern.indices)
    for _ in range(5):
        w = rng.random(n) * (rng.random(n) < rng.uniform(0.1, 0.9))
        S = spa.csc_matrix(A @ spa.diags(w) @ A.T + 1e-3 * spa.eye(m))
        U = upper(S)
        assert U.nnz < pattern.nnz  # a pattern strictly inside the analysed one
        factor = symbolic.factor(U.indptr, U.indices, U.data)
        assert factor is not None and factor.positive == m
        # Pivots of a positive definite matrix are at least its smallest eigenvalue.
        assert factor.smallest >= 1e-3 * (1.0 - 1e-9)
        b = rng.standard_normal(m)
        assert np.abs(S @ factor.solve(b) - b).max() <= 1e-10 * (1.0 + np.abs(b).max())


def test_a_zero_pivot_gives_none():
    K = spa.csc_matrix(np.array([[1.0, 1.0], [1.0, 1.0]]))  # singular: second pivot 0
    U = upper(K)
    assert _sparse_ldl.SymbolicLDL(U.indptr, U.indices).factor(U.indptr, U.indices, U.data) is None
    assert _supernodal(K).factor(*_triangle(K), ldl=True) is None


def test_a_pattern_outside_the_analysis_is_refused():
    analysed = upper(spa.eye(3, format="csc"))
    symbolic = _sparse_ldl.SymbolicLDL(analysed.indptr, analysed.indices)
    full = spa.csc_matrix(np.array([[2.0, 1.0, 0.0], [1.0, 2.0, 0.0], [0.0, 0.0, 1.0]]))
    with pytest.raises(ValueError, match="analysed pattern"):
        symbolic.factor(*_triangle(upper(full)))
    lower = spa.csc_matrix(np.tril(full.toarray()))  # entries below the diagonal
    with pytest.raises(ValueError, match="analysed pattern"):
        symbolic.factor(*_triangle(lower))
    with pytest.raises(ValueError, match="analysed pattern"):
        symbolic.factor(np.array([0, 1]), np.array([0]), np.array([1.0]))
    factor = symbolic.factor(*_triangle(analysed))
    with pytest.raises(ValueError, match="entries"):
        factor.solve(np.ones(2))


def _triangle(U):
    return U.indptr, U.indices, U.data


def test_an_entry_whose_row_is_not_below_it_in_the_tree_is_refused():
    """A review's reproducer: (0, 1) is not analysed, and its walk up the tree
    misses column 1, which the factor would silently get wrong (residual 0.25)."""
    symbolic = _sparse_ldl.SymbolicLDL(np.array([0, 1, 2, 4, 7]), np.array([0, 1, 0, 2, 0, 2, 3]))
    indptr, indices = np.array([0, 1, 3, 4, 6]), np.array([0, 0, 1, 2, 0, 3])
    with pytest.raises(ValueError, match="analysed pattern"):
        symbolic.factor(indptr, indices, np.array([4.0, 1.0, 4.0, 4.0, 1.0, 4.0]))


@pytest.mark.parametrize(
    "indptr, indices, message",
    [
        ([0, 1, 10**9, 4], [0, 0, 1, 2], "indptr"),  # beyond the indices: reads out of bounds
        ([0, 2, 1, 3], [0, 0, 1], "indptr"),  # not monotone
        ([1, 2, 3, 4], [0, 1, 2, 3], "indptr"),  # not from 0
        ([0, 1, 2, 3], [0, 1, 2**32 + 2], "indices"),  # wraps to 2 as a C int
        ([0, 1, 2, 3], [0, -1, 2], "indices"),
    ],
)
def test_malformed_triangles_are_refused_before_the_kernel_reads_them(indptr, indices, message):
    dense = upper(spa.csc_matrix(np.full((3, 3), 1.0) + 3.0 * np.eye(3)))
    symbolic = _sparse_ldl.SymbolicLDL(dense.indptr, dense.indices)
    data = np.ones(max(len(indices), 4))
    with pytest.raises(ValueError, match=message):
        symbolic.factor(np.array(indptr), np.array(indices, dtype=np.int64), data)
    with pytest.raises(ValueError, match=message):
        _sparse_ldl.SymbolicLDL(np.array(indptr), np.array(indices, dtype=np.int64))


def test_duplicate_entries_are_summed():
    # (0, 2) stored twice, and the diagonal of column 1: scipy's convention, the sum.
    indptr, indices = np.array([0, 1, 3, 6]), np.array([0, 1, 1, 0, 0, 2])
    data = np.array([4.0, 2.0, 2.0, 0.5, 0.5, 4.0])
    symbolic = _sparse_ldl.SymbolicLDL(indptr, indices)
    factor = symbolic.factor(indptr, indices, data)
    K = np.array([[4.0, 0.0, 1.0], [0.0, 4.0, 0.0], [1.0, 0.0, 4.0]])
    b = np.array([1.0, 2.0, 3.0])
    assert np.abs(K @ factor.solve(b) - b).max() <= 1e-15


def test_a_cached_analysis_covers_an_a_with_the_same_stored_pattern(monkeypatch):
    """The plan's cache keys on A's stored pattern: an A whose stored zeros made
    products vanish must not leave an analysis too small for the next A."""
    rng = np.random.default_rng(0)
    m = 600
    rows = np.concatenate([np.arange(m - 1), np.arange(1, m), rng.integers(0, m, 80)])
    cols = np.concatenate([np.arange(m - 1), np.arange(m - 1), m - 1 + np.arange(80) // 2])
    full = spa.csc_matrix((rng.uniform(0.5, 2.0, rows.size), (rows, cols)), shape=(m, m + 39))
    full.sort_indices()
    zeros = full.copy()
    zeros.data[rng.choice(zeros.nnz, 60, replace=False)] = 0.0
    _sparse_schur._ORDERS.clear()
    try:
        first = sparse_gram_plan(zeros)
        second = sparse_gram_plan(full)
        assert first is not None and second.symbolic is first.symbolic  # the cached analysis
        w = rng.uniform(0.5, 2.0, full.shape[1])
        g = rng.standard_normal(m)
        # The kernel itself, not SuperLU's fallback, must take it.
        monkeypatch.setattr(spa.linalg, "splu", None)
        step = sparse_gram(second, w).factor().newton_step(g)
        S = full @ spa.diags(w) @ full.T
        assert np.abs(S @ step - g).max() <= 1e-12 * np.abs(g).max()
    finally:
        _sparse_schur._ORDERS.clear()


@pytest.mark.parametrize("seed", range(4))
def test_newton_system_directions_as_with_superlu(seed, monkeypatch):
    """The augmented Lagrangian's and the IPM's steps: same directions either way."""
    rng = np.random.default_rng(seed)
    n, m = 120, 50
    P = spa.random(n, n, 0.03, random_state=seed)
    P = spa.csc_matrix(P @ P.T)
    A = spa.random(m, n, 0.05, random_state=seed + 7, format="csc")
    extras = [np.concatenate([rng.uniform(0, 10, n), -rng.uniform(0.1, 10, m)]) for _ in range(4)]
    rhs = rng.standard_normal(n + m)

    def solves():
        system = NewtonSystem(P, A)
        out = []
        for extra in extras:
            assert system.factor(extra)
            out.append(system.solve(rhs))
        return out, system

    compiled, system = solves()
    assert system._symbolic is not None  # the kernel took the factorisations after the first
    monkeypatch.setattr(_alm_system, "SymbolicLDL", None)
    reference, system = solves()
    assert system._symbolic is None
    for a, b in zip(compiled, reference, strict=True):
        assert np.abs(a - b).max() <= 1e-9 * (1.0 + np.abs(b).max())


def test_sparse_schur_factors_with_the_kernel_as_with_superlu(monkeypatch):
    """The dual iteration's sparse S (many rows): same steps, the same singular verdicts."""
    from problems import staircase_rows

    rng = np.random.default_rng(3)
    A = staircase_rows(600, 602, rng)
    w = rng.uniform(0.5, 2.0, A.shape[1])
    # Rows 100 and 101 left with variable 101 alone: S has rank one less.
    rank_lost = w.copy()
    rank_lost[[100, 102, 103]] = 0.0
    g = rng.standard_normal(A.shape[0])
    steps = []
    for kernel in (_sparse_schur.SymbolicLDL, None):
        monkeypatch.setattr(_sparse_schur, "SymbolicLDL", kernel)
        _sparse_schur._ORDERS.clear()
        plan = sparse_gram_plan(A)
        assert plan is not None and (plan.symbolic is None) == (kernel is None)
        S = sparse_gram(plan, w)
        system = S.factor()
        steps.append(None if system is None else system.newton_step(g))
        assert isinstance(S, SparseGram)
        assert sparse_gram(plan, rank_lost).factor() is None
    _sparse_schur._ORDERS.clear()
    assert steps[0] is not None and steps[1] is not None
    assert np.abs(steps[0] - steps[1]).max() <= 1e-9 * (1.0 + np.abs(steps[1]).max())


def test_long_columns_take_the_supernodal_ldl(monkeypatch):
    """The up-looking kernel has no supernodes: on factors with long columns
    (flops per entry of L) it was up to 2x slower than SuperLU's supernodal LU
    (a review, random sparse KKT matrices with 500k-900k entries in L); there
    the supernodal L D L' factors K, with SuperLU's directions."""
    banded = upper(spa.diags([1.0, 4.0, 1.0], [-1, 0, 1], shape=(200, 200), format="csc"))
    symbolic = _sparse_ldl.SymbolicLDL(banded.indptr, banded.indices)
    assert not symbolic.supernodal
    dense = upper(spa.csc_matrix(np.ones((700, 700)) + 700.0 * np.eye(700)))
    symbolic = _sparse_ldl.SymbolicLDL(dense.indptr, dense.indices)
    assert symbolic.flops > 300 * symbolic.nnz and symbolic.supernodal
    P = spa.csc_matrix(np.ones((600, 600)) + 600.0 * np.eye(600))  # flops / nnz(L) ~ 400
    A = spa.csc_matrix(np.ones((1, 600)))
    extra = np.concatenate([np.ones(600), [-1.0]])
    rhs = np.random.default_rng(0).standard_normal(601)
    solves = []
    for kernel in (_alm_system.SymbolicLDL, None):
        monkeypatch.setattr(_alm_system, "SymbolicLDL", kernel)
        system = NewtonSystem(P, A)
        assert system.factor(extra) and system.factor(extra)  # the second in the kept order
        assert isinstance(system._symbolic, _sparse_ldl.SupernodalCholesky) == (kernel is not None)
        solves.append(system.solve(rhs))
    assert np.abs(solves[0] - solves[1]).max() <= 1e-12 * np.abs(solves[1]).max()


def _supernodal(M):
    """The supernodal analysis of M's pattern (M symmetric, CSC)."""
    U = upper(M)
    return _sparse_ldl.SupernodalCholesky(
        _sparse_ldl.SymbolicLDL(U.indptr, U.indices), U.indptr, U.indices
    )


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), m=st.integers(1, 80), density=st.floats(0.0, 0.3))
def test_supernodal_solves_match_dense_for_every_free_set(seed, m, density):
    # S = A_F diag(w) A_F' + c I for several free sets, from one analysis of A A'.
    rng = np.random.default_rng(seed)
    n = 3 * m
    A = spa.random(m, n, density, random_state=seed, format="csc")
    analysis = _supernodal(spa.csc_matrix(abs(A) @ abs(A).T + spa.eye(m)))
    for _ in range(3):
        w = rng.random(n) * (rng.random(n) < rng.uniform(0.1, 1.0))
        S = spa.csc_matrix(A @ spa.diags(w) @ A.T + rng.uniform(1e-3, 1.0) * spa.eye(m))
        factor = analysis.factor(S.indptr, S.indices, S.data)
        assert factor is not None and factor.positive == m
        assert factor.smallest >= S.diagonal().min() * 1e-12
        b = rng.standard_normal(m)
        expected = np.linalg.solve(S.toarray(), b)
        assert np.abs(factor.solve(b) - expected).max() <= 1e-9 * (1.0 + np.abs(expected).max())
        # Entries above the diagonal are not read: the lower triangle alone gives the same.
        lower = spa.tril(S, format="csc")
        again = analysis.factor(lower.indptr, lower.indices, lower.data)
        assert np.array_equal(again.solve(b), factor.solve(b))


def test_supernodes_group_columns_with_nested_rows():
    # A dense block factors as one supernode; a diagonal matrix as one per column.
    assert _supernodal(spa.csc_matrix(np.ones((30, 30)) + 30.0 * np.eye(30))).supernodes == 1
    assert _supernodal(spa.eye(30, format="csc")).supernodes == 30


def test_supernodal_refuses_indefinite_matrices_and_outside_patterns():
    indefinite = spa.csc_matrix(np.array([[1.0, 2.0], [2.0, 1.0]]))
    analysis = _supernodal(indefinite)
    assert analysis.factor(indefinite.indptr, indefinite.indices, indefinite.data) is None
    diagonal = _supernodal(spa.eye(3, format="csc"))
    full = spa.csc_matrix(np.array([[2.0, 1.0, 0.0], [1.0, 2.0, 0.0], [0.0, 0.0, 1.0]]))
    with pytest.raises(ValueError, match="analysed pattern"):
        diagonal.factor(full.indptr, full.indices, full.data)
    factor = diagonal.factor(*_triangle(spa.csc_matrix(2.0 * spa.eye(3))))
    assert np.abs(factor.solve(np.ones(3)) - 0.5).max() <= 1e-15
    with pytest.raises(ValueError, match="entries"):
        factor.solve(np.ones(2))


def test_sparse_schur_takes_supernodes_where_columns_are_long(monkeypatch):
    """A 2-D grid's rows (CONT-like): S's factor has long columns, the supernodal
    Cholesky takes it, with SuperLU's steps and singular verdicts."""
    k = 40
    T = spa.diags([-1.0, 2.0, -1.0], [-1, 0, 1], shape=(k, k))
    grid = spa.kron(T, spa.eye(k)) + spa.kron(spa.eye(k), T)
    A = spa.csc_matrix(spa.hstack([grid, spa.eye(k * k)]))  # a control per row
    rng = np.random.default_rng(0)
    w = rng.uniform(0.5, 2.0, A.shape[1])
    g = rng.standard_normal(A.shape[0])
    _sparse_schur._ORDERS.clear()
    try:
        plan = sparse_gram_plan(A)
        assert isinstance(plan.symbolic, _sparse_ldl.SupernodalCholesky)
        supernodal = sparse_gram(plan, w).factor().newton_step(g)
        monkeypatch.setattr(_sparse_schur, "SymbolicLDL", None)
        _sparse_schur._ORDERS.clear()
        plan = sparse_gram_plan(A)
        assert plan.symbolic is None
        reference = sparse_gram(plan, w).factor().newton_step(g)
        assert np.abs(supernodal - reference).max() <= 1e-9 * (1.0 + np.abs(reference).max())
    finally:
        _sparse_schur._ORDERS.clear()


def test_supernodal_ldl_of_a_wide_dense_panel():
    # One supernode of 130 columns: its diagonal block factored in blocks.
    rng = np.random.default_rng(5)
    B = rng.standard_normal((90, 90))
    A = rng.standard_normal((40, 90))
    K = spa.csc_matrix(np.block([[B @ B.T + np.eye(90), A.T], [A, -np.eye(40)]]))
    analysis = _supernodal(K)
    assert analysis.supernodes == 1
    factor = analysis.factor(K.indptr, K.indices, K.data, ldl=True)
    assert factor.positive == 90
    b = rng.standard_normal(130)
    expected = np.linalg.solve(K.toarray(), b)
    assert np.abs(factor.solve(b) - expected).max() <= 1e-9 * (1.0 + np.abs(expected).max())


def test_relaxed_supernodes_merge_a_chain_and_solve_it():
    # A tridiagonal matrix: no two columns share their rows (no fundamental
    # supernode wider than one column), but each column's parent is the next
    # one, so relaxed supernodes of up to 16 columns form, explicit zeros inside.
    m = 200
    S = spa.diags([-1.0, 4.0, -1.0], [-1, 0, 1], shape=(m, m), format="csc")
    analysis = _supernodal(S)
    assert analysis.supernodes <= m // 8
    b = np.random.default_rng(1).standard_normal(m)
    for ldl in (False, True):
        x = analysis.factor(S.indptr, S.indices, S.data, ldl).solve(b)
        assert np.abs(S @ x - b).max() <= 1e-13


def test_a_postorder_keeps_the_fill_and_puts_children_before_parents():
    m = 300
    B = spa.random(m, m, 0.01, random_state=2)
    S = upper(spa.csc_matrix(B @ B.T + spa.eye(m)))
    symbolic = _sparse_ldl.SymbolicLDL(S.indptr, S.indices)
    post = symbolic.postorder()
    assert np.array_equal(np.sort(post), np.arange(m))
    permuted = upper(spa.csc_matrix(B @ B.T + spa.eye(m))[post][:, post])
    again = _sparse_ldl.SymbolicLDL(permuted.indptr, permuted.indices)
    assert again.nnz == symbolic.nnz and again.flops == symbolic.flops
    # Each subtree's columns are now consecutive and end at its root: the
    # reordered tree is its own postorder.
    assert np.array_equal(again.postorder(), np.arange(m))


def test_an_analysis_of_another_pattern_is_refused():
    # A review's reproducer: the walks up the diagonal pattern's (empty) tree
    # left it and wrote out of bounds.
    diagonal = spa.eye(3, format="csc")
    symbolic = _sparse_ldl.SymbolicLDL(diagonal.indptr, diagonal.indices)
    full = upper(spa.csc_matrix(np.ones((3, 3)) + 3.0 * np.eye(3)))
    with pytest.raises(ValueError, match="analysis"):
        _sparse_ldl.SupernodalCholesky(symbolic, full.indptr, full.indices)


def test_nan_pivots_give_no_factor():
    # dpotrf lets a NaN pivot through; neither kernel may return a factor of NaNs.
    M = spa.csc_matrix(np.array([[np.nan, 1.0], [1.0, 4.0]]))
    U = upper(M)
    assert _supernodal(M).factor(M.indptr, M.indices, M.data) is None
    assert _supernodal(M).factor(M.indptr, M.indices, M.data, ldl=True) is None
    assert _sparse_ldl.SymbolicLDL(U.indptr, U.indices).factor(*_triangle(U)) is None


def test_a_panel_wider_than_a_cholesky_block():
    # 300 columns in one supernode: dpotrf on blocks of 256 (OpenBLAS's own
    # dpotrf crashed on a 20,000-column matrix here), the rest by dtrsm and dgemm.
    rng = np.random.default_rng(7)
    B = rng.standard_normal((300, 300))
    S = spa.csc_matrix(B @ B.T + 300.0 * np.eye(300))
    analysis = _supernodal(S)
    assert analysis.supernodes == 1
    factor = analysis.factor(S.indptr, S.indices, S.data)
    b = rng.standard_normal(300)
    expected = np.linalg.solve(S.toarray(), b)
    assert np.abs(factor.solve(b) - expected).max() <= 1e-10 * np.abs(expected).max()
