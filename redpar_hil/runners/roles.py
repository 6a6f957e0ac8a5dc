"""The single-party roles for a bus shared between processes (SocketCAN, the loopback bus server of
`--role split`, or any real interface):

- `controller`: the firmware alone.  Real time: periods paced by the wall clock, the four TPDO1
  awaited until 0.6 Ts after the boundary.  Lockstep: it first waits for the drives' boot-up, then
  each period waits for the four TPDO1 (``LOCKSTEP_FEEDBACK_TIMEOUT`` of wall time; a timeout is
  the firmware's missing-TPDO1 fault, never a hang), so simulated time advances only with SYNC.
  While the firmware boots and configures the drives it waits for the SDO responses the firmware
  expects instead (pre-operational drives answer no SYNC).
  Feedback from an earlier period is never used for this period's torque: a TPDO1 that arrives
  before the period's SYNC went out, or that answers an earlier SYNC (a drive answers every SYNC
  with one TPDO1, in order: the controller counts both per drive), is dropped and counted as
  stale; the firmware holds, then stops.  Honours --record (x_true and internal_torque are NaN:
  no plant here) and --can-log (what it sent and received, as the `all` role logs it);
- `rig`: the plant and the four simulated drives alone, driven by the SYNCs of another controller
  (the firmware model in another process, or a real controller board: HIL).  Real time: its clock
  is the wall clock (SYNC and RPDO watchdogs run on it).  Lockstep: time advances only with SYNC;
  once SYNCs have come and then none for ``LOCKSTEP_SYNC_SILENCE`` s of wall time the controller
  is gone, and the rig's clock moves on by the SYNC watchdog time, so the drives fault on it (as
  they would in real time).  --record writes the plant's truth per SYNC (t, x_true,
  internal_torque) - what `--role split` merges into the controller's recording;
- `monitor`: listen, decode, show (the dashboard).

Each ends on SIGINT/SIGTERM/SIGHUP cleanly (exit code 128 + signal, files written), and on a bus
error of any interface (redpar_hil.wire.remote.BUS_ERRORS) with one line and exit code BUS_LOST,
files written.  The controller exits COMPLETED or FIRMWARE_STOP like the `all` role.

On `virtual` these roles cannot meet anyone (the virtual bus lives inside one process), so they
are refused with a hint.  `--role split` (runners/split.py) starts all three.
"""

from __future__ import annotations

import argparse
import math
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np
from rich.console import Console

from firmware_model.cia402 import NmtState, done_stopping
from firmware_model.codec import MessageSet
from firmware_model.cycle import Firmware, Mode

from .. import exit_codes
from ..settings import RunConfig
from ..wire.bus import BusSettings, data_frame, open_bus, resolve_bus_settings
from ..wire.remote import BUS_ERRORS, describe_bus_error, no_delay, shutdown_quietly
from .pacer import LatenessHistogram, Pacer
from .recorder import Recorder, RecorderError
from .run import (
    CAN_LOG_SUFFIXES,
    STOP_LIMIT,
    RunOptions,
    _CanLog,
    _check_output,
    _recorder_observer,
    run_meta,
)
from .session import build_firmware, build_reference, build_rig
from .signals import StopRequest, stop_on_signals

LOCKSTEP_FEEDBACK_TIMEOUT = 2.0  # s of wall time the lockstep controller waits for the four TPDO1
LOCKSTEP_QUIET_WAIT = 0.02  # s: after a timeout, until TPDO1 come again (a dead rig costs little)
BOOT_TIMEOUT = 30.0  # s of wall time the lockstep controller waits for the drives' boot-up
LOCKSTEP_SYNC_SILENCE = 5.0  # s of wall time without SYNC after which the lockstep rig's drives fault
# (with 1.5 s, a live controller's SYNCs came that far apart on a 2-CPU machine at load 9: the rig moved
# its clock on by the watchdog time, and its telemetry's sim_time was 10 ms ahead of the in-process run)
REALTIME_FEEDBACK_WINDOW = 0.6  # of Ts after the boundary: the real-time controller's TPDO1 deadline


class RoleError(ValueError):
    """A role that cannot work on the chosen bus."""


def run_role(role: str, cfg: RunConfig, bus: BusSettings, args: argparse.Namespace, console: Console) -> int:
    """Run one party (or, for `split`, all three as processes); its exit code."""
    if role == "split":
        from .split import run_split

        return run_split(cfg, bus, args, console)
    settings = resolve_bus_settings(bus, BusSettings(cfg.bus.interface, cfg.bus.channel, cfg.bus.bitrate))
    if settings.interface == "virtual":
        raise RoleError(
            f"role {role!r} needs a bus shared with another process, but {settings} is python-can's "
            "in-process virtual bus; use --interface socketcan --channel vcan0 (or a real interface), "
            "--role split (starts a loopback bus server), or --role all"
        )
    cfg = cfg.resolved()
    outputs = _Outputs.check(args, role)
    messages = MessageSet.load()
    ready = getattr(args, "ready_file", None)
    # SIGINT/SIGTERM/SIGHUP: a stop request the party takes at its next period (runners.signals);
    # the monitor's loop ends on KeyboardInterrupt, so there every signal raises it at once
    with stop_on_signals(defer=role != "monitor") as stop:
        try:
            handle = open_bus(settings)
            no_delay(handle)
        except KeyboardInterrupt:
            return stop.exit_code or exit_codes.interrupted(signal.SIGINT)
        try:
            if ready:
                Path(ready).touch()  # for `--role split`: this party is on the bus
            if role == "controller":
                return ControllerRole(cfg, messages, handle, settings, args, outputs, console).run(stop)
            if role == "rig":
                return RigRole(cfg, messages, handle, args, outputs, console).run(stop)
            return _monitor(messages, handle, args, console, stop)
        finally:
            shutdown_quietly(handle)


@dataclass
class _Outputs:
    """The files a party writes: recording, CAN log, and (for `--role split`) its frame list."""

    record: Path | None
    can_log: Path | None
    frames: Path | None

    @classmethod
    def check(cls, args: argparse.Namespace, role: str) -> _Outputs:
        record = getattr(args, "record", None)
        can_log = getattr(args, "can_log", None)
        frames = getattr(args, "frames_file", None)
        if role == "monitor" and (record or can_log):
            raise RoleError(
                "the monitor role records nothing: --record / --can-log go to the controller or rig"
            )
        if record is not None:
            _check_output(record, "record to")
        if can_log is not None:
            _check_output(can_log, "log CAN frames to")
            if can_log.suffix.lower() not in CAN_LOG_SUFFIXES:
                raise RecorderError(
                    f"cannot log CAN frames to {can_log}: unknown format {can_log.suffix!r}; "
                    f"use one of {', '.join(CAN_LOG_SUFFIXES)}"
                )
        return cls(record, can_log, Path(frames) if frames else None)


# ---------------------------------------------------------------------------------- frame lists
@dataclass
class FrameList:
    """The frames one party put on (or took from) the bus, each with the period it belongs to and
    its phase (0 before the rig, 1 the rig's, 2 the controller's after the rig) - what
    `--role split` merges into one CAN log in the order the `all` role writes it."""

    period: list[int] = field(default_factory=list)
    phase: list[int] = field(default_factory=list)
    frame_id: list[int] = field(default_factory=list)
    data: list[bytes] = field(default_factory=list)
    stamps: dict[int, float] = field(default_factory=dict)  # period -> wall time (real time)

    def add(self, period: int, phase: int, frames: list[tuple[int, bytes]]) -> None:
        for fid, data in frames:
            self.period.append(period)
            self.phase.append(phase)
            self.frame_id.append(fid)
            self.data.append(bytes(data))

    def save(self, path: Path) -> None:
        raw = np.zeros((len(self.data), 8), dtype=np.uint8)
        for i, d in enumerate(self.data):
            raw[i, : len(d)] = np.frombuffer(d, dtype=np.uint8)
        np.savez(
            path,
            period=np.asarray(self.period, dtype=np.int64),
            phase=np.asarray(self.phase, dtype=np.int8),
            frame_id=np.asarray(self.frame_id, dtype=np.int64),
            dlc=np.asarray([len(d) for d in self.data], dtype=np.int8),
            data=raw,
            stamp_period=np.asarray(list(self.stamps), dtype=np.int64),
            stamp=np.asarray(list(self.stamps.values()), dtype=np.float64),
        )

    @classmethod
    def load(cls, path: Path) -> FrameList:
        out = cls()
        with np.load(path) as z:
            out.period = z["period"].tolist()
            out.phase = z["phase"].tolist()
            out.frame_id = z["frame_id"].tolist()
            out.data = [bytes(row[:n]) for row, n in zip(z["data"], z["dlc"], strict=True)]
            out.stamps = dict(zip(z["stamp_period"].tolist(), z["stamp"].tolist(), strict=True))
        return out


def _bus_lost(who: str, exc: BaseException, console: Console, saved: str) -> int:
    console.print(f"{who}: CAN bus lost ({describe_bus_error(exc)}){saved}", highlight=False, soft_wrap=True)
    return exit_codes.BUS_LOST


# ---------------------------------------------------------------------------------- controller
class ControllerRole:
    """The firmware as its own party; the loop attributes the recorder and CAN log read (the
    same observers the `all` role uses)."""

    def __init__(
        self,
        cfg: RunConfig,
        messages: MessageSet,
        bus: can.BusABC,
        settings: BusSettings,
        args: argparse.Namespace,
        outputs: _Outputs,
        console: Console,
    ) -> None:
        self.cfg = cfg
        self.messages = messages
        self.bus = bus
        self.console = console
        self.outputs = outputs
        self.lockstep = args.mode == "lockstep"
        self.period = cfg.robot.period
        periods = round(args.duration / self.period) if args.duration else None
        traj, reference = build_reference(cfg, periods, args.repeat)
        self.periods = periods if periods is not None else (None if args.repeat else traj.n_samples)
        self.firmware: Firmware = build_firmware(cfg, messages, reference)
        self.busy_wait = getattr(args, "busy_wait", None)
        self.wait_boot = self.lockstep or bool(getattr(args, "wait_boot", False))
        self._tpdo1 = self.firmware.feedback_ids
        self._owed = dict.fromkeys(self._tpdo1, 0)  # per drive: SYNCs sent minus TPDO1 received
        self._boot_ids = frozenset(messages.frame(f"HEARTBEAT_DRIVE{i}").frame_id for i in range(1, 5))
        # what the recorder and CAN log observers of the `all` role read
        self.n = 0
        self.late = False
        self.x_true = (math.nan, math.nan)  # no plant in this process
        self.internal_torque = math.nan
        self.sent_before_rig: list[tuple[int, bytes]] = []
        self.received: list[tuple[int, bytes]] = []
        self.sent_after_rig: list[tuple[int, bytes]] = []
        self.stale_feedback = 0  # TPDO1 that arrived after their period: dropped
        self.filtered_frames = 0
        # periods in which the four TPDO1 did not come (lockstep: timeout; real time: by 0.6 Ts)
        self.feedback_timeouts = 0
        self.feedback_lost_at: int | None = None  # the first period without all four TPDO1
        self.lateness = LatenessHistogram(late_threshold=0.5 * self.period)
        self.frames = FrameList()
        self._pending: list[tuple[int, bytes]] = []
        opts = RunOptions(
            mode=args.mode, periods=periods, repeat=args.repeat, record=outputs.record, bus=settings
        )
        self.meta = run_meta(cfg, opts, settings)
        self.meta["role"] = "controller"
        self.recorder = Recorder(outputs.record, self.meta) if outputs.record else None
        self.canlog = _CanLog(outputs.can_log, self.lockstep, self.period) if outputs.can_log else None
        self.observers: list[Any] = []
        if self.recorder is not None:
            self.observers.append(_recorder_observer(self.recorder, self.firmware.scaling))
        if self.canlog is not None:
            self.observers.append(self.canlog)

    @property
    def t(self) -> float:
        return self.n * self.period

    # -------------------------------------------------------------- wire
    def _send(self, frames: list[tuple[int, bytes]]) -> None:
        send = self.bus.send
        for fid, data in frames:
            send(data_frame(fid, data))

    def _take(self, msg: can.Message, into: list[tuple[int, bytes]]) -> bool:
        """Keep a received frame (standard data frames only); whether it is a TPDO1 answering the
        SYNC just sent.  A drive answers every SYNC with one TPDO1, in order: a TPDO1 while that
        drive still owes answers to later SYNCs is an old one (it came more than a period late)
        and is dropped, counted in ``stale_feedback``."""
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            self.filtered_frames += 1
            return False
        fid = msg.arbitration_id
        owed = self._owed.get(fid)
        if owed is not None:
            self._owed[fid] = max(0, owed - 1)
            if owed != 1:  # an answer to an earlier SYNC (or to none)
                self.stale_feedback += 1
                return False
        into.append((fid, bytes(msg.data)))
        return owed is not None

    def _before_sync(self) -> list[tuple[int, bytes]]:
        """What arrived since the last period: kept for the firmware, except a TPDO1 - it answers
        an earlier SYNC than the one about to go out (dropped, counted as stale)."""
        got: list[tuple[int, bytes]] = self._pending
        self._pending = []
        recv = self.bus.recv
        while (msg := recv(0.0)) is not None:
            self._take(msg, got)
        kept = [f for f in got if f[0] not in self._tpdo1]
        self.stale_feedback += len(got) - len(kept)
        return kept

    def _feedback(self, deadline: float) -> tuple[list[tuple[int, bytes]], bool]:
        """The frames until all four TPDO1 are in (then what else is there) or the deadline."""
        frames: list[tuple[int, bytes]] = []
        seen: set[int] = set()
        recv = self.bus.recv
        clock = time.perf_counter
        while len(seen) < 4:
            remaining = deadline - clock()
            if remaining <= 0:
                break
            msg = recv(remaining)
            if msg is None:
                break
            if self._take(msg, frames):
                seen.add(msg.arbitration_id)
        while (msg := recv(0.0)) is not None:
            self._take(msg, frames)
        return frames, len(seen) == 4

    def _boot_feedback(self, deadline: float) -> tuple[list[tuple[int, bytes]], bool]:
        """During the boot-up: the frames until the SDO responses the firmware waits for are in
        (then what else is there) or the deadline."""
        boot = self.firmware.boot
        assert boot is not None
        awaited = set(boot.awaited())
        frames: list[tuple[int, bytes]] = []
        recv = self.bus.recv
        clock = time.perf_counter
        while awaited:
            remaining = deadline - clock()
            if remaining <= 0:
                break
            msg = recv(remaining)
            if msg is None:
                break
            self._take(msg, frames)
            awaited.discard(msg.arbitration_id)
        while (msg := recv(0.0)) is not None:
            self._take(msg, frames)
        return frames, not awaited

    def _await_boot(self, stop: StopRequest) -> None:
        """Lockstep: the rig answers SYNC 0 only once it is there; wait for the four boot-ups
        (kept: the firmware gets them in period 0, as in the `all` role)."""
        booted: set[int] = set()
        deadline = time.monotonic() + BOOT_TIMEOUT
        recv = self.bus.recv
        while len(booted) < 4 and not stop():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise _BootTimeout(4 - len(booted))
            msg = recv(min(remaining, 0.5))
            if msg is None:
                continue
            self._take(msg, self._pending)
            if msg.arbitration_id in self._boot_ids and msg.data[:1] == bytes([NmtState.BOOT_UP]):
                booted.add(msg.arbitration_id)

    # -------------------------------------------------------------- periods
    def _period(self, pacer: Pacer | None, wait: float) -> bool:
        """One control period; whether the four TPDO1 came."""
        fw = self.firmware
        if pacer is not None:
            late = pacer.wait(self.n)
            self.lateness.add(late)
            self.late = late > 0.5 * self.period
            if self.late:
                fw.note_overrun()
            deadline = pacer.boundary(self.n) + REALTIME_FEEDBACK_WINDOW * self.period
        earlier = self._before_sync()
        first = fw.start_period()
        self._send(first)
        booting = fw.status.mode is Mode.INIT and fw.boot is not None
        if not booting:  # pre-operational drives (the boot-up) answer no SYNC
            for fid in self._owed:  # each drive owes one TPDO1 for this SYNC
                self._owed[fid] += 1
        if pacer is None:
            deadline = time.perf_counter() + wait
        if booting:
            got, complete = self._boot_feedback(deadline)
        else:
            got, complete = self._feedback(deadline)
        if not complete and self.feedback_lost_at is None and self.firmware.status.mode is Mode.RUNNING:
            self.feedback_lost_at = self.n
        self.received = earlier + got
        out = fw.finish_period(self.received)
        self._send(out)
        self.sent_before_rig, self.sent_after_rig = first, out
        if self.outputs.frames is not None:
            n = self.n
            self.frames.add(n, 0, first)
            self.frames.add(n, 2, out)
            if not self.lockstep:
                self.frames.stamps[n] = time.time()
        for obs in self.observers:
            obs(self, self.n)
        self.n += 1
        self.late = False
        return complete

    def run(self, stop: StopRequest) -> int:
        console, fw = self.console, self.firmware
        ended_by = "completed"
        code = exit_codes.COMPLETED
        rig = self.cfg.rig
        finished = _ControllerFinished(
            self.periods, rig.rpdo_timeout, rig.sync_timeout, self.period, self.messages
        )
        wall0 = time.perf_counter()
        try:
            if self.wait_boot:
                self._await_boot(stop)
            pacer = None if self.lockstep else Pacer(self.period, self.busy_wait, start_delay=0.05)
            wait = LOCKSTEP_FEEDBACK_TIMEOUT
            wall0 = time.perf_counter()
            while not stop() and not finished(self):
                complete = self._period(pacer, wait)
                self.feedback_timeouts += not complete
                wait = LOCKSTEP_FEEDBACK_TIMEOUT if complete else LOCKSTEP_QUIET_WAIT
            if stop():
                ended_by, code = "interrupted", stop.exit_code or code
            elif self.stopped:
                ended_by = f"firmware stop: {fw.status.stop_reason}"
                code = exit_codes.FIRMWARE_STOP
        except _BootTimeout as exc:
            ended_by = f"firmware stop: {exc}"
            code = exit_codes.FIRMWARE_STOP
        except KeyboardInterrupt:  # a second signal: the loop did not come round in time
            if not stop():
                stop.note(signal.SIGINT)
            ended_by, code = "interrupted", stop.exit_code or exit_codes.interrupted(signal.SIGINT)
        except BUS_ERRORS as exc:
            ended_by = f"bus lost: {describe_bus_error(exc)}"
            code = exit_codes.BUS_LOST
        wall = time.perf_counter() - wall0
        with stop.shield():  # a signal now must not cut a file short
            saved = self._save(ended_by, stop)
        if code == exit_codes.BUS_LOST:
            return _bus_lost("controller", _Reason(ended_by[len("bus lost: ") :]), console, saved)
        self._summary(ended_by if ended_by != "interrupted" else f"interrupted ({stop.name})", wall, saved)
        return code

    @property
    def stopped(self) -> bool:
        return self.firmware.status.mode in (Mode.QUICK_STOP, Mode.FAULT)

    def _save(self, ended_by: str, stop: StopRequest) -> str:
        """Write what was recorded; a note for the last line."""
        fw = self.firmware
        written = []
        if self.canlog is not None:
            self.canlog.close()
            written.append(str(self.outputs.can_log))
        if self.recorder is not None:
            self.recorder.save(
                ended_by=ended_by,
                periods=self.n,
                faults={},
                controller_rejected=fw.status.rejected_frames,
                controller_foreign=fw.status.foreign_frames,
                controller_filtered=self.filtered_frames,
                controller_stale_feedback=self.stale_feedback,
                controller_feedback_timeouts=self.feedback_timeouts,
                controller_feedback_lost_at=self.feedback_lost_at,
                lateness=self.lateness.percentiles() if len(self.lateness) else {},
                late_periods=self.lateness.late,
                signal=stop.name if ended_by == "interrupted" else None,
            )
            written.append(str(self.outputs.record))
        if self.outputs.frames is not None:
            self.frames.save(self.outputs.frames)
        return f"; written: {', '.join(written)}" if written else ""

    def _summary(self, ended_by: str, wall: float, saved: str) -> None:
        st = self.firmware.status
        speed = self.n * self.period / wall if wall > 0 else math.inf
        parts = [f"controller: {self.n} periods, {ended_by}, mode {st.mode.name}"]
        if self.lockstep:
            parts.append(f"{speed:.2f}× real time")
            if self.feedback_timeouts:
                parts.append(f"{self.feedback_timeouts} periods without the four TPDO1")
        elif len(self.lateness):
            p = self.lateness.percentiles()
            parts.append(
                f"lateness p50/p99/max {p['p50'] * 1e6:.0f}/{p['p99'] * 1e6:.0f}/{p['max'] * 1e6:.0f} µs, "
                f"{self.lateness.late} of {len(self.lateness)} periods late (> Ts/2), "
                f"{self.feedback_timeouts} without the four TPDO1 by {REALTIME_FEEDBACK_WINDOW:g} Ts"
            )
        if self.stale_feedback:
            parts.append(f"{self.stale_feedback} stale TPDO1 dropped")
        self.console.print(", ".join(parts) + saved, highlight=False, soft_wrap=True)


class _Reason(Exception):
    """A bus error already turned into text."""

    def __str__(self) -> str:
        return str(self.args[0])


class _BootTimeout(Exception):
    def __init__(self, missing: int) -> None:
        super().__init__(
            f"{missing} of 4 drives sent no boot-up within {BOOT_TIMEOUT:g} s (lockstep starts at the "
            "drives' boot-up: start the rig after the controller, or use --mode realtime)"
        )


class _ControllerFinished:
    """The `all` role's end rule from what reaches the controller: its periods done (counted from
    the start of the cyclic phase), or - after a firmware stop - every drive reporting it is done
    stopping (`cia402.done_stopping`: disabled, faulted, or at standstill in quick stop active), or
    STOP_LIMIT, or no drive heard for the drives' watchdog time plus two periods (they get safe on
    their own).  The controller does not see the tool's speed: an axis a drive let coast (0x605A =
    0) may still move when this ends."""

    def __init__(
        self, periods: int | None, rpdo_timeout: int, sync_timeout: int, period: float, messages: MessageSet
    ) -> None:
        self.periods = periods
        self.grace = max(rpdo_timeout, sync_timeout) + 2
        self.limit = max(self.grace, round(STOP_LIMIT / period))
        self._statusword = {
            c.frame_id: c.decode_raw for c in (messages.frame(f"TPDO1_DRIVE{i}") for i in range(1, 5))
        }
        self.started_at: int | None = None
        self.stopped_at: int | None = None
        self.heard_at = 0  # the last period in which a drive's TPDO1 came

    def __call__(self, loop: ControllerRole) -> bool:
        st = loop.firmware.status
        if self.started_at is None and st.mode is Mode.RUNNING:
            self.started_at = loop.n - st.k
        if loop.stopped:
            if self.stopped_at is None:
                self.stopped_at = self.heard_at = loop.n
            words = {fid: self._statusword[fid](d)[0] for fid, d in loop.received if fid in self._statusword}
            if words:
                self.heard_at = loop.n
            safe = len(words) == 4 and all(done_stopping(w) for w in words.values())
            silent = loop.n - self.heard_at >= self.grace
            return safe or silent or loop.n - self.stopped_at >= self.limit
        self.stopped_at = None
        return self.periods is not None and loop.n - (self.started_at or 0) >= self.periods


# ---------------------------------------------------------------------------------- rig
class _LoggingBus:
    """The rig's bus handle with a note of every frame it sends and the period it belongs to."""

    def __init__(self, bus: can.BusABC, frames: FrameList | None) -> None:
        self.bus = bus
        self.frames = frames
        self.period = 0
        self.channel_info = bus.channel_info

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.bus.send(msg, timeout)
        if self.frames is not None:
            self.frames.add(self.period, 1, [(msg.arbitration_id, bytes(msg.data))])

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.bus.recv(timeout)

    def shutdown(self) -> None:
        shutdown_quietly(self.bus)


class RigRole:
    """The plant and four drives as their own party (SYNC-driven; see the module docstring)."""

    def __init__(
        self,
        cfg: RunConfig,
        messages: MessageSet,
        bus: can.BusABC,
        args: argparse.Namespace,
        outputs: _Outputs,
        console: Console,
    ) -> None:
        self.cfg = cfg
        self.console = console
        self.outputs = outputs
        self.lockstep = args.mode == "lockstep"
        self.period = cfg.robot.period
        self.frames = FrameList() if outputs.frames is not None else None
        self.bus = _LoggingBus(bus, self.frames)
        self.sync_id = messages.frame("SYNC").frame_id
        self.rows: dict[str, list[Any]] = {"t": [], "x_true": [], "internal_torque": []}
        self.meta: dict[str, Any] = {"role": "rig", "mode": args.mode, "period": self.period}
        self.messages = messages

    def run(self, stop: StopRequest) -> int:
        console = self.console
        ended_by, code, error = "interrupted", exit_codes.COMPLETED, None
        rig = None
        try:
            rig = build_rig(self.cfg, self.bus, self.messages)  # type: ignore[arg-type]
            rig.realtime = not self.lockstep
            console.print(
                f"rig: serving drives 1-4 on {self.bus.channel_info}; Ctrl-C stops",
                highlight=False,
                soft_wrap=True,
            )
            self._serve(rig, stop)
        except KeyboardInterrupt:
            if not stop():
                stop.note(signal.SIGINT)
        except BUS_ERRORS as exc:
            ended_by, code, error = f"bus lost: {describe_bus_error(exc)}", exit_codes.BUS_LOST, exc
        if error is None:
            code = stop.exit_code or code
        with stop.shield():
            saved = self._save(rig, ended_by)
        if error is not None:
            return _bus_lost("rig", error, console, saved)
        syncs = rig.stats.syncs if rig is not None else 0
        console.print(f"rig: stopped after {syncs} SYNCs{saved}", highlight=False, soft_wrap=True)
        return code

    def _serve(self, rig: Any, stop: StopRequest) -> None:
        recv = self.bus.recv
        period, sync_id, bus = self.period, self.sync_id, self.bus
        rows = self.rows
        plant = rig.plant
        faulted = [False] * 4
        t0 = time.perf_counter()
        last_sync = time.monotonic()
        while not stop():
            msg = recv(0.05 if self.lockstep else 0.001)
            if msg is not None:
                bus.period = rig.stats.syncs
                if msg.arbitration_id == sync_id and not msg.is_extended_id:
                    if self.lockstep:
                        rig.on_time((rig.stats.syncs + rig.stats.coasted) * period)
                    # the plant's truth at this SYNC, before the rig advances it (as the `all` loop records)
                    rows["t"].append(rig.stats.syncs * period)
                    rows["x_true"].append((plant.state.x, plant.state.y))
                    rows["internal_torque"].append(plant.internal_torque_norm())
                    last_sync = time.monotonic()
                rig.process(msg)
            if not self.lockstep:
                bus.period = rig.stats.syncs
                rig.on_time(time.perf_counter() - t0)
            elif rig.stats.syncs and time.monotonic() - last_sync > LOCKSTEP_SYNC_SILENCE:
                # the controller is gone: its missing SYNCs are the drives' watchdog time
                bus.period = rig.stats.syncs
                rig.on_time(rig.now + (self.cfg.rig.sync_timeout + 1) * period)
                last_sync = math.inf  # once
            self._report_sync_loss(rig, faulted)

    def _report_sync_loss(self, rig: Any, faulted: list[bool]) -> None:
        """One line when drives fault on their SYNC watchdog (the controller has gone)."""
        new = [i for i, d in enumerate(rig.drives) if not faulted[i] and d.state.counters.sync_timeouts]
        if not new:
            return
        for i in new:
            faulted[i] = True
        names = ", ".join(str(i + 1) for i in new)
        self.console.print(
            f"rig: drive{'s' if len(new) > 1 else ''} {names} faulted on the SYNC watchdog (no SYNC for "
            f"{self.cfg.rig.sync_timeout} periods: the controller is gone)",
            highlight=False,
            soft_wrap=True,
        )

    def _save(self, rig: Any, ended_by: str) -> str:
        written = []
        if self.outputs.record is not None:
            self._save_record(rig, ended_by)
            written.append(str(self.outputs.record))
        if self.frames is not None and self.outputs.frames is not None:
            self.frames.save(self.outputs.frames)
        return f"; written: {', '.join(written)}" if written else ""

    def _save_record(self, rig: Any, ended_by: str) -> None:
        import json

        meta = dict(self.meta, ended_by=ended_by)
        if rig is not None:
            meta["syncs"] = rig.stats.syncs
            meta["coasted"] = rig.stats.coasted
            meta["rig_rejected"] = dict(rig.stats.rejected)
            meta["rig_rejections"] = [str(r) for r in rig.stats.rejection_log]
            meta["sync_timeouts"] = [d.state.counters.sync_timeouts for d in rig.drives]
            meta["drive_faults"] = [d.state.counters.faults for d in rig.drives]
        n = len(self.rows["t"])
        path = self.outputs.record
        assert path is not None
        np.savez(
            path,
            meta=np.array(json.dumps(meta, default=str)),
            t=np.asarray(self.rows["t"], dtype=np.float64),
            x_true=np.asarray(self.rows["x_true"], dtype=np.float64).reshape(n, 2),
            internal_torque=np.asarray(self.rows["internal_torque"], dtype=np.float64),
        )


# ---------------------------------------------------------------------------------- monitor
def _monitor(
    messages: MessageSet, bus: can.BusABC, args: argparse.Namespace, console: Console, stop: StopRequest
) -> int:
    from ..ui.dashboard import run_monitor

    try:
        snap = run_monitor(bus, messages, dashboard=not args.no_dashboard)
    except BUS_ERRORS as exc:
        return _bus_lost("monitor", exc, console, "")
    console.print(f"monitor: {snap.frames_total} frames seen", highlight=False)
    return stop.exit_code or exit_codes.COMPLETED
