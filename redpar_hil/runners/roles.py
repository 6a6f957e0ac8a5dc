"""The single-party roles for a bus shared between processes (SocketCAN, the interface-local
udp_multicast bus or the loopback bus server of `--role split`, or any real interface):

- `controller`: the firmware alone, through the controller driver every role uses
  (runners/driver.py): the NMT master and SYNC producer.  Real time: periods paced by the wall
  clock (it sleeps until ``ROLE_BUSY_WAIT`` before each boundary and waits for frames in the
  kernel, so it leaves the other CPU to the rig), the answers awaited until 0.6 Ts after the
  boundary.  Lockstep: each period waits for its answers (5 s of wall time; a timeout is a missing
  answer, never a hang), and the SYNC after the NMT reset waits for the drives' boot-ups for the
  configured boot time (``[boot] boot_timeout``), so the rig may start before or after it.
  Feedback from an earlier period is never used (the driver counts SYNCs and TPDO1 per drive).
  Honours --record (x_true and internal_torque are NaN: no plant here) and --can-log;
- `rig`: the plant and the four simulated drives alone, driven by the SYNCs of another controller
  (the firmware model in another process, or a real controller board: HIL).  Real time: its clock
  is the wall clock (SYNC and RPDO watchdogs run on it).  Lockstep: time advances only with SYNC;
  once SYNCs have come and then none for ``LOCKSTEP_SYNC_SILENCE`` s of wall time the controller
  is gone, and the rig's clock moves on by the SYNC watchdog time, so the drives fault on it (as
  they would in real time).  It ends by itself ``RIG_GONE_AFTER`` s after the last SYNC, or when
  its clock reaches --duration.  --record writes the plant's truth per SYNC (t, x_true,
  internal_torque) - what `--role split` merges into the controller's recording;
- `monitor`: listen, decode, show (the dashboard).

Faults (--fault, [[fault]]) act where their party is: the rig's in the rig role, the controller's
in the controller role; the other party's frames are faulted as they are received (a real board
or real drives on the other end), except in `--role split`, where each party applies its own.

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
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np
from rich.console import Console

from firmware_model.cia402 import NmtState
from firmware_model.codec import MessageSet

from .. import exit_codes
from ..faults import FaultInjector, parse_fault
from ..settings import RunConfig
from ..wire.bus import BusCounters, BusSettings, bus_counters, data_frame, open_bus, resolve_bus_settings
from ..wire.remote import BUS_ERRORS, describe_bus_error, no_delay, shutdown_quietly
from .canlog import CanLog
from .driver import LOCKSTEP_ANSWER_TIMEOUT, READ_BUDGET, REALTIME_ANSWER_WINDOW, ControllerDriver, EndRule
from .pacer import ROLE_BUSY_WAIT, Pacer, freeze_start_up
from .recorder import Recorder, check_outputs
from .run import RunOptions, _recorder_observer, run_meta
from .session import LateBus, build_firmware, build_reference, build_rig
from .signals import StopRequest, stop_on_signals

LOCKSTEP_SYNC_SILENCE = LOCKSTEP_ANSWER_TIMEOUT + 5.0  # s of wall time without SYNC after which the
# lockstep rig's drives fault.  Longer than the controller's wait for a TPDO1: a lost one holds the next
# SYNC back by that wait (at 5 s, both timeouts ran out together and the drives faulted on their
# watchdog).  With 1.5 s, a live controller's SYNCs came that far apart on a 2-CPU machine at load 9.
RIG_GONE_AFTER = LOCKSTEP_SYNC_SILENCE + 1.0  # s of wall time after the last SYNC the rig role ends
LOCKSTEP_HOLD = 1.0  # s of quiet after which a lockstep rig handles frames no SYNC followed


class RoleError(ValueError):
    """A role that cannot work on the chosen bus."""


def run_role(role: str, cfg: RunConfig, bus: BusSettings, args: argparse.Namespace, console: Console) -> int:
    """Run one party (controller, rig or monitor) on a shared bus; its exit code.

    Everything slow (the firmware's law, the plant) is built before the bus is opened, and the
    party reads the bus from the moment it is open: traffic of other nodes at start-up cannot fill
    the receive queue and push out the NMT reset or the boot-ups."""
    settings = resolve_bus_settings(bus, BusSettings(cfg.bus.interface, cfg.bus.channel, cfg.bus.bitrate))
    if settings.interface == "virtual":
        raise RoleError(
            f"role {role!r} needs a bus shared with another process, but {settings} is python-can's "
            "in-process virtual bus; use --interface socketcan --channel vcan0 (or a real interface), "
            "--role split (starts the parties on a bus of this machine), or --role all"
        )
    cfg = cfg.resolved()
    outputs = _Outputs.check(args, role)
    messages = MessageSet.load()
    ready = getattr(args, "ready_file", None)
    party: ControllerRole | RigRole | None = None
    if role == "controller":
        party = ControllerRole(cfg, messages, settings, args, outputs, console)
    elif role == "rig":
        party = RigRole(cfg, messages, args, outputs, console)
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
            if party is not None:
                return party.run(handle, stop)
            return _monitor(messages, handle, args, console, stop)
        finally:
            shutdown_quietly(handle)


@dataclass
class _Outputs:
    """The files a party writes: recording and CAN log."""

    record: Path | None
    can_log: Path | None

    @classmethod
    def check(cls, args: argparse.Namespace, role: str) -> _Outputs:
        record = getattr(args, "record", None)
        can_log = getattr(args, "can_log", None)
        if role == "monitor" and (record or can_log):
            raise RoleError(
                "the monitor role records nothing: --record / --can-log go to the controller or rig"
            )
        check_outputs(record, can_log)
        return cls(record, can_log)


def _bus_lost(who: str, exc: BaseException, console: Console, saved: str) -> int:
    console.print(f"{who}: CAN bus lost ({describe_bus_error(exc)}){saved}", highlight=False, soft_wrap=True)
    return exit_codes.BUS_LOST


# ---------------------------------------------------------------------------------- controller
class ControllerRole(ControllerDriver):
    """The firmware as its own party, through the driver every role uses (runners/driver.py); the
    recorder and CAN log observers of the `all` role read it."""

    def __init__(
        self,
        cfg: RunConfig,
        messages: MessageSet,
        settings: BusSettings,
        args: argparse.Namespace,
        outputs: _Outputs,
        console: Console,
    ) -> None:
        lockstep = args.mode == "lockstep"
        period = cfg.robot.period
        periods = round(args.duration / period) if args.duration else None
        traj, reference = build_reference(cfg, periods, args.repeat)
        firmware = build_firmware(cfg, messages, reference)
        super().__init__(
            firmware,
            None,  # opened once the firmware is built (run_role)
            messages,
            answer_timeout=LOCKSTEP_ANSWER_TIMEOUT if lockstep else None,
            count_answers=True,  # frames cross processes: a TPDO1 can come a period late
            boot_wait=cfg.boot.boot_timeout if lockstep and cfg.boot.enabled else 0.0,
            injector=_injector(args, cfg, messages, "controller"),
        )
        if self.injector is not None:
            self.injector.attach(firmware=firmware)
        self.cfg = cfg
        self.console = console
        self.outputs = outputs
        self.lockstep = lockstep
        self.periods = periods if periods is not None else (None if args.repeat else traj.n_samples)
        busy_wait = getattr(args, "busy_wait", None)
        self.busy_wait = ROLE_BUSY_WAIT if busy_wait is None else busy_wait
        opts = RunOptions(
            mode=args.mode, periods=periods, repeat=args.repeat, record=outputs.record, bus=settings
        )
        self.meta = run_meta(cfg, opts, settings)
        self.meta["role"] = "controller"
        self.recorder = Recorder(outputs.record, self.meta) if outputs.record else None
        # the wire from a handle of its own, opened now: before this party or the rig sends
        self._last_sent: tuple[int, bytes] | None = None  # the run's last frame (its NMT stop)
        self.canlog = (
            CanLog(outputs.can_log, settings, lockstep=lockstep, period=period, messages=messages)
            if outputs.can_log
            else None
        )
        if self.recorder is not None:
            self.observers.append(_recorder_observer(self.recorder, firmware.scaling))
        if self.canlog is not None:
            self.observers.append(self.canlog)

    def _losses(self) -> dict[str, BusCounters]:
        """The kernel's losses of this party's handle and of its CAN log's (those with any)."""
        found = {"controller": bus_counters(self.bus)}
        if self.canlog is not None:
            found["CAN log"] = BusCounters(rx_dropped=self.canlog.dropped)
        return {k: c for k, c in found.items() if c}

    def run(self, bus: can.BusABC, stop: StopRequest) -> int:
        """The periods on ``bus`` until the end rule or a stop request; the exit code."""
        self.bus = bus
        console, fw = self.console, self.firmware
        ended_by, code = "completed", exit_codes.COMPLETED
        finished = EndRule.for_rig(self.periods, self.cfg.rig, self.period, should_stop=stop)
        self.should_stop = stop
        if not self.lockstep:
            freeze_start_up()  # before the pacer's clock starts
        wall0 = time.perf_counter()
        try:
            pacer = None if self.lockstep else Pacer(self.period, self.busy_wait, start_delay=0.05)
            self.run_until(finished, pacer)
            if stop():
                ended_by, code = "interrupted", stop.exit_code or code
            elif self.stopped:
                ended_by = f"firmware stop: {fw.status.stop_reason}"
                code = exit_codes.FIRMWARE_STOP
            ended = self.end()  # NMT stop: the drives are told the run is over
            self._last_sent = ended[-1] if ended else None  # the CAN log waits for it at close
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

    def _save(self, ended_by: str, stop: StopRequest) -> str:
        """Write what was recorded; a note for the last line."""
        fw, ds = self.firmware, self.driver_stats
        written = []
        if self.canlog is not None:
            self.canlog.close(self._last_sent)
            written.append(str(self.outputs.can_log))
        if self.recorder is not None:
            self.recorder.save(
                ended_by=ended_by,
                periods=self.n,
                faults=self.injector.summary() if self.injector else {},
                controller_rejected=fw.status.rejected_frames,
                controller_foreign=fw.status.foreign_frames,
                controller_filtered=ds.filtered,
                controller_stale_feedback=ds.stale_feedback,
                controller_unsolicited_feedback=ds.unsolicited_feedback,
                controller_feedback_timeouts=ds.feedback_timeouts,
                controller_feedback_lost_at=ds.feedback_lost_at,
                controller_cpu_per_period=self.cpu_per_period(),
                bus_losses={k: asdict(c) for k, c in self._losses().items()},
                lateness=self.lateness.percentiles() if len(self.lateness) else {},
                late_periods=self.lateness.late,
                signal=stop.name if ended_by == "interrupted" else None,
            )
            written.append(str(self.outputs.record))
        return f"; written: {', '.join(written)}" if written else ""

    def _summary(self, ended_by: str, wall: float, saved: str) -> None:
        st, ds = self.firmware.status, self.driver_stats
        speed = self.n * self.period / wall if wall > 0 else math.inf
        parts = [f"controller: {self.n} periods, {ended_by}, mode {st.mode.name}"]
        if self.lockstep:
            parts.append(f"{speed:.2f}× real time")
            if ds.feedback_timeouts:
                parts.append(f"{ds.feedback_timeouts} periods without the four TPDO1")
        elif len(self.lateness):
            p = self.lateness.percentiles()
            parts.append(
                f"lateness p50/p99/max {p['p50'] * 1e6:.0f}/{p['p99'] * 1e6:.0f}/{p['max'] * 1e6:.0f} µs, "
                f"{self.lateness.late} of {len(self.lateness)} periods late (> Ts/2), "
                f"{ds.feedback_timeouts} without the four TPDO1 by {REALTIME_ANSWER_WINDOW:g} Ts"
            )
        if self.n:
            parts.append(_cpu_text(self.cpu_per_period(), self.period))
        for count, what in (
            (ds.stale_feedback, "stale TPDO1 dropped"),
            (ds.unsolicited_feedback, "TPDO1 answering no SYNC dropped"),
            (ds.over_budget, f"periods that read {READ_BUDGET} frames"),
        ):
            if count:
                parts.append(f"{count} {what}")
        parts += [f"kernel losses: {who}: {c.describe()}" for who, c in self._losses().items()]
        self.console.print(", ".join(parts) + saved, highlight=False, soft_wrap=True)


def _cpu_text(per: float, period: float) -> str:
    """'CPU 0.41 ms per period (21%)': a party's own CPU time per period."""
    return f"CPU {per * 1e3:.2f} ms per period ({per / period:.0%})"


class _Reason(Exception):
    """A bus error already turned into text."""

    def __str__(self) -> str:
        return str(self.args[0])


# ---------------------------------------------------------------------------------- rig
class RigRole:
    """The plant and four drives as their own party (SYNC-driven; see the module docstring)."""

    def __init__(
        self,
        cfg: RunConfig,
        messages: MessageSet,
        args: argparse.Namespace,
        outputs: _Outputs,
        console: Console,
    ) -> None:
        self.cfg = cfg
        self.console = console
        self.outputs = outputs
        self.lockstep = args.mode == "lockstep"
        self.period = cfg.robot.period
        self.duration: float | None = args.duration
        self.bus = LateBus()  # opened in run(): the rig is built first, its boot-ups pending
        self.messages = messages
        self.sync_id = messages.frame("SYNC").frame_id
        self.nmt_id = messages.frame("NMT").frame_id
        self.rows: dict[str, list[Any]] = {"t": [], "x_true": [], "internal_torque": [], "counter": []}
        self.meta: dict[str, Any] = {"role": "rig", "mode": args.mode, "period": self.period}
        self.ended_normally = False  # the controller's NMT stop came
        self.rig = build_rig(cfg, self.bus, messages)  # type: ignore[arg-type]  # boot-ups: pending
        self.rig.realtime = not self.lockstep
        self.injector = _injector(args, cfg, messages, "rig")
        if self.injector is not None:
            self.injector.attach(rig=self.rig)
        self._cpu_at_sync: list[float] = []  # process time at each SYNC: the CPU the periods cost

    @property
    def cpu_per_period(self) -> float:
        """s of CPU time per SYNC period, from the first SYNC to the last (idle time outside)."""
        c = self._cpu_at_sync
        return (c[-1] - c[0]) / (len(c) - 1) if len(c) > 1 else 0.0

    def run(self, bus: can.BusABC, stop: StopRequest) -> int:
        console, rig = self.console, self.rig
        ended_by, code, error = "interrupted", exit_codes.COMPLETED, None
        if not self.lockstep:
            freeze_start_up()  # before the boot-ups: a controller may be waiting to configure the drives
        try:
            self.bus.attach(bus)  # the drives power on: their boot-ups go out now
            console.print(
                f"rig: serving drives 1-4 on {self.bus.channel_info}; ends "
                f"{f'after {self.duration:g} s, ' if self.duration else ''}"
                f"{RIG_GONE_AFTER:g} s after the last SYNC, or on Ctrl-C",
                highlight=False,
                soft_wrap=True,
            )
            ended_by = self._serve(stop)
        except KeyboardInterrupt:
            if not stop():
                stop.note(signal.SIGINT)
        except BUS_ERRORS as exc:
            ended_by, code, error = f"bus lost: {describe_bus_error(exc)}", exit_codes.BUS_LOST, exc
        if ended_by == "interrupted" and self.ended_normally:  # the split stops its rig after the end
            ended_by = f"ended normally (the controller's NMT stop, then {stop.name or 'a stop request'})"
        if error is None:
            code = stop.exit_code or code
        with stop.shield():
            saved = self._save(ended_by)
        if error is not None:
            return _bus_lost("rig", error, console, saved)
        syncs = rig.stats.syncs
        cpu = f", {_cpu_text(self.cpu_per_period, self.period)}" if syncs > 1 else ""
        counters = self._counters()
        lost = f", kernel losses: rig: {counters.describe()}" if counters else ""
        console.print(
            f"rig: {ended_by} after {syncs} SYNCs{cpu}{lost}{saved}", highlight=False, soft_wrap=True
        )
        return code

    def _counters(self) -> BusCounters:
        """The kernel's losses of the rig's handle (zeros before it is open)."""
        return bus_counters(self.bus.bus) if self.bus.bus is not None else BusCounters()

    def _serve(self, stop: StopRequest) -> str:
        """Frames until a stop request, ``--duration`` of the rig's clock, or the controller gone;
        how it ended.  One frame at a time (lockstep: one SYNC's batch): a flood of frames delays
        the plant, never the stop.

        Lockstep: what arrives between two SYNCs is held and handled with the next SYNC, as the
        in-process rig reads it (rig.poll after the controller's SYNC group), so the wire carries
        one order; frames no SYNC follows (the NMT stop at the end) are handled after LOCKSTEP_HOLD
        s of quiet, or at the stop."""
        rig, recv = self.rig, self.bus.recv
        sync_id = self.sync_id
        faulted = [False] * 4
        held: list[can.Message] = []
        t0 = time.perf_counter()
        last_sync = last_frame = time.monotonic()
        moved_on = False
        wait = 0.05 if self.lockstep else 0.001
        try:
            while not stop():
                msg = recv(wait)
                if msg is not None:
                    last_frame = time.monotonic()
                    if msg.arbitration_id == sync_id and not msg.is_extended_id:
                        self._on_sync(msg, held)
                        held.clear()
                        last_sync = time.monotonic()
                        moved_on = False
                    elif self.lockstep:
                        held.append(msg)
                    else:
                        self._deliver(msg)
                elif held and time.monotonic() - last_frame > LOCKSTEP_HOLD:
                    self._release(held)
                if not self.lockstep:
                    rig.on_time(time.perf_counter() - t0)
                elif (
                    rig.stats.syncs and not moved_on and time.monotonic() - last_sync > LOCKSTEP_SYNC_SILENCE
                ):
                    # the controller is gone: its missing SYNCs are the drives' watchdog time
                    rig.on_time(rig.now + (self.cfg.rig.sync_timeout + 1) * self.period)
                    moved_on = True  # once per silence
                self._report_sync_loss(faulted)
                if self.duration is not None and rig.now >= self.duration:
                    return f"ended after --duration {self.duration:g} s"
                if rig.stats.syncs and time.monotonic() - last_sync > RIG_GONE_AFTER:
                    return "ended: the controller is gone" + (
                        " (its NMT stop came)" if self.ended_normally else ""
                    )
            return "interrupted"
        finally:
            self._release(held)

    def _on_sync(self, sync: can.Message, held: list[can.Message]) -> None:
        """SYNC n: the rig's part of the period's faults, the clock, the plant's truth at the SYNC
        (as the `all` loop records it, before the rig advances the plant), what came with the SYNC,
        the SYNC.  A lockstep rig that came on the bus late starts its clock at the SYNC's counter."""
        rig, inj = self.rig, self.injector
        if self.lockstep and not rig.stats.syncs and len(sync.data) == 1 and sync.data[0] > 1:
            rig.join_at(sync.data[0] - 1)  # the controller's SYNCs before this one went to no one
        n = rig.periods  # the period this SYNC begins
        if inj is not None:
            inj.begin_period(n)
            inj.begin_rig_period(n)
        if self.lockstep:
            rig.on_time(n * self.period)
        plant = self.rig.plant
        self.rows["t"].append(n * self.period)
        self.rows["x_true"].append((plant.state.x, plant.state.y))
        self.rows["internal_torque"].append(plant.internal_torque_norm())
        self.rows["counter"].append(sync.data[0] if len(sync.data) == 1 else 0)
        self._cpu_at_sync.append(time.process_time())
        if inj is not None:
            rig.transmit(inj.release("rig"))  # the rig's frames held back
        batch = [*held, sync]
        if inj is not None and inj.remote is not None:  # received as a rig without its controller
            received = [inj.received((m.arbitration_id, bytes(m.data))) for m in batch]
            batch = [data_frame(f, d) for frames in received for f, d in frames]
            batch += [data_frame(f, d) for f, d in inj.release("rx")]  # the controller's frames held back
        rig.process_batch(batch)  # as rig.poll in one process: the same wire order
        if any(m.arbitration_id == self.nmt_id for m in held):
            self._report_nmt_stop()

    def _release(self, held: list[can.Message]) -> None:
        """Frames held for a SYNC that did not come."""
        for msg in held:
            self._deliver(msg)
        held.clear()

    def _deliver(self, msg: can.Message) -> None:
        """One frame to the rig, through the receive-side faults of a rig without its controller."""
        inj = self.injector
        if inj is None or inj.remote is None:
            self.rig.process(msg)
        else:
            for fid, data in inj.received((msg.arbitration_id, bytes(msg.data))):
                self.rig.process(data_frame(fid, data))
        if msg.arbitration_id == self.nmt_id:
            self._report_nmt_stop()

    def _report_nmt_stop(self) -> None:
        """One line when the controller ends the run as a CANopen master does (NMT stop)."""
        rig = self.rig
        if not self.ended_normally and all(d.state.nmt is NmtState.STOPPED for d in rig.drives):
            self.ended_normally = True
            self.console.print(
                f"rig: the run ended normally: the controller stopped drives 1, 2, 3, 4 (NMT stop) after "
                f"{rig.stats.syncs} SYNCs",
                highlight=False,
                soft_wrap=True,
            )

    def _report_sync_loss(self, faulted: list[bool]) -> None:
        """One line when drives fault on their SYNC watchdog (the controller has gone)."""
        drives = self.rig.drives
        new = [i for i, d in enumerate(drives) if not faulted[i] and d.state.counters.sync_timeouts]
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

    def _save(self, ended_by: str) -> str:
        written = []
        if self.outputs.record is not None:
            self._save_record(ended_by)
            written.append(str(self.outputs.record))
        return f"; written: {', '.join(written)}" if written else ""

    def _save_record(self, ended_by: str) -> None:
        import json

        rig = self.rig
        meta = dict(self.meta, ended_by=ended_by)
        meta["syncs"] = rig.stats.syncs
        meta["coasted"] = rig.stats.coasted
        meta["rig_rejected"] = dict(rig.stats.rejected)
        meta["rig_rejections"] = [str(r) for r in rig.stats.rejection_log]
        meta["sync_timeouts"] = [d.state.counters.sync_timeouts for d in rig.drives]
        meta["drive_faults"] = [d.state.counters.faults for d in rig.drives]
        meta["cpu_per_period"] = self.cpu_per_period
        meta["faults"] = self.injector.summary() if self.injector is not None else {}
        counters = self._counters()
        meta["bus_losses"] = {"rig": asdict(counters)} if counters else {}
        n = len(self.rows["t"])
        path = self.outputs.record
        assert path is not None
        np.savez(
            path,
            meta=np.array(json.dumps(meta, default=str)),
            t=np.asarray(self.rows["t"], dtype=np.float64),
            x_true=np.asarray(self.rows["x_true"], dtype=np.float64).reshape(n, 2),
            internal_torque=np.asarray(self.rows["internal_torque"], dtype=np.float64),
            counter=np.asarray(self.rows["counter"], dtype=np.int16),
        )


def _injector(
    args: argparse.Namespace, cfg: RunConfig, messages: MessageSet, party: str
) -> FaultInjector | None:
    """The faults of ``--fault`` and ``[[fault]]`` for a single party; in ``--role split`` (hidden
    ``--split-faults``) the other party applies its own faults, else this party faults the other
    party's frames as it receives them."""
    specs = getattr(args, "fault", None) or []
    faults = (*cfg.faults, *(parse_fault(spec, cfg.robot.period, messages) for spec in specs))
    if not faults:
        return None
    return FaultInjector(
        faults, messages, local=(party,), peer_at_source=bool(getattr(args, "split_faults", False))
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
