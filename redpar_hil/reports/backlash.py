"""`redpar-hil backlash`: the anti-backlash task (paper ref. [7]) shown - every law with and without
the anti-backlash preload, on gears with backlash, on the ideal and on the ±0.5 mm robot.

Each case is a lockstep run of the reference trajectory (the full CAN path, as `compare`'s) with
the gears' play in the plant (`[robot.drive] backlash`), the law's preload (`[controller]
anti_backlash_preload`; the GPC's is its QP's) and the firmware's flank compensation
(`[boot] flank_compensation`: the home offsets take out the half play the preload holds each
motor ahead of its arm).  Per case: the max / RMS tracking error, how often each drive's commanded
torque changed sign, how often each motor changed flank in its play, the flank impacts and the
peak internal torque.  docs/RESULTS.md keeps the table and docs/BACKLASH.md the model;
`--plot` draws the error and the flank state over time.
"""

from __future__ import annotations

import argparse
import math
import os
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console

from .compare import _markdown, _rich, _wide, map_on_pool
from .plots import save_figure

ARCMIN = math.pi / (180.0 * 60.0)  # rad
BACKLASH = 2.0 * ARCMIN  # the study's play: 2 arcmin total at the arm (a precision planetary gear)
PRELOAD = 1.0  # N·m: every drive at least this on its side
LAWS = ("decentralized", "centralized", "gpc")
SECTION = "## Gear backlash and the anti-backlash preload (paper ref. [7])"
ZOOM = (1.0, 1.05)  # s: the window the figure shows the flank changes without preload in


@dataclass(frozen=True)
class BacklashCase:
    """One run of the study (SI: rad, N·m, m)."""

    law: str
    tolerance: float  # m; 0: the ideal robot
    backlash: float  # rad, total play of every gear
    preload: float = 0.0
    flank_compensation: bool = True
    seed: int | None = None  # None: the shipped seed

    @property
    def geometry(self) -> str:
        return "ideal" if self.tolerance == 0 else f"±{self.tolerance * 1e3:g} mm"


@dataclass(frozen=True)
class BacklashResult:
    """What one case measured; the series (every running period) only with keep_series."""

    case: BacklashCase
    max_error: float  # m
    rms_error: float  # m
    sign_changes: tuple[int, ...]  # per drive: sign changes of the commanded torque, running phase
    flank_changes: tuple[int, ...]  # per drive: the motor changed flank (none without backlash)
    impacts: int  # flank impacts over the run
    peak_internal: float  # N·m
    ended_by: str
    t: tuple[float, ...] = ()
    error: tuple[float, ...] = ()
    contact: tuple[tuple[float, ...], ...] = ()  # per period: each drive's flank (+1, -1) or 0 (free)
    extra: dict[str, Any] = field(default_factory=dict)


def case_config(case: BacklashCase) -> Any:
    """The run configuration of a case: the shipped defaults with the case's law, robot, play and
    preload."""
    from ..settings import load_run_config

    cfg = load_run_config().with_law(case.law)
    robot = cfg.robot.ideal() if case.tolerance == 0 else cfg.robot.with_inaccuracy(case.tolerance, case.seed)
    robot = replace(robot, backlash=case.backlash)
    gpc = replace(cfg.gpc, anti_backlash_preload=case.preload if case.law == "gpc" else 0.0)
    preload = case.preload if case.law != "gpc" else 0.0
    boot = replace(cfg.boot, flank_compensation=case.flank_compensation)
    return replace(cfg, robot=robot, gpc=gpc, anti_backlash_preload=preload, boot=boot)


class _Watch:
    """Observer of a run: the tracking error and the motors' flank state per running period."""

    def __init__(self, loop: Any) -> None:
        self.loop = loop
        self.t: list[float] = []
        self.error: list[float] = []
        self.contact: list[tuple[float, ...]] = []
        self.torque: list[tuple[int, ...]] = []

    def __call__(self, loop: Any, n: int) -> None:
        from firmware_model.cycle import Mode

        st = loop.firmware.status
        if st.mode is not Mode.RUNNING or st.last_output is None:
            return
        plant = loop.rig.plant
        self.t.append(loop.t)
        self.error.append(math.dist(st.last_output.x_des, loop.x_true))
        self.contact.append(tuple(float(c) for c in plant.contact) if plant.has_backlash else (0.0,) * 4)
        self.torque.append(tuple(st.command))

    def close(self) -> None:
        pass


def sign_changes(torques: np.ndarray) -> tuple[int, ...]:
    """Per column: how often the sign changes between successive non-zero values."""
    out = []
    for col in np.asarray(torques).T:
        s = np.sign(col[col != 0])
        out.append(int(np.count_nonzero(s[1:] != s[:-1])))
    return tuple(out)


def run_backlash_case(case: BacklashCase, keep_series: bool = False) -> BacklashResult:
    """One lockstep run of a case (picklable: runs in a worker process)."""
    from ..runners.run import RunOptions, run
    from ..wire.bus import BusSettings

    cfg = case_config(case)
    watches: list[_Watch] = []

    def watch(loop: Any) -> _Watch:
        watches.append(_Watch(loop))
        return watches[-1]

    opts = RunOptions(
        mode="lockstep",
        bus=BusSettings("virtual", f"backlash-{os.getpid()}-{threading.get_ident()}"),
        dashboard=watch,
    )
    result = run(cfg, opts)
    (w,) = watches
    plant = w.loop.rig.plant
    err = np.array(w.error)
    flanks = tuple(int(v) for v in plant.flank_changes) if plant.has_backlash else (0, 0, 0, 0)
    series: dict[str, Any] = {}
    if keep_series:
        series = {"t": tuple(w.t), "error": tuple(w.error), "contact": tuple(w.contact)}
    return BacklashResult(
        case=case,
        max_error=float(err.max()),
        rms_error=float(np.sqrt(np.mean(err * err))),
        sign_changes=sign_changes(np.array(w.torque)),
        flank_changes=flanks,
        impacts=int(plant.tally[0]) if plant.has_backlash else 0,
        peak_internal=result.stats.peak_internal,
        ended_by=result.ended_by,
        **series,
    )


def study_cases() -> list[BacklashCase]:
    """Every law, ideal and ±0.5 mm robot, without backlash and with 2 arcmin, without and with the
    preload; and the GPC's preload without the flank compensation (what the compensation buys)."""
    cases = []
    for law in LAWS:
        for tol in (0.0, 0.0005):
            for play in (0.0, BACKLASH):
                for preload in (0.0, PRELOAD):
                    cases.append(BacklashCase(law, tol, play, preload))
            cases.append(BacklashCase(law, tol, BACKLASH, PRELOAD, flank_compensation=False))
    return cases


HEADERS = (
    "law",
    "geometry",
    "backlash [arcmin]",
    "preload [N·m]",
    "flank comp.",
    "max err [µm]",
    "RMS err [µm]",
    "torque sign changes 1/2/3/4",
    "flank changes 1/2/3/4",
    "impacts",
    "internal peak [N·m]",
)


def table_rows(results: Sequence[BacklashResult]) -> list[tuple[str, ...]]:
    rows = []
    for r in results:
        c = r.case
        play = c.backlash > 0
        rows.append(
            (
                c.law,
                c.geometry,
                f"{c.backlash / ARCMIN:g}",
                f"{c.preload:g}",
                ("yes" if c.flank_compensation else "no") if play and c.preload else "—",
                f"{r.max_error * 1e6:.1f}",
                f"{r.rms_error * 1e6:.1f}",
                "/".join(str(v) for v in r.sign_changes),
                "/".join(str(v) for v in r.flank_changes) if play else "—",
                str(r.impacts) if play else "—",
                f"{r.peak_internal:.2f}",
            )
        )
    return rows


def markdown_table(results: Sequence[BacklashResult]) -> str:
    return _markdown(HEADERS, table_rows(results))


def write_section(results: Sequence[BacklashResult], path: Path, command: str, figure: Path | None) -> None:
    """The study's section of docs/RESULTS.md (replaced where it is, else appended)."""
    body = (
        f"{SECTION}\n\n"
        f"Regenerate with `{command}` (docs/BACKLASH.md: the model and what the table shows). The same\n"
        "lockstep runs of the reference trajectory with every gear's play 2 arcmin (5.82e-4 rad at the\n"
        "arm) in the plant: the encoders read the motors, which drive their arms only from a flank.\n"
        f"Preload {PRELOAD:g} N·m: internal torque holds every drive at least that on one side (the\n"
        "GPC in its QP, the PSDs by the smallest null-space torque added to their command); flank\n"
        "comp.: the boot-up's home offsets take out the half play the preload holds each motor\n"
        "ahead of its arm. Sign and flank changes are counted over the running phase per drive.\n\n"
        + markdown_table(results)
    )
    if figure is not None:
        body += f"\n![error and flank state](figures/{figure.name})\n"
    text = path.read_text() if path.exists() else ""
    if SECTION in text:
        head, _, rest = text.partition(SECTION)
        tail = rest.find("\n## ")
        text = head + body + (rest[tail:] if tail >= 0 else "")
    else:
        text = text.rstrip("\n") + "\n\n" + body
    path.write_text(text)


def write_figure(results: Sequence[BacklashResult], out_dir: Path) -> Path:
    """The GPC on the ideal robot with 2 arcmin of play, without and with the preload: the tracking
    error over time, and each motor's flank state (+1 / −1 on a flank, 0 free in the play)."""
    import matplotlib.pyplot as plt

    picks = [
        r
        for r in results
        if r.case.law == "gpc" and r.case.tolerance == 0 and r.case.backlash > 0 and r.case.flank_compensation
    ]
    ref = next(r for r in results if r.case.law == "gpc" and r.case.tolerance == 0 and r.case.backlash == 0)
    out_dir.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(3, 1, figsize=(9, 8))
    ax = axes[0]
    ax.semilogy(ref.t, np.maximum(np.array(ref.error) * 1e6, 1e-3), "k-", lw=0.8, label="no backlash")
    for r, color in zip(picks, ("C3", "C0"), strict=False):
        label = f"2 arcmin, preload {r.case.preload:g} N·m"
        ax.semilogy(r.t, np.maximum(np.array(r.error) * 1e6, 1e-3), color=color, lw=0.8, label=label)
    ax.set(ylabel="|x_true − x_des| [µm]", xlabel="t [s]", title="GPC, ideal robot: tracking error")
    ax.legend(fontsize=8)
    for ax, r, window in zip(axes[1:], picks, (ZOOM, None), strict=False):
        t, c = np.array(r.t), np.array(r.contact)
        keep = (t >= window[0]) & (t <= window[1]) if window else np.ones(len(t), dtype=bool)
        for i in range(4):
            ax.step(t[keep], c[keep, i] * 0.35 + 3 - i, where="post", lw=0.8)
        ax.set_yticks([3, 2, 1, 0], [f"drive {i + 1}" for i in range(4)])
        span = f", {window[0]:g}-{window[1]:g} s" if window else ""
        ax.set(
            ylabel="flank (+ up, − down)",
            xlabel="t [s]",
            title=f"motor on its flank (±) or free in the play (0), preload {r.case.preload:g} N·m{span}",
        )
    return save_figure(fig, out_dir / "backlash_flanks.png")


def run_study(workers: int | None, console: Console | None = None) -> list[BacklashResult]:
    cases = study_cases()
    return map_on_pool(run_backlash_case, [(c, True) for c in cases], workers, "backlash runs", console)


def cmd_backlash(args: argparse.Namespace, console: Console) -> int:
    console = _wide(console)
    results = run_study(args.workers, console)
    console.print(_rich(SECTION.removeprefix("## "), HEADERS, table_rows(results), ("law", "geometry")))
    figure = write_figure(results, args.plot) if args.plot else None
    if figure:
        console.print(f"figure: {figure}")
    if args.markdown:
        command = f"redpar-hil backlash --markdown {args.markdown}" + (
            f" --plot {args.plot}" if args.plot else ""
        )
        write_section(results, args.markdown, command, figure)
        console.print(f"wrote {args.markdown}")
    return 0


def register(sub: argparse._SubParsersAction, name: str) -> None:
    p = sub.add_parser(
        name, help="the anti-backlash task: every law with and without preload on gears with backlash"
    )
    p.add_argument(
        "--markdown", type=Path, metavar="FILE.md", help="write (or replace) the section in FILE.md"
    )
    p.add_argument("--plot", type=Path, metavar="DIR", help="write the figure (backlash_flanks.png)")
    p.add_argument("--workers", type=int, help="worker processes (default: one per core)")
    p.set_defaults(func=cmd_backlash)
