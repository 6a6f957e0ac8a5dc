"""`redpar-hil compare` and `redpar-hil tolerance`: every controller through the full loop, side by side.

Each case is one lockstep run on the reference trajectory (fixed-point firmware, CAN frames on the
virtual bus, encoder and torque quantisation, the one-period command delay).  Cases run in a
process pool, one per core, with a progress bar.  Lockstep runs are bit-reproducible on one machine
and install; another CPU or numpy build rounds the float paths differently in the last bits, so the
Markdown table in docs/RESULTS.md is regenerated to its printed digits (tests/test_paper_results.py).
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import tempfile
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from rich import box
from rich.console import Console
from rich.table import Table
from rich.text import Text

from firmware_model.laws.centralized import CentralizedPSD
from firmware_model.laws.decentralized import DecentralizedPSD
from firmware_model.laws.gpc import GPCLaw
from firmware_model.mechanism import Geometry

from ..argtypes import bounded
from ..engine import Engine, add_engine_options, engine_from_args, map_ordered
from .plots import _figure_legend, save_figure

CONTROLLERS = ("decentralized", "decentralized_no_projection", "centralized", "gpc")
# as each law declares it (the paper counts 3, 12 and 2)
TUNING_PARAMETERS = {
    "decentralized": DecentralizedPSD.n_tuning_parameters,
    "decentralized_no_projection": DecentralizedPSD.n_tuning_parameters,
    "centralized": CentralizedPSD.n_tuning_parameters,
    "gpc": GPCLaw.n_tuning_parameters,
}


R = TypeVar("R")


@dataclass(frozen=True)
class Case:
    """One run of the comparison."""

    controller: str
    tolerance: float  # m; 0 = ideal geometry
    arithmetic: str = "fixed"
    seed: int | None = None  # None: the shipped seed
    periods: int | None = None  # None: the reference trajectory with its hold
    calibrated: Geometry | None = None  # the firmware's geometry instead of the nominal (calibrate)
    calibrated_offsets: tuple[float, ...] | None = None  # and the encoder zero offsets it identified (rad)
    config: str | None = None  # a run file laid over the defaults (a user's own law: docs/LAWS.md)

    @property
    def geometry(self) -> str:
        """The robot as the tables name it: ideal or the ± tolerance."""
        return "ideal" if self.tolerance == 0 else f"±{self.tolerance * 1e3:g} mm"


@dataclass(frozen=True)
class CaseResult:
    """What one case measured (SI units)."""

    case: Case
    max_error: float
    rms_error: float
    peak_torque: tuple[float, ...]
    rms_torque: tuple[float, ...]
    final_unproductive: float
    unproductive_quarter: float  # at a quarter of the run
    max_unproductive: float
    peak_internal: float
    final_internal: float
    ended_by: str
    periods: int
    period: float  # s, the control period (Ts)
    tuning_parameters: int = 0  # as the law declares it (the paper counts 3, 12 and 2)
    t: tuple[float, ...] = ()  # series for the figures (every period of the run)
    torque: tuple[tuple[float, ...], ...] = ()
    s_channel_1: tuple[float, ...] = ()
    s_unproductive: tuple[float, ...] = ()


def run_case(case: Case, keep_series: bool = False) -> CaseResult:
    """One lockstep run of a case (picklable: runs in a worker process)."""
    from ..runners.recorder import load_recording, running_rows
    from ..runners.run import RunOptions, run
    from ..settings import load_run_config
    from ..wire.bus import BusSettings

    cfg = load_run_config(case.config)
    if case.controller in CONTROLLERS:
        projection = case.controller != "decentralized_no_projection"
        law = "decentralized" if case.controller.startswith("decentralized") else case.controller
        cfg = cfg.with_law(law, projection)
        n_params = TUNING_PARAMETERS[case.controller]
    elif cfg.custom_law is not None and cfg.law == case.controller:
        n_params = cfg.custom_law.n_tuning_parameters
    else:
        raise ValueError(f"case {case.controller!r} is neither a shipped law nor the law of {case.config}")
    cfg = replace(cfg, arithmetic=case.arithmetic)
    robot = cfg.robot.ideal() if case.tolerance == 0 else cfg.robot.with_inaccuracy(case.tolerance, case.seed)
    offsets = case.calibrated_offsets or robot.calibrated_encoder_offsets
    cfg = replace(
        cfg,
        robot=replace(
            robot, calibrated=case.calibrated or robot.calibrated, calibrated_encoder_offsets=offsets
        ),
    )
    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "case.npz"
        opts = RunOptions(
            mode="lockstep",
            periods=case.periods,
            record=rec,
            bus=BusSettings("virtual", f"compare-{os.getpid()}-{threading.get_ident()}"),
            stop_on_fault=True,
        )
        result = run(cfg, opts)
        arrays, _ = load_recording(rec)
    running = running_rows(arrays)
    unprod = arrays["s_unproductive"][running]
    final_unproductive, unproductive_quarter, max_unproductive = unproductive_figures(unprod)
    series = {}
    if keep_series:
        series = {
            "t": tuple(arrays["t"][running]),
            "torque": tuple(tuple(r) for r in arrays["torque_cmd"][running]),
            "s_channel_1": tuple(arrays["s_channel"][running, 0]),
            "s_unproductive": tuple(unprod),
        }
    st = result.stats
    return CaseResult(
        case=case,
        max_error=st.max_error,
        rms_error=st.rms_error,
        peak_torque=tuple(st.peak_torque),
        rms_torque=tuple(st.rms_torque()),
        final_unproductive=final_unproductive,
        unproductive_quarter=unproductive_quarter,
        max_unproductive=max_unproductive,
        peak_internal=st.peak_internal,
        final_internal=result.final_internal_torque,
        ended_by=result.ended_by,
        periods=st.running_periods,
        period=cfg.robot.period,
        tuning_parameters=n_params,
        **series,
    )


def unproductive_figures(unproductive: np.ndarray) -> tuple[float, float, float]:
    """The unproductive I part over the RUNNING periods of a run: at its end, at a quarter of it, and
    its maximum (N·m; zeros for a run that never ran)."""
    n = len(unproductive)
    if not n:
        return 0.0, 0.0, 0.0
    return float(unproductive[-1]), float(unproductive[n // 4]), float(unproductive.max())


def growth_rate(final: float, quarter: float, periods: int, period: float) -> float:
    """Unproductive I growth from a quarter of the run to its end (N·m/s)."""
    dt = 0.75 * periods * period
    return (final - quarter) / dt if dt > 0 else math.nan


def run_cases(
    cases: Sequence[Case],
    workers: int | None = None,
    keep_series: bool = False,
    console: Console | None = None,
    engine: Engine | None = None,
) -> list[CaseResult]:
    """All cases on the engine (a local pool of ``workers``, one per core by default), with a
    progress bar; the results in case order."""
    return map_on_pool(run_case, [(c, keep_series) for c in cases], workers, "lockstep runs", console, engine)


def map_on_pool(
    fn: Callable[..., R],
    arguments: Sequence[tuple[Any, ...]],
    workers: int | None = None,
    label: str = "runs",
    console: Console | None = None,
    engine: Engine | None = None,
) -> list[R]:
    """``fn(*a)`` for every ``a`` of ``arguments`` on the engine (redpar_hil.engine: by default a
    local pool of ``workers`` processes, one per core; in this process for one), with a progress
    bar; the results in the order of ``arguments``."""
    return map_ordered(fn, arguments, engine or Engine(workers=workers), label, console)


def comparison_cases(
    tolerance: float = 0.0005,
    arithmetics: Sequence[str] = ("fixed", "float"),
    periods: int | None = None,
    config: str | None = None,
    extra: Sequence[str] = (),
) -> list[Case]:
    """Every shipped controller (and ``extra``: a run file's own law), ideal and inaccurate."""
    return [
        Case(c, tol, a, periods=periods, config=config)
        for c, tol, a in itertools.product((*CONTROLLERS, *extra), (0.0, tolerance), arithmetics)
    ]


def configured_extra(config: Path | None) -> tuple[str, ...]:
    """The run file's own law as an extra comparison row (none for a shipped law)."""
    if config is None:
        return ()
    from ..settings import load_run_config

    cfg = load_run_config(config)
    return (cfg.law,) if cfg.custom_law is not None else ()


HEADERS = (
    "controller",
    "geometry",
    "arith",
    "max err [µm]",
    "RMS err [µm]",
    "peak torque 1/2/3/4 [N·m]",
    "RMS torque 1/2/3/4 [N·m]",
    "final unprod. I [N·m]",
    "internal peak / final [N·m]",
    "params",
)


def table_rows(results: Sequence[CaseResult]) -> list[tuple[str, ...]]:
    rows = []
    for r in results:
        c = r.case
        rows.append(
            (
                c.controller,
                c.geometry,
                c.arithmetic,
                f"{r.max_error * 1e6:.1f}",
                f"{r.rms_error * 1e6:.1f}",
                "/".join(f"{v:.1f}" for v in r.peak_torque),
                "/".join(f"{v:.2f}" for v in r.rms_torque),
                f"{r.final_unproductive:.3g}",
                f"{r.peak_internal:.2f} / {r.final_internal:.2f}",
                str(r.tuning_parameters),
            )
        )
    return rows


NAME_WIDTH = 16  # the controller column of a terminal table: the shipped names fit, longer ones fold


def _rich(
    title: str,
    headers: Sequence[str],
    rows: Sequence[Sequence[str]],
    left: Sequence[str] = (),
    caption: str | None = None,
) -> Table:
    """A terminal table that reads at 100 columns: headers on several lines (the unit on its own),
    no cell wrapped or cut (a name too long for its column folds onto the next line), no vertical
    rules, the caption under it."""
    t = Table(
        title=title,
        caption=caption,
        box=box.SIMPLE_HEAD,  # its column separator is a space: with no padding, one space between columns
        padding=0,
        caption_justify="left",
    )
    for h in headers:
        t.add_column(
            Text(h),
            justify="left" if h in left else "right",
            no_wrap=h != "controller",
            overflow="fold",
            max_width=NAME_WIDTH if h == "controller" else None,  # a longer (user law) name folds
        )
    for row in rows:
        t.add_row(*row)
    return t


def _markdown(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


TERMINAL_HEADERS = (
    "controller",
    "geometry",
    "arith",
    "max err\n[µm]",
    "RMS err\n[µm]",
    "peak |τ|\ndrive 1/2\n3/4 [N·m]",
    "RMS τ\ndrive 1/2\n3/4 [N·m]",
    "final\nunprod. I\n[N·m]",
    "internal τ\npeak/final\n[N·m]",
    "params\n[count]",
)
CAPTION = (
    "params: how many tuning parameters the law exposes (decentralized: Kp, Ki, Kd shared by the "
    "drives; centralized: Kp, Ki, Kd per Cartesian axis; GPC: N and λ; the paper counts 3, 12 and 2). "
    "Errors are |x_true − x_des| of the true tool point; "
    "torques arm side, drives 1/2 on the first line of a row, 3/4 on the second; "
    "unprod. I: the S-channel part in the null space of R1ᵀ (what eq. 11 removes); "
    "internal τ: the unproductive part of the torques acting on the true mechanism."
)


def terminal_name(controller: str) -> str:
    """A controller as a terminal table shows it: the projection variant on two lines."""
    return controller.replace("_no_projection", "\n no projection")


def terminal_rows(results: Sequence[CaseResult]) -> list[tuple[str, ...]]:
    """The comparison's rows as the terminal shows them: per-drive values two to a line."""

    def two_lines(cell: str) -> str:
        v = cell.split("/")
        return f"{'/'.join(v[:2])}\n{'/'.join(v[2:])}"

    return [
        (
            terminal_name(r.case.controller),
            *row[1:5],
            two_lines(row[5]),
            two_lines(row[6]),
            row[7],
            f"{r.peak_internal:.1f}/{r.final_internal:.1f}",
            row[9],
        )
        for r, row in zip(results, table_rows(results), strict=True)
    ]


def rich_table(results: Sequence[CaseResult], title: str) -> Table:
    """The comparison for the terminal (docs/RESULTS.md has the Markdown one: `markdown_table`)."""
    return _rich(
        title,
        TERMINAL_HEADERS,
        terminal_rows(results),
        left=("controller", "geometry", "arith"),
        caption=CAPTION,
    )


def markdown_table(results: Sequence[CaseResult]) -> str:
    return _markdown(HEADERS, table_rows(results))


def write_results_markdown(results: Sequence[CaseResult], path: Path, command: str) -> None:
    """docs/RESULTS.md: the comparison table, regenerated by the command."""
    text = (
        "# Controller comparison (lockstep, reference trajectory, full CAN path)\n\n"
        f"Regenerate with `{command}`. Lockstep runs are bit-reproducible on one machine and\n"
        "install; on another CPU or numpy build they agree to the printed digit.\n"
        "Tracking error is |x_true − x_des| of the plant's true tool point; torques are arm side;\n"
        "geometry ±0.5 mm is the shipped inaccuracy draw (seed in the robot TOML).\n\n"
        + markdown_table(results)
    )
    kept = path.read_text().partition("\n## ")[2] if path.exists() else ""  # other commands' sections
    path.write_text(text + ("\n## " + kept if kept else ""))


# ---------------------------------------------------------------------------- figures
def write_figures(results: Sequence[CaseResult], out_dir: Path) -> list[Path]:
    """Paper Fig. 6 (path, velocity, acceleration), Fig. 8 (torques per controller), Fig. 3 (S-channel
    of drive 1 in the stop sequence with and without projection)."""
    import matplotlib.pyplot as plt

    from ..runners.session import build_trajectory
    from ..settings import load_run_config

    out_dir.mkdir(parents=True, exist_ok=True)
    files = []
    traj = build_trajectory(load_run_config())
    fig, axes = plt.subplots(3, 1, figsize=(8, 8))
    axes[0].plot(traj.position[:, 0] * 1e3, traj.position[:, 1] * 1e3)
    axes[0].set(xlabel="x [mm]", ylabel="y [mm]", aspect="equal", title="desired path")
    for j, name in enumerate("xy"):
        axes[1].plot(traj.t, traj.velocity[:, j], label=f"{name}'")
        axes[2].plot(traj.t, traj.acceleration[:, j], label=f"{name}''")
    axes[1].set(ylabel="velocity [m/s]")
    axes[2].set(ylabel="acceleration [m/s²]", xlabel="t [s]")
    axes[1].legend()
    axes[2].legend()
    fig.suptitle("the reference trajectory: path and time law (paper Fig. 6)")
    files.append(save_figure(fig, out_dir / "fig6_trajectory.png"))

    chosen = [
        r
        for r in results
        if r.case.arithmetic == "fixed"
        and r.case.tolerance > 0
        and r.t
        and r.case.controller != "decentralized_no_projection"
    ]
    if chosen:
        limit = load_run_config().robot.drive.arm_torque_limit
        fig, axes = plt.subplots(1, len(chosen), figsize=(5 * len(chosen), 4), sharey=True, squeeze=False)
        for ax, r in zip(axes[0], chosen, strict=True):
            tq = np.array(r.torque)
            for i in range(4):
                ax.plot(r.t, tq[:, i], lw=0.8, label=f"drive {i + 1}")
            ax.axhline(limit, color="0.35", ls="--", lw=0.8, label=f"torque limit ±{limit:g} N·m")
            ax.axhline(-limit, color="0.35", ls="--", lw=0.8)
            ax.set(title=f"{r.case.controller} (max err {r.max_error * 1e6:.0f} µm)", xlabel="t [s]")
        axes[0][0].set_ylabel("torque [N·m] (arm side)")
        _figure_legend(fig, axes)
        geometries = sorted({r.case.geometry for r in chosen})
        fig.suptitle(
            f"drive torques per controller on the {' / '.join(geometries)} inaccurate robot "
            "(fixed arithmetic, reference trajectory; paper Fig. 8)"
        )
        files.append(save_figure(fig, out_dir / "fig8_torques.png"))

    pair = {
        r.case.controller: r
        for r in results
        if r.case.arithmetic == "fixed"
        and r.case.tolerance > 0
        and r.t
        and r.case.controller.startswith("decentralized")
    }
    if len(pair) == 2:
        fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
        for ax, name in zip(axes, ("decentralized_no_projection", "decentralized"), strict=True):
            r = pair[name]
            ax.plot(r.t, r.s_channel_1, label="S-channel of drive 1")
            ax.plot(r.t, r.s_unproductive, label="unproductive part (norm, 4 drives)")
            ax.set(ylabel="[N·m]", title=("without" if "no_" in name else "with") + " projection (eq. 11)")
            ax.legend()
        axes[1].set_xlabel("t [s] (the last second is the stop sequence)")
        fig.suptitle("I/S-channel on the inaccurate mechanism (paper Fig. 3)")
        files.append(save_figure(fig, out_dir / "fig3_windup.png"))
    return files


def write_tolerance_figure(results: Sequence[CaseResult], out_dir: Path) -> Path:
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for ctrl in dict.fromkeys(r.case.controller for r in results):
        rs = sorted((r for r in results if r.case.controller == ctrl), key=lambda r: r.case.tolerance)
        if not rs:
            continue
        tol = [r.case.tolerance * 1e3 for r in rs]
        axes[0].plot(tol, [r.max_error * 1e6 for r in rs], "o-", label=ctrl)
        axes[1].plot(tol, [_growth_rate(r) for r in rs], "o-", label=ctrl)
        axes[2].plot(tol, [r.peak_internal for r in rs], "o-", label=ctrl)
    axes[0].set(xlabel="inaccuracy [mm]", ylabel="max tracking error [µm]", yscale="log", title="tracking")
    axes[1].set(xlabel="inaccuracy [mm]", ylabel="unproductive I growth [N·m/s]", title="S-channel windup")
    axes[2].set(xlabel="inaccuracy [mm]", ylabel="peak internal torque [N·m]", title="internal torque")
    _figure_legend(fig, axes)
    fig.suptitle("the controllers over geometric inaccuracy (fixed arithmetic, reference trajectory)")
    return save_figure(fig, out_dir / "tolerance.png")


def _growth_rate(r: CaseResult) -> float:
    """Unproductive I growth from a quarter of the run to its end (N·m/s)."""
    return growth_rate(r.final_unproductive, r.unproductive_quarter, r.periods, r.period)


# ---------------------------------------------------------------------------- CLI
def _wide(console: Console) -> Console:
    """Tables of many columns: don't wrap them to a narrow pipe or CI log."""
    return console if console.is_terminal else Console(width=200)


def cmd_compare(args: argparse.Namespace, console: Console) -> int:
    console = _wide(console)
    arith = ("fixed", "float") if args.arith == "both" else (args.arith,)
    config = str(args.config) if args.config else None
    cases = comparison_cases(args.tolerance, arith, config=config, extra=configured_extra(args.config))
    results = run_cases(cases, keep_series=bool(args.plot), console=console, engine=engine_from_args(args))
    console.print(rich_table(results, "controller comparison (lockstep, reference trajectory)"))
    if args.markdown:
        write_results_markdown(results, args.markdown, "redpar-hil compare --markdown docs/RESULTS.md")
        console.print(f"wrote {args.markdown}")
    if args.plot:
        files = write_figures(results, args.plot)
        console.print("figures: " + ", ".join(map(str, files)))
    return 0


TOLERANCE_HEADERS = (
    "controller",
    "inaccuracy [mm]",
    "max err [µm]",
    "RMS err [µm]",
    "unprod. I growth [N·m/s]",
    "final unprod. I [N·m]",
    "internal peak / final [N·m]",
)


TERMINAL_TOLERANCE_HEADERS = (
    "controller",
    "inaccuracy\n[mm]",
    "max err\n[µm]",
    "RMS err\n[µm]",
    "unprod. I\ngrowth\n[N·m/s]",
    "final\nunprod. I\n[N·m]",
    "internal τ\npeak / final\n[N·m]",
)


def tolerance_rows(results: Sequence[CaseResult]) -> list[tuple[str, ...]]:
    return [
        (
            r.case.controller,
            f"{r.case.tolerance * 1e3:g}",
            f"{r.max_error * 1e6:.1f}",
            f"{r.rms_error * 1e6:.1f}",
            f"{_growth_rate(r):.3g}",
            f"{r.final_unproductive:.3g}",
            f"{r.peak_internal:.2f} / {r.final_internal:.2f}",
        )
        for r in results
    ]


def cmd_tolerance(args: argparse.Namespace, console: Console) -> int:
    console = _wide(console)
    config = str(args.config) if args.config else None
    controllers = (*CONTROLLERS, *configured_extra(args.config))
    cases = [
        Case(c, tol * 1e-3, "fixed", config=config)
        for c, tol in itertools.product(controllers, args.tolerances)
    ]
    results = run_cases(cases, console=console, engine=engine_from_args(args))
    rows = tolerance_rows(results)
    shown = [(terminal_name(row[0]), *row[1:]) for row in rows]
    caption = (
        "inaccuracy: uniform ± on every base coordinate and link length (the shipped seed); "
        "unprod. I growth from a quarter of the run to its end; internal: the unproductive torque "
        "on the true mechanism."
    )
    console.print(
        _rich(
            "tolerance study (fixed arithmetic, reference trajectory)",
            TERMINAL_TOLERANCE_HEADERS,
            shown,
            left=("controller",),
            caption=caption,
        )
    )
    figure = write_tolerance_figure(results, args.plot) if args.plot else None
    if figure:
        console.print(f"figure: {figure}")
    if args.markdown:
        text = (
            "# Tolerance study (lockstep, reference trajectory, fixed arithmetic, full CAN path)\n\n"
            "Regenerate with `redpar-hil tolerance --markdown FILE.md --plot DIR` (one robot per tolerance;\n"
            "docs/TOLERANCE.md is the Monte Carlo of `redpar-hil sweep`).\n"
            "Each inaccuracy is a uniform ±tolerance draw on every base coordinate and link length\n"
            "(the shipped seed). Unproductive I growth is measured from a quarter of the run to its end.\n\n"
            + _markdown(TOLERANCE_HEADERS, rows)
        )
        if figure:
            text += f"\n![tolerance study]({Path('figures') / figure.name})\n"
        args.markdown.write_text(text)
        console.print(f"wrote {args.markdown}")
    return 0


def register(sub: argparse._SubParsersAction, name: str) -> None:
    if name == "compare":
        p = sub.add_parser(
            "compare", help="every controller, ideal and inaccurate, fixed and float: one table"
        )
        p.add_argument(
            "--tolerance", type=float, default=0.0005, help="inaccuracy of the 'inaccurate' case (m)"
        )
        p.add_argument("--arith", choices=("fixed", "float", "both"), default="both")
        p.add_argument(
            "--config",
            type=Path,
            metavar="FILE.toml",
            help="run file laid over the defaults for every case; its own law (docs/LAWS.md) joins as a row",
        )
        p.add_argument("--markdown", type=Path, metavar="FILE.md", help="also write the table as Markdown")
        p.add_argument("--plot", type=Path, metavar="DIR", help="write the paper's Figures 3, 6 and 8")
        add_engine_options(p)
        p.set_defaults(func=cmd_compare)
    else:
        p = sub.add_parser("tolerance", help="the comparison over a range of geometric inaccuracy")
        p.add_argument(
            "--tolerances",
            type=_tolerance_mm,
            nargs="+",
            default=[0.0, 0.1, 0.5, 1.0, 2.0],
            metavar="MM",
            help="inaccuracies in mm (default: 0 0.1 0.5 1 2)",
        )
        p.add_argument("--plot", type=Path, metavar="DIR", help="write the scaling figure")
        p.add_argument(
            "--config",
            type=Path,
            metavar="FILE.toml",
            help="run file laid over the defaults for every case; its own law (docs/LAWS.md) joins as a row",
        )
        p.add_argument("--markdown", type=Path, metavar="FILE.md", help="also write the table as Markdown")
        add_engine_options(p)
        p.set_defaults(func=cmd_tolerance)


_tolerance_mm = bounded(
    float, "a number of millimetres", lambda v: 0 <= v <= 10, "must be within 0 .. 10 mm, got {text}"
)

__all__ = ["Case", "CaseResult", "comparison_cases", "run_case", "run_cases"]
