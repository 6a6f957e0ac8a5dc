"""`redpar-hil plot RUN.npz --out DIR` and `redpar-hil replay RUN.log`: the outputs of a run, after it.

`plot` draws the figures of a recording (docs/RECORDING.md) with the nominal geometry the run's
controller knew (from the recording's meta), so it needs nothing but the file.  `replay` feeds a CAN
log (any format python-can's `can.LogReader` reads: .asc .blf .log .csv .trc .mf4 ...) frame by
frame into the monitor model and draws the dashboard, paced by the log's timestamps at a chosen
speed: the dashboard a run would have shown, or a real bus's log seen through the DBC.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
from rich.console import Console
from rich.live import Live

from firmware_model.codec import MessageSet
from firmware_model.mechanism import Geometry, Mechanism

from ..argtypes import bounded
from ..runners.recorder import COLUMNS, RecorderError, load_recording
from ..ui.monitor import MonitorModel, MonitorSnapshot


def recorded_mechanism(meta: dict[str, Any]) -> Mechanism:
    """The nominal mechanism of a recording's robot (its kinematics: what the controller knew)."""
    try:
        nominal = meta["robot"]["nominal"]
        geometry = Geometry(
            tuple((float(x), float(y)) for x, y in nominal["base_points"]),
            tuple(float(v) for v in nominal["proximal_lengths"]),
            tuple(float(v) for v in nominal["distal_lengths"]),
            int(nominal["elbow"]),
        )
        return Mechanism(geometry, min_sin_elbow=float(meta["robot"]["min_sin_elbow"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise RecorderError(f"the recording's meta has no usable robot geometry ({exc})") from None


def read_recording(path: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """A recording, or RecorderError saying why the file is not one."""
    if not path.is_file():
        raise RecorderError(f"{path}: no such recording")
    try:
        arrays, meta = load_recording(path)
    except (OSError, ValueError, KeyError) as exc:
        raise RecorderError(f"{path}: not a redpar-hil recording (.npz with meta): {exc}") from None
    missing = sorted(set(COLUMNS) - set(arrays))
    if missing:
        raise RecorderError(f"{path}: not a redpar-hil recording: columns {', '.join(missing)} missing")
    return arrays, meta


def cmd_plot(args: argparse.Namespace, console: Console) -> int:
    from .plots import write_run_plots

    arrays, meta = read_recording(args.recording)
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RecorderError(f"--out {args.out}: cannot create the directory: {exc.strerror or exc}") from None
    files = write_run_plots(arrays, meta, recorded_mechanism(meta), args.out)
    console.print("figures: " + ", ".join(str(f) for f in files))
    return 0


def replay_log(
    path: Path,
    model: MonitorModel,
    *,
    speed: float = 1.0,
    draw: Callable[[MonitorSnapshot], None] | None = None,
    refresh_per_second: float = 8.0,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> tuple[MonitorSnapshot, int]:
    """Feed every frame of a CAN log into ``model`` at ``speed`` × the log's pace (``math.inf``: as
    fast as it reads), calling ``draw`` with a snapshot ``refresh_per_second`` times a second of wall
    time and once at the end.  Returns the final snapshot and the number of frames fed."""
    try:
        reader = can.LogReader(str(path))
    except (ValueError, ImportError, OSError) as exc:
        raise RecorderError(f"{path}: cannot read as a CAN log: {exc}") from None
    interval = 1.0 / refresh_per_second
    first_ts: float | None = None
    wall0 = clock()
    next_draw = wall0
    frames = 0
    with contextlib.closing(reader) if hasattr(reader, "close") else contextlib.nullcontext(reader):
        try:
            for msg in reader:
                if msg.is_error_frame:
                    model.count_bad(msg.timestamp)
                    continue
                if msg.is_remote_frame:
                    continue
                if first_ts is None:
                    first_ts = msg.timestamp
                if math.isfinite(speed):
                    due = wall0 + (msg.timestamp - first_ts) / speed
                    while (now := clock()) < due:
                        if draw is not None and now >= next_draw:
                            draw(model.snapshot())
                            next_draw = now + interval
                        sleep(min(due - now, interval))
                model.feed(msg.timestamp, msg.arbitration_id, bytes(msg.data))
                frames += 1
                if draw is not None and clock() >= next_draw:
                    draw(model.snapshot())
                    next_draw = clock() + interval
        except (ValueError, IndexError, UnicodeDecodeError) as exc:
            raise RecorderError(f"{path}: unreadable CAN log after {frames} frames: {exc}") from None
    final = model.snapshot()
    if draw is not None:
        draw(final)
    return final, frames


def cmd_replay(args: argparse.Namespace, console: Console) -> int:
    from ..runners.session import configured_bus_load
    from ..settings import load_run_config
    from ..ui.dashboard import render

    if not args.log.is_file():
        raise RecorderError(f"{args.log}: no such CAN log")
    cfg = load_run_config(args.config)
    messages = MessageSet.load()
    bitrate = args.bitrate or cfg.bus.bitrate
    model = MonitorModel(
        messages,
        cfg.robot.period,
        scaling=cfg.robot.drive,
        mechanism=cfg.robot.nominal_mechanism(),
        bus_load=configured_bus_load(cfg, messages, bitrate).load,
        bitrate=bitrate,
        telemetry_divider=cfg.firmware.telemetry_divider,
        law_name=cfg.law_name if cfg.custom_law else None,
    )
    speed = math.inf if args.speed == 0 else args.speed
    if args.no_dashboard:
        final, frames = replay_log(args.log, model, speed=speed)
    else:
        with Live(render(None), console=console, auto_refresh=False, transient=False) as live:
            final, frames = replay_log(
                args.log,
                model,
                speed=speed,
                draw=lambda s: live.update(render(s, *console.size), refresh=True),
            )
    if args.no_dashboard:
        console.print(render(final, *console.size))
    console.print(f"replayed {frames} frames of {args.log}")
    return 0


_speed = bounded(
    float,
    "a factor like 1, 0.5 or 10",
    lambda v: v >= 0 and math.isfinite(v),
    "must be a finite number >= 0, got {text}",
)


def register(sub: argparse._SubParsersAction, name: str) -> None:
    if name == "plot":
        p = sub.add_parser("plot", help="write the figures of a recording (.npz) into a directory")
        p.add_argument(
            "recording", type=Path, metavar="RUN.npz", help="a recording (--record; docs/RECORDING.md)"
        )
        p.add_argument("--out", type=Path, metavar="DIR", required=True, help="directory for the PNG figures")
        p.set_defaults(func=cmd_plot)
    else:
        p = sub.add_parser("replay", help="drive the dashboard from a CAN log (.asc .blf .log .csv .trc ...)")
        p.add_argument(
            "log", type=Path, metavar="RUN.log", help="a CAN log in any format can.LogReader reads"
        )
        p.add_argument(
            "--speed",
            type=_speed,
            default=1.0,
            help="pace as a factor of the log's own timestamps (1: as recorded, 10: ten times faster, "
            "0: as fast as it reads); default 1",
        )
        p.add_argument(
            "--config",
            type=Path,
            metavar="FILE.toml",
            help="the run file of the logged run: its robot (period, scaling, geometry) decodes the frames",
        )
        p.add_argument("--bitrate", type=int, help="bit rate of the logged bus in bit/s (for the bus load)")
        p.add_argument("--no-dashboard", action="store_true", help="no live view; print the final frame only")
        p.set_defaults(func=cmd_replay)
