"""The compiled kernel (``_lean.pyx``) against its numpy reference."""

from __future__ import annotations

import numpy as np
import pytest
import qpsolvers
from hypothesis import example, given
from hypothesis import strategies as st
from problems import qpsolvers_kkt_rel, random_problem, solve
from test_muscles import _full_body_poses, as_problem

from comparisons.corpora.synthetic import muscle_problem
from qpsolvers_partition import _newton, _residuals, _validation
from qpsolvers_partition._active_set import Settings, solve_dual
from qpsolvers_partition._validation import normalize

lean = pytest.importorskip("qpsolvers_partition._lean", reason="compiled kernel not built")


def _solve_both(problem, monkeypatch):
    """solve_dual with the kernel, then with the numpy loop."""
    qp = normalize(*problem.unpack())
    compiled = solve_dual(qp, Settings())
    with monkeypatch.context() as patch:
        patch.setattr(_newton, "_lean", None)
        reference = solve_dual(qp, Settings())
    return compiled, reference


@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 40),
    m=st.integers(1, 8),
    load=st.sampled_from([0.1, 1.0, 10.0]),
    fixed=st.integers(0, 3),
    infinite=st.sampled_from([0.0, 0.3]),
)
# Found by the stress profile: with 5 free variables for 6 rows, rounding of
# the downdates lifted S's last pivot above the rank test; the kernel's y went
# to 1e12 and the solve ended "stalled". S is now singular by counting.
@example(seed=45362, n=9, m=6, load=0.1, fixed=0, infinite=0.0)
def test_kernel_and_numpy_loop_agree(seed, n, m, load, fixed, infinite):
    """Both paths reach the solution, to the accuracy the solver promises.

    Both stop at the same row tolerance (1e-12 relative), which fixes x only
    to that tolerance times the conditioning of the final KKT system: seen
    3.5e-10 apart on an n = 6, m = 3 problem with three pinned variables,
    where the kernel's x was 1.6e-11 from DAQP's. So: the same status, both
    points KKT to 1e-9 by qpsolvers' own residuals, and x within the 1e-8 the
    property tests demand against peers.
    """
    problem = random_problem(seed, n, min(m, n), load=load, fixed=fixed, infinite=infinite)
    compiled = solve(problem)
    with pytest.MonkeyPatch.context() as monkeypatch:
        monkeypatch.setattr(_newton, "_lean", None)
        reference = solve(problem)
    assert compiled.extras["status"] == reference.extras["status"]
    if reference.found:
        assert qpsolvers_kkt_rel(compiled) <= 1e-9
        assert qpsolvers_kkt_rel(reference) <= 1e-9
        scale = 1.0 + np.abs(reference.x).max()
        np.testing.assert_allclose(compiled.x, reference.x, rtol=0, atol=1e-8 * scale)


def test_kernel_takes_the_same_steps_on_muscle_problems(monkeypatch):
    for load in ("light", "heavy", "near_limit"):
        problem = as_problem(muscle_problem(0, load))
        compiled, reference = _solve_both(problem, monkeypatch)
        assert compiled.status == reference.status == "optimal"
        assert compiled.iterations == reference.iterations
        np.testing.assert_allclose(compiled.x, reference.x, rtol=0, atol=1e-12)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_kernel_line_search_takes_the_same_steps(seed, monkeypatch):
    # The kernel's trial points on the line are O(n) each (from q + A'y and
    # A' step); the globalised iteration's line search evaluates A itself.
    problem = as_problem(muscle_problem(seed, "near_limit"))
    compiled, reference = _solve_both(problem, monkeypatch)
    assert compiled.status == reference.status == "optimal"
    assert "line_search" in compiled.safeguards
    assert compiled.iterations == reference.iterations
    np.testing.assert_allclose(compiled.x, reference.x, rtol=0, atol=1e-12)


@pytest.mark.parametrize("seed", range(6))
def test_kernel_reports_the_partition_of_the_numpy_loop(seed):
    # The kernel returns the converged point's fixed sets itself; pinned
    # variables (lb = ub) count as lower, infinite bounds never fix.
    problem = random_problem(seed, 30, 6, load=10.0, fixed=3, infinite=0.3)
    compiled = solve(problem)
    with pytest.MonkeyPatch.context() as monkeypatch:
        monkeypatch.setattr(_newton, "_lean", None)
        reference = solve(problem)
    assert compiled.found and reference.found
    assert compiled.extras["active_set"] == reference.extras["active_set"]
    pinned = np.flatnonzero(problem.lb == problem.ub)
    assert set(pinned) <= set(compiled.extras["active_set"].lb_indices)
    assert compiled.extras["active_set"].ub_indices  # load 10 puts some at ub


def _solve_in_formats(problem, sparse_factor: bool = False) -> tuple:
    """The solution with the kernel on A's compressed columns, then on the dense array.

    With ``sparse_factor`` the first factors S sparse whatever its size.
    """
    found = []
    for density in (1.0, 0.0):  # every A compressed, then every A dense
        with pytest.MonkeyPatch.context() as monkeypatch:
            monkeypatch.setattr(lean, "SPARSE_DENSITY", density)
            if sparse_factor:
                monkeypatch.setattr(_newton, "SPARSE_FACTOR_ROWS", 1)
                monkeypatch.setattr(_newton, "SPARSE_FACTOR_FILL", 1.0)
            found.append(solve(problem))
    return tuple(found)


@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 40),
    m=st.integers(1, 8),
    load=st.sampled_from([0.1, 1.0, 10.0]),
    kept=st.sampled_from([0.05, 0.2, 0.5, 1.0]),
    sparse_factor=st.booleans(),
)
def test_compressed_and_dense_columns_agree(seed, n, m, load, kept, sparse_factor):
    """The kernel on A's compressed columns and on the dense array: the same answers.

    A keeps each entry with probability ``kept`` (columns and rows of zeros
    included); with ``sparse_factor`` the compressed solve factors S by the
    sparse Cholesky at any size (by default only from 48 rows). Rounding
    differs between the two (entry by entry against BLAS), so: the same
    status, both KKT to 1e-9, x within 1e-8.
    """
    problem = random_problem(seed, n, min(m, n), load=load)
    mask = np.random.default_rng(seed).random(problem.A.shape) < kept
    problem.A = np.where(mask, problem.A, 0.0)
    compressed, dense = _solve_in_formats(problem, sparse_factor)
    assert compressed.extras["status"] == dense.extras["status"]
    if dense.found:
        assert qpsolvers_kkt_rel(compressed) <= 1e-9 and qpsolvers_kkt_rel(dense) <= 1e-9
        scale = 1.0 + np.abs(dense.x).max()
        np.testing.assert_allclose(compressed.x, dense.x, rtol=0, atol=1e-8 * scale)


@pytest.mark.parametrize("delta", [1e-6, 1e-2])
def test_compressed_columns_at_capacity(delta, monkeypatch):
    # A full-body pose 71 x 416 (7.5 % of A nonzero: compressed by default,
    # and S factored sparse, L with 724 entries) with torques delta inside
    # capacity: the same answer as on dense A with S factored dense.
    analyses = []
    original = _newton._sparse_factor
    monkeypatch.setattr(
        _newton, "_sparse_factor", lambda *a: analyses.append(original(*a)) or analyses[-1]
    )
    from comparisons.bench import at_capacity

    problem = at_capacity(_full_body_poses()[0], delta, 0)
    compressed, dense = _solve_in_formats(problem)
    assert len(analyses[0]) == 8 and analyses[1] == ()  # S factored sparse, then dense
    assert compressed.found and dense.found
    assert qpsolvers_kkt_rel(compressed) <= 1e-12 and qpsolvers_kkt_rel(dense) <= 1e-12
    np.testing.assert_allclose(compressed.x, dense.x, rtol=0, atol=1e-9)


def _review_problem(seed: int, scale: float):
    """A review's random problem (diagonal P, sparse A, a box), its objective times ``scale``."""
    rng = np.random.default_rng(seed)
    m, n = int(rng.integers(1, 80)), int(rng.integers(1, 200))
    density = rng.choice([0.02, 0.05, 0.1, 0.3, 0.6])
    A = rng.standard_normal((m, n)) * (rng.random((m, n)) < density)
    kind = rng.integers(0, 8)
    assert kind in (0, 4, 7)  # the review's other variants change A or the bounds
    p = 10.0 ** rng.uniform(-3, 3, n) if kind != 4 else 10.0 ** rng.uniform(-8, 8, n)
    q = rng.standard_normal(n) * 10
    lb, ub = -rng.random(n), rng.random(n)
    b = A @ np.clip(rng.standard_normal(n), np.maximum(lb, -1), np.minimum(ub, 1))
    if kind == 7:  # rows moved off the box's image, feasible or not
        b = b + rng.standard_normal(m) * 0.5
    return qpsolvers.Problem(np.diag(p * scale), q * scale, A=A, b=b, lb=lb, ub=ub)


@pytest.mark.parametrize("compiled", [True, False])
def test_a_tiny_objective_keeps_its_minimiser(compiled, monkeypatch):
    # A review's problem (45 x 161) with P and q times 1e-9: the same
    # minimiser. The last piece's refinement (the kernel's, and the numpy
    # polish) tested the fixed multipliers' signs against |c_j| + 1 and
    # stationarity against max(1, terms): absolute once the objective is
    # below 1, so a piece with a multiplier of the wrong sign (x at ub,
    # z_box < 0) passed, x 0.3 from the minimiser, reported optimal.
    if not compiled:
        monkeypatch.setattr(_newton, "_lean", None)
    one, tiny = (solve(_review_problem(76, scale)) for scale in (1.0, 1e-9))
    assert one.found and tiny.found
    np.testing.assert_allclose(tiny.x, one.x, rtol=0, atol=1e-9)
    lb, ub = tiny.problem.lb, tiny.problem.ub
    assert np.all(tiny.x[tiny.z_box < 0] == lb[tiny.z_box < 0])
    assert np.all(tiny.x[tiny.z_box > 0] == ub[tiny.z_box > 0])


def test_kernel_products_in_many_column_blocks(monkeypatch):
    # 2,000 x 40 entries: the products with A run in ten blocks of columns.
    problem = as_problem(muscle_problem(1, "heavy", 2000, 40))
    compiled, reference = _solve_both(problem, monkeypatch)
    assert compiled.status == reference.status == "optimal"
    np.testing.assert_allclose(compiled.x, reference.x, rtol=0, atol=1e-10)


@pytest.mark.parametrize("n", [0, 1, 2, 7, 64])
def test_offdiagonal_scan_matches_numpy(n):
    rng = np.random.default_rng(n)
    P = np.diag(rng.uniform(1.0, 2.0, n))
    assert not lean.offdiagonal_nonzero(P)
    if n < 2:
        return
    for value in (1e-300, -3.0, np.nan, np.inf):
        Q = P.copy()
        Q[rng.integers(n), (rng.integers(n - 1) + 1) % n] = value
        Q[np.diag_indices(n)] = P.diagonal()
        expected = bool(Q[~np.eye(n, dtype=bool)].any()) or np.isnan(Q).any()
        assert lean.offdiagonal_nonzero(Q) == expected
    Q = P.copy()
    Q[0, 1] = -0.0  # a zero
    assert not lean.offdiagonal_nonzero(Q)


@pytest.mark.parametrize("n", [2, 3, 5, 9])
def test_offdiagonal_scan_sees_every_position(n):
    # The scan reads the flat array in runs between diagonal entries, four
    # entries at a time: every off-diagonal position, tails included.
    P = np.diag(np.arange(1.0, n + 1.0))
    for i in range(n):
        for j in range(n):
            if i != j:
                Q = P.copy()
                Q[i, j] = 5e-324  # the smallest subnormal
                assert lean.offdiagonal_nonzero(Q), (i, j)


def test_offdiagonal_scan_refuses_a_non_square_array():
    with pytest.raises(ValueError, match="square"):
        lean.offdiagonal_nonzero(np.zeros((3, 2)))


def test_offdiagonal_scan_and_fallback_agree_on_views(monkeypatch):
    P = np.diag(np.arange(1.0, 7.0))[::1, ::1].T  # a Fortran-ordered view
    assert not _validation._offdiagonal_nonzero(P)
    monkeypatch.setattr(_validation, "_lean", None)
    assert not _validation._offdiagonal_nonzero(P)
    P = P.copy()
    P[2, 4] = 1.0
    assert _validation._offdiagonal_nonzero(P)


def test_kkt_terms_match_numpy(monkeypatch):
    for seed in range(20):
        problem = random_problem(seed, 25, 5, load=5.0, infinite=0.2)
        compiled = solve(problem)
        with monkeypatch.context() as patch:
            patch.setattr(_residuals, "_lean", None)
            reference = solve(problem)
        assert compiled.found and reference.found
        np.testing.assert_array_equal(compiled.z_box, reference.z_box)
        # Residuals are at rounding level, summed in another order: equal to
        # rounding of the terms they are made of (|b'y|, |q'x| ~ 1 to 100).
        for key, value in reference.extras["kkt"].items():
            assert compiled.extras["kkt"][key] == pytest.approx(value, rel=1e-12, abs=1e-12)
        assert compiled.obj == pytest.approx(reference.obj, rel=1e-14)


def test_non_contiguous_inputs():
    base = random_problem(3, 30, 4, load=3.0)
    expected = solve(base)
    wide = np.zeros((base.A.shape[0], 2 * base.A.shape[1]))
    wide[:, ::2] = base.A
    strided = type(base)(
        base.P,
        np.repeat(base.q, 2)[::2],
        A=np.asfortranarray(wide[:, ::2]),
        b=base.b,
        lb=np.repeat(base.lb, 2)[::2],
        ub=np.repeat(base.ub, 2)[::2],
    )
    got = solve(strided)
    assert got.found
    np.testing.assert_allclose(got.x, expected.x, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", ["q", "b", "lb", "ub", "A"])
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_fused_vector_check_agrees_with_numpy(name, value):
    rng = np.random.default_rng(0)
    n, m = 6, 3
    data = {
        "q": rng.standard_normal(n),
        "b": rng.standard_normal(m),
        "lb": np.full(n, -1.0),
        "ub": np.full(n, 1.0),
        "A": rng.standard_normal((m, n)),
    }
    assert lean.vectors_valid(data["q"], data["b"], data["lb"], data["ub"], data["A"])
    data[name].flat[2] = value
    args = (data["q"], data["A"], data["b"], data["lb"], data["ub"])
    try:
        _validation._check_vectors(*args)
        valid = True
    except ValueError:
        valid = False
    assert lean.vectors_valid(data["q"], data["b"], data["lb"], data["ub"], data["A"]) == valid
