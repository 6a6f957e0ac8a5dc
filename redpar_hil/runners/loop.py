"""One HIL period for the `all` role: frames between the firmware and the rig over a real bus.

    start_period()  ->  SYNC on the controller's bus handle
    rig.poll()      ->  the rig takes last period's RPDO1s, then the SYNC: latches, sends TPDO1s,
                        advances the plant by Ts
    drain           ->  the controller's handle reads the TPDO1s (and telemetry, EMCY, ...)
    finish_period() ->  RPDO1s (and telemetry) on the controller's handle; the rig reads them at
                        the start of the next period, before the next SYNC

Observers (recorder, CAN log, dashboard feed, statistics) see each period once it is complete.
The lockstep and real-time runners differ only in what happens between two periods.

The controller's CAN driver takes standard data frames only (an MCU's acceptance filter):
extended-ID, remote and error frames are dropped before the firmware sees them and counted in
`LoopStats.filtered_frames`.  A `FaultInjector` (redpar_hil.faults), if given, starts its faults
at each period boundary and decides what the controller sends and receives; `sent_before_rig`,
`received` and `sent_after_rig` are what actually went over the wire.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import can

from firmware_model.cycle import Firmware, Mode

from ..rig.rig import Rig
from ..wire.bus import data_frame

if TYPE_CHECKING:
    from ..faults import FaultInjector

Observer = Callable[["HilLoop", int], None]


@dataclass
class LoopStats:
    """Running figures of a run (true tracking error from the plant, drive torques as sent).

    The tracking error and the torques are those of the running phase (the law ran); the stop phase
    (the firmware stopped the drives: quick stop or fault) is reported on its own, as the distance the
    tool moved from where it was at the SYNC of the stop period and its distance to the last desired
    point (the x_des the recording keeps in those rows)."""

    periods: int = 0
    running_periods: int = 0
    max_error: float = 0.0
    sum_sq_error: float = 0.0
    stop_periods: int = 0  # periods with the firmware stopped (quick stop or fault)
    stop_max_drift: float = 0.0  # m, max |x_true - x_true at the stop|, over every stop
    stop_max_error: float = 0.0  # m, max |last x_des - x_true| while stopped
    stop_peak_internal: float = 0.0  # N·m, internal torque while stopped (the drives braking on their own)
    stop_origin: tuple[float, float] | None = None  # the true point at the current stop, if stopped
    stop_start: int = 0  # the period of the current (last) stop
    peak_torque: list[float] = field(default_factory=lambda: [0.0] * 4)
    sum_sq_torque: list[float] = field(default_factory=lambda: [0.0] * 4)
    peak_internal: float = 0.0
    frames_from_controller: int = 0
    frames_to_controller: int = 0
    filtered_frames: int = 0  # extended-ID, remote or error frames the controller's driver dropped

    @property
    def rms_error(self) -> float:
        return math.sqrt(self.sum_sq_error / self.running_periods) if self.running_periods else 0.0

    def rms_torque(self) -> list[float]:
        n = max(1, self.running_periods)
        return [math.sqrt(s / n) for s in self.sum_sq_torque]


class HilLoop:
    """The firmware and the rig, each on its own handle of one bus."""

    def __init__(
        self,
        firmware: Firmware,
        rig: Rig,
        controller_bus: can.BusABC,
        feedback_timeout: float = 0.0,
        injector: FaultInjector | None = None,
    ):
        self.firmware = firmware
        self.rig = rig
        self.bus = controller_bus
        self.period = firmware.period
        self.feedback_timeout = feedback_timeout  # s to wait for the 4th TPDO1 (0 on `virtual`)
        self.stats = LoopStats()
        self.observers: list[Observer] = []
        self._tpdo1_ids = firmware.feedback_ids
        self.n = 0  # periods done
        self.received: list[tuple[int, bytes]] = []  # this period's frames to the controller
        self.sent_before_rig: list[tuple[int, bytes]] = []  # SYNC (+ NMT, heartbeat)
        self.sent_after_rig: list[tuple[int, bytes]] = []  # RPDO1s (+ telemetry)
        self.late = False  # set by the real-time pacer for the period about to run
        self.x_true = (rig.plant.state.x, rig.plant.state.y)
        self.internal_torque = 0.0
        self.injector = injector
        if injector is not None:
            injector.attach(self)

    @property
    def t(self) -> float:
        """Simulated time of the current period's SYNC (s)."""
        return self.n * self.period

    def _send(self, frames: list[tuple[int, bytes]], phase: str) -> list[tuple[int, bytes]]:
        """Send the controller's frames (through the injector, if any); what went on the wire."""
        if self.injector is not None:
            frames = self.injector.controller_tx(frames, phase)
        send = self.bus.send
        for fid, data in frames:
            send(data_frame(fid, data))
        self.stats.frames_from_controller += len(frames)
        return frames

    def _drain(self) -> list[tuple[int, bytes]]:
        frames: list[tuple[int, bytes]] = []
        recv = self.bus.recv
        tpdo1 = self._tpdo1_ids
        seen = 0
        deadline = time.perf_counter() + self.feedback_timeout if self.feedback_timeout else 0.0
        while True:
            msg = recv(0.0)
            if msg is None:
                if seen >= 4 or not deadline:
                    break
                remaining = deadline - time.perf_counter()
                if remaining <= 0:
                    break
                msg = recv(remaining)
                if msg is None:
                    break
            if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
                self.stats.filtered_frames += 1
                continue
            if msg.arbitration_id in tpdo1:
                seen += 1
            frames.append((msg.arbitration_id, bytes(msg.data)))
        inj = self.injector
        if inj is not None and not inj.controller_listens:  # bus-off: nothing reaches the firmware
            inj.controller_rx_blocked(len(frames))
            frames = []
        self.stats.frames_to_controller += len(frames)
        return frames

    def step(self) -> None:
        """One control period."""
        fw, rig, inj = self.firmware, self.rig, self.injector
        if inj is not None:
            inj.begin_period(self.n)
        rig.on_time(self.t)
        first = self._send(fw.start_period(), "pre")
        plant = rig.plant
        # the true state at this SYNC, before the rig advances the plant past it
        self.x_true = (plant.state.x, plant.state.y)
        self.internal_torque = plant.internal_torque_norm()
        if inj is not None:
            rig.transmit(inj.release("rig"))  # the rig's frames held back from earlier periods
        rig.poll()
        self.received = self._drain()
        out = self._send(fw.finish_period(self.received), "post")
        self.sent_before_rig, self.sent_after_rig = first, out
        self._account()
        for obs in self.observers:
            obs(self, self.n)
        self.n += 1

    def _account(self) -> None:
        st = self.stats
        st.periods += 1
        fw = self.firmware
        mode = fw.status.mode
        if mode is Mode.QUICK_STOP or mode is Mode.FAULT:
            self._account_stop()
            return
        st.stop_origin = None
        if mode is not Mode.RUNNING or fw.status.last_output is None:
            return
        st.running_periods += 1
        err = math.dist(fw.status.last_output.x_des, self.x_true)
        st.max_error = max(st.max_error, err)
        st.sum_sq_error += err * err
        nm = fw.scaling.nm_per_permille
        for i, c in enumerate(fw.status.command):
            tq = c * nm
            st.peak_torque[i] = max(st.peak_torque[i], abs(tq))
            st.sum_sq_torque[i] += tq * tq
        st.peak_internal = max(st.peak_internal, self.internal_torque)

    def _account_stop(self) -> None:
        st = self.stats
        st.stop_periods += 1
        if st.stop_origin is None:
            st.stop_origin = self.x_true
            st.stop_start = self.n
        st.stop_max_drift = max(st.stop_max_drift, math.dist(self.x_true, st.stop_origin))
        if self.n >= st.stop_start + 2:  # the drives' own torques (the quick stop acts at the next SYNC)
            st.stop_peak_internal = max(st.stop_peak_internal, self.internal_torque)
        out = self.firmware.status.last_output
        if out is not None:
            st.stop_max_error = max(st.stop_max_error, math.dist(out.x_des, self.x_true))

    @property
    def stopped(self) -> bool:
        return self.firmware.status.mode in (Mode.QUICK_STOP, Mode.FAULT)
