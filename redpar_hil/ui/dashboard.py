"""Terminal dashboard of the HIL rig: a pure ``render(snapshot)``, a render process, and the monitor role.

Rendering a rich layout costs milliseconds, and a rich ``Live`` refreshing inside the 500 Hz loop's
process delays the loop by as much, so the control process never renders: it hands small
:class:`~redpar_hil.ui.monitor.MonitorSnapshot` objects to :class:`DashboardProcess`, whose child
process (``spawn``) owns the ``Live`` and draws the newest one it has.  The parent side never waits:
a snapshot is pickled and written only into an empty pipe, i.e. once the child has taken the previous
one (else it is dropped), at most ``max_rate`` times a second.

:func:`run_monitor` is the ``monitor`` role on any python-can bus (no control loop in that
process, so it renders in-process).
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing
import os
import pickle
import select
import signal
import struct
import sys
import time
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from typing import Any

import can
from rich.console import Console, RenderableType
from rich.live import Live
from rich.text import Text

from firmware_model.codec import MessageSet

from .monitor import EXTENDED_FLAG, MonitorModel, MonitorSnapshot

__all__ = ["DashboardProcess", "render", "run_monitor", "sparkline", "stdout_is_terminal", "torque_bar"]

_BLOCKS = "▁▂▃▄▅▆▇█"
_DASH = "—"
_STATE_LABELS = {
    "NOT_READY_TO_SWITCH_ON": ("not ready", "yellow"),
    "SWITCH_ON_DISABLED": ("on disabled", "yellow"),
    "READY_TO_SWITCH_ON": ("ready", "yellow"),
    "SWITCHED_ON": ("switched on", "yellow"),
    "OPERATION_ENABLED": ("op enabled", "green"),
    "QUICK_STOP_ACTIVE": ("quick stop", "bold yellow"),
    "FAULT_REACTION_ACTIVE": ("fault react", "bold red"),
    "FAULT": ("FAULT", "bold red"),
}
_CTRL_STATE_STYLE = {
    "running": "green",
    "quick_stop": "bold yellow",
    "fault": "bold red",
    "stopped": "yellow",
}


# ------------------------------------------------------------------------------------------- render
def trend_scale(*trends: Sequence[float]) -> tuple[float, float] | None:
    """(min, max) of the finite values of ``trends`` together: one scale for sparklines shown side by side."""
    finite = [v for t in trends for v in t if math.isfinite(v)]
    return (min(finite), max(finite)) if finite else None


def _scale_text(scale: tuple[float, float] | None, fmt: str = ".3g", unit: str = "") -> str:
    if scale is None:
        return _DASH
    return f"{format(scale[0], fmt)}…{format(scale[1], fmt)}{' ' + unit if unit else ''}"


def sparkline(values: Sequence[float], width: int = 24, scale: tuple[float, float] | None = None) -> str:
    """``values`` as at most ``width`` block characters, scaled to ``scale`` (min, max) or to their own
    min..max (flat: mid level)."""
    n = len(values)
    if n == 0 or width < 1:
        return ""
    if n > width:  # block means down to the width, aligned on the newest value
        size = -(-n // width)
        data = list(values)[n % size :]
        values = [sum(data[i : i + size]) / size for i in range(0, len(data), size)]
    finite = [v for v in values if math.isfinite(v)]
    if not finite:
        return ""
    lo, hi = scale if scale is not None else (min(finite), max(finite))
    span = hi - lo
    if span <= 1e-12 * max(1.0, abs(hi)):
        return _BLOCKS[3] * len(values)
    top = len(_BLOCKS) - 1
    return "".join(
        _BLOCKS[max(0, min(top, int((v - lo) / span * top + 0.5)))] if math.isfinite(v) else " "
        for v in values
    )


def torque_bar(value: float | None, limit: float, width: int = 17) -> Text:
    """A bar from the centre: left for negative, right for positive, full scale = ±``limit``.

    Half-cell resolution (``▌``/``▐``); green below 80 % of the limit, yellow below it, red at it.
    """
    half = max(1, (width - 1) // 2)
    if value is None or not math.isfinite(value):
        return Text(" " * half + "┆" + " " * half, style="dim")
    frac = min(1.0, abs(value) / limit) if limit > 0 else 1.0
    halves = round(frac * 2 * half)
    full, part = divmod(halves, 2)
    style = "red" if frac >= 1.0 else "yellow" if frac >= 0.8 else "green"
    text = Text()
    if value < 0:
        body = "▐" * part + "█" * full
        text.append(" " * (half - len(body)))
        text.append(body, style=style)
        text.append("│", style="bold")
        text.append(" " * half)
    else:
        body = "█" * full + "▌" * part
        text.append(" " * half)
        text.append("│", style="bold")
        text.append(body, style=style)
        text.append(" " * (half - len(body)))
    return text


def _num(value: float | None, fmt: str, scale: float = 1.0) -> str:
    if value is None or not math.isfinite(value):
        return _DASH
    return format(value * scale, fmt)


def _fit(text: str, width: int, align: str = "<") -> str:
    """``text`` padded or cut to exactly ``width`` cells (all our glyphs are one cell wide)."""
    return format(text[:width], f"{align}{width}")


# Layout is laid out by hand in fixed-width Text lines: on this machine a rich Table of the four drives
# costs ~7 ms to render and nested panels as much again; styled Text lines cost a fraction of that.
_WIDTH = 100
_GAP = "  "
_DRIVE_COLUMNS: tuple[tuple[str, str, int, str], ...] = (
    # (header line 1, header line 2, width, alignment)
    ("", "#", 1, ">"),
    ("τ cmd", "(N·m)", 7, ">"),
    ("command", "", 13, "<"),  # second header line: the full scale, filled in per snapshot
    ("CiA 402", "state", 11, "<"),
    ("q arm", "(rad)", 7, ">"),
    ("S", "(N·m)", 8, ">"),
    ("S prod", "(N·m)", 8, ">"),
    ("S unprod", "(N·m)", 8, ">"),
    ("S trend", "", 10, "<"),  # second header line: the trend span
    ("EMCY", "code", 5, "<"),
)
_COMPACT_DROP = {"q arm", "S trend"}  # what an 80-column terminal leaves out of the drive table
_NA = "n/a"


def _drive_lines(snap: MonitorSnapshot, compact: bool = False) -> list[Text]:
    lim = snap.torque_limit_nm
    cols = list(_DRIVE_COLUMNS)
    cols[2] = ("command", f"±{lim:g} N·m", 13, "<")
    cols[8] = ("S trend", f"{snap.trend_seconds:g} s", 10, "<")
    keep = [i for i, c in enumerate(cols) if not (compact and c[0] in _COMPACT_DROP)]
    s_ch = snap.s_channels
    scale = trend_scale(*(d.s_trend for d in snap.drives)) if s_ch else None
    title = Text("drives", style="bold")
    title.append(f" · arm side · command bar ±{lim:g} N·m", style="")
    if not compact:
        shared = _scale_text(scale, "+.3g", "N·m") if s_ch else _NA
        title.append(f" · S trends {snap.trend_seconds:g} s on one scale {shared}")
    head1 = Text(_GAP.join(_fit(cols[i][0], cols[i][2], cols[i][3]) for i in keep), style="bold")
    head2 = Text(_GAP.join(_fit(cols[i][1], cols[i][2], cols[i][3]) for i in keep), style="bold")
    rule = Text("─" * len(head1.plain), style="dim")
    lines = [title, head1, head2, rule]
    w = [c[2] for c in cols]
    for d in snap.drives:
        cells: dict[int, Text] = {}
        cells[0] = Text(_fit(str(d.drive), w[0], ">"))
        limited = "bold red" if d.torque_limited else ""
        cells[1] = Text(_fit(_num(d.torque_nm, "+.2f"), w[1], ">"), style=limited)
        cells[2] = torque_bar(d.torque_nm, lim, w[2])
        if d.state is None:
            cells[3] = Text(_fit(_DASH, w[3]), style="dim")
        else:
            label, style = _STATE_LABELS.get(d.state, (f"? 0x{d.statusword or 0:04X}", "red"))
            cells[3] = Text(_fit(label, w[3]), style=style)
        cells[4] = Text(_fit(_num(d.angle_rad, "+.3f"), w[4], ">"))
        for j, v in ((5, d.s_channel), (6, d.s_productive), (7, d.s_unproductive)):
            cells[j] = Text(_fit(_num(v, "+.3f") if s_ch else _NA, w[j], ">"), style="" if s_ch else "dim")
        cells[8] = Text(_fit(sparkline(d.s_trend, w[8], scale) if s_ch else "", w[8]), style="cyan")
        if d.emcy_code is None:
            cells[9] = Text(_fit(_DASH, w[9]), style="dim")
        elif d.emcy_code == 0:
            cells[9] = Text(_fit("reset", w[9]), style="dim")
        else:
            cells[9] = Text(_fit(f"{d.emcy_code:04X}", w[9]), style="bold red")
        lines.append(Text(_GAP).join(cells[i] for i in keep))
    return lines


def _boxed(title: str, body: list[Text], width: int, height: int) -> list[Text]:
    """``body`` in a rounded box of ``width`` cells and ``height`` body lines, ``title`` in the top edge."""
    inner = width - 4
    top = Text()
    top.append("╭─ ", style="dim")
    top.append(title, style="bold")
    top.append(" " + "─" * max(0, width - len(title) - 5) + "╮", style="dim")
    out = [top]
    for k in range(height):
        text = body[k].copy() if k < len(body) else Text()
        text.truncate(inner, pad=True)
        line = Text()
        line.append("│ ", style="dim")
        line.append_text(text)
        line.append(" │", style="dim")
        out.append(line)
    out.append(Text("╰" + "─" * (width - 2) + "╯", style="dim"))
    return out


def _channels_body(snap: MonitorSnapshot) -> list[Text]:
    s_ch = snap.s_channels

    def row(label: str, value: float | None, trend: Sequence[float] | None, na: bool = False) -> Text:
        text = Text(_fit(label, 18) + " " + _fit(_NA if na else _num(value, ".3f"), 7, ">") + " ")
        if trend is not None and not na:
            text.append(sparkline(trend, 16), style="magenta")
        return text

    unprod = _scale_text(trend_scale(snap.s_unproductive_trend), ".2g") if s_ch else _NA
    internal = _scale_text(trend_scale(snap.internal_torque_trend), ".2g")
    return [
        row("‖S unprod‖ (N·m)", snap.s_unproductive, snap.s_unproductive_trend, na=not s_ch),
        row("  recomputed (N·m)", snap.s_unproductive_split_norm, None, na=not s_ch),
        row("internal τ (N·m)", snap.internal_torque, snap.internal_torque_trend),
        Text(f"trend scales ({snap.trend_seconds:g} s), N·m:", style="dim"),
        Text(f"  ‖S unprod‖ {unprod} · internal τ {internal}", style="dim"),
    ]


def _tracking_body(snap: MonitorSnapshot) -> list[Text]:
    def row(label: str, *cells: str, style: str = "") -> Text:
        return Text(_fit(label, 15) + "".join(_fit(c, 9, ">") for c in cells), style=style)

    mm = 1e3
    which = "true" if snap.err_true_um is not None else "ctrl"
    trend = snap.err_true_trend_um if which == "true" else snap.err_ctrl_trend_um
    spark = Text()
    spark.append(_fit(f"{which} trend", 15), style="dim")
    spark.append(sparkline(trend, 18), style="cyan")
    spark.append(" " + _scale_text(trend_scale(trend), ".0f", "µm"), style="dim")
    return [
        row("tool (mm)", "x", "y", style="bold"),
        row("desired", _num(snap.x_des, ".3f", mm), _num(snap.y_des, ".3f", mm)),
        row("true", _num(snap.x_true, ".3f", mm), _num(snap.y_true, ".3f", mm)),
        row("error (µm)", "now", "max", "RMS", style="bold"),
        row(
            "des − true",
            _num(snap.err_true_um, ".1f"),
            _num(snap.err_true_max_um, ".1f"),
            _num(snap.err_true_rms_um, ".1f"),
        ),
        row(
            "des − ctrl est",
            _num(snap.err_ctrl_um, ".1f"),
            _num(snap.err_ctrl_max_um, ".1f"),
            _num(snap.err_ctrl_rms_um, ".1f"),
        ),
        spark,
    ]


_NMT_SHORT = {"operational": "op", "pre_operational": "pre-op", "boot_up": "boot", "stopped": "stopped"}
_NODE_SHORT = {"CONTROLLER": "ctrl", "RIG": "rig"}


def _status_lines(snap: MonitorSnapshot, compact: bool = False) -> list[Text]:
    line = Text()
    state = snap.controller_state or _DASH
    line.append("ctrl ", style="bold")
    line.append(state, style=_CTRL_STATE_STYLE.get(state, ""))
    line.append(f" · law {snap.law or _DASH}")
    late = snap.overruns
    line.append(" · late " if compact else " · late periods ")
    line.append(str(late) if late is not None else _DASH, style="bold red" if late else "")
    rtf, mean = _num(snap.real_time_factor, ".2f"), _num(snap.real_time_factor_mean, ".2f")
    line.append(f" · sim {_num(snap.sim_time, '.3f')} s")
    line.append(f" · RTF {rtf} (mean {mean})" if compact else f" · real-time factor {rtf} (mean {mean})")
    bus = Text()
    bus.append("bus ", style="bold")
    bus.append(f"load cfg {_num(snap.bus_load_configured, '.1f', 100.0)} %")
    bus.append(f" obs {_num(snap.bus_load_observed, '.1f', 100.0)} % at {snap.bitrate / 1e3:g} kbit/s")
    bus.append(f" · {snap.frames_per_s:.0f} frames/s")
    if not compact:
        bus.append(f" · {snap.frames_total} frames")
    bus.append(f" · SYNC {snap.syncs}")
    frames = Text()
    frames.append("frames ", style="bold")
    frames.append("bad ")
    frames.append(str(snap.bad_frames), style="bold red" if snap.bad_frames else "")
    frames.append(" · missing TPDO1 ")
    frames.append(str(snap.missing_tpdo1), style="bold red" if snap.missing_tpdo1 else "")
    frames.append(" · unknown ")
    frames.append(str(snap.unknown_frames), style="yellow" if snap.unknown_frames else "")
    if snap.unknown_ids:
        shown = ", ".join(
            f"0x{i & ~EXTENDED_FLAG:X}{'x' if i & EXTENDED_FLAG else ''}" for i in snap.unknown_ids[:4]
        )
        frames.append(f" ({shown}{', …' if len(snap.unknown_ids) > 4 else ''})", style="dim")
    out = [line, bus, frames]
    if snap.nmt:
        nmt = Text()
        nmt.append("NMT ", style="bold")
        nmt.append(
            " ".join(
                f"{_NODE_SHORT.get(node, node.lower().replace('drive', 'd'))}:{_NMT_SHORT.get(st, st)}"
                for node, st in snap.nmt
            )
        )
        out.append(nmt)
    emcy = [
        f"drive {d.drive}: {d.emcy_name} (reg 0x{d.emcy_register or 0:02X})"
        for d in snap.drives
        if d.emcy_code
    ]
    if emcy:
        text = Text()
        text.append("EMCY ", style="bold red")
        text.append("; ".join(emcy), style="red")
        out.append(text)
    if snap.run_status or snap.keys:
        end = Text()
        if snap.run_status:
            end.append("run ", style="bold")
            end.append(snap.run_status, style="green" if snap.run_status == "completed" else "yellow")
        if snap.keys:
            end.append(" · " if snap.run_status else "")
            end.append(f"keys: {snap.keys}", style="dim")
        out.append(end)
    return out


def _compact_body(snap: MonitorSnapshot) -> list[Text]:
    """The S-channel, internal-torque and tracking lines of the 80-column layout."""
    s_ch = snap.s_channels
    mm = 1e3
    ich = Text()
    ich.append("‖S unprod‖ ", style="bold")
    if s_ch:
        ich.append(f"{_num(snap.s_unproductive, '.3f')} N·m ")
        ich.append(sparkline(snap.s_unproductive_trend, 16), style="magenta")
        ich.append(f" {_scale_text(trend_scale(snap.s_unproductive_trend), '.2g', 'N·m')}", style="dim")
    else:
        ich.append(_NA + " (the law has no S-channels)", style="dim")
    internal = Text()
    internal.append("internal τ ", style="bold")
    internal.append(f"{_num(snap.internal_torque, '.3f')} N·m ")
    internal.append(sparkline(snap.internal_torque_trend, 16), style="magenta")
    internal.append(f" {_scale_text(trend_scale(snap.internal_torque_trend), '.2g', 'N·m')}", style="dim")
    internal.append(f" (trends: last {snap.trend_seconds:g} s)", style="dim")
    tool = Text()
    tool.append("tool (mm) ", style="bold")
    tool.append(f"desired {_num(snap.x_des, '+.3f', mm)} {_num(snap.y_des, '+.3f', mm)}")
    tool.append(f" · true {_num(snap.x_true, '+.3f', mm)} {_num(snap.y_true, '+.3f', mm)}")
    err = Text()
    err.append("error (µm) ", style="bold")
    err.append(
        f"des−true now {_num(snap.err_true_um, '.1f')} max {_num(snap.err_true_max_um, '.1f')}"
        f" RMS {_num(snap.err_true_rms_um, '.1f')} · des−est now {_num(snap.err_ctrl_um, '.1f')}"
        f" max {_num(snap.err_ctrl_max_um, '.1f')}"
    )
    which = "true" if snap.err_true_um is not None else "ctrl"
    trend = snap.err_true_trend_um if which == "true" else snap.err_ctrl_trend_um
    spark = Text()
    spark.append(f"{which} error trend ({snap.trend_seconds:g} s) ", style="dim")
    spark.append(sparkline(trend, 30), style="cyan")
    spark.append(f" {_scale_text(trend_scale(trend), '.0f', 'µm')}", style="dim")
    return [ich, internal, tool, err, spark]


COMPACT_BELOW = (_WIDTH, 27)  # a console narrower or lower than this gets the compact layout


def render(
    snapshot: MonitorSnapshot | None, width: int | None = None, height: int | None = None
) -> RenderableType:
    """The dashboard for one snapshot; pure, no I/O.  At least 100 columns × 27 lines (or no size
    given): the full layout; a smaller console (80 × 24) gets the compact one, which keeps the
    torques, the S-channels with their productive and unproductive parts, the error, the states and
    the EMCY and leaves out the angles and the per-drive trends.

    Lines are cropped (not wrapped) on a narrower console, so the layout never falls apart.
    """
    if snapshot is None:
        return Text("redpar-hil monitor: waiting for frames …", style="dim")
    compact = (width is not None and width < COMPACT_BELOW[0]) or (
        height is not None and height < COMPACT_BELOW[1]
    )
    if compact:
        lines = [
            *_drive_lines(snapshot, compact=True),
            *_compact_body(snapshot),
            *_status_lines(snapshot, compact=True),
        ]
    else:
        left_w = (_WIDTH - 1) // 2
        right_w = _WIDTH - 1 - left_w
        left, right = _channels_body(snapshot), _tracking_body(snapshot)
        box_h = max(len(left), len(right))
        boxes = [
            lb + Text(" ") + rb
            for lb, rb in zip(
                _boxed("S-channels, internal torque", left, left_w, box_h),
                _boxed("tool point, tracking error", right, right_w, box_h),
                strict=True,
            )
        ]
        lines = [*_drive_lines(snapshot), *boxes, *_status_lines(snapshot)]
    out = Text("\n").join(lines)
    out.no_wrap = True
    out.overflow = "crop"
    return out


# ------------------------------------------------------------------------------ render process
def stdout_is_terminal() -> bool:
    """Whether standard output is a terminal (not a pipe, a file, CI's log): live frames only go there.

    The file descriptor itself, not rich's guess (FORCE_COLOR, TTY_COMPATIBLE make rich treat a pipe
    as a terminal)."""
    try:
        return os.isatty(sys.stdout.fileno())
    except (AttributeError, OSError, ValueError):  # no stdout, or one without a descriptor
        return False


_F_GETPIPE_SZ = 1032  # Linux fcntl: capacity of a pipe


def _pipe_state(fd: int) -> tuple[int, int] | None:
    """(bytes queued, capacity) of the pipe behind ``fd`` (Linux), or None where the platform cannot tell."""
    try:
        import fcntl
        import termios

        capacity = fcntl.fcntl(fd, _F_GETPIPE_SZ)
        queued = struct.unpack("i", fcntl.ioctl(fd, termios.FIONREAD, b"\0\0\0\0"))[0]
    except (ImportError, OSError, AttributeError):
        return None
    return queued, capacity


def _child_main(
    conn: Connection,
    refresh_per_second: float,
    width: int | None,
    ready: Any = None,
    to_terminal: bool = True,
) -> None:
    """Child process: draw the newest snapshot received at ``refresh_per_second`` until EOF.

    ``ready`` (an Event) is set once the imports and the first frame are done.  ``to_terminal``
    False: every frame is drawn as on a terminal, into the null device (the same work, no output)."""
    # Ctrl-C, SIGTERM, SIGHUP (to the whole process group) are the parent's to handle; it stops us
    for name in ("SIGINT", "SIGTERM", "SIGHUP"):
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), signal.SIG_IGN)
    sink = None if to_terminal else open(os.devnull, "w")  # noqa: SIM115 - closed below
    if sink is not None:
        console = Console(file=sink, force_terminal=True, width=width or _WIDTH)
    else:
        console = Console(width=width) if width else Console()
    latest: MonitorSnapshot | None = None
    interval = 1.0 / refresh_per_second
    with Live(render(None), console=console, auto_refresh=False, screen=False, transient=False) as live:
        if ready is not None:
            ready.set()
        running = True
        while running:
            deadline = time.monotonic() + interval
            fresh = False
            while running:  # drain the pipe until the next frame is due; keep only the newest
                remaining = deadline - time.monotonic()
                if not conn.poll(max(0.0, remaining)):
                    break
                try:
                    latest = pickle.loads(conn.recv_bytes())
                    fresh = True
                except EOFError:
                    running = False
                if remaining <= 0:
                    break
            if fresh or not running:
                size = console.size
                live.update(render(latest, size.width, size.height), refresh=True)
    conn.close()
    if sink is not None:
        sink.close()


class DashboardProcess:
    """The dashboard in a child process, fed snapshots without ever blocking the caller.

    ``update(snapshot)`` sends at most ``max_rate`` snapshots per second and only when the child has
    taken the previous one (the pipe is empty, so the write cannot wait); otherwise it drops the
    snapshot and returns False.  Use
    ``due()`` to skip building a snapshot that would be dropped anyway.  ``stop()`` closes the pipe;
    the child draws its last frame (left on screen) and exits.  Idempotent; a context manager.
    """

    def __init__(
        self,
        refresh_per_second: float = 8.0,
        max_rate: float = 10.0,
        width: int | None = None,
        join_timeout: float = 5.0,
        ready_timeout: float = 10.0,
        terminal_only: bool = True,
    ) -> None:
        """``terminal_only``: frames go to standard output only when it is a terminal; otherwise
        (a pipe, a file, CI) the child renders them into the null device."""
        if not refresh_per_second > 0 or not max_rate > 0:
            raise ValueError("refresh_per_second and max_rate must be > 0")
        self.refresh_per_second = refresh_per_second
        self.min_interval = 1.0 / max_rate
        self.width = width
        self.join_timeout = join_timeout
        self.ready_timeout = ready_timeout
        self.terminal_only = terminal_only
        self.to_terminal = False  # set by start(): whether the frames go to standard output
        self._process: Any = None
        self._conn: Connection | None = None
        self._ready: Any = None  # the child's "imports done, first frame drawn" Event
        self._last_sent = -math.inf
        self.sent = 0
        self.dropped = 0

    @property
    def running(self) -> bool:
        """True between start() and stop() while the child is alive."""
        return self._process is not None and self._process.is_alive()

    def start(self) -> DashboardProcess:
        """Spawn the render process and wait (up to ``ready_timeout`` s) until it has imported its
        modules and drawn its first frame (no-op if already started).

        Waiting keeps the child's start-up - ~0.5 s of CPU - out of the run: on a 2-CPU VM it made
        the first periods of a real-time run late.  A child that is not ready in time is used anyway."""
        if self._process is not None:
            return self
        ctx = multiprocessing.get_context("spawn")
        reader, writer = ctx.Pipe(duplex=False)
        ready = ctx.Event()
        self.to_terminal = not self.terminal_only or stdout_is_terminal()
        process = ctx.Process(
            target=_child_main,
            args=(reader, self.refresh_per_second, self.width, ready, self.to_terminal),
            name="redpar-hil-dashboard",
            daemon=True,
        )
        process.start()
        reader.close()  # the child holds its own copy; ours would keep the pipe open after it dies
        self._process, self._conn, self._ready = process, writer, ready
        deadline = time.monotonic() + self.ready_timeout
        while not ready.wait(0.05) and process.is_alive() and time.monotonic() < deadline:
            pass
        return self

    @property
    def ready(self) -> bool:
        """Whether the child has reported its start-up done."""
        return self._ready is not None and self._ready.is_set()

    def due(self) -> bool:
        """Whether update() would send now (started, alive pipe, rate limit passed)."""
        return self._conn is not None and time.monotonic() - self._last_sent >= self.min_interval

    def update(self, snapshot: MonitorSnapshot) -> bool:
        """Send ``snapshot`` if due and the pipe has room; never blocks. Returns whether it was sent."""
        conn = self._conn
        now = time.monotonic()
        if conn is None or now - self._last_sent < self.min_interval:
            return False
        self._last_sent = now
        payload = pickle.dumps(snapshot, protocol=pickle.HIGHEST_PROTOCOL)
        # A write blocks when the pipe lacks room, and the room in page slots is not the byte count
        # (writes fragment pages), so send only into an empty pipe: the child has taken the previous
        # snapshot. An empty Linux pipe takes up to its capacity (64 KiB) without waiting.
        state = _pipe_state(conn.fileno())
        if state is None:  # not Linux: select says "some room", enough for snapshots of a few KiB
            _, writable, _ = select.select([], [conn.fileno()], [], 0)
            ok = bool(writable)
        else:
            queued, capacity = state
            ok = queued == 0 and len(payload) + 8 <= capacity  # 4-byte length header (8 for > 2 GiB)
        if not ok:
            self.dropped += 1
            return False
        try:
            conn.send_bytes(payload)
        except OSError:  # the child died: stop feeding it
            self.dropped += 1
            self._close_conn()
            return False
        self.sent += 1
        return True

    def _close_conn(self) -> None:
        if self._conn is not None:
            with contextlib.suppress(OSError):
                self._conn.close()
            self._conn = None

    def stop(self, final: MonitorSnapshot | None = None) -> None:
        """Optionally send a ``final`` snapshot, close the pipe and join the child (idempotent)."""
        if final is not None and self._conn is not None:
            self._last_sent = -math.inf
            self.update(final)
        self._close_conn()
        process, self._process = self._process, None
        if process is None:
            return
        process.join(self.join_timeout)
        if process.is_alive():
            process.terminate()
            process.join(1.0)
        with contextlib.suppress(ValueError):
            process.close()

    def __enter__(self) -> DashboardProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


# --------------------------------------------------------------------------------- monitor role
def run_monitor(
    bus: can.BusABC,
    message_set: MessageSet,
    *,
    stop_after: float | None = None,
    stop: Callable[[], bool] | None = None,
    dashboard: bool = True,
    model: MonitorModel | None = None,
    refresh_per_second: float = 8.0,
    console: Console | None = None,
) -> MonitorSnapshot:
    """The ``monitor`` role: feed every frame on ``bus`` to a model and show it until Ctrl-C.

    Stops after ``stop_after`` seconds (wall clock) if given, or once ``stop()`` is true (asked after
    every frame and every wait, e.g. a `runners.signals.StopRequest`); either way the last frame drawn
    shows every frame taken. Error frames count as bad frames; remote
    frames carry no data and are skipped. The rates in the snapshots refer to the bus timestamps
    advanced by the wall time since the newest frame, so a silent bus shows 0 frames/s whatever
    clock the interface stamps with. Returns the final snapshot; the bus is left open (the caller owns it).
    """
    model = model if model is not None else MonitorModel(message_set)
    deadline = time.monotonic() + stop_after if stop_after is not None else math.inf
    interval = 1.0 / refresh_per_second
    last_mono: float | None = None

    def snapshot() -> MonitorSnapshot:
        ts = model.last_timestamp
        if ts is None or last_mono is None:
            return model.snapshot()
        return model.snapshot(wall_time=ts + (time.monotonic() - last_mono))

    live = (
        Live(render(None), console=console or Console(), auto_refresh=False, screen=False, transient=False)
        if dashboard
        else None
    )
    next_draw = time.monotonic()
    try:
        with live if live is not None else contextlib.nullcontext():
            while True:
                now = time.monotonic()
                if now >= deadline or (stop is not None and stop()):
                    break
                msg = bus.recv(timeout=min(0.05, max(0.0, deadline - now)))
                while msg is not None:
                    if msg.is_error_frame:
                        model.count_bad(msg.timestamp)
                    elif not msg.is_remote_frame:
                        fid = msg.arbitration_id | EXTENDED_FLAG if msg.is_extended_id else msg.arbitration_id
                        model.feed(msg.timestamp, fid, msg.data)
                    last_mono = time.monotonic()
                    if last_mono >= deadline or last_mono >= next_draw or (stop is not None and stop()):
                        break
                    msg = bus.recv(timeout=0.0)
                if live is not None and time.monotonic() >= next_draw:
                    live.update(render(snapshot(), *live.console.size), refresh=True)
                    next_draw = time.monotonic() + interval
            if live is not None:
                live.update(render(snapshot(), *live.console.size), refresh=True)
    except KeyboardInterrupt:
        pass
    return snapshot()
