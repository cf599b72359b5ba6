"""Solver list, settings table and per-solver problem preparation.

``SETTINGS[solver][label]`` holds the keyword arguments forwarded to
``qpsolvers.solve_problem``. Two labels per solver:

* ``"default"``: the solver's own defaults (empty dict);
* ``"high"``: documented high-accuracy settings (absolute tolerances 1e-9,
  relative tolerances 0 where the solver combines them as ``abs + rel*scale``,
  polishing where available, generous iteration limits).
"""

from __future__ import annotations

import importlib
import sys

import numpy as np
import qpsolvers
import scipy.sparse as spa

REFERENCE = "partition"
PEERS_ALWAYS = ["osqp", "clarabel", "proxqp"]
PEERS_OPTIONAL = ["daqp", "piqp", "highs", "quadprog"]
HIGH, DEFAULT = "high", "default"

SETTINGS: dict[str, dict[str, dict]] = {
    # Partition's own options are defined by qpsolvers_partition; its defaults
    # are what users get, so it is run (and serves as reference) at defaults.
    "partition": {DEFAULT: {}},
    # https://osqp.org/docs/interfaces/solver_settings.html (OSQP >= 1.0 names
    # the polishing switch ``polishing``; 0.6 called it ``polish``).
    "osqp": {
        HIGH: {
            "eps_abs": 1e-9,
            "eps_rel": 0.0,
            "polishing": True,
            "polish_refine_iter": 10,
            "max_iter": 1_000_000,
        },
        DEFAULT: {},
    },
    # https://oxfordcontrol.github.io/ClarabelDocs/stable/api_settings/
    # Clarabel stops when gap_abs <= tol_gap_abs OR gap_rel <= tol_gap_rel.
    # tol_gap_rel = 0, as in qpbenchmark's high accuracy, makes the absolute
    # 1e-9 the test: with 1e-9 for both, Clarabel stopped above an absolute
    # gap of 1e-9 on large objectives and solved 17 of the 34 Maros-Meszaros
    # problems with n <= 4100, against 30 under qpbenchmark's own settings
    # (docs/results_maros.md). tol_feas is relative by design.
    "clarabel": {
        HIGH: {
            "tol_gap_abs": 1e-9,
            "tol_gap_rel": 0.0,
            "tol_feas": 1e-9,
            "tol_ktratio": 1e-8,
            "max_iter": 500,
        },
        DEFAULT: {},
    },
    # https://simple-robotics.github.io/proxsuite/ (ProxQP settings) and the
    # signature of proxsuite.proxqp.{dense,sparse}.solve.
    "proxqp": {
        HIGH: {
            "eps_abs": 1e-9,
            "eps_rel": 0.0,
            "check_duality_gap": True,
            "eps_duality_gap_abs": 1e-9,
            "eps_duality_gap_rel": 0.0,
            "max_iter": 100_000,
        },
        DEFAULT: {},
    },
    # https://predict-epfl.github.io/piqp/interfaces/settings
    "piqp": {
        HIGH: {
            "eps_abs": 1e-9,
            "eps_rel": 0.0,
            "check_duality_gap": True,
            "eps_duality_gap_abs": 1e-9,
            "eps_duality_gap_rel": 0.0,
            "max_iter": 1000,
        },
        DEFAULT: {},
    },
    # https://darnstrom.github.io/daqp/parameters (dual_tol default is already
    # 1e-12, kept explicit so that "high" never loosens it).
    "daqp": {
        HIGH: {"primal_tol": 1e-9, "dual_tol": 1e-12, "iter_limit": 100_000},
        DEFAULT: {},
    },
    # https://ergo-code.github.io/HiGHS/stable/options/definitions/
    # (feasibility tolerances cannot go below 1e-10).
    "highs": {
        HIGH: {
            "primal_feasibility_tolerance": 1e-9,
            "dual_feasibility_tolerance": 1e-9,
            "optimality_tolerance": 1e-9,
        },
        DEFAULT: {},
    },
    # quadprog (Goldfarb-Idnani dual active set) has no tolerance settings:
    # https://github.com/quadprog/quadprog; both labels run the same solver.
    "quadprog": {HIGH: {}, DEFAULT: {}},
}

# Matrix format each solver consumes natively. Conversion happens once before
# timing, so timings measure the solver and its qpsolvers wrapper rather than
# scipy conversions; "native" keeps the corpus format (dense for the muscle
# problems, CSC for Maros).
MATRIX_FORMAT = {
    "partition": "native",
    "proxqp": "native",
    "piqp": "native",
    "osqp": "sparse",
    "clarabel": "sparse",
    "highs": "sparse",
    "quadprog": "dense",
    "daqp": "dense",
}

# Peers with a dense and a sparse backend, which qpsolvers picks by the type
# of P and A: a speed comparison times both and keeps the faster
# (:func:`variants`). Neither wins everywhere (measured, session 22, one
# core): on muscle problems (diagonal P, n = 80-508) PIQP's dense backend,
# which factors the n x n KKT matrix, is 2-25x slower than its sparse one
# (seed size 34 against 1.5 ms, full body at capacity 33 against 1.9 ms;
# ProxQP 44 against 9.4 ms), while on a small dense QP with inequalities
# (n = 30) it is 2.8x faster (0.22 against 0.63 ms). Until session 22 the
# speed comparisons gave both peers the dense backend on dense inputs.
TWO_BACKENDS = ("piqp", "proxqp")
# Interior-point peers stop at a duality gap of ~1e-9, which leaves x only
# accurate to about sqrt(gap) near weakly active bounds: measured 3e-8..6e-6
# from partition on the gate corpus at "high", shrinking to <1e-8 as their
# tolerances go to 1e-12 (partition's answer is the one they converge to, and
# the active-set peers agree with it to 1e-8). The gate does not use them as
# arbiters of x unless asked to (``gate --strict``).
INTERIOR_POINT = ("clarabel", "piqp")

# Native per-solve time limits (seconds), applied only with ``--time-limit``:
# an in-process run cannot otherwise stop a solver, and proxqp, piqp and
# quadprog have no such setting. Documented on the same pages as SETTINGS.
TIME_LIMIT_KEYS = {
    "partition": "time_limit",
    "osqp": "time_limit",
    "clarabel": "time_limit",
    "highs": "time_limit",
    "daqp": "time_limit",
}

# Dense solvers factor n x n matrices: beyond this they take minutes or run
# out of memory, and there is no reliable in-process time limit to stop them.
DENSE_MAX_N = 3000


def import_partition(verbose: bool = True) -> bool:
    """Import ``qpsolvers_partition`` so that it registers ``partition``.

    Returns
    -------
    :
        True if ``"partition"`` is then in ``qpsolvers.available_solvers``.
    """
    try:
        importlib.import_module("qpsolvers_partition")
    except Exception as exc:  # not written yet, or broken: run the peers only
        if verbose:
            print(
                f"[solvers] partition skipped: cannot import qpsolvers_partition "
                f"({type(exc).__name__}: {exc})",
                file=sys.stderr,
            )
        return False
    if REFERENCE not in qpsolvers.available_solvers:
        if verbose:
            print(
                "[solvers] partition skipped: qpsolvers_partition imported but "
                "did not register 'partition' with qpsolvers",
                file=sys.stderr,
            )
        return False
    return True


def select(requested: list[str] | None = None, verbose: bool = True) -> list[str]:
    """Solvers to run, reference first.

    Parameters
    ----------
    requested :
        Solver names; ``None`` means partition, the always-run peers and the
        optional peers that are installed.
    """
    names = requested or [REFERENCE] + PEERS_ALWAYS + PEERS_OPTIONAL
    out = []
    for name in names:
        if name not in SETTINGS:
            raise ValueError(f"unknown solver {name!r}; known: {sorted(SETTINGS)}")
        if name == REFERENCE:
            if import_partition(verbose):
                out.append(name)
        elif name in qpsolvers.available_solvers:
            out.append(name)
        elif verbose:
            print(f"[solvers] {name} skipped: not installed", file=sys.stderr)
    return out


def configurations(solvers: list[str], labels=(HIGH, DEFAULT)) -> list[tuple]:
    """(solver, settings label) pairs to run, in table order."""
    return [(s, label) for s in solvers for label in labels if label in SETTINGS[s]]


def settings_for(solver: str, label: str, time_limit: float | None = None) -> dict:
    """Keyword arguments of one configuration, with the native time limit if any."""
    kwargs = dict(SETTINGS[solver][label])
    if time_limit is not None and solver in TIME_LIMIT_KEYS:
        kwargs[TIME_LIMIT_KEYS[solver]] = float(time_limit)
    return kwargs


def skip_reason(solver: str, n: int) -> str | None:
    """Why a solver is not run on a problem of size ``n`` (None: run it)."""
    if MATRIX_FORMAT.get(solver) == "dense" and n > DENSE_MAX_N:
        return f"skipped: dense solver and n={n} > {DENSE_MAX_N}"
    return None


def prepare(problem: qpsolvers.Problem, solver: str, fmt: str | None = None) -> qpsolvers.Problem:
    """Copy of ``problem`` with matrices in ``fmt`` (default: the solver's native format)."""
    fmt = fmt or MATRIX_FORMAT.get(solver, "native")
    if fmt == "native":
        return problem

    def convert(M):
        if M is None:
            return None
        if fmt == "sparse":
            return M if spa.issparse(M) else spa.csc_matrix(M)
        return M.toarray() if spa.issparse(M) else np.asarray(M)

    p = problem
    return qpsolvers.Problem(convert(p.P), p.q, convert(p.G), p.h, convert(p.A), p.b, p.lb, p.ub)


def variants(problem: qpsolvers.Problem, solver: str) -> list[tuple[str, qpsolvers.Problem]]:
    """``(format, problem)`` for each input format a speed comparison times the solver on.

    For the peers of ``TWO_BACKENDS`` (each picks its backend by the type of
    P and A) a dense problem in both formats, a problem with a sparse matrix
    in the sparse one only: densified, a sparse problem of a few thousand
    variables took PIQP's dense backend minutes (a family of
    ``comparisons families``), which no user with sparse data would try.
    Else the solver's native format alone.
    """
    if solver in TWO_BACKENDS:
        given_sparse = any(spa.issparse(M) for M in (problem.P, problem.G, problem.A))
        formats = ("sparse",) if given_sparse else ("dense", "sparse")
        return [(fmt, prepare(problem, solver, fmt)) for fmt in formats]
    return [(MATRIX_FORMAT.get(solver, "native"), prepare(problem, solver))]
