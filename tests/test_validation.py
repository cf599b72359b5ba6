"""Bad input: a clear error naming the argument, before any numerical work."""

import numpy as np
import pytest
import qpsolvers
from problems import kkt_rel, solve
from qpsolvers import ParamError

N = 4


def base(**overrides):
    args = dict(
        P=np.eye(N),
        q=np.ones(N),
        A=np.ones((1, N)),
        b=np.array([1.0]),
        lb=np.zeros(N),
        ub=np.ones(N),
    )
    args.update(overrides)
    return args


def run(**overrides):
    args = base(**overrides)
    problem = qpsolvers.Problem(**args)
    return solve(problem)


@pytest.mark.parametrize("name", ["P", "q", "A", "b"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_data(name, bad):
    value = base()[name].copy()
    value.flat[0] = bad
    with pytest.raises(ValueError, match=rf"^{name} contains NaN or infinite"):
        run(**{name: value})


@pytest.mark.parametrize("name", ["lb", "ub"])
def test_nan_bound(name):
    value = base()[name].copy()
    value[1] = np.nan
    with pytest.raises(ValueError, match=rf"^{name} contains NaN"):
        run(**{name: value})


def test_wrong_infinite_bounds():
    with pytest.raises(ValueError, match="lb contains \\+inf"):
        run(lb=np.full(N, np.inf), ub=np.full(N, np.inf))
    with pytest.raises(ValueError, match="ub contains -inf"):
        run(lb=np.full(N, -np.inf), ub=np.full(N, -np.inf))


def test_lb_above_ub():
    with pytest.raises(ValueError, match="lb > ub at index 2"):
        run(lb=np.array([0.0, 0.0, 2.0, 0.0]))


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(A=np.ones((1, N + 1))), "A has shape"),
        (dict(b=np.ones(2)), "b has length 2"),
        (dict(q=np.ones(N + 1)), "q has length 5, but P has shape"),
        (dict(P=np.ones((N, N + 1))), "P has shape"),
        (dict(lb=np.zeros(N - 1)), "lb has length"),
        (dict(ub=np.zeros(N + 2)), "ub has length"),
    ],
)
def test_shape_mismatch(overrides, message):
    with pytest.raises(ValueError, match=message):
        run(**overrides)


def test_indefinite_P():
    P = np.diag([1.0, -1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="P is not positive semidefinite"):
        run(P=P)
    dense = np.array([[1.0, 2.0], [2.0, 1.0]])
    with pytest.raises(ValueError, match="P is not positive semidefinite"):
        solve(qpsolvers.Problem(dense, np.zeros(2)))


def test_semidefinite_P_with_zero_rows():
    # Zero rows are left out of the eigenvalue test: the rest decides.
    P = np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 2.0], [0.0, 2.0, 1.0]])
    with pytest.raises(ValueError, match="P is not positive semidefinite"):
        solve(qpsolvers.Problem(P, np.zeros(3)))
    P = np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.5], [0.0, 0.5, 1.0]])
    assert solve(qpsolvers.Problem(P, np.zeros(3), lb=-np.ones(3), ub=np.ones(3))).found
    # A zero diagonal entry beside rounding-level entries is still a
    # semidefinite P (smallest eigenvalue -1e-34 of 1.5), decided as before.
    P = np.array([[0.0, 1e-17, 0.0], [1e-17, 1.0, 0.5], [0.0, 0.5, 1.0]])
    assert solve(qpsolvers.Problem(P, np.zeros(3), lb=-np.ones(3), ub=np.ones(3))).found
    # Coupled to the others, the zero diagonal entry makes P indefinite: at
    # 1e-3 only weakly (eigenvalue -1.3e-6, see test_weakly_convex), at 0.1
    # beyond NONCONVEX_TOL.
    P[0, 1] = P[1, 0] = 0.1
    with pytest.raises(ValueError, match="P is not positive semidefinite"):
        solve(qpsolvers.Problem(P, np.zeros(3)))


def test_semidefinite_P_without_zero_rows_needs_no_eigenvalues(monkeypatch):
    # A shifted Cholesky decides a rank-deficient P; eigenvalues only when it
    # fails: a weakly nonconvex P (-1e-7 of the largest) is still measured.
    from qpsolvers_partition import _validation

    rng = np.random.default_rng(0)
    M = rng.standard_normal((30, 12))
    semidefinite = M @ M.T
    calls = []
    eigvalsh = np.linalg.eigvalsh

    def counted(P):
        calls.append(P.shape)
        return eigvalsh(P)

    monkeypatch.setattr(_validation.np.linalg, "eigvalsh", counted)
    assert _validation._singular_dense(semidefinite) == (True, 0.0)
    assert calls == []
    Q, _ = np.linalg.qr(rng.standard_normal((30, 30)))
    weak = Q @ np.diag(np.r_[-1e-7, np.linspace(0.5, 1.0, 29)]) @ Q.T
    singular, nonconvexity = _validation._singular_dense((weak + weak.T) / 2)
    assert calls and not singular and nonconvexity == pytest.approx(1e-7, rel=1e-3)


def test_singular_P_is_solved():
    sol = run(P=np.diag([1.0, 0.0, 1.0, 1.0]))
    assert sol.found, sol.extras
    assert "interior_point" in sol.extras["safeguards"]
    assert kkt_rel(sol) <= 1e-12


def test_non_symmetric_P_raises_with_remedy():
    P = np.eye(N)
    P[0, 1] = 0.5
    with pytest.raises(ValueError, match=r"P is not symmetric.*\(P \+ P.T\) / 2"):
        run(P=P)


def test_inequalities_are_solved():
    problem = qpsolvers.Problem(np.eye(2), -np.ones(2), G=np.ones((1, 2)), h=np.ones(1))
    sol = solve(problem)
    assert sol.found, sol.extras
    np.testing.assert_allclose(sol.x, [0.5, 0.5], atol=1e-14)
    np.testing.assert_allclose(sol.z, [0.5], atol=1e-14)


def test_bad_inequality_data():
    with pytest.raises(ValueError, match="h contains NaN"):
        solve(qpsolvers.Problem(np.eye(2), np.zeros(2), G=np.ones((1, 2)), h=np.array([np.nan])))
    with pytest.raises(ValueError, match="G has shape"):
        solve(qpsolvers.Problem(np.eye(2), np.zeros(2), G=np.ones((1, 3)), h=np.ones(1)))


def test_unknown_setting():
    with pytest.raises(ParamError, match="unknown setting.*'max_iterations'"):
        solve(qpsolvers.Problem(**base()), max_iterations=5)


@pytest.mark.parametrize(
    "setting, value",
    [
        ("max_iter", -1),
        ("max_iter", 0),
        ("max_iter", None),
        ("max_iter", "10"),
        ("max_iter", 3.5),
        ("max_iter", True),
        ("tol", "1e-9"),
        ("tol", None),
        ("tol", float("nan")),
        ("tol", -1.0),
        ("tol", 0.0),
        ("eps_abs", float("inf")),
        ("eps_abs", -1e-9),
        ("time_limit", 0.0),
        ("time_limit", -1.0),
        ("time_limit", float("nan")),
        ("time_limit", "1"),
        ("time_limit", True),
    ],
)
def test_bad_setting_values(setting, value):
    # Before session 9 these failed deep inside (UnboundLocalError,
    # TypeError) or passed silently (a NaN tol, an infinite eps_abs).
    with pytest.raises(ParamError, match=f"^{setting} must be"):
        solve(qpsolvers.Problem(**base()), **{setting: value})


def test_integer_settings_of_numpy_types_are_accepted():
    problem = qpsolvers.Problem(**base())
    sol = solve(problem, max_iter=np.int64(50), tol=np.float32(1e-9), eps_abs=0)
    assert sol.found


@pytest.mark.parametrize("name", ["P", "q", "A", "b", "lb", "ub"])
def test_complex_data_is_refused(name):
    # numpy would drop the imaginary part with a ComplexWarning only.
    value = base()[name] * (1.0 + 1.0j)
    with pytest.raises(ValueError, match=f"^{name} must be real"):
        run(**{name: value})


@pytest.mark.parametrize("fmt", ["csc", "csr", "coo", "lil", "dok", "dia", "bsr"])
def test_every_sparse_format_is_read(fmt):
    """P, A and G in any scipy.sparse format, matrix or array: the dense x.

    DOK has no ``.data``: until session 15 it failed with an AttributeError
    from the complex-entry check.
    """
    import scipy.sparse as spa
    from test_inequalities import inequality_problem

    dense = inequality_problem(0, 8, 2, 3, True, True)
    expected = solve(dense)
    assert expected.found
    for kind in (spa.csc_matrix, spa.csc_array):
        P, A, G = (kind(M).asformat(fmt) for M in (dense.P, dense.A, dense.G))
        got = solve(qpsolvers.Problem(P, dense.q, G, dense.h, A, dense.b, dense.lb, dense.ub))
        assert got.found
        np.testing.assert_allclose(got.x, expected.x, rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="^P must be real"):
        solve(qpsolvers.Problem(spa.dok_matrix(dense.P * (1.0 + 1.0j)), dense.q))


def test_complex_initvals_are_refused():
    with pytest.raises(ValueError, match="^initvals must be real"):
        solve(qpsolvers.Problem(**base()), initvals=np.zeros(N) + 1j)


def test_bad_initvals_and_active_set():
    problem = qpsolvers.Problem(**base())
    with pytest.raises(ValueError, match="initvals"):
        solve(problem, initvals=np.ones(N + 1))
    with pytest.raises(ValueError, match="active_set.lb_indices"):
        solve(problem, active_set=qpsolvers.ActiveSet(lb_indices=[N]))
    with pytest.raises(ParamError, match="qpsolvers.ActiveSet"):
        solve(problem, active_set=[0])
    with pytest.raises(ValueError, match="^initvals must be real numbers"):
        solve(problem, initvals=["a"] * N)
    # A float index, or a boolean mask passed for indices, is not cast.
    for indices in ([0.5], np.ones(N, dtype=bool).tolist()):
        with pytest.raises(ValueError, match="^active_set.ub_indices must be a list of integer"):
            solve(problem, active_set=qpsolvers.ActiveSet(ub_indices=indices))
    with pytest.raises(ValueError, match="^active_set.lb_indices must be a flat list"):
        solve(problem, active_set=qpsolvers.ActiveSet(lb_indices=[[0, 1]]))
    # Integers in any numeric type are indices.
    for indices in (np.array([1, 2]), [1.0, 2.0]):
        seeded = solve(problem, active_set=qpsolvers.ActiveSet(ub_indices=indices))
        assert seeded.found


def test_sparse_diagonal_P_of_every_format():
    """A diagonal P as DIA, CSR or CSC (read without conversion) gives dense P's x exactly."""
    import scipy.sparse as spa
    from problems import random_problem, solve

    from qpsolvers_partition._validation import _stored_diagonal

    base = random_problem(4, 20, 4, load=3.0)
    expected = solve(base)
    p = base.P.diagonal()
    for P in (spa.diags(p), spa.csr_matrix(np.diag(p)), spa.csc_matrix(np.diag(p))):
        np.testing.assert_array_equal(_stored_diagonal(P, 20), p)
        got = solve(qpsolvers.Problem(P, base.q, A=base.A, b=base.b, lb=base.lb, ub=base.ub))
        assert got.found
        np.testing.assert_array_equal(got.x, expected.x)
    # Not only the diagonal stored (an entry off it, or a zero dropped):
    # the general reading, with the same answer.
    coupled = spa.csc_matrix(np.diag(p) + np.eye(20, k=1) * 1e-3)
    assert _stored_diagonal(coupled, 20) is None
    q = p.copy()
    q[5] = 0.0
    dropped = spa.csc_matrix(np.diag(q))
    assert dropped.nnz == 19 and _stored_diagonal(dropped, 20) is None
    sparse_zero = qpsolvers.Problem(dropped, base.q, A=base.A, b=base.b, lb=base.lb, ub=base.ub)
    dense_zero = qpsolvers.Problem(np.diag(q), base.q, A=base.A, b=base.b, lb=base.lb, ub=base.ub)
    np.testing.assert_array_equal(solve(sparse_zero).x, solve(dense_zero).x)
    bad = p.copy()
    bad[3] = np.nan
    for P in (spa.diags(bad), spa.csc_matrix(np.diag(bad))):
        with pytest.raises(ValueError, match="P contains NaN"):
            solve(qpsolvers.Problem(P, base.q, A=base.A, b=base.b, lb=base.lb))
    with pytest.raises(ValueError, match="P has shape"):
        solve(qpsolvers.Problem(spa.diags(p[:-1]), base.q, A=base.A, b=base.b))


def test_tiny_diagonal_curvature_is_curvature():
    """Diagonal entries 1e-8 next to 1e8 are data, not rounding: the definite path."""
    from problems import PEERS, qpsolvers_kkt_rel
    from test_known_failures import wide_curvature_problem

    from qpsolvers_partition._validation import normalize

    problem = wide_curvature_problem(1)
    assert not normalize(*problem.unpack()).singular
    sol = solve(problem)
    assert sol.found and qpsolvers_kkt_rel(sol) <= 1e-9
    # x is poorly determined along curvature 1e-8 (DAQP's x is 2e-5 away,
    # with dual residual and gap 2e-6 where partition's are 3e-12 and 0): the
    # objective is what a peer can confirm.
    peer = qpsolvers.solve_problem(problem, solver="daqp", **PEERS["daqp"])
    assert sol.obj <= peer.obj + 1e-12 * abs(peer.obj)
    P = np.diag([1.0, 1e-30, 2.0])  # far below 1e-24 of the largest: a zero
    assert normalize(P, np.ones(3), lb=np.zeros(3), ub=np.ones(3)).singular


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize(
    "diag, singular",
    [([1.0, 2.0], False), ([1e25, 1e25], False), ([1.0, 0.0], True), ([], False)],
)
def test_diagonal_curvature_is_analysed_alike_with_and_without_the_kernel(
    monkeypatch, compiled, diag, singular
):
    # The numpy fallback once took min(0, p) for the smallest curvature and
    # sent every diagonal P to the proximal loop.
    from qpsolvers_partition import _validation

    if not compiled:
        monkeypatch.setattr(_validation, "_lean", None)
    assert _validation._diagonal_curvature(np.array(diag))[2] is singular


def test_small_sparse_A_beside_a_diagonal_P_is_read_dense(monkeypatch):
    """At muscle sizes a scipy.sparse A goes to the compiled kernel, densely, with the same x."""
    import scipy.sparse as spa
    from problems import qpsolvers_kkt_rel

    from qpsolvers_partition import _validation
    from qpsolvers_partition._validation import normalize

    monkeypatch.setattr(_validation, "DENSE_A_MAX_ENTRIES", 2**18)  # the default
    from comparisons.capacity import problems

    _, dense = problems(1, 0)[40]
    assert dense.A.shape == (31, 416) and isinstance(dense.A, np.ndarray)
    for A in (spa.csc_matrix(dense.A), spa.csr_matrix(dense.A)):
        sparse = qpsolvers.Problem(dense.P, dense.q, A=A, b=dense.b, lb=dense.lb, ub=dense.ub)
        assert isinstance(normalize(*sparse.unpack()).A, np.ndarray)
        got, expected = solve(sparse), solve(dense)
        assert got.found and qpsolvers_kkt_rel(got) <= 1e-12
        np.testing.assert_array_equal(got.x, expected.x)
    # Beyond the limit, below 1% nonzeros or beside a non-diagonal P, A
    # stays sparse.
    monkeypatch.setattr(_validation, "DENSE_A_MAX_ENTRIES", 31 * 416 - 1)
    assert spa.issparse(normalize(*sparse.unpack()).A)
    monkeypatch.setattr(_validation, "DENSE_A_MAX_ENTRIES", 2**18)
    thin = spa.random(31, 416, density=0.005, random_state=0, format="csc")
    assert spa.issparse(normalize(dense.P, dense.q, None, None, thin, dense.b).A)
    coupled = dense.P.toarray() + 1e-3 * np.eye(416, k=1) + 1e-3 * np.eye(416, k=-1)
    assert spa.issparse(normalize(coupled, dense.q, None, None, A, dense.b).A)


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(P=[[1.0, 0.0], [0.0, 1.0, 2.0]]), "P must be a real array"),
        (dict(q=np.array(["1"] * N)), "q must be real numbers, got dtype <U1"),
        (dict(q=np.array(["2020-01-01"] * N, dtype="datetime64[D]")), "q must be real numbers"),
        (dict(P=np.ma.masked_array(np.eye(N), mask=np.eye(N) == 0)), "P has masked entries"),
        (dict(q=np.ones(N + 1)), r"q has length 5, but P has shape \(4, 4\)"),
        (dict(P=None), r"P must be a matrix of shape \(4, 4\), got None"),
    ],
)
def test_what_numpy_would_cast_or_misname_is_refused_naming_the_argument(overrides, message):
    # A review's findings: a ragged list reached numpy's own message, strings
    # and dates were cast to numbers, a mask was ignored, and q's length was
    # reported as P's shape.
    args = base(**overrides)
    with pytest.raises(ValueError, match=message):
        qpsolvers.solve_qp(**args, solver="partition")


def test_a_masked_array_without_masked_entries_is_an_array():
    args = base(P=np.ma.masked_array(np.eye(N)))
    assert qpsolvers.solve_qp(**args, solver="partition") is not None


def test_vectors_as_lists_or_numbers_reach_validation_through_partition_solve_qp():
    # qpsolvers' Problem reads .ndim: a list or a number failed there with an
    # AttributeError; as arrays they are solved, or refused by name.
    from qpsolvers_partition import partition_solve_qp

    x = partition_solve_qp(np.eye(3), [1, 1, 1], lb=[0, 0, 0], ub=(1, 1, 1))
    assert np.array_equal(x, np.zeros(3))
    with pytest.raises(ValueError, match="lb has length 1, expected 3"):
        partition_solve_qp(np.eye(3), np.ones(3), lb=0.0)


def test_overflowing_terms_end_unfound_not_in_a_zero_division():
    # b = 1e308 beside G: the residuals' terms overflow to NaN, whose running
    # maximum could end at 0 (ZeroDivisionError out of the solve, a review).
    P = np.array([[4.0, 1.0, 0.0], [1.0, 3.0, 0.5], [0.0, 0.5, 2.0]])
    G, h = np.array([[1.0, -1.0, 0.0], [0.0, 1.0, 1.0]]), np.array([0.5, 2.0])
    problem = qpsolvers.Problem(P, np.ones(3), G, h, A=np.ones((1, 3)), b=np.array([1e308]))
    with np.errstate(all="ignore"):
        solution = qpsolvers.solve_problem(problem, solver="partition")
    assert not solution.found
