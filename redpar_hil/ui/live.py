"""The live dashboard of an `all`-role run: the loop's frames feed a MonitorModel in this process
(cheap, decode only), and a snapshot goes to the render process at most ~10 times a second.

Rendering never runs in the control loop's process (it costs ~3 ms a frame), so the loop's timing
is not disturbed by it.  The dashboard shows what the frames carry, exactly as the `monitor` role
on a real bus would.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from firmware_model.codec import MessageSet

from ..runners.loop import HilLoop
from ..runners.session import configured_bus_load
from ..settings import RunConfig
from ..wire.bus import BusSettings
from .dashboard import DashboardProcess
from .monitor import MonitorModel


class LiveDashboard:
    """Observer of a HilLoop: feeds every frame of each period to the monitor model."""

    def __init__(self, cfg: RunConfig, bitrate: int, messages: MessageSet):
        load = configured_bus_load(cfg, messages, bitrate)
        self.model = MonitorModel(
            messages,
            cfg.robot.period,
            scaling=cfg.robot.drive,
            mechanism=cfg.robot.nominal_mechanism(),
            bus_load=load.load,
            bitrate=bitrate,
            telemetry_divider=cfg.firmware.telemetry_divider,
            law_name=cfg.law_name if cfg.custom_law else None,
        )
        self.process = DashboardProcess().start()

    def __call__(self, loop: HilLoop, n: int) -> None:
        now = time.time()
        feed = self.model.feed
        for frames in (loop.sent_before_rig, loop.received, loop.sent_after_rig):
            for fid, data in frames:
                feed(now, fid, data)
        if self.process.due():
            self.process.update(self.model.snapshot(wall_time=now))

    def close(self) -> None:
        """Stop the render process, leaving the last frame on screen."""
        self.process.stop(self.model.snapshot(wall_time=time.time()))


def dashboard_observer(cfg: RunConfig, bus: BusSettings) -> Callable[[HilLoop], LiveDashboard]:
    """The factory RunOptions.dashboard expects: called with the loop once the run starts."""
    bitrate = bus.bitrate or cfg.bus.bitrate

    def start(loop: HilLoop) -> LiveDashboard:
        return LiveDashboard(cfg, bitrate, loop.rig.message_set)  # the DBC the run loaded

    return start
