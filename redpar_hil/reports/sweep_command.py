"""The `redpar-hil sweep` command: flags (over a sweep file) → `SweepDefinition`, the runs on the
engine, then the answers (sweep_answers).  It stands above both: sweep.py is the sweep as data and
its runs, sweep_answers what the rows say, and neither imports this."""

from __future__ import annotations

import argparse
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.markup import escape

from ..argtypes import at_least, bounded
from ..engine import add_engine_options, engine_from_args
from ..exit_codes import COMPLETED, INTERNAL_ERROR, interrupted
from .compare import CONTROLLERS
from .sweep import (
    DEFAULT_OUT,
    MAX_TOLERANCE,
    SweepDefinition,
    calibration_spec,
    law_spec,
    load_definition,
    run_sweep,
)
from .sweep_answers import print_answers, write_figure, write_markdown


def definition_from_args(args: argparse.Namespace) -> SweepDefinition:
    """The sweep file (if any) with the flags laid over it."""
    defn = load_definition(args.definition) if args.definition else SweepDefinition()
    kw: dict[str, Any] = {}
    if args.law:
        kw["laws"] = tuple(dict.fromkeys(law_spec(v, Path.cwd()) for v in args.law))
    if args.tolerance:
        kw["tolerances"] = tuple(dict.fromkeys(args.tolerance))
    for name in ("seeds", "first_seed", "duration", "config", "out", "recordings", "fraction"):
        value = getattr(args, name)
        if value is not None:
            kw[name] = value
    if args.arith:
        kw["arithmetics"] = (args.arith,)
    if args.fault:
        kw["fault_sets"] = (tuple(args.fault),)
    if args.target:
        kw["targets"] = tuple(dict.fromkeys(args.target))
    if args.calibrate is not None:
        from ..calibration import CalibrationPlan

        kw["calibration"] = calibration_spec(CalibrationPlan(external=args.calibrate))
    return replace(defn, **kw)


def cmd_sweep(args: argparse.Namespace, console: Console) -> int:
    defn = definition_from_args(args)
    engine = engine_from_args(args)
    outcome = run_sweep(defn, engine, console)
    for note in outcome.engine.notes:
        console.print(f"[yellow]{escape(note)}[/]")
    rate = outcome.ran / outcome.wall if outcome.wall > 0 else math.nan
    console.print(
        f"ran {outcome.ran} runs in {outcome.wall:.1f} s ({rate:.2f} runs/s), {outcome.skipped} were "
        f"already in {defn.out}; {len(outcome.rows)} of {len(outcome.specs)} rows there now",
        highlight=False,
    )
    if outcome.interrupted:
        console.print(
            f"interrupted: run the same command again for the other "
            f"{len(outcome.specs) - len(outcome.rows)} runs"
        )
        return interrupted()
    if outcome.rows:
        print_answers(outcome.rows, defn, console)
        figure = write_figure(outcome.rows, defn, args.plot) if args.plot else None
        if figure:
            console.print(f"figure: {figure}")
        if args.markdown:
            write_markdown(outcome.rows, defn, args.markdown, figure, _command(args), outcome)
            console.print(f"wrote {args.markdown}")
    if outcome.errors:
        spec, exc = outcome.errors[0]
        console.print(
            f"[red]{len(outcome.errors)} runs raised (not stored; rerunning the command retries them); "
            f"first: {escape(spec.law)} tolerance {spec.tolerance:g} seed {spec.seed}: "
            f"{escape(type(exc).__name__)}: {escape(str(exc))}[/]"
        )
        return INTERNAL_ERROR
    return COMPLETED


def _command(args: argparse.Namespace) -> str:
    """The command that regenerates the Markdown (from the flags given; the file, if one was)."""
    words = ["redpar-hil", "sweep"]
    if args.definition:
        words.append(str(args.definition))
    for law in args.law or ():
        words += ["--law", law]
    for tol in args.tolerance or ():
        words += ["--tolerance", f"{tol:g}"]
    for flag, value in (
        ("--seeds", args.seeds),
        ("--first-seed", args.first_seed),
        ("--duration", args.duration),
        ("--arith", args.arith),
        ("--config", args.config),
    ):
        if value is not None:
            words += [flag, str(value)]
    for spec in args.fault or ():
        words += ["--fault", repr(spec)]
    for target in args.target or ():
        words += ["--target", f"{target:g}"]
    if args.calibrate is not None:
        words += ["--calibrate", str(args.calibrate)]
    if args.fraction is not None:
        words += ["--fraction", f"{args.fraction:g}"]
    if args.out is not None:
        words += ["--out", str(args.out)]
    words += ["--markdown", str(args.markdown)]
    if args.plot:
        words += ["--plot", str(args.plot)]
    return " ".join(words)


_tolerance_m = bounded(
    float,
    "metres",
    lambda v: 0 <= v <= MAX_TOLERANCE,
    f"{{text}} m is outside 0 .. {MAX_TOLERANCE:g} m (e.g. 0.0005 for ±0.5 mm)",
)


_target_m = bounded(
    float, "metres", lambda v: 0 < v <= 1, "{text} m is outside (0, 1] m (e.g. 100e-6 for 100 µm)"
)


_fraction = bounded(
    float, "a fraction", lambda v: 0 < v <= 1, "must be in (0, 1], got {text} (0.95 for 95 %)"
)


_count = at_least


_seconds = bounded(float, "seconds", lambda v: 0 < v <= 3600, "must be in (0, 3600] s, got {text}")


def register(sub: argparse._SubParsersAction, name: str) -> None:
    from ..settings import ARITHMETICS

    p = sub.add_parser(
        name,
        help="Monte Carlo over tolerance, seeds and any factor: many full runs, rows in Parquet, answers",
        description="Many full lockstep runs (each one `tools/hil_sim.py --mode lockstep`), one Parquet row "
        "each, appended as runs finish; an interrupted sweep resumes. Flags override the sweep file. "
        "See docs/SWEEP.md.",
    )
    p.add_argument("definition", nargs="?", type=Path, metavar="SWEEP.toml", help="the sweep as data")
    g = p.add_argument_group("what to run")
    g.add_argument(
        "--law",
        action="append",
        metavar="LAW",
        help=f"control law: {', '.join(CONTROLLERS)}, or your own as `run` names it: FILE.py:Class, "
        "module:Class, an entry point (repeatable; default: the three shipped ones)",
    )
    g.add_argument(
        "--tolerance",
        action="append",
        type=_tolerance_m,
        metavar="M",
        help="manufacturing tolerance in m, uniform ± on every base coordinate and link length "
        "(repeatable; default 0 0.00025 0.0005 0.001 0.002; 0 is the ideal robot, run once)",
    )
    g.add_argument("--seeds", type=_count(1), metavar="N", help="random robots per tolerance (default 100)")
    g.add_argument("--first-seed", type=_count(0), metavar="S", help="seeds S .. S+N-1 (default 0)")
    g.add_argument(
        "--duration",
        type=_seconds,
        metavar="SECONDS",
        help="simulated s per run (default: the reference trajectory and its hold)",
    )
    g.add_argument("--arith", choices=ARITHMETICS, help="arithmetic of the firmware (default fixed)")
    g.add_argument("--config", type=Path, metavar="FILE.toml", help="run configuration the runs start from")
    g.add_argument(
        "--fault",
        action="append",
        metavar="SPEC",
        help="inject this fault in every run (repeatable; see run --help)",
    )
    g.add_argument(
        "--calibrate",
        type=_count(0),
        metavar="K",
        help="calibrate each robot first (calibrate --run-poses: the 7 × 7 grid, the decentralized PSD, "
        "K laser-tracker points of σ 5 µm) and run on its calibrated model (docs/CALIBRATION.md)",
    )
    g = p.add_argument_group("where")
    add_engine_options(g)
    g.add_argument(
        "--out", type=Path, metavar="FILE.parquet", help=f"results, one row per run (default {DEFAULT_OUT})"
    )
    g.add_argument(
        "--keep-recordings",
        dest="recordings",
        type=Path,
        metavar="DIR",
        help="keep every run's .npz recording in DIR (RUN_ID.npz)",
    )
    g = p.add_argument_group("answers")
    g.add_argument(
        "--target",
        action="append",
        type=_target_m,
        metavar="M",
        help="target max error in m (repeatable; default 100e-6 500e-6)",
    )
    g.add_argument(
        "--fraction", type=_fraction, help="fraction of the robots that must meet it (default 0.95)"
    )
    g.add_argument(
        "--markdown", type=Path, metavar="FILE.md", help="write the answers as Markdown (docs/TOLERANCE.md)"
    )
    g.add_argument("--plot", type=Path, metavar="DIR", help="write the figure (tolerance_mc.png) into DIR")
    p.set_defaults(func=cmd_sweep)
