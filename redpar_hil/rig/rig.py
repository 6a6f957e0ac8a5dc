"""The simulated rig: the plant and the four CiA 402 drives as ONE CAN party on one bus handle.

Frames are dispatched by COB-ID, resolved once at start-up from the DBC (NMT, SYNC, RPDO1_DRIVEi);
other parties' frames are counted as ignored. Frames addressed to the rig's nodes that are
malformed (wrong DLC, remote frame, target torque outside the DBC range, unknown NMT command,
SYNC counter outside 1..240) are counted in :attr:`Rig.stats` by reason, logged in the bounded
:attr:`RigStats.rejection_log` (the last ``REJECTION_LOG_LENGTH`` with time, COB-ID, payload and
reason) and never applied.

Timeline of control period k (Ts = robot.period; the k-th SYNC is at t_k = k·Ts, k = 0, 1, ...)::

    t_k   SYNC k arrives (NMT frames are applied the moment they arrive)
          per drive i = 1..4, in node order:
            1. latch the encoder: position = floor(q1_i(t_k) / rad_per_increment)   (x(t_k))
            2. end a fault reaction (-> Fault) or a finished quick stop (-> Switch on disabled)
            3. RPDO watchdog: no RPDO1 during period k-1 -> one more missed period (trip -> Fault)
            4. apply the RPDO1 received during period k-1: controlword -> power state machine,
               target torque -> active torque (clamped; zero outside Operation enabled)
            5. send TPDO1 (statusword after 4, position of 1); TPDO2 every n-th SYNC
          rig:
            6. every n-th SYNC: RIG_POSITION (true x(t_k), y(t_k)) and RIG_INTERNAL (norm of the
               internal part of the torques that acted during period k-1, at x(t_k); t_k; flags)
            7. plant.step: integrate t_k -> t_k + Ts holding the active arm torques (‰ × N·m/‰)
    t_k..t_k+1  the controller reads the TPDO1 of k, computes u_k, sends four RPDO1 (buffered)
    t_k+1 SYNC k+1: u_k becomes active (step 4) and acts during period k+1; the positions
          latched at t_k+1 (step 1) show the effect of u_{k-1} only: one period of command delay.

Time: the rig's clock is ``max(time given to on_time(), t_k of the last SYNC)``; SYNC arrivals are
stamped with it, and the drives' SYNC watchdogs and heartbeats run on it. Call ``on_time(t)``
before delivering the frames of time t (lockstep runners may skip it: without SYNC, no time passes).
t_k counts plant periods: SYNCs received plus periods coasted. The mechanism does not stop when
the SYNCs do: once a SYNC is overdue by a whole period (the drives' SYNC watchdog rule, half a
period of jitter allowed), ``on_time`` integrates the plant over that period with the torques the
drives hold (the drives latch nothing and send nothing without SYNC) - one period per missing SYNC,
counted in :attr:`RigStats.coasted` - until the SYNCs return or the drives' watchdogs cut the torque.

:meth:`poll` handles what it drains as one batch (:meth:`process_batch`): the frames the batch
produces go out together at its end, those a controller waits for (TPDO1, SDO responses, boot-ups)
last, so a controller that has them has everything the rig sent for that SYNC - across processes
in lockstep no frame of the rig's races the controller's next ones (one wire order).

Fault-injection hooks (used by ``redpar_hil.faults`` through the HIL loop; all off by default):
``tx_filter`` sees every list of frames before it goes on the bus and returns what is sent;
``rx_filter`` decides per received frame whether the rig gets it (False: counted in
``rx_blocked``); :meth:`set_drive_offline` takes one drive off the bus (bus-off: it gets no SYNC,
NMT or RPDO1 and its frames are not sent, counted in ``tx_blocked``); :meth:`drive_fault` makes a
drive fault with an EMCY code; :meth:`transmit` sends frames as they are (held frames released).

A plant failure (the mechanism driven out of its workspace or to a singularity: WorkspaceError,
a math error or a non-finite state) does not stop the rig: every drive faults (EMCY 0x5000 device
hardware, manufacturer_info 3, persistent: fault reset does not clear it), the plant is frozen at
its last valid state, TPDO1 keeps reporting that pose, and :attr:`RigStats.plant_fault` says why.
The rig's telemetry node 0x20 is simulation-only: it is always operational (no NMT start needed).
"""

from __future__ import annotations

import functools
import math
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from types import TracebackType

import can

from firmware_model.cia402 import EmcyCode, NmtState
from firmware_model.codec import FrameError, MessageSet

from ..config import ConfigError, RobotConfig
from ..wire.bus import frame_sender
from .drive import Drive, DriveConfig, FaultDetail, Frame, missed_syncs, tx_codecs
from .plant import Plant

__all__ = ["REJECTION_LOG_LENGTH", "REST_SPEED", "RIG_FLAG_BITS", "Rejection", "Rig", "RigStats"]

REST_SPEED = 1e-3
"""m/s: below this true tool speed, with every drive done stopping, the axes are at rest (`axes_at_rest`)."""

DRIVE_NODES = ("DRIVE1", "DRIVE2", "DRIVE3", "DRIVE4")
_NOT_MINE = "not addressed to the rig"  # a handler's answer for another node's frame: counted as ignored
RIG_NODE = "RIG"

RIG_FLAG_BITS = {
    "ideal_geometry": 1 << 0,
    "plant_fault": 1 << 1,
    "drive_fault": 1 << 2,
    "torque_limited": 1 << 3,
    "realtime": 1 << 4,
    "deadline_missed": 1 << 5,
}
"""RIG_INTERNAL.rig_flags bits (DBC comment of the signal)."""

POLL_LIMIT = 256
"""Frames :meth:`Rig.poll` reads at most (a 1 Mbit/s CAN bus carries at most ~42 per 2 ms period)."""

REJECTION_LOG_LENGTH = 100
"""How many rejected frames :attr:`RigStats.rejection_log` keeps (the most recent ones)."""


@dataclass(frozen=True, slots=True)
class Rejection:
    """One rejected frame: when (rig clock, s), what (COB-ID, payload as received) and why."""

    time: float
    arbitration_id: int
    data: bytes
    reason: str

    def __str__(self) -> str:
        frame = f"0x{self.arbitration_id:03X} [{len(self.data)}] {self.data.hex()}"
        return f"t={self.time:.4f} s {frame}: {self.reason}"


@dataclass
class RigStats:
    """What the rig saw and did."""

    received: int = 0  # every frame read from the bus
    ignored: int = 0  # other parties' frames (not addressed to the rig's nodes)
    sent: int = 0
    send_errors: int = 0
    syncs: int = 0
    rejected: Counter[str] = field(default_factory=Counter)  # by reason; never applied
    rejection_log: deque[Rejection] = field(default_factory=lambda: deque(maxlen=REJECTION_LOG_LENGTH))
    rx_blocked: int = 0  # frames the rig (or an offline drive) did not get: injected bus-off / rx fault
    tx_blocked: int = 0  # frames an offline drive did not send
    coasted: int = 0  # plant periods integrated without a SYNC (SYNC producer stalled)
    plant_fault: str | None = None  # why the plant stopped
    plant_fault_time: float | None = None


class Rig:
    """Plant + four drives behind one python-can bus handle (see the module docstring)."""

    def __init__(
        self,
        robot: RobotConfig,
        bus: can.BusABC,
        message_set: MessageSet,
        *,
        drive_config: DriveConfig | None = None,
        telemetry_every: int = 20,
        start: tuple[float, float] = (0.0, 0.0),
        owns_bus: bool = False,
    ) -> None:
        """Build the plant and the drives, resolve every frame, check the DBC against the robot's
        scaling, and send the boot-up heartbeats. ``owns_bus``: ``close()`` shuts the bus down."""
        if telemetry_every < 1:
            raise ValueError(f"telemetry_every must be >= 1, got {telemetry_every}")
        self.robot = robot
        self.bus = bus
        self.message_set = message_set
        self.owns_bus = owns_bus
        self.telemetry_every = telemetry_every
        self.period = robot.period
        self.plant = Plant.from_config(robot, start)
        self.stats = RigStats()
        self.realtime = False  # set by a real-time runner (rig_flags bit 4)
        self.deadline_missed = False  # set by a real-time runner (rig_flags bit 5)
        self._closed = False
        self._batch: list[Frame] | None = None  # while process_batch runs: its frames, sent at its end
        self._plant_alive = True
        self._now = 0.0
        self._plant_periods = 0  # SYNCs received + periods coasted: t_k = this · Ts
        self._coast_from = 0.0  # rig time of the last SYNC (coasting counts missing SYNCs from it)
        self._coasted_since_sync = 0
        self.tx_filter: Callable[[list[Frame]], list[Frame]] | None = None
        self.rx_filter: Callable[[can.Message], bool] | None = None
        self._offline_tx: frozenset[int] = frozenset()  # COB-IDs of offline drives' frames
        self._offline_rx: frozenset[int] = frozenset()  # COB-IDs offline drives receive on (RPDO, SDO)
        self._limited_since_telemetry = False
        scaling = robot.drive
        _check_scaling(message_set, robot)

        missing = [n for n in (*DRIVE_NODES, RIG_NODE) if n not in message_set.node_ids]
        if missing:
            raise ValueError(f"DBC {message_set.path} has no NodeId for {', '.join(missing)}")
        self.drives: tuple[Drive, ...] = tuple(
            Drive(message_set.node_ids[n], scaling, message_set, robot.period, drive_config)
            for n in DRIVE_NODES
        )
        self._node_ids = {d.node_id: d for d in self.drives}
        # what a controller waits for in a period: TPDO1 (running), SDO responses and boot-ups (boot)
        self._awaited = frozenset(
            {message_set.frame(f"TPDO1_{n}").frame_id for n in DRIVE_NODES}
            | {message_set.frame(f"HEARTBEAT_{n}").frame_id for n in DRIVE_NODES}
            | {d.sdo_response_id for d in self.drives}
        )
        self._nm_per_permille = scaling.nm_per_permille
        self._dbc_tx_ids = tuple(
            frozenset(c.frame_id for c in tx_codecs(message_set, node)) for node in DRIVE_NODES
        )

        nmt = message_set.frame("NMT")
        sync = message_set.frame("SYNC")
        self._nmt_decode = nmt.decode_raw
        self._sync_decode = sync.decode_raw
        lo, hi = sync.signal("counter").raw_range
        self._sync_counter_range = (lo, hi)
        self._fixed_dispatch: dict[int, Callable[[bytes | bytearray], str | None]] = {
            nmt.frame_id: self._on_nmt,
            sync.frame_id: self._on_sync,
        }
        self._dispatch = dict(self._fixed_dispatch)
        self._heartbeat_nodes = {
            message_set.frame(f"HEARTBEAT_{n}").frame_id: nid
            for n, nid in message_set.node_ids.items()
            if f"HEARTBEAT_{n}" in message_set and n not in DRIVE_NODES
        }  # the heartbeats of other nodes a drive may consume (0x1016): the controller's
        self._rebuild_dispatch()

        pos = message_set.frame("RIG_POSITION")
        internal = message_set.frame("RIG_INTERNAL")
        heartbeat = message_set.frame("HEARTBEAT_RIG")
        for codec in (
            pos,
            internal,
            heartbeat,
            *(c for n in DRIVE_NODES for c in tx_codecs(message_set, n)),
        ):
            if codec.is_extended_frame:
                raise ValueError(f"frame {codec.name}: the rig sends standard (11-bit) CANopen IDs only")
        self._pos_id, self._pos_pack = pos.frame_id, pos.encode_raw
        self._pos_scale = [pos.signal(n).saturator() for n in ("x_true", "y_true")]
        self._int_id, self._int_pack = internal.frame_id, internal.encode_raw
        self._int_scale = [internal.signal(n).saturator() for n in ("internal_torque", "sim_time")]
        self._heartbeat = heartbeat
        self._next_heartbeat = 1.0
        self._ideal = _is_ideal(robot)
        # each encoder's zero offset (rad at the arm), added to the motor angle it latches
        offsets = robot.true_encoder_offsets
        self._encoder_offsets = offsets if any(offsets) else None
        self._brakes = robot.holding_brake

        boot: list[Frame] = [(heartbeat.frame_id, heartbeat.encode_raw(NmtState.BOOT_UP))]
        for d in self.drives:
            boot += d.boot(0.0)
        self._send(boot)

    # ------------------------------------------------------------------ public API
    @property
    def now(self) -> float:
        """The rig's clock (s)."""
        return self._now

    @property
    def plant_alive(self) -> bool:
        return self._plant_alive

    @property
    def periods(self) -> int:
        """Plant periods so far (SYNCs received, periods coasted, and those before the rig came on the
        bus): the next SYNC begins this period, at t = periods · Ts."""
        return self._plant_periods

    def join_at(self, periods: int) -> None:
        """The rig comes on the bus after ``periods`` SYNCs of its controller went by (started after
        it): its clock starts there; the mechanism was at rest, its drives off, meanwhile."""
        if self.stats.syncs or periods <= self._plant_periods:
            return
        self._plant_periods = periods
        self._now = max(self._now, periods * self.period)

    def process(self, msg: can.Message) -> None:
        """Handle one received frame (dispatch by COB-ID; count and drop anything malformed)."""
        if self._closed:
            return
        st = self.stats
        st.received += 1
        if self.rx_filter is not None and not self.rx_filter(msg):
            st.rx_blocked += 1
            return
        handler = self._dispatch.get(msg.arbitration_id)
        if handler is None or msg.is_extended_id or msg.is_error_frame:
            st.ignored += 1
            return
        if self._offline_rx and msg.arbitration_id in self._offline_rx:
            st.rx_blocked += 1
            return
        reason = "remote_frame" if msg.is_remote_frame else handler(msg.data)
        if reason is _NOT_MINE:
            st.ignored += 1
        elif reason is not None:
            st.rejected[reason] += 1
            st.rejection_log.append(Rejection(self._now, msg.arbitration_id, bytes(msg.data), reason))

    def poll(self, timeout: float = 0.0, limit: int = POLL_LIMIT) -> int:
        """Wait up to ``timeout`` s for a frame, then read what is there, at most ``limit`` frames (a
        babbling node on the bus must not keep the rig from its period), and handle them as one
        batch (:meth:`process_batch`); the number of frames handled."""
        if self._closed:
            return 0
        recv = self.bus.recv
        msg = recv(timeout)
        batch = []
        while msg is not None:
            batch.append(msg)
            if len(batch) >= limit:
                break
            msg = recv(0.0)
        if batch:
            self.process_batch(batch)
        return len(batch)

    def process_batch(self, msgs: list[can.Message]) -> None:
        """Handle frames received together (a SYNC and what came since the last one), then send what
        they produced at once, in order but for the frames a controller waits for - TPDO1, SDO
        responses, boot-ups - which go last: once a controller has those it has everything this batch
        sent, so across processes no frame of the rig's races the controller's next ones on the wire
        (lockstep's one wire order, the same as in one process)."""
        self._batch = []
        try:
            for msg in msgs:
                self.process(msg)
        finally:
            out, self._batch = self._batch, None
            awaited = self._awaited
            if any(f[0] in awaited for f in out):
                out = [f for f in out if f[0] not in awaited] + [f for f in out if f[0] in awaited]
            self._transmit(out)

    def on_time(self, t: float) -> None:
        """The simulated time is now ``t`` (s): the plant coasts over missing SYNC periods, then
        SYNC watchdogs, fault reactions, heartbeats."""
        if self._closed or t <= self._now:
            return
        self._now = t
        if self.stats.syncs and t - self._coast_from > self.period:  # else none is missing yet
            missing = missed_syncs(t, self._coast_from, self.period)
            while self._coasted_since_sync < missing:
                self._coasted_since_sync += 1
                self._plant_periods += 1
                self.stats.coasted += 1
                self._step_plant(self.arm_torques(), (self._plant_periods - 1) * self.period)
        out: list[Frame] = []
        for d in self.drives:
            d.on_time(t, out)
        self._rig_heartbeat(t, out)
        if out:
            self._send(out)

    def transmit(self, frames: list[Frame]) -> None:
        """Put frames on the bus exactly as given (no tx filter, no offline check): the fault
        injector releases held (delayed) frames through this."""
        self._transmit(frames)

    def set_drive_offline(self, index: int, offline: bool) -> None:
        """Bus-off of drive ``index`` (0..3): it gets no SYNC, NMT or RPDO1 and sends nothing
        (heartbeats, EMCYs and TPDOs are dropped and counted in ``tx_blocked``)."""
        drive = self.drives[index]
        drive.hooks.offline = offline
        off = [i for i, d in enumerate(self.drives) if d.hooks.offline]
        self._offline_tx = frozenset(fid for i in off for fid in self._drive_tx_ids(i))
        self._rebuild_dispatch()

    def _drive_tx_ids(self, i: int) -> frozenset[int]:
        """The COB-IDs drive ``i`` sends on: the DBC's (TPDOs, EMCY, heartbeat), its SDO responses and
        whatever its TPDO mapping uses now."""
        d = self.drives[i]
        tpdos = (lay.cob_id for lay in d.tpdos.layouts if lay.valid)
        return self._dbc_tx_ids[i] | {d.sdo_response_id, *tpdos}

    def drive_fault(self, index: int, code: int, data: int = 0) -> None:
        """Drive ``index`` (0..3) faults now with EMCY ``code`` (manufacturer_info: injected)."""
        self._send(self.drives[index].fault(code, FaultDetail.INJECTED, data))

    def close(self) -> None:
        """Stop handling frames; shut the bus down if the rig owns it. Idempotent."""
        if self._closed:
            return
        self._closed = True
        if self.owns_bus:
            self.bus.shutdown()

    def __enter__(self) -> Rig:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def arm_torques(self) -> list[float]:
        """The drives' active torques at the arm (N·m): what the plant gets this period."""
        k = self._nm_per_permille
        return [d.state.active_torque * k for d in self.drives]

    def axes_at_rest(self, speed: float = REST_SPEED) -> bool:
        """After a stop: no drive brakes or drives any more (each disabled, faulted, or at standstill
        in quick stop active, 0x605A) and the true tool point moves slower than `speed` (m/s)."""
        s = self.plant.state
        done = all(not d.powered or d.at_standstill for d in self.drives)
        return done and math.hypot(s.vx, s.vy) <= speed

    def flags(self) -> int:
        """RIG_INTERNAL.rig_flags now."""
        b = RIG_FLAG_BITS
        f = b["ideal_geometry"] if self._ideal else 0
        if not self._plant_alive:
            f |= b["plant_fault"]
        if any(d.in_fault for d in self.drives):
            f |= b["drive_fault"]
        if self._limited_since_telemetry or any(d.state.limited for d in self.drives):
            f |= b["torque_limited"]
        if self.realtime:
            f |= b["realtime"]
        if self.deadline_missed:
            f |= b["deadline_missed"]
        return f

    # ------------------------------------------------------------------ handlers
    def _rebuild_dispatch(self) -> None:
        """COB-ID -> handler from what the drives receive now (their RPDO COB-IDs and SDO channel
        change with SDO writes and NMT resets), the heartbeats they consume, NMT and SYNC."""
        table = dict(self._fixed_dispatch)
        offline: set[int] = set()
        for d in self.drives:
            for cob_id, (kind, i) in d.rx_ids().items():
                if cob_id in table:
                    continue  # a COB-ID used twice: the first node in node order gets it
                if kind == "sdo":
                    table[cob_id] = functools.partial(self._on_sdo, d)
                else:
                    table[cob_id] = functools.partial(self._on_rpdo, d, i)
                if d.hooks.offline:
                    offline.add(cob_id)
        for cob_id, node in self._heartbeat_nodes.items():
            if any(node in d.consumers for d in self.drives):
                table.setdefault(cob_id, functools.partial(self._on_heartbeat, node))
        self._dispatch = table
        self._offline_rx = frozenset(offline)

    def _on_sdo(self, drive: Drive, data: bytes | bytearray) -> str | None:
        if len(data) != 8:
            return "dlc"  # CiA 301: SDO frames are 8 bytes; a server does not answer others
        out: list[Frame] = []
        drive.sdo_frame(data, out)
        if out:
            self._send(out)
        if drive.rx_changed:
            self._rebuild_dispatch()
        return None

    def _on_rpdo(self, drive: Drive, i: int, data: bytes | bytearray) -> str | None:
        out: list[Frame] = []
        reason = drive.rpdo_frame(i, data, out)
        if out:
            self._send(out)
        return reason

    def _on_heartbeat(self, node: int, data: bytes | bytearray) -> str | None:
        if len(data) != 1:
            return "dlc"
        for d in self.drives:
            if not d.hooks.offline:
                d.heartbeat_received(node)
        return None

    def _on_nmt(self, data: bytes | bytearray) -> str | None:
        try:
            command, node_id = self._nmt_decode(data)
        except FrameError:
            return "dlc"
        if node_id == 0:
            targets: tuple[Drive, ...] = self.drives
        else:
            drive = self._node_ids.get(node_id)
            if drive is None:
                return _NOT_MINE  # another node's NMT (the rig node 0x20 is always operational)
            targets = (drive,)
        out: list[Frame] = []
        for d in targets:
            reason = d.nmt(command, out)
            if reason is not None:
                return reason
        if out:
            self._send(out)
        if any(d.rx_changed for d in self.drives):
            self._rebuild_dispatch()
        return None

    def _on_sync(self, data: bytes | bytearray) -> str | None:
        n = len(data)
        if n:  # CiA 301 also allows a SYNC without counter (DLC 0)
            try:
                (counter,) = self._sync_decode(data)
            except FrameError:
                return "dlc"
            lo, hi = self._sync_counter_range
            if not lo <= counter <= hi:
                return "sync_counter"
        plant = self.plant
        t_sync = self._plant_periods * self.period
        self._plant_periods += 1
        self.stats.syncs += 1
        now = self._now
        if t_sync > now:
            now = self._now = t_sync
        self._coast_from = now
        self._coasted_since_sync = 0
        drives = self.drives
        angles = plant.drive_angles()
        if self._encoder_offsets is not None:
            angles = [a + e for a, e in zip(angles, self._encoder_offsets, strict=True)]
        out: list[Frame] = []
        # the arm rates only when a drive sends TPDO2 now (Drive.on_sync reads its rate only then);
        # loops, not any() of a generator: this and the torque-limit flag below run every period
        rates = _NO_RATES
        for d in drives:
            if d.needs_velocity:
                rates = plant.drive_rates()
                break
        offline = bool(self._offline_rx)  # a drive in bus-off latches nothing and answers nothing
        for d, a, r in zip(drives, angles, rates, strict=True):
            if not (offline and d.hooks.offline):
                d.on_sync(a, r, now, out)
        torques = self.arm_torques()
        if self._brakes:
            self._set_brakes(rates)
        for d in drives:
            if d.state.limited:
                self._limited_since_telemetry = True
                break
        if (self.stats.syncs - 1) % self.telemetry_every == 0:
            self._telemetry(t_sync, out)
        if now >= self._next_heartbeat:
            self._rig_heartbeat(now, out)
        self._send(out)
        self._step_plant(torques, t_sync)
        return None

    def _set_brakes(self, rates: tuple[float | None, ...] | list[float]) -> None:
        """The holding brakes after this SYNC: open while a drive's power stage is on (operation
        enabled, quick stop active), closed once it is off and its axis at rest (|rate| within the
        drive's standstill window 0x606F); the plant holds the axes (Plant.brakes)."""
        plant = self.plant
        held = list(plant.brakes)
        if None in rates:
            rates = plant.drive_rates()
        for i, (d, r) in enumerate(zip(self.drives, rates, strict=True)):
            if d.powered:
                held[i] = False
            elif not held[i] and r is not None and abs(r) <= d.standstill_rate:
                held[i] = True
        plant.brakes = tuple(held)

    def _step_plant(self, torques: list[float], t: float) -> None:
        """One plant period from ``t`` holding ``torques``; a failure faults every drive."""
        if not self._plant_alive:
            return
        try:
            self.plant.step(torques)  # a failed step leaves the plant at its last valid state
        except (ValueError, ArithmeticError) as exc:  # WorkspaceError is a ValueError
            self._plant_failed(exc, t)

    # ------------------------------------------------------------------ internals
    def _telemetry(self, t_sync: float, out: list[Frame]) -> None:
        plant = self.plant
        s = plant.state
        sx, sy = self._pos_scale
        out.append((self._pos_id, self._pos_pack(sx.raw(s.x), sy.raw(s.y))))
        si, st = self._int_scale
        norm = plant.internal_torque_norm()  # torques of period k-1 at x(t_k)
        out.append((self._int_id, self._int_pack(si.raw(norm), st.raw(t_sync), self.flags())))
        self._limited_since_telemetry = False

    def _rig_heartbeat(self, now: float, out: list[Frame]) -> None:
        if now >= self._next_heartbeat:
            out.append((self._heartbeat.frame_id, self._heartbeat.encode_raw(NmtState.OPERATIONAL)))
            nxt = self._next_heartbeat + 1.0
            self._next_heartbeat = nxt if nxt > now else now + 1.0

    def _plant_failed(self, exc: BaseException, t: float) -> None:
        self._plant_alive = False
        self.stats.plant_fault = f"{type(exc).__name__}: {exc}"
        self.stats.plant_fault_time = t
        out: list[Frame] = []
        for d in self.drives:
            out += d.fault(EmcyCode.DEVICE_HARDWARE, FaultDetail.PLANT, self.stats.syncs, persistent=True)
        self._send(out)

    def _send(self, frames: list[Frame]) -> None:
        st = self.stats
        if self._offline_tx:
            kept = [f for f in frames if f[0] not in self._offline_tx]
            st.tx_blocked += len(frames) - len(kept)
            frames = kept
        if self.tx_filter is not None:
            frames = self.tx_filter(frames)  # the injector counts what it drops or holds back
        if self._batch is not None:
            self._batch += frames
            return
        self._transmit(frames)

    def _transmit(self, frames: list[Frame]) -> None:
        send, st = frame_sender(self.bus), self.stats
        for frame_id, data in frames:
            try:
                send(frame_id, data)
            except can.CanError:
                st.send_errors += 1
            else:
                st.sent += 1


_NO_RATES = (None, None, None, None)


def _check_scaling(message_set: MessageSet, robot: RobotConfig) -> None:
    """The DBC's raw scalings must be the robot's drive units (encoder increments, ‰ of rated), and
    its target-torque range must carry the torque limit: otherwise a ConfigError naming the key."""
    d = robot.drive
    where = robot.source or "the robot config"
    checks = (
        (
            "TPDO1_DRIVE1",
            "position_actual",
            2.0 * math.pi / d.encoder_increments,
            "encoder_increments",
            "rad/increment (motor)",
            f"{d.encoder_increments} increments per turn",
        ),
        (
            "RPDO1_DRIVE1",
            "target_torque",
            d.rated_torque * 1e-3,
            "rated_torque",
            "N·m per ‰ (motor)",
            f"{d.rated_torque} N·m",
        ),
        (
            "TPDO2_DRIVE1",
            "torque_actual",
            d.rated_torque * 1e-3,
            "rated_torque",
            "N·m per ‰ (motor)",
            f"{d.rated_torque} N·m",
        ),
    )
    for frame, signal, expected, key, what, value in checks:
        scale = message_set.frame(frame).signal(signal).scale
        if not math.isclose(scale, expected, rel_tol=1e-9):
            raise ConfigError(
                f"{where}: drive.{key} = {value} does not match the DBC {message_set.path}: "
                f"{frame}.{signal} is {scale:.10g} {what}, the key gives {expected:.10g}; "
                "the wire format fixes it (change both, or set REDPAR_HIL_DBC to a DBC that matches)"
            )
    spec = message_set.frame("RPDO1_DRIVE1").signal("target_torque")
    if spec.maximum is not None and d.torque_limit > spec.maximum * (1 + 1e-9):
        raise ConfigError(
            f"{where}: drive.torque_limit = {d.torque_limit} N·m is beyond the DBC's target torque range "
            f"(RPDO1 target_torque up to {spec.maximum:g} N·m in {message_set.path}); the drives would "
            "refuse every larger command"
        )


def _is_ideal(robot: RobotConfig) -> bool:
    d = robot.inaccuracy.deviations()
    return not any(
        v
        for v in (
            *(c for p in d.base_point_deviation for c in p),
            *d.proximal_length_deviation,
            *d.distal_length_deviation,
        )
    )
