"""One HIL period for the `all` role: the firmware and the rig in one process, each on its own
handle of one real bus, through the controller driver every role uses (runners/driver.py):

    start_period()  ->  SYNC on the controller's bus handle
    rig.poll()      ->  the rig takes last period's RPDO1s, then the SYNC: latches, sends TPDO1s,
                        advances the plant by Ts
    read            ->  the controller's handle reads the TPDO1s (and telemetry, EMCY, ...)
    finish_period() ->  RPDO1s (and telemetry) on the controller's handle; the rig reads them at
                        the start of the next period, before the next SYNC

Observers (recorder, CAN log, dashboard feed, statistics) see each period once it is complete.
The lockstep and real-time runners differ only in what happens between two periods.  A
`FaultInjector` (redpar_hil.faults), if given, starts its faults at each period boundary and
decides what the controller sends and receives and what the rig sends; `sent_before_rig`,
`received` and `sent_after_rig` are what actually went over the wire.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import can

from firmware_model.cycle import Firmware

from ..rig.rig import Rig
from .driver import _RUNNING, _STOPPED, ControllerDriver

if TYPE_CHECKING:
    from ..faults import FaultInjector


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


class HilLoop(ControllerDriver):
    """The firmware and the rig, each on its own handle of one bus; ``feedback_timeout``: s to wait
    for the answers after the rig has run (0 on `virtual`: the rig answers at once).  On a bus with
    a kernel or a network between the handles (``feedback_timeout`` > 0) the answers are matched to
    their SYNC by counting, as across processes: another node's TPDO1 is then found and named."""

    def __init__(
        self,
        firmware: Firmware,
        rig: Rig,
        controller_bus: can.BusABC | None,
        feedback_timeout: float = 0.0,
        injector: FaultInjector | None = None,
    ):
        super().__init__(
            firmware,
            controller_bus,
            rig.message_set,
            answer_timeout=feedback_timeout or None,
            count_answers=feedback_timeout > 0,
            injector=injector,
        )
        self.rig = rig
        self.feedback_timeout = feedback_timeout
        self.stats = LoopStats()
        self.x_true = (rig.plant.state.x, rig.plant.state.y)
        self.internal_torque = 0.0
        if injector is not None:
            injector.attach(rig, firmware)

    def answer(self) -> None:
        # the rig takes the period as the rig role does: with the SYNC (after the controller's group)
        if self.injector is not None:
            self.injector.begin_rig_period(self.n)
        self.rig.on_time(self.t)
        plant = self.rig.plant
        # the true state at this SYNC, before the rig advances the plant past it
        self.x_true = (plant.state.x, plant.state.y)
        self.internal_torque = plant.internal_torque_norm()
        if self.injector is not None:
            self.rig.transmit(self.injector.release("rig"))  # the rig's frames held back from earlier periods
        self.rig.poll()

    def on_late(self) -> None:
        self.rig.deadline_missed = True

    def account(self) -> None:
        st = self.stats
        ds = self.driver_stats
        st.frames_from_controller, st.frames_to_controller = ds.sent, ds.received
        st.filtered_frames = ds.filtered
        st.periods += 1
        fw = self.firmware
        mode = fw.status.mode
        if mode in _STOPPED:
            self._account_stop()
            return
        st.stop_origin = None
        if mode is not _RUNNING or fw.status.last_output is None:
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
