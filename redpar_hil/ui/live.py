"""The live dashboard of an `all`-role run: the loop's frames feed a MonitorModel in this process
(cheap, decode only), and a snapshot goes to the render process at most ~10 times a second.

Rendering never runs in the control loop's process (it costs ~3 ms a frame), so the loop's timing
is not disturbed by it.  The dashboard shows what the frames carry, exactly as the `monitor` role
on a real bus would.

Clocks: in real time frames are stamped with the wall clock, as a bus would stamp them.  In
lockstep they are stamped with simulated time, so the observed bus load and the frame rate are per
simulated second (what the bus would carry at this period), not per wall second of a run that goes
ten times faster than real time; the real-time factor is then simulated over wall time, measured here.

Keys: where stdin is a terminal, it is put in cbreak mode for the run and polled between periods
(never blocking); ``q`` ends the run at the next period boundary (``quit_requested``), as the end
of its duration would.  The terminal's mode is restored on close.
"""

from __future__ import annotations

import contextlib
import os
import select
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import replace
from typing import Any

from firmware_model.codec import MessageSet

from ..runners.loop import HilLoop
from ..runners.session import configured_bus_load
from ..settings import RunConfig
from ..wire.bus import BusSettings
from .dashboard import DashboardProcess
from .monitor import MonitorModel, MonitorSnapshot

KEY_HINTS = "q quit · Ctrl-C stop"


class _Keys:
    """Single key presses from a terminal stdin, without waiting (cbreak mode while open)."""

    def __init__(self, fd: int | None = None) -> None:
        """Keys from terminal ``fd`` (default: stdin, if both stdin and stdout are terminals)."""
        self.fd: int | None = None
        self._saved: Any = None
        try:
            import termios
            import tty

            if fd is None and sys.stdin is not None and sys.stdin.isatty() and sys.stdout.isatty():
                fd = sys.stdin.fileno()
            if fd is not None and os.isatty(fd):
                self._saved = termios.tcgetattr(fd)
                tty.setcbreak(fd)
                self.fd = fd
        except (ImportError, OSError, ValueError, AttributeError):
            self.fd = None

    def read(self) -> str:
        """The keys pressed since the last call ('' if none, or no terminal)."""
        if self.fd is None:
            return ""
        try:
            if not select.select([self.fd], [], [], 0)[0]:
                return ""
            return os.read(self.fd, 64).decode(errors="ignore")
        except OSError:
            return ""

    def close(self) -> None:
        if self.fd is not None and self._saved is not None:
            import termios

            with contextlib.suppress(OSError):
                termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
        self.fd = None


class LiveDashboard:
    """Observer of a HilLoop: feeds every frame of each period to the monitor model."""

    def __init__(
        self,
        cfg: RunConfig,
        bitrate: int,
        messages: MessageSet,
        lockstep: bool = False,
        keys: bool | _Keys = True,
        process: DashboardProcess | None = None,
    ):
        """``keys``: read key presses from the terminal (True), not at all (False), or from these.
        ``process``: where the snapshots go (default: a new render process)."""
        load = configured_bus_load(cfg, messages, bitrate)
        custom = cfg.custom_law
        self.model = MonitorModel(
            messages,
            cfg.robot.period,
            scaling=cfg.robot.drive,
            mechanism=cfg.robot.controller_mechanism(),
            bus_load=load.load,
            bitrate=bitrate,
            telemetry_divider=cfg.firmware.telemetry_divider,
            law_name=cfg.law_name if custom else None,
            s_channels=getattr(custom.factory, "has_s_channels", True) if custom else None,
        )
        self.lockstep = lockstep
        self.quit_requested = False
        self._keys = keys if isinstance(keys, _Keys) else (_Keys() if keys else None)
        self._hints = KEY_HINTS if self._keys is not None and self._keys.fd is not None else None
        self._rtf: deque[tuple[float, float]] = deque(maxlen=64)  # (wall, simulated) for lockstep
        self._wall0: tuple[float, float] | None = None
        self._sim = 0.0
        self.process = (process or DashboardProcess()).start()

    def __call__(self, loop: HilLoop, n: int) -> None:
        wall = time.time()
        stamp = loop.t if self.lockstep else wall
        self._sim = loop.t
        feed = self.model.feed
        for frames in (loop.sent_before_rig, loop.received, loop.sent_after_rig):
            for fid, data in frames:
                feed(stamp, fid, data)
        if self.process.due():
            if self._keys is not None and "q" in self._keys.read().lower():
                self.quit_requested = True
            self.process.update(self.snapshot(wall))

    def snapshot(self, wall: float, run_status: str | None = None) -> MonitorSnapshot:
        """The model's snapshot; in lockstep rates per simulated second and the RTF from the wall clock."""
        if not self.lockstep:
            snap = self.model.snapshot(wall_time=wall)
        else:
            snap = self.model.snapshot(wall_time=self._sim)
            if self._wall0 is None:
                self._wall0 = (wall, self._sim)
            self._rtf.append((wall, self._sim))
            while len(self._rtf) > 2 and self._rtf[1][0] <= wall - 1.0:
                self._rtf.popleft()
            (w_old, s_old), (w0, s0) = self._rtf[0], self._wall0
            rtf = (self._sim - s_old) / (wall - w_old) if wall > w_old else None
            mean = (self._sim - s0) / (wall - w0) if wall > w0 else None
            snap = replace(snap, real_time_factor=rtf, real_time_factor_mean=mean)
        return replace(snap, run_status=run_status, keys=None if run_status else self._hints)

    def finish(self, ended_by: str) -> None:
        """Stop the render process with the final frame saying how the run ended."""
        try:
            self.process.stop(self.snapshot(time.time(), run_status=ended_by))
        finally:
            if self._keys is not None:
                self._keys.close()

    def close(self) -> None:
        """Stop the render process, leaving the last frame on screen."""
        self.finish("ended")


def dashboard_observer(
    cfg: RunConfig, bus: BusSettings, lockstep: bool = False
) -> Callable[[HilLoop], LiveDashboard]:
    """The factory RunOptions.dashboard expects: called with the loop once the run starts."""
    bitrate = bus.bitrate or cfg.bus.bitrate

    def start(loop: HilLoop) -> LiveDashboard:
        return LiveDashboard(cfg, bitrate, loop.rig.message_set, lockstep=lockstep)  # the run's DBC

    return start
