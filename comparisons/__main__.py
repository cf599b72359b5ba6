"""Command line: ``python -m comparisons SUBCOMMAND`` (run, gate, report, muscles, bench, ...).

``run`` benchmarks a corpus and writes ``results.csv``, ``report.md`` and PNG
plots; ``gate`` is the CI accuracy check (exit status 1 on violation);
``report`` re-renders the report and plots from an existing ``results.csv``;
``muscles`` runs static optimisation over a gait cycle (comparisons/gait.py);
``bench`` prints every speed ratio of the speed targets (comparisons/bench.py);
``near-limit`` is the stress run at the seed size (comparisons/near_limit.py);
``capacity`` times every bundled MyoSuite pose at capacity (comparisons/capacity.py);
``fuzz`` checks small nasty QPs against Clarabel, PIQP and DAQP (comparisons/fuzz.py);
``families`` times general QP families against Clarabel and PIQP (comparisons/families.py).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from . import (
    bench,
    capacity,
    corpora,
    environment,
    families,
    fuzz,
    gait,
    gate,
    near_limit,
    plots,
    report,
    results,
    runner,
    solvers,
)

# Subcommands with their own argument parsers.
PASSTHROUGH = {
    "bench": bench.main,
    "near-limit": near_limit.main,
    "capacity": capacity.main,
    "fuzz": fuzz.main,
    "families": families.main,
}

DEFAULT_OUT = Path(__file__).resolve().parent / "results"


def _solver_list(text: str | None) -> list[str] | None:
    return [s.strip() for s in text.split(",") if s.strip()] if text else None


def write_outputs(rows: list[dict], out: Path, meta: dict) -> None:
    """results.csv, PNG plots and report.md into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    results.write_csv(rows, out / "results.csv")
    # Re-read so the report and plots see exactly what the CSV holds.
    rows = results.read_csv(out / "results.csv")
    figures = plots.make_all(rows, out)
    (out / "report.md").write_text(report.render(rows, environment.describe(), meta, figures))


def cmd_run(args) -> int:
    start = time.perf_counter()
    problems = corpora.CORPORA[args.corpus](args.max_n)
    names = solvers.select(_solver_list(args.solvers))
    if solvers.REFERENCE not in names:
        print("[run] note: partition is not available; dx_inf will be empty", file=sys.stderr)
    configs = solvers.configurations(names, labels=tuple(args.settings.split(",")))
    print(
        f"[run] {len(problems)} problems x {len(configs)} configurations x {args.repeats} repeats",
        file=sys.stderr,
    )
    rows = runner.run(
        problems, configs, args.repeats, progress=not args.no_progress, time_limit=args.time_limit
    )
    elapsed = time.perf_counter() - start
    meta = {
        "corpus": args.corpus,
        "repeats": args.repeats,
        "wall time": f"{elapsed:.0f} s",
        "time limit": args.time_limit or "none",
    }
    write_outputs(rows, args.out, meta)
    print(report.console_summary(results.read_csv(args.out / "results.csv")))
    print(f"[run] wrote {args.out}/results.csv, report.md, *.png in {elapsed:.0f} s")
    return 0


def cmd_gate(args) -> int:
    start = time.perf_counter()
    if args.from_csv:
        rows = results.read_csv(args.from_csv)
        rows = [r for r in rows if r["strictly_convex"] is True]
    else:
        if not solvers.import_partition():
            print("[gate] FAIL: partition solver is not available", file=sys.stderr)
            return 2
        peers = [s for s in solvers.select(_solver_list(args.solvers)) if s != solvers.REFERENCE]
        configs = [(solvers.REFERENCE, solvers.DEFAULT)] + [(s, solvers.HIGH) for s in peers]
        problems = corpora.CORPORA["gate"](corpora.DEFAULT_MAROS_MAX_N)
        rows = runner.run(problems, configs, repeats=1, progress=not args.no_progress)
        if args.out:
            results.write_csv(rows, args.out / "gate.csv")
    violations = gate.evaluate(rows, strict=args.strict)
    n_problems = len({r["problem"] for r in rows})
    elapsed = time.perf_counter() - start
    for v in violations:
        print(f"[gate] {v}")
    verdict = "FAIL" if violations else "PASS"
    print(
        f"[gate] {verdict}: {len(violations)} violation(s) over {n_problems} problems "
        f"(dx tol {gate.DX_TOL:g} rel, KKT tol {gate.KKT_TOL:g} rel) in {elapsed:.1f} s"
    )
    return 1 if violations else 0


def cmd_report(args) -> int:
    rows = results.read_csv(args.out / "results.csv")
    write_outputs(rows, args.out, {"re-rendered from": str(args.out / "results.csv")})
    print(report.console_summary(rows))
    return 0


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m comparisons",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="benchmark a corpus, write CSV, report and plots")
    run.add_argument("--corpus", default="default", choices=sorted(corpora.CORPORA))
    run.add_argument("--solvers", help="comma-separated list (default: all available)")
    run.add_argument(
        "--settings",
        default=f"{solvers.HIGH},{solvers.DEFAULT}",
        help="comma-separated settings labels (default: high,default)",
    )
    run.add_argument("--repeats", type=int, default=3, help="timed solves per configuration")
    run.add_argument("--max-n", type=int, default=5000, help="size limit for --corpus maros")
    run.add_argument(
        "--time-limit",
        type=float,
        help="native per-solve time limit in s (partition, osqp, clarabel, highs, daqp)",
    )
    run.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output directory")
    run.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    run.set_defaults(func=cmd_run)

    g = sub.add_parser("gate", help="CI accuracy gate (exit 1 on violation)")
    g.add_argument("--solvers", help="comma-separated peers (default: all available)")
    g.add_argument("--out", type=Path, help="also write the gate rows to OUT/gate.csv")
    g.add_argument(
        "--from-csv",
        type=Path,
        help="evaluate the strictly convex rows of an existing results.csv instead of solving",
    )
    g.add_argument(
        "--strict",
        action="store_true",
        help="also require 1e-8 agreement with interior-point peers (clarabel, piqp)",
    )
    g.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    g.set_defaults(func=cmd_gate)

    rep = sub.add_parser("report", help="re-render report.md and plots from results.csv")
    rep.add_argument("--out", type=Path, default=DEFAULT_OUT, help="directory holding results.csv")
    rep.set_defaults(func=cmd_report)

    gait.add_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in PASSTHROUGH:
        return PASSTHROUGH[argv[0]](argv[1:])
    args = parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
