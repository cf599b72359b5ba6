"""Tests of comparisons/qpbenchmark_maros.py, the qpbenchmark recipe.

The first tests need no qpbenchmark: how the recipe fails without it, and
that the solver package never imports the harness. The others build the test
set and run qpbenchmark on two tiny problems; they skip when qpbenchmark is
not installed (it is not a test dependency: see docs/results_maros.md).
"""

from __future__ import annotations

import importlib
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as spa

ROOT = Path(__file__).resolve().parent.parent
MODULE = "comparisons.qpbenchmark_maros"
# Run as a script with qpbenchmark made unimportable, installed or not.
WITHOUT_QPBENCHMARK = (
    "import runpy, sys; sys.modules['qpbenchmark'] = None; "
    f"runpy.run_module('{MODULE}', run_name='__main__')"
)


def test_cli_without_qpbenchmark_says_how_to_install():
    proc = subprocess.run(
        [sys.executable, "-c", WITHOUT_QPBENCHMARK, "list"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 1
    assert "qpbenchmark is not installed" in proc.stderr
    assert "pip install qpbenchmark==" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_import_without_qpbenchmark_raises_the_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "qpbenchmark", None)
    monkeypatch.delitem(sys.modules, MODULE, raising=False)
    with pytest.raises(ImportError, match="qpbenchmark is not installed"):
        importlib.import_module(MODULE)


def test_solver_package_never_imports_the_recipe():
    code = (
        "import sys, qpsolvers_partition; "
        "print(sorted(m for m in sys.modules "
        "if m.split('.')[0] in ('comparisons', 'qpbenchmark')))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "[]"


@pytest.fixture()
def recipe():
    pytest.importorskip("qpbenchmark")
    return importlib.import_module(MODULE)


def test_test_set_holds_the_bundled_problems(recipe):
    from comparisons.corpora import maros

    test_set = recipe.MarosMeszaros(max_n=4100, time_limit=10.0)
    names = [problem.name for problem in test_set]
    expected = sorted(row["name"] for row in maros.read_index() if row["n"] <= 4100)
    assert names == expected
    assert len(names) == 34
    assert test_set.count_problems() == 34
    assert len(list(recipe.MarosMeszaros())) == 51


def test_partition_is_run_with_qpbenchmark_settings(recipe):
    test_set = recipe.MarosMeszaros(time_limit=10.0)
    assert "partition" in test_set.solvers
    assert "daqp" not in test_set.solvers  # sparse solvers only, as upstream
    assert list(test_set.solver_settings) == ["high_accuracy"]
    assert list(test_set.tolerances) == ["high_accuracy"]
    high = test_set.tolerances["high_accuracy"]
    assert (high.primal, high.dual, high.gap, high.runtime) == (1e-9, 1e-9, 1e-9, 10.0)
    assert test_set.solver_settings["high_accuracy"]["partition"] == {"time_limit": 10.0}
    assert test_set.solver_settings["high_accuracy"]["osqp"]["time_limit"] == 10.0


def test_solver_and_settings_selection_is_checked(recipe):
    test_set = recipe.MarosMeszaros(solvers=["partition", "piqp"], settings=("default",))
    assert test_set.solvers == {"partition", "piqp"}
    assert list(test_set.tolerances) == ["default"]
    with pytest.raises(ValueError, match="daqp"):
        recipe.MarosMeszaros(solvers=["daqp"])
    with pytest.raises(ValueError, match="unknown"):
        recipe.MarosMeszaros(settings=("very_high",))


def test_problems_match_the_harness_reading(recipe):
    # Both benchmarks then see bit-identical problems: differences between
    # docs/results_maros.md's two tables come from the runners, not the data.
    from comparisons.corpora import maros

    for row in maros.read_index():
        name = row["name"]
        ours = recipe.load_mat(maros.DATA_DIR / f"{name}.mat")
        theirs = maros.load_problem(name, index_row=row).problem
        assert ours.name == name
        assert ours.G is None and ours.h is None
        for key in ("P", "A"):
            mine, other = getattr(ours, key), getattr(theirs, key)
            assert (mine is None) == (other is None), (name, key)
            if mine is not None:
                assert abs(mine - other).max() == 0.0, (name, key)
        for key in ("q", "b", "lb", "ub"):
            mine, other = getattr(ours, key), getattr(theirs, key)
            assert (mine is None) == (other is None), (name, key)
            if mine is not None:
                np.testing.assert_array_equal(mine, other, err_msg=f"{name}.{key}")


def test_double_sided_rows_become_inequalities(recipe):
    C = spa.csc_matrix(np.array([[1.0, 1.0], [1.0, -1.0], [0.0, 1.0]]))
    lo = np.array([1.0, -np.inf, 0.0])
    up = np.array([1.0, 2.0, 3.0])
    box = np.full(2, np.inf)
    problem = recipe.from_double_sided(
        spa.eye(2, format="csc"), np.zeros(2), C, lo, up, -box, box, name="toy"
    )
    np.testing.assert_array_equal(problem.A.toarray(), [[1.0, 1.0]])
    np.testing.assert_array_equal(problem.b, [1.0])
    # Row 2 keeps its finite upper side only; row 3 both sides.
    np.testing.assert_array_equal(problem.G.toarray(), [[1.0, -1.0], [0.0, 1.0], [0.0, -1.0]])
    np.testing.assert_array_equal(problem.h, [2.0, 3.0, 0.0])


def test_dense_subset(recipe):
    test_set = recipe.MarosMeszaros(dense=True)
    problems = list(test_set)
    assert "daqp" in test_set.solvers
    assert len(problems) == 19
    assert all(isinstance(problem.P, np.ndarray) for problem in problems)
    assert max(problem.q.size for problem in problems) <= recipe.DENSE_MAX


@pytest.mark.parametrize("hard_limit", [[], ["--hard-limit", "60"]])
def test_run_and_report_on_two_problems(recipe, tmp_path, hard_limit):
    from comparisons.corpora import maros

    data = tmp_path / "data"
    data.mkdir()
    for name in ("HS51", "TAME"):
        shutil.copy(maros.DATA_DIR / f"{name}.mat", data)
    csv = tmp_path / "out.csv"
    argv = ["run", "--data-dir", str(data), "--solvers", "partition", "--results", str(csv)]
    # With a hard limit every solve runs in the solver's worker process.
    assert recipe.main(argv + hard_limit) == 0
    import pandas

    df = pandas.read_csv(csv)
    assert sorted(df["problem"]) == ["HS51", "TAME"]
    assert df["found"].all()
    assert (df[["primal_residual", "dual_residual", "duality_gap"]].max() < 1e-9).all()
    report = csv.with_suffix(".md").read_text()
    assert "Success rate" in report and "partition" in report
