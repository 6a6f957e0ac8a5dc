"""The controller's period driver: one rule set for every role that runs the firmware.

The firmware is two entry points, as the target's two interrupts (firmware_model.cycle):
``start_period() -> frames`` at the period boundary and ``finish_period(frames) -> frames`` once
the drives have answered.  This module is what a board's CAN driver and timer do around them, and
it knows the firmware only through those two calls (plus ``status`` for the observers, the end rule
and the operator's actions ``quick_stop``, ``note_overrun``, ``fault_reset``): the Python model or
the C firmware alike.  The in-process `all` role (runners/loop.py ``HilLoop``) and the controller
role (runners/roles.py) both run it; they differ only in where the drives are.

One period n:

1. what arrived since the last period is read (bounded): kept for the firmware, except a TPDO1 -
   it answers an earlier SYNC than the one about to go out (dropped, counted as stale);
2. ``start_period()``; its frames go on the wire;
3. the answers are awaited (bounded in time and in frames): one TPDO1 from every drive the
   controller started (NMT start) for this SYNC, and the response to every SDO request sent; until
   a deadline (in-process: none - the rig answered already; lockstep: 5 s of wall time, 20 ms once
   a wait has timed out; real time: 0.6 Ts after the SYNC went out).  Across processes, what has
   not come by the deadline is given up on; a TPDO1 that comes later is dropped as late, and only
   a TPDO1 that answers no SYNC at all is another node's.  In lockstep across processes the
   period of the NMT reset also waits for the reset nodes' boot-ups, at most the configured boot
   time of wall time (CiA 302's boot time): a rig that starts after the controller still boots;
4. ``finish_period(frames)``; its frames go on the wire; the observers see the period.

What the driver expects comes from the wire alone (CANopen: NMT start/stop/reset, SYNC, SDO
requests, boot-ups), never from the firmware's inside.  Only standard data frames reach the
firmware (extended, remote, error and FD frames are filtered and counted, as an MCU's acceptance
filter would).  Another node that produces SYNC (a well-formed SYNC that the controller did not
send) or a well-formed TPDO1 that answers no SYNC (a drive's COB-ID used by another node; counted
when frames cross processes) is a wiring fault the firmware cannot tell apart from its drives: the
driver stops the firmware (quick stop, the reason naming the frames).  Malformed frames with those
IDs are harmless (the drives ignore them) and only counted.

Reading is bounded: at most ``READ_BUDGET`` frames per period (a 1 Mbit/s CAN bus carries at most
~42 per 2 ms), and every wait is sliced so that a stop request (a signal, ``--duration``) is taken
within ``STOP_SLICE`` s: a babbling node can delay the feedback - the firmware then holds and stops
safely - but never hang the period.

A run ends (``EndRule``) when its periods are done (counted from the start of the cyclic phase: a
run whose drives never came up does not "complete"), on a stop request, or - after a firmware stop
- once the drives are done stopping: the quick stop reaches them at the next SYNC and each brakes
its axis to standstill (0x605A), or their own watchdogs cut the torque.  Done is, from the wire,
every drive reporting it (``cia402.done_stopping``: a state without torque, or quick stop active at
standstill, statusword bit 10); in-process, where the plant is at hand, the axes at rest
(``Rig.axes_at_rest``: every drive done and the true tool point slower than 1 mm/s).  At most
``STOP_LIMIT`` after the stop (at least the drives' watchdog time plus two periods), and from the
wire alone also once no drive has been heard for the drives' watchdog time plus two periods (they
get safe on their own).  Then ``end()`` sends NMT stop to all nodes, as a CANopen master ending its
run.
"""

from __future__ import annotations

import errno
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import can

from firmware_model.cia402 import NmtCommand, NmtState, done_stopping
from firmware_model.codec import MessageSet
from firmware_model.cycle import Mode
from firmware_model.sdo import SDO_REQUEST_BASE as SDO_REQUEST
from firmware_model.sdo import SDO_RESPONSE_BASE as SDO_RESPONSE

from ..wire.bus import data_frame, frame_sender
from .pacer import LatenessHistogram, Pacer

Frame = tuple[int, bytes]
Observer = Callable[[Any, int], None]

READ_BUDGET = 256  # frames per period the controller reads at most (what a babbling node can cost)
STOP_SLICE = 0.05  # s: the longest a wait goes without looking at the stop request
LOCKSTEP_ANSWER_TIMEOUT = 5.0  # s of wall time a lockstep period waits for its answers (a hang guard: the
# rig answers in well under 1 ms; shorter, a rig descheduled that long on a busy machine stops the run)
LATE_ALLOWED = 8  # per drive: answers given up on at a deadline that are still taken as late, not foreign
# (a flood can hold several back; another node sending with a drive's COB-ID is found 8 frames later)
LOCKSTEP_QUIET_WAIT = 0.02  # s: after a timeout, until answers come again (a dead rig costs little)
REALTIME_ANSWER_WINDOW = 0.6  # of Ts after the SYNC: the real-time deadline of the answers
STOP_LIMIT = 2.0  # s of simulated time after a firmware stop: the run ends then even if not at rest
# Mode members as module constants for the per-period checks (an enum class attribute costs ≈ 30× a
# global in CPython 3.11: EnumType's attribute hook)
_RUNNING, _STOPPED = Mode.RUNNING, (Mode.QUICK_STOP, Mode.FAULT)


class FirmwareLike(Protocol):
    """What the driver uses of a firmware (firmware_model.cycle.Firmware or the C one)."""

    period: float
    status: Any

    def start_period(self) -> list[Frame]: ...
    def finish_period(self, received: list[Frame]) -> list[Frame]: ...
    def quick_stop(self, stop: Any) -> None: ...  # a firmware_model.stops.Stop or a reason in words
    def note_overrun(self) -> None: ...


@dataclass
class DriverStats:
    """What the controller's CAN driver saw, sent and dropped."""

    sent: int = 0
    received: int = 0  # standard data frames read (before any was dropped)
    send_errors: int = 0  # frames the bus refused with a full transmit queue (ENOBUFS): lost
    filtered: int = 0  # extended-ID, remote, error or FD frames (the acceptance filter)
    stale_feedback: int = 0  # TPDO1 answering an earlier SYNC: dropped
    unsolicited_feedback: int = 0  # well-formed TPDO1 answering no SYNC (another node): dropped
    foreign_syncs: int = 0  # well-formed SYNCs the controller did not send
    feedback_timeouts: int = 0  # periods whose answers did not all come by the deadline
    feedback_lost_at: int | None = None  # the first running period without them
    over_budget: int = 0  # periods that read READ_BUDGET frames (a babbling node)
    cpu: float = 0.0  # s of this process's CPU time over the run's periods


class Expected:
    """The answers a CANopen master's frames call for, from the frames alone: the nodes it started
    (each owes one TPDO1 per SYNC), the nodes it reset (each owes a boot-up), the SDO responses it
    waits for."""

    def __init__(self, messages: MessageSet, nodes: tuple[int, ...] = (1, 2, 3, 4)) -> None:
        names = {nid: name for name, nid in messages.node_ids.items()}
        self.nodes = nodes
        self.nmt_id = messages.frame("NMT").frame_id
        self.sync_id = messages.frame("SYNC").frame_id
        self.tpdo1 = {n: messages.frame(f"TPDO1_{names[n]}").frame_id for n in nodes}
        self.tpdo1_node = {fid: n for n, fid in self.tpdo1.items()}
        self.tpdo1_length = {fid: messages.frame(f"TPDO1_{names[n]}").length for n, fid in self.tpdo1.items()}
        self.tpdo1_decode = {
            fid: messages.frame(f"TPDO1_{names[n]}").decode_raw for n, fid in self.tpdo1.items()
        }
        self.boot_ids = {messages.frame(f"HEARTBEAT_{names[n]}").frame_id: n for n in nodes}
        self.operational: set[int] = set()
        self.boot_owed: set[int] = set()
        self.sdo_owed: set[int] = set()  # response COB-IDs
        self.owed = dict.fromkeys(self.tpdo1.values(), 0)  # per TPDO1: SYNCs sent minus TPDO1 taken
        self.late = dict.fromkeys(self.tpdo1.values(), 0)  # per TPDO1: answers given up on (forget)

    def sent(self, fid: int, data: bytes) -> None:
        """A frame the controller put on the wire."""
        if fid == self.sync_id:
            for n in self.operational:
                self.owed[self.tpdo1[n]] += 1
        elif fid == self.nmt_id and len(data) == 2:
            command, node = data[0], data[1]
            targets = set(self.nodes) if node == 0 else {node} & set(self.nodes)
            if command == NmtCommand.START:
                self.operational |= targets
            elif command in (NmtCommand.RESET_NODE, NmtCommand.RESET_COMMUNICATION):
                self.operational -= targets
                self.boot_owed |= targets
            elif command in (NmtCommand.STOP, NmtCommand.ENTER_PRE_OPERATIONAL):
                self.operational -= targets
            for n in targets - self.operational:
                self.owed[self.tpdo1[n]] = self.late[self.tpdo1[n]] = 0
        elif SDO_REQUEST < fid <= SDO_REQUEST + 0x7F and fid - SDO_REQUEST in self.nodes:
            self.sdo_owed.add(fid - SDO_REQUEST + SDO_RESPONSE)

    def took(self, fid: int, data: bytes | bytearray) -> None:
        """A frame from the wire that is not a TPDO1: boot-ups and SDO responses pay what is owed."""
        node = self.boot_ids.get(fid)
        if node is not None and data[:1] == b"\x00" and len(data) == 1:  # a boot-up: pre-operational
            self.boot_owed.discard(node)
            self.operational.discard(node)
            self.owed[self.tpdo1[node]] = self.late[self.tpdo1[node]] = 0
        elif fid in self.sdo_owed:
            self.sdo_owed.discard(fid)

    def forget(self) -> None:
        """The answers that did not come by the deadline are given up on: owed no more.  Lost or
        late, the wire cannot tell (a TPDO1 carries no SYNC count): up to `LATE_ALLOWED` per drive
        are remembered, and a TPDO1 that then comes owed by no SYNC is one of them (late: dropped),
        not another node's."""
        for fid, owed in self.owed.items():
            self.late[fid] = min(LATE_ALLOWED, self.late[fid] + owed)
            self.owed[fid] = 0
        self.sdo_owed.clear()

    def take_late(self, fid: int) -> bool:
        """A TPDO1 owed by no SYNC: whether it is an answer given up on earlier (then counted off)."""
        if self.late[fid] == 0:
            return False
        self.late[fid] -= 1
        return True

    def awaited(self) -> set[int]:
        """The COB-IDs of the answers this period still waits for."""
        return {self.tpdo1[n] for n in self.operational if self.owed[self.tpdo1[n]] > 0} | self.sdo_owed


class ControllerDriver:
    """The firmware on one bus handle, one period at a time (see the module docstring).

    ``answer_timeout``: None - the answers are in once ``answer()`` returned (an in-process rig);
    a number - s of wall time to wait for them after the SYNC in lockstep (the real-time deadline is
    the pacer's).  ``count_answers``: a TPDO1 is matched to its SYNC by counting (frames that cross
    processes can be a period late); in-process a TPDO1 always answers this period's SYNC.
    ``boot_wait``: s of wall time the period of an NMT reset waits for the boot-ups (lockstep across
    processes; 0: not waited for, the firmware's own boot time runs in periods)."""

    def __init__(
        self,
        firmware: FirmwareLike,
        bus: can.BusABC | None,
        messages: MessageSet,
        *,
        answer_timeout: float | None = None,
        count_answers: bool = False,
        boot_wait: float = 0.0,
        injector: Any = None,
    ) -> None:
        self.firmware = firmware
        self.bus: can.BusABC = bus  # type: ignore[assignment]  # None: the role opens it later
        self.messages = messages
        self.period = firmware.period
        self.answer_timeout = answer_timeout
        self.count_answers = count_answers
        self.boot_wait = boot_wait
        self.injector = injector
        self.expected = Expected(messages)
        self.driver_stats = DriverStats()
        self.observers: list[Observer] = []
        self.should_stop: Callable[[], bool] = _never
        self.n = 0  # periods done
        self.late = False  # set by the real-time pacer for the period about to run
        self.x_true: tuple[float, float] = (math.nan, math.nan)  # no plant here (HilLoop has one)
        self.internal_torque = math.nan
        self.received: list[Frame] = []  # this period's frames from the wire (what the CAN log shows)
        self.delivered: list[Frame] = []  # ... and those the firmware got
        self.sent_before_rig: list[Frame] = []  # SYNC (+ NMT, heartbeat)
        self.sent_after_rig: list[Frame] = []  # RPDO1s (+ telemetry, SDO)
        self.lateness = LatenessHistogram(late_threshold=0.5 * self.period)
        self._deadline_wait = answer_timeout
        self._sync_id = self.expected.sync_id
        self._budget = 0
        self._foreign: list[str] = []  # this period's well-formed SYNC / unsolicited TPDO1 of others
        self._boot_waited = False

    @property
    def t(self) -> float:
        """Simulated time of the current period's SYNC (s)."""
        return self.n * self.period

    @property
    def stopped(self) -> bool:
        return self.firmware.status.mode in _STOPPED

    # ------------------------------------------------------------------ hooks (HilLoop: the rig)
    def begin(self) -> None:
        """The period begins (before anything is read or sent)."""
        if self.injector is not None:
            self.injector.begin_period(self.n)

    def answer(self) -> None:
        """The controller's SYNC group is on the wire: an in-process rig answers it here."""

    # ------------------------------------------------------------------ the wire
    def _send(self, frames: list[Frame], phase: str) -> list[Frame]:
        """Put the controller's frames on the wire (through the injector, if any); what went out."""
        if self.injector is not None:
            frames = self.injector.controller_tx(frames, phase)
        send, expected, st = frame_sender(self.bus), self.expected, self.driver_stats
        for fid, data in frames:
            try:
                send(fid, data)
            except can.CanOperationError as exc:
                if exc.error_code != errno.ENOBUFS:
                    raise  # the bus went away (interface down, ...): the caller's bus loss
                st.send_errors += 1  # a full transmit queue: the frame is lost, the period goes on
                continue
            expected.sent(fid, data)
        st.sent += len(frames)
        return frames

    def _read(self, timeout: float) -> can.Message | None:
        """One standard data frame, or None after ``timeout`` s or once the period's budget is spent."""
        if self._budget <= 0:
            return None
        recv, st = self.bus.recv, self.driver_stats
        while True:
            msg = recv(timeout)
            if msg is None:
                return None
            self._budget -= 1
            if self._budget == 0:
                st.over_budget += 1
            if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd:
                st.filtered += 1
                if self._budget <= 0:
                    return None
                continue
            st.received += 1
            inj = self.injector
            if inj is not None and inj.remote is not None:  # the drives' frames, faulted as received
                got = inj.received((msg.arbitration_id, bytes(msg.data)))
                if not got:
                    if self._budget <= 0:
                        return None
                    continue
                msg = data_frame(*got[0])
            return msg

    def _take(self, msg: can.Message, into: list[Frame], window: bool) -> None:
        """Keep a frame for this period (``window``: the SYNC is out).  A TPDO1 outside the window
        answers an earlier SYNC (stale); counting, one that comes while an earlier SYNC's is still
        owed is that one (stale), one owed by no SYNC is an answer given up on at a deadline (late,
        stale: `Expected.forget`) or else another node's (unsolicited); all are dropped and counted,
        the firmware never uses them."""
        fid, data = msg.arbitration_id, bytes(msg.data)
        exp = self.expected
        if fid in exp.owed:
            if len(data) != exp.tpdo1_length[fid]:
                into.append((fid, data))  # malformed: the firmware rejects and counts it
                return
            st = self.driver_stats
            owed = exp.owed[fid]
            exp.owed[fid] = max(0, owed - 1)
            if self.count_answers and owed == 0 and exp.tpdo1_node[fid] in exp.operational:
                if exp.take_late(fid):  # an answer the last deadline gave up on
                    st.stale_feedback += 1
                    return
                st.unsolicited_feedback += 1
                self._foreign.append(f"TPDO1 0x{fid:03X}")
                return
            if not window or (self.count_answers and owed != 1):
                st.stale_feedback += 1
                return
            into.append((fid, data))
            return
        if fid == self._sync_id and (len(data) == 0 or (len(data) == 1 and 1 <= data[0] <= 240)):
            self.driver_stats.foreign_syncs += 1  # another SYNC producer: the drives will answer it
            self._foreign.append(f"SYNC 0x{fid:03X}")
        exp.took(fid, data)
        into.append((fid, data))

    def _collect(self, into: list[Frame], window: bool) -> None:
        """What is there now (no waiting), bounded."""
        while (msg := self._read(0.0)) is not None:
            self._take(msg, into, window)

    def _await(self, into: list[Frame], deadline: float, wanted: Callable[[], set[int]]) -> bool:
        """Frames until nothing ``wanted`` is missing (then what else is there) or the deadline;
        whether all came.  Sliced: a stop request ends the wait within STOP_SLICE."""
        clock = time.perf_counter
        while wanted():
            remaining = deadline - clock()
            if remaining <= 0 or self.should_stop():
                break
            msg = self._read(min(remaining, STOP_SLICE))
            if msg is None:
                if self._budget <= 0:
                    break
                continue
            self._take(msg, into, window=True)
        self._collect(into, window=True)
        return not wanted()

    # ------------------------------------------------------------------ one period
    def step(self, window: float | None = None) -> bool:
        """One control period; whether its answers all came.  ``window`` (s): real time, how long
        after its SYNC went out the answers may come (else the driver's own: in-process none,
        lockstep a timeout).  Counted from the SYNC, not the boundary: a period run late, to catch
        up, still gives the drives their time to answer."""
        fw = self.firmware
        self._budget = READ_BUDGET
        self._foreign = []
        self.begin()
        before: list[Frame] = []
        if self.injector is not None and self.injector.remote is not None:
            for fid, data in self.injector.release("rx"):  # received frames held back: late ones
                self._take(data_frame(fid, data), before, window=False)
        self._collect(before, window=False)
        sent = self._send(fw.start_period(), "pre")
        deadline = None if window is None else time.perf_counter() + window
        self.answer()
        got: list[Frame] = []
        exp = self.expected
        if self.boot_wait and exp.boot_owed and not self._boot_waited:
            self._boot_waited = True  # once a run: a drive that boots later is booted when it comes
            deadline = time.perf_counter() + self.boot_wait
            complete = self._await(got, deadline, lambda: exp.awaited() | exp.boot_owed)
        elif deadline is None and self._deadline_wait is None:
            self._collect(got, window=True)
            complete = not exp.awaited()
        else:
            if deadline is None:
                deadline = time.perf_counter() + (self._deadline_wait or 0.0)
            complete = self._await(got, deadline, exp.awaited)
        self.received = before + got
        inj = self.injector
        if inj is not None and not inj.controller_listens:  # bus-off: nothing reaches the firmware
            inj.controller_rx_blocked(len(self.received))
            before, got, self.received = [], [], []
        self.delivered = before + got
        self._foreign_check()
        out = self._send(fw.finish_period(self.delivered), "post")
        self.sent_before_rig, self.sent_after_rig = sent, out
        st = self.driver_stats
        if not complete and not self.should_stop():  # (a stop request cut the wait short)
            st.feedback_timeouts += 1
            if st.feedback_lost_at is None and fw.status.mode is _RUNNING:
                st.feedback_lost_at = self.n
            if self.count_answers and self._budget > 0:
                # the deadline passed (the timeout in lockstep, the window in real time, as
                # CANopen's synchronous window): what did not come is given up on (a spent read
                # budget is not that: the answers may be in the queue behind the flood, still owed)
                self.expected.forget()
        if self.answer_timeout is not None:  # lockstep: a dead rig must not cost 2 s every period
            self._deadline_wait = (
                self.answer_timeout if complete else min(self.answer_timeout, LOCKSTEP_QUIET_WAIT)
            )
        self.account()
        for obs in self.observers:
            obs(self, self.n)
        self.n += 1
        return complete

    def _foreign_check(self) -> None:
        """Another node producing SYNC, or sending a drive's TPDO1, this period: stop, naming them."""
        if not self._foreign or self.stopped:
            return
        first = self._foreign[0]
        if first.startswith("SYNC"):
            why = "another node produces SYNC (a second SYNC producer on the bus)"
        else:
            node = self.expected.tpdo1_node[int(first.split()[1], 16)]
            why = f"a TPDO1 that answers no SYNC (another node sends with drive {node}'s COB-ID)"
        n = len(self._foreign)
        self.firmware.quick_stop(
            f"foreign frames on the bus: {first}{f' and {n - 1} more' if n > 1 else ''}: {why}"
        )

    def account(self) -> None:
        """After a period, before the observers (HilLoop: the running statistics)."""

    # ------------------------------------------------------------------ a whole run
    def run_until(self, finished: Callable[[ControllerDriver], bool], pacer: Pacer | None = None) -> None:
        """Periods until ``finished``; paced by the wall clock with a pacer (real time)."""
        cpu0 = time.process_time()
        try:
            if pacer is None:
                while not finished(self):
                    self.step()
                return
            half = 0.5 * self.period
            window = REALTIME_ANSWER_WINDOW * self.period
            while not finished(self):
                lateness = pacer.wait(self.n)
                self.lateness.add(lateness)
                self.late = lateness > half
                if self.late:
                    self.firmware.note_overrun()
                    self.on_late()
                self.step(window)
                self.late = False
        finally:
            self.driver_stats.cpu = time.process_time() - cpu0

    def on_late(self) -> None:
        """The period about to run started more than Ts/2 late (HilLoop tells the rig)."""

    def end(self) -> list[Frame]:
        """The run is over: NMT stop to all nodes, as a CANopen master ending its run (the drives
        leave operational - power stage off - and their SYNC watchdogs do not take it for a lost
        controller); what went on the wire, as the last period's last frames (none before period 0)."""
        if not self.n:
            return []
        nmt = self.messages.frame("NMT")
        out = self._send([(nmt.frame_id, nmt.encode_raw(NmtCommand.STOP, 0))], "post")
        self.sent_after_rig = self.sent_after_rig + out
        return out

    def reported_safe(self) -> bool:
        """Every drive reported this period, on the wire, that it is done stopping
        (``cia402.done_stopping``: no torque, or quick stop active at standstill)."""
        words = self.reported_statuswords()
        return len(words) == len(self.expected.tpdo1) and all(done_stopping(w) for w in words.values())

    def reported_statuswords(self) -> dict[int, int]:
        """The statuswords of this period's well-formed TPDO1s the firmware got, by COB-ID."""
        exp = self.expected
        words: dict[int, int] = {}
        for fid, data in self.delivered:
            decode = exp.tpdo1_decode.get(fid)
            if decode is not None and len(data) == exp.tpdo1_length[fid]:
                words[fid] = decode(data)[0]
        return words

    def cpu_per_period(self) -> float:
        """s of CPU time per period over the run (this process)."""
        return self.driver_stats.cpu / self.n if self.n else 0.0


def _never() -> bool:
    return False


@dataclass
class EndRule:
    """When a run ends (the module docstring): ``periods`` cyclic periods (None: never by count),
    ``stop_on_fault`` (False: a stopped run goes on, e.g. for an operator's fault reset),
    ``should_stop`` (signals, ``q``, a caller's request).  After a stop: done once ``at_rest()``
    (in-process: ``Rig.axes_at_rest``) or, without it, once every drive reports on the wire that it
    is done stopping; at the latest ``limit`` periods after the stop (None: ``grace``); without
    ``at_rest`` also once no drive has been heard for ``grace`` periods (the drives' watchdog time
    plus two: they get safe on their own - the controller does not see the tool's speed, so an axis
    a drive let coast, 0x605A = 0, may still move when this ends)."""

    periods: int | None
    grace: int
    stop_on_fault: bool = True
    should_stop: Callable[[], bool] = _never
    limit: int | None = None
    at_rest: Callable[[], bool] | None = None
    started_at: int | None = field(default=None, init=False)  # the driver's period of the cyclic start
    stopped_at: int | None = field(default=None, init=False)
    heard_at: int = field(default=0, init=False)  # the last period (after a stop) a drive's TPDO1 came

    @classmethod
    def for_rig(cls, periods: int | None, rig: Any, period: float, **kw: Any) -> EndRule:
        """The drives' watchdog time plus two periods as the grace after a stop, STOP_LIMIT (at
        least the grace) as its limit."""
        grace = max(rig.rpdo_timeout, rig.sync_timeout) + 2
        return cls(periods, grace, limit=max(grace, round(STOP_LIMIT / period)), **kw)

    def __call__(self, driver: ControllerDriver) -> bool:
        st = driver.firmware.status
        if self.started_at is None and st.mode is _RUNNING:
            self.started_at = driver.n - st.k
        if driver.stopped:
            if self.stopped_at is None:
                self.stopped_at = self.heard_at = driver.n
            if self.stop_on_fault and self._stop_done(driver):
                return True
        else:
            self.stopped_at = None
        if (
            self.periods is not None
            and self.started_at is not None
            and driver.n - self.started_at >= self.periods
        ):
            return True
        return self.should_stop()

    def _stop_done(self, driver: ControllerDriver) -> bool:
        """After a stop: the drives done stopping (the class docstring), or out of time."""
        assert self.stopped_at is not None
        since = driver.n - self.stopped_at
        if since >= (self.grace if self.limit is None else self.limit):
            return True
        if self.at_rest is not None:
            return self.at_rest()
        words = driver.reported_statuswords()
        if words:
            self.heard_at = driver.n
        if len(words) == len(driver.expected.tpdo1) and all(done_stopping(w) for w in words.values()):
            return True
        return driver.n - self.heard_at >= self.grace


__all__ = [
    "LOCKSTEP_ANSWER_TIMEOUT",
    "LOCKSTEP_QUIET_WAIT",
    "READ_BUDGET",
    "REALTIME_ANSWER_WINDOW",
    "STOP_LIMIT",
    "ControllerDriver",
    "DriverStats",
    "EndRule",
    "Expected",
    "NmtState",
]
