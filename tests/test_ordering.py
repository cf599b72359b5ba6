"""The approximate minimum degree order (``_ordering``) and its users."""

import numpy as np
import pytest
import scipy.sparse as spa
from hypothesis import given, settings
from hypothesis import strategies as st

from qpsolvers_partition import _alm_system, _kkt, _sparse_schur
from qpsolvers_partition._alm_system import NewtonSystem

_ordering = pytest.importorskip("qpsolvers_partition._ordering")
_sparse_ldl = pytest.importorskip("qpsolvers_partition._sparse_ldl")
amd = _ordering.approximate_minimum_degree


def symmetric(M) -> spa.csc_matrix:
    """The structure of M + M' (diagonal included), sorted, without duplicates."""
    M = abs(spa.csc_matrix(M))
    S = spa.csc_matrix(M + M.T + spa.eye(M.shape[0]))
    S.data[:] = 1.0
    S.sort_indices()
    return S


def factor_entries(S: spa.csc_matrix, order: np.ndarray) -> int:
    """The entries of L below its diagonal for the symmetric pattern S eliminated in ``order``."""
    T = spa.triu(S[order][:, order], format="csc")
    T.sort_indices()
    return _sparse_ldl.SymbolicLDL(T.indptr, T.indices).nnz


def is_permutation(order: np.ndarray, n: int) -> bool:
    return order.shape == (n,) and np.array_equal(np.sort(order), np.arange(n))


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(0, 80), density=st.floats(0.0, 0.5))
def test_the_order_is_a_permutation_of_every_node(seed, n, density):
    S = symmetric(spa.random(n, n, density, random_state=seed)) if n else spa.csc_matrix((0, 0))
    order = amd(S.indptr, S.indices)
    assert is_permutation(order, n)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 200))
def test_a_tree_is_ordered_without_fill(seed, n):
    # A tree has an elimination order without fill (leaves first), and each
    # leaf has the least degree: minimum degree finds one.
    rng = np.random.default_rng(seed)
    parents = np.array([rng.integers(0, i) for i in range(1, n)])
    edges = spa.coo_matrix((np.ones(n - 1), (np.arange(1, n), parents)), shape=(n, n))
    S = symmetric(edges)
    order = amd(S.indptr, S.indices)
    assert is_permutation(order, n)
    assert factor_entries(S, order) == n - 1


def test_a_dense_row_goes_last_and_leaves_an_arrow_without_fill():
    # An arrow: node 0 joined to all others, a path among them. Eliminated
    # first it would fill everything; last, nothing beyond the pattern.
    n = 400
    path = spa.diags([np.ones(n - 2)], [1], shape=(n - 1, n - 1))
    S = symmetric(spa.bmat([[spa.csc_matrix((1, 1)), np.ones((1, n - 1))], [None, path]]))
    order = amd(S.indptr, S.indices)
    assert is_permutation(order, n)
    assert order[-1] == 0
    assert factor_entries(S, order) == (S.nnz - n) // 2


def test_a_grid_fills_far_less_than_in_its_natural_order():
    # A 40 x 40 grid Laplacian: its band order fills about k^3 entries,
    # a minimum degree order about k^2 log k (19,171 against 62,439).
    k = 40
    line = spa.diags([np.ones(k - 1), np.ones(k - 1)], [-1, 1])
    S = symmetric(spa.kronsum(line, line))
    order = amd(S.indptr, S.indices)
    assert is_permutation(order, k * k)
    assert factor_entries(S, order) * 2 < factor_entries(S, np.arange(k * k))


def test_an_unsymmetric_pattern_still_gives_a_permutation():
    # Callers pass symmetric patterns; one that is not must not crash or loop.
    M = spa.random(60, 60, 0.1, random_state=3, format="csc")
    M.data[:] = 1.0
    M.sort_indices()
    assert is_permutation(amd(M.indptr, M.indices), 60)


def test_repeated_entries_count_once():
    # Outside the contract, but once wrote past the degree lists (a review's
    # fuzz): column 0 lists node 1 sixteen times, a degree of 16 for n = 2.
    order = amd(np.array([0, 16, 17]), np.array([1] * 16 + [0]))
    assert is_permutation(order, 2)
    n = 60
    indices = np.concatenate([[(i + 1) % n] * 70 for i in range(n)])
    assert is_permutation(amd(np.arange(0, 70 * n + 1, 70), indices), n)


def test_lists_that_drop_nothing_move_out_of_place_within_the_workspace():
    # An unsymmetric pattern (a review's reproducer) whose lists keep every
    # entry after a step: once copied past the end of the workspace. A clique
    # of 40, and two hubs, each listing 30 nodes that list the clique only.
    clique, targets = 40, 30
    columns = [[j for j in range(clique) if j != i] for i in range(clique)]
    for _ in range(2):
        first = len(columns) + 1
        columns.append(list(range(first, first + targets)))
        columns += [list(range(clique)) for _ in range(targets)]
    indptr = np.concatenate([[0], np.cumsum([len(c) for c in columns])])
    for _ in range(20):
        assert is_permutation(amd(indptr, np.concatenate(columns)), len(columns))


@pytest.mark.parametrize(
    "indptr, indices, message",
    [
        ([1, 2], [0], "rise from 0"),
        ([0, 1, 0], [1], "must not decrease"),
        ([0, 1, 2], [0, 5], r"\[0, 2\)"),
    ],
)
def test_a_malformed_pattern_is_refused(indptr, indices, message):
    with pytest.raises(ValueError, match=message):
        amd(np.array(indptr), np.array(indices))


def test_no_second_opinion_on_a_dense_factor(monkeypatch):
    # Where L is dense, MMD works on a near-dense graph for orders that agree.
    pattern = symmetric(spa.random(300, 300, 0.05, random_state=2)) + 300 * spa.eye(300)
    pattern = spa.csc_matrix(pattern)
    calls = []
    monkeypatch.setattr(_sparse_schur, "SECOND_OPINION_FLOPS", 0.0)
    monkeypatch.setattr(_sparse_schur.spla, "spilu", lambda *a, **k: calls.append(1))
    order, analysis = _sparse_schur.fill_reducing_order(pattern)
    assert analysis.nnz > _sparse_schur.SECOND_OPINION_MAX_DENSITY * 300 * 300 / 2
    assert is_permutation(order, 300) and calls == []


def test_the_second_opinion_keeps_the_order_with_fewer_flops(monkeypatch):
    # A heavy factor for its pattern (a grid's A A'): SuperLU's minimum degree
    # is also tried, and the cheaper of the two analyses kept.
    k = 30
    line = spa.diags([np.ones(k - 1), np.ones(k - 1)], [-1, 1])
    grid = spa.kronsum(line, line)
    # As symmetric_analysis passes it: a dominant diagonal, for SuperLU.
    pattern = spa.csc_matrix(symmetric(grid @ grid) + k * k * spa.eye(k * k))
    monkeypatch.setattr(_sparse_schur, "SECOND_OPINION_FLOPS", 0.0)
    order, analysis = _sparse_schur.fill_reducing_order(pattern)
    monkeypatch.setattr(_sparse_schur, "SECOND_OPINION_FLOPS", np.inf)
    own, own_analysis = _sparse_schur.fill_reducing_order(pattern)
    assert is_permutation(order, k * k) and is_permutation(own, k * k)
    assert analysis.flops <= own_analysis.flops


def test_a_large_newton_system_is_ordered_and_factored_without_superlu(monkeypatch):
    # From LDL_FIRST_MIN rows the first factorisation is the compiled one in
    # the approximate minimum degree order; its solve is K's.
    rng = np.random.default_rng(0)
    n, m = 3000, 1200
    P = spa.diags(rng.uniform(1.0, 2.0, n), format="csc")
    A = spa.random(m, n, 3.0 / n, random_state=1, format="csc")
    assert n + m >= _kkt.LDL_FIRST_MIN
    calls = []
    monkeypatch.setattr(_alm_system.spla, "splu", lambda *args, **kwargs: calls.append(1) or None)
    system = NewtonSystem(P, A)
    extra = np.concatenate([rng.uniform(0.1, 1.0, n), -rng.uniform(0.5, 2.0, m)])
    assert system.factor(extra)
    assert calls == []
    K = spa.bmat([[P + spa.diags(extra[:n]), A.T], [A, spa.diags(extra[n:])]], format="csc")
    b = rng.standard_normal(n + m)
    x = system.solve(b)
    assert np.abs(K @ x - b).max() <= 1e-10 * (1.0 + np.abs(b).max())
