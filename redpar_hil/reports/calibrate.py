"""`redpar-hil calibrate`: identify the robot's geometry from its redundant encoders (docs/CALIBRATION.md).

    redpar-hil calibrate --run-poses --out calibrated.toml     calibration run over the wire + identification
    redpar-hil calibrate RUN.npz --out calibrated.toml         identification from an existing recording
    redpar-hil calibrate --study --seeds 2002 1 2              every law on the nominal and calibrated models

The written file is a run configuration: `tools/hil_sim.py --config calibrated.toml` runs the same
simulated robot with the calibrated geometry in the firmware.
"""

from __future__ import annotations

import argparse
import math
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.markup import escape

from firmware_model.mechanism import geometry_vector

from ..argtypes import bounded
from ..calibration import (
    CalibrationError,
    CalibrationPlan,
    Identification,
    Measurements,
    calibrated_config_text,
    calibrated_offsets,
    calibration_run,
    identifiability_by_external,
    identify,
    measurements_from_recording,
    model_error,
    tool_point_error,
)
from ..settings import RunConfig, load_run_config
from .compare import CONTROLLERS, Case, CaseResult, _markdown, _rich, _wide, map_on_pool, run_cases
from .plots import save_figure

BOUND_SIGMAS = 4.0  # the stated bound: |seen error| <= 4 σ of the propagated quantisation and tracker noise


# ---------------------------------------------------------------------------- report of one identification
def summary_rows(ident: Identification, half_width: float) -> list[tuple[str, str]]:
    rows = [
        ("poses", str(ident.n_poses)),
        ("external tool points", f"{ident.n_external} (σ = {ident.tracker_sigma * 1e6:g} µm)"),
        ("encoder LSB at the arm", f"{ident.lsb * 1e6:.3f} µrad"),
        (
            "loop-closure RMS nominal → calibrated",
            f"{ident.loop_rms_before * 1e6:.3f} → {ident.loop_rms_after * 1e6:.3f} µm",
        ),
    ]
    if ident.n_external:
        rows.append(
            (
                "tracker RMS nominal → calibrated",
                f"{ident.tracker_rms_before * 1e6:.2f} → {ident.tracker_rms_after * 1e6:.2f} µm",
            )
        )
    unseen = [n for n, share in ident.unseen.items() if share > 0.5]
    rows.append(("directions the data cannot see", ", ".join(unseen) or "none"))
    if unseen:
        rows.append(("kept at", "the nominal values (not identified: add external points)"))
    sv = ident.singular_values / ident.singular_values[0]
    rows.append(("singular values / largest", " ".join(f"{v:.2g}" for v in sv)))
    for rel, parts in ident.weakest:
        what = ", ".join(f"{name} {v:+.2f}" for name, v in parts)
        rows.append((f"weak seen direction ({rel:.2g} of the largest)", what))
    if ident.offsets is not None:
        rows.append(("encoder zero offsets identified", "yes (4, with the geometry)"))
    if ident.true is not None:
        true_offsets = ident.true_offsets if ident.true_offsets is not None else np.zeros(4)
        before = tool_point_error(ident.nominal, ident.true, half_width, angle_error=tuple(true_offsets))
        after = model_error(ident, half_width)
        assert after is not None
        rows.append(
            (
                "static tool-point error max / RMS, nominal → calibrated",
                f"{before[0] * 1e6:.1f} / {before[1] * 1e6:.1f} → "
                f"{after[0] * 1e6:.2f} / {after[1] * 1e6:.2f} µm",
            )
        )
        if ident.error is not None:
            ok = ident.within_bound(BOUND_SIGMAS)
            rows.append(
                (
                    f"seen parameters within {BOUND_SIGMAS:g}σ of the quantisation and tracker noise",
                    f"{int(ok.sum())} of {len(ok)}",
                )
            )
    return rows


PARAMETER_HEADERS = (
    "parameter",
    "nominal [mm, mrad]",
    "calibrated [mm, mrad]",
    "true − nominal [µm, µrad]",
    "error [µm, µrad]",
    "seen error [µm, µrad]",
    "predicted σ [µm, µrad]",
)


def parameter_rows(ident: Identification) -> list[tuple[str, ...]]:
    """One row per identified parameter: lengths in mm / µm, the encoder offsets in mrad / µrad."""
    nom = np.concatenate([geometry_vector(ident.nominal), np.zeros(len(ident.names) - 16)])
    est = ident.theta
    true, err, seen = ident.true_theta, ident.error, ident.seen_error
    rows = []
    for i, name in enumerate(ident.names):
        rows.append(
            (
                name,
                f"{nom[i] * 1e3:.3f}",
                f"{est[i] * 1e3:.6f}",
                "" if true is None else f"{(true[i] - nom[i]) * 1e6:.1f}",
                "" if err is None else f"{err[i] * 1e6:.2f}",
                "" if seen is None else f"{seen[i] * 1e6:.2f}",
                f"{ident.predicted_std[i] * 1e6:.2f}",
            )
        )
    return rows


IDENTIFIABILITY_HEADERS = (
    "external points",
    "unseen directions",
    "smallest seen σ / largest",
    "loop-closure RMS [µm]",
    "static tool error max [µm]",
)


def identifiability_rows(
    m: Measurements, half_width: float, counts: Sequence[int], offsets: bool = True
) -> list[tuple[str, ...]]:
    rows = []
    for row in identifiability_by_external(m, tuple(counts), offsets):
        ident: Identification = row["identification"]
        err = model_error(ident, half_width)
        tool = "" if err is None else f"{err[0] * 1e6:.1f}"
        rows.append(
            (
                str(row["external"]),
                ", ".join(row["unseen"]) or "none",
                f"{row['smallest_seen']:.2g}",
                f"{row['loop_rms_after'] * 1e6:.3f}",
                tool,
            )
        )
    return rows


def print_identification(
    console: Console,
    m: Measurements,
    ident: Identification,
    half_width: float,
    counts: Sequence[int],
    markdown: Path | None = None,
    offsets: bool = True,
) -> None:
    """The three tables (summary, parameters, identifiability by external points); Markdown too."""
    tables = (
        ("kinematic calibration", ("quantity", "value"), summary_rows(ident, half_width), ("quantity",)),
        ("identified geometry", PARAMETER_HEADERS, parameter_rows(ident), ("parameter",)),
        (
            "identifiability by external points",
            IDENTIFIABILITY_HEADERS,
            identifiability_rows(m, half_width, counts, offsets),
            ("unseen directions",),
        ),
    )
    for title, headers, rows, left in tables:
        console.print(_rich(title, headers, rows, left))
    if markdown:
        markdown.write_text("\n".join(f"**{t}**\n\n" + _markdown(h, r) for t, h, r, _ in tables))


# ---------------------------------------------------------------------------- the study
@dataclass(frozen=True)
class SeedCalibration:
    """One robot's calibration: the encoders-only and the encoders + K points identification."""

    seed: int
    encoders: Identification
    external: Identification


def calibrate_seed(cfg: RunConfig, plan: CalibrationPlan, seed: int, offsets: bool = True) -> SeedCalibration:
    """The calibration run and both identifications for the robot of `seed` (runs in a worker);
    `offsets`: the encoder zero offsets identified too."""
    robot = cfg.robot.with_inaccuracy(cfg.robot.inaccuracy.tolerance or 0.0005, seed)
    cfg = replace(cfg, robot=robot)
    with tempfile.TemporaryDirectory() as tmp:
        run_file = calibration_run(cfg, plan, Path(tmp) / "cal.npz")
        m = measurements_from_recording(run_file)
    return SeedCalibration(seed, identify(m.with_external(0), offsets=offsets), identify(m, offsets=offsets))


STUDY_HEADERS = (
    "seed",
    "controller",
    "firmware model",
    "max err [µm]",
    "RMS err [µm]",
    "unprod. I growth [N·m/s]",
    "growth in the hold [N·m/s]",
    "final unprod. I [N·m]",
    "internal peak / final [N·m]",
)


def hold_growth(r: CaseResult, hold: float) -> float:
    """Growth of the unproductive I part through the final hold (N·m/s)."""
    n = round(hold / r.period)
    u = r.s_unproductive
    if n < 1 or len(u) <= n:
        return math.nan
    return (u[-1] - u[-1 - n]) / hold


def study_rows(results: Sequence[tuple[int, str, CaseResult]], hold: float) -> list[tuple[str, ...]]:
    from .compare import _growth_rate

    return [
        (
            "—" if r.case.tolerance == 0 else str(seed),
            r.case.controller,
            model,
            f"{r.max_error * 1e6:.1f}",
            f"{r.rms_error * 1e6:.1f}",
            f"{_growth_rate(r):.3g}",
            f"{hold_growth(r, hold):.3g}",
            f"{r.final_unproductive:.3g}",
            f"{r.peak_internal:.2f} / {r.final_internal:.2f}",
        )
        for seed, model, r in results
    ]


DISTRIBUTION_HEADERS = ("controller", "firmware model", "robots", "max err median [µm]", "max err worst [µm]")


def distribution_rows(results: Sequence[tuple[int, str, CaseResult]]) -> list[tuple[str, ...]]:
    groups: dict[tuple[str, str], list[float]] = {}
    for _seed, model, r in results:
        groups.setdefault((r.case.controller, model), []).append(r.max_error)
    return [
        (c, model, str(len(v)), f"{np.median(v) * 1e6:.1f}", f"{max(v) * 1e6:.1f}")
        for (c, model), v in groups.items()
    ]


def run_study(
    cfg: RunConfig,
    plan: CalibrationPlan,
    seeds: Sequence[int],
    jobs: int | None,
    console: Console,
    offsets: bool = True,
) -> tuple[list[SeedCalibration], list[tuple[int, str, CaseResult]]]:
    """Calibrate each robot, then every law on the ideal robot, and on each robot with the nominal,
    the encoders-only and the encoders + K points model."""
    cals = map_on_pool(
        calibrate_seed, [(cfg, plan, s, offsets) for s in seeds], jobs, "calibration runs", console
    )
    tol = cfg.robot.inaccuracy.tolerance or 0.0005
    labelled: list[tuple[int, str, Case]] = [(0, "ideal robot", Case(c, 0.0)) for c in CONTROLLERS]
    k = plan.external
    lsb = cfg.robot.drive.rad_per_increment
    prior = cfg.robot.calibrated_encoder_offsets

    def model(ident: Identification) -> dict:
        offsets = calibrated_offsets(ident, prior, lsb) if ident.offsets is not None else None
        return {"calibrated": ident.estimate, "calibrated_offsets": offsets}

    for cal in cals:
        for c in CONTROLLERS:
            labelled += [
                (cal.seed, "nominal", Case(c, tol, seed=cal.seed)),
                (cal.seed, "encoders only", Case(c, tol, seed=cal.seed, **model(cal.encoders))),
                (cal.seed, f"encoders + {k} points", Case(c, tol, seed=cal.seed, **model(cal.external))),
            ]
    results = run_cases([case for _, _, case in labelled], jobs, keep_series=True, console=console)
    return cals, [(s, model, r) for (s, model, _), r in zip(labelled, results, strict=True)]


def write_study_figure(results: Sequence[tuple[int, str, CaseResult]], out_dir: Path) -> Path:
    """Max tracking error per law for each firmware model (log scale), every robot a marker."""
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    models = list(dict.fromkeys(model for _, model, _ in results))
    fig, ax = plt.subplots(figsize=(9, 4.5))
    width = 0.8 / len(models)
    for j, model in enumerate(models):
        for i, c in enumerate(CONTROLLERS):
            v = [r.max_error * 1e6 for _, mo, r in results if mo == model and r.case.controller == c]
            x = i + (j - (len(models) - 1) / 2) * width
            ax.bar(x, float(np.median(v)), width, color=f"C{j}", label=model if i == 0 else None, alpha=0.7)
            ax.plot([x] * len(v), v, "k.", ms=3)
    ax.set_xticks(range(len(CONTROLLERS)), [c.replace("_", "\n") for c in CONTROLLERS])
    ax.set(yscale="log", ylabel="max tracking error [µm]", title="before/after calibration (bars: median)")
    ax.legend(fontsize=8)
    return save_figure(fig, out_dir / "calibration_errors.png")


def write_singular_value_figure(cal: SeedCalibration, out_dir: Path) -> Path:
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 4))
    for ident, label in (
        (cal.encoders, "encoders only"),
        (cal.external, f"+ {cal.external.n_external} points"),
    ):
        s = ident.singular_values / ident.singular_values[0]
        ax.semilogy(range(1, len(s) + 1), np.maximum(s, 1e-18), "o-", label=label)
    ax.set(xlabel="index", ylabel="singular value / largest", title="identification Jacobian")
    ax.legend()
    return save_figure(fig, out_dir / "calibration_singular_values.png")


# ---------------------------------------------------------------------------- a calibration sweep
SWEEP_HEADERS = (
    "robots",
    "GPC max err median [µm]",
    "p95 [µm]",
    "p95 90 % CI [µm]",
    "worst [µm]",
    "within the target",
    "model error median / p95 [µm]",
    "offset error median / p95 [µrad]",
)


def sweep_rows(rows: Sequence[dict], target: float, fraction: float) -> list[tuple[str, ...]]:
    """One line per law of a calibration sweep's rows (`redpar-hil sweep` with [calibration]): the
    calibrated robots' max tracking error (median, the `fraction` quantile with its confidence
    interval, worst), how many meet `target`, and how well the calibration itself did."""
    from .sweep_answers import quantile, quantile_interval

    out = []
    for law in dict.fromkeys(r["law"] for r in rows):
        mine = [r for r in rows if r["law"] == law]
        err = [r["max_error"] for r in mine]
        model = [r["cal_model_error"] for r in mine]
        offsets = [r["cal_offset_error"] for r in mine]
        lo, hi = quantile_interval(err, fraction)
        met = sum(e <= target for e in err)
        out.append(
            (
                str(len(mine)),
                f"{np.median(err) * 1e6:.1f}",
                f"{quantile(err, fraction) * 1e6:.2f}",
                f"{lo * 1e6:.2f} – {hi * 1e6:.2f}",
                f"{max(err) * 1e6:.2f}",
                f"{met} of {len(mine)} ({100 * met / len(mine):.0f} %) ≤ {target * 1e6:g} µm",
                f"{np.median(model) * 1e6:.2f} / {quantile(model, fraction) * 1e6:.2f}",
                f"{np.median(offsets) * 1e6:.0f} / {quantile(offsets, fraction) * 1e6:.0f}",
            )
        )
    return out


def write_sweep_figure(rows: Sequence[dict], target: float, fraction: float, out_dir: Path) -> Path:
    """The calibrated robots' max tracking error, sorted (the empirical distribution), with the
    target and the `fraction` quantile."""
    import matplotlib.pyplot as plt

    from .sweep_answers import quantile

    out_dir.mkdir(parents=True, exist_ok=True)
    err = np.sort([r["max_error"] for r in rows]) * 1e6
    model = np.sort([r["cal_model_error"] for r in rows]) * 1e6
    share = np.arange(1, len(err) + 1) / len(err)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.step(err, share, where="post", label="GPC max tracking error, calibrated model")
    ax.step(model, share, where="post", label="static error of the calibrated model (workspace)")
    q = quantile(list(err), fraction)
    ax.axvline(target * 1e6, color="k", ls="--", lw=1, label=f"target {target * 1e6:g} µm")
    ax.axhline(fraction, color="grey", ls=":", lw=1)
    ax.plot([q], [fraction], "ro", label=f"{fraction:.0%} quantile: {q:.2f} µm")
    ax.set(
        xlabel="µm",
        ylabel="share of the robots",
        title=f"{len(err)} robots (±0.5 mm, ±2 mrad encoder offsets), each calibrated",
    )
    ax.legend(fontsize=8, loc="lower right")
    return save_figure(fig, out_dir / "calibration_sweep.png")


def _sweep_report(args: argparse.Namespace, console: Console) -> int:
    from .sweep_store import _pyarrow

    rows = _pyarrow().parquet.read_table(args.sweep_rows).to_pylist()
    if not rows or "cal_model_error" not in rows[0]:
        from ..cli import UsageError

        raise UsageError(
            f"{args.sweep_rows}: not the rows of a sweep with [calibration] (no cal_model_error)"
        )
    table = sweep_rows(rows, args.target * 1e-6, 0.95)
    console.print(_rich("calibrated robots", SWEEP_HEADERS, table, ()))
    if args.plot:
        console.print(f"figure: {write_sweep_figure(rows, args.target * 1e-6, 0.95, args.plot)}")
    if args.markdown:
        args.markdown.write_text(_markdown(SWEEP_HEADERS, table))
        console.print(f"wrote {escape(str(args.markdown))}")
    return 0


# ---------------------------------------------------------------------------- CLI
def _plan(args: argparse.Namespace) -> CalibrationPlan:
    return CalibrationPlan(
        poses=args.poses,
        grid=args.grid,
        samples=args.samples,
        external=CalibrationPlan.external if args.external is None else args.external,
        tracker_sigma=args.tracker_sigma * 1e-6,
        tracker_seed=args.tracker_seed,
    )


def _config(args: argparse.Namespace) -> RunConfig:
    cfg = load_run_config(args.config)
    if args.controller:
        cfg = replace(cfg, law=args.controller)
    if args.seed is not None:
        cfg = replace(
            cfg, robot=cfg.robot.with_inaccuracy(cfg.robot.inaccuracy.tolerance or 0.0005, args.seed)
        )
    return cfg


def cmd_calibrate(args: argparse.Namespace, console: Console) -> int:
    from ..cli import UsageError

    console = _wide(console)
    try:
        if args.sweep_rows:
            return _sweep_report(args, console)
        if args.study:
            return _study(args, console)
        if (args.run is None) == (not args.run_poses):
            raise UsageError("give a recording (calibrate RUN.npz) or --run-poses, not both and not neither")
        cfg = _config(args)
        plan = _plan(args)
        if args.run_poses:
            with tempfile.TemporaryDirectory() as tmp:
                run_file = args.record or Path(tmp) / "calibration_run.npz"
                calibration_run(cfg, plan, run_file)
                m = measurements_from_recording(run_file)
            if args.record:
                console.print(f"calibration run: {escape(str(args.record))}")
        else:
            m = measurements_from_recording(
                args.run,
                samples=args.samples,
                external=args.external,
                tracker_sigma=args.tracker_sigma * 1e-6,
                tracker_seed=args.tracker_seed,
            )
        offsets = not args.no_offsets
        ident = identify(m, offsets=offsets)
        half = float(m.meta.get("robot", {}).get("workspace_half_width", cfg.robot.workspace_half_width))
        print_identification(console, m, ident, half, range(len(m.ext_rows) + 1), args.markdown, offsets)
        if args.out:
            args.out.write_text(calibrated_config_text(ident, m.meta))
            console.print(
                f"wrote {escape(str(args.out))} (run it: tools/hil_sim.py --config {escape(str(args.out))})"
            )
    except CalibrationError as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        raise UsageError(f"{getattr(exc, 'filename', '') or ''}: {exc.strerror or exc}") from None
    return 0


def _study(args: argparse.Namespace, console: Console) -> int:
    cfg = _config(args)
    plan = _plan(args)
    seeds = args.seeds or [cfg.robot.inaccuracy.seed]
    cals, results = run_study(cfg, plan, seeds, args.workers, console, offsets=not args.no_offsets)
    hold = cfg.trajectory.hold
    rows = study_rows(results, hold)
    console.print(
        _rich(
            "calibrated vs nominal model (lockstep, reference trajectory)",
            STUDY_HEADERS,
            rows,
            ("controller", "firmware model"),
        )
    )
    dist = distribution_rows(results)
    if len(seeds) > 1:
        console.print(_rich("over the robots", DISTRIBUTION_HEADERS, dist, ("controller", "firmware model")))
    figures = []
    if args.plot:
        figures = [write_study_figure(results, args.plot), write_singular_value_figure(cals[0], args.plot)]
        console.print("figures: " + ", ".join(map(str, figures)))
    if args.markdown:
        text = _markdown(STUDY_HEADERS, rows)
        if len(seeds) > 1:
            text += "\n" + _markdown(DISTRIBUTION_HEADERS, dist)
        args.markdown.write_text(text)
        console.print(f"wrote {escape(str(args.markdown))}")
    return 0


_um = bounded(float, "micrometres", lambda v: 0 <= v <= 1000, "must be in 0 .. 1000 µm, got {text}")


def _count(low: int, high: int):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if not low <= v <= high:
            raise argparse.ArgumentTypeError(f"must be in {low} .. {high}, got {text}")
        return v

    return parse


def register(sub: argparse._SubParsersAction, name: str) -> None:
    from ..settings import LAWS

    p = sub.add_parser(
        name, help="identify the geometry from the redundant encoders; write a calibrated configuration"
    )
    p.add_argument("run", nargs="?", type=Path, metavar="RUN.npz", help="a recording to identify from")
    p.add_argument("--run-poses", action="store_true", help="make the calibration run over the wire first")
    p.add_argument("--out", type=Path, metavar="FILE.toml", help="write the calibrated run configuration")
    p.add_argument("--record", type=Path, metavar="RUN.npz", help="--run-poses: keep the calibration run")
    p.add_argument(
        "--config", type=Path, metavar="FILE.toml", help="the robot and controller (docs/CONFIG.md)"
    )
    p.add_argument("--seed", type=_count(0, 2**31), help="seed of the robot's inaccuracy draw")
    p.add_argument("--controller", choices=LAWS, help="the law that moves the robot in the calibration run")
    p.add_argument(
        "--poses", choices=("grid", "path"), default="grid", help="grid of stops, or rows along the path"
    )
    p.add_argument("--grid", type=_count(2, 30), default=7, help="stops per side of the grid (default 7)")
    p.add_argument("--samples", type=_count(4, 100000), default=60, help="rows along a path (default 60)")
    p.add_argument(
        "--external",
        type=_count(0, 1000),
        help=f"tool-point measurements (simulated laser tracker) at this many poses (default "
        f"{CalibrationPlan.external}; for a plain recording: 0)",
    )
    p.add_argument(
        "--tracker-sigma", type=_um, default=5.0, metavar="UM", help="tracker noise σ in µm (default 5)"
    )
    p.add_argument(
        "--tracker-seed", type=_count(0, 2**31), help="tracker noise seed (default: the robot's seed)"
    )
    p.add_argument("--study", action="store_true", help="every law on the nominal and the calibrated models")
    p.add_argument(
        "--no-offsets",
        action="store_true",
        help="identify the 16 geometric parameters only (encoders with a known zero; default: + 4 offsets)",
    )
    p.add_argument(
        "--sweep-rows",
        type=Path,
        metavar="RUNS.parquet",
        help="report the rows of a calibration sweep (redpar-hil sweep with [calibration]; CALIBRATION.md)",
    )
    p.add_argument(
        "--target", type=_um, default=5.0, metavar="UM", help="--sweep-rows: target max error (µm)"
    )
    p.add_argument("--seeds", type=_count(0, 2**31), nargs="+", metavar="SEED", help="--study: the robots")
    p.add_argument("--markdown", type=Path, metavar="FILE.md", help="also write the tables as Markdown")
    p.add_argument("--plot", type=Path, metavar="DIR", help="--study: write the figures")
    p.add_argument(
        "--workers", type=_count(1, 1024), help="--study: local worker processes (default: one per core)"
    )
    p.set_defaults(func=cmd_calibrate)
