"""A simulated CiA 402 servo drive node (cyclic synchronous torque): pure logic, no bus.

The rig feeds a :class:`Drive` decoded frames and the encoder angle at each SYNC; the drive answers
with the frames it wants to send, as ``(arbitration_id, payload)`` pairs appended to a list the caller
passes in (no python-can here, so tests drive it cycle by cycle). All state lives in
:class:`DriveState` so a test can build, snapshot and inspect it.

Behaviour (choices where CiA 301 / CiA 402 leave options open):

- **NMT** (CiA 301): :meth:`Drive.boot` sends the boot-up heartbeat and enters pre-operational.
  PDOs (RPDO1 in, TPDO1/TPDO2 out) are exchanged only in operational; EMCY in pre-operational and
  operational; heartbeats (every ``heartbeat_time``, default 1 s) in every state after boot-up.
  Leaving operational (stop, pre-operational, reset communication) while the power stage is on
  (operation enabled, quick stop active) disables voltage at once: torque off, switch on disabled
  (object 0x6007 abort connection option "disable voltage"). Reset node resets the drive to
  not ready to switch on → switch on disabled and re-boots; diagnostic counters survive it.
- **Synchronous RPDO1**: controlword and target torque received during period k are buffered and
  take effect together at the SYNC that starts period k+1 (the last one received wins; overwrites
  are counted). The statusword in the TPDO1 sent at that SYNC already reflects the controlword.
  A frame with a wrong DLC or a target torque outside the DBC range is rejected as a whole, counted
  and never applied, and does not feed the RPDO watchdog. Without a new RPDO1 the previous target
  is held until the watchdog trips.
- **Torque**: applied only in operation enabled while NMT operational, else zero; clamped to the
  drive's max torque (``max_torque_permille``, default the motor limit), clamps counted and shown in
  statusword bit 11 (internal limit active).
- **Quick stop** (from operation enabled): the torque is cut at once by default (ramped linearly to
  zero over ``quick_stop_ramp_periods`` periods if > 0); at the first SYNC after the torque has
  reached zero the drive enters switch on disabled (option code 2).
- **Fault**: any fault (watchdog, :meth:`Drive.fault`) cuts the torque at once and enters fault
  reaction active; the reaction is complete at the next SYNC (or one period later in
  :meth:`Drive.on_time`) → fault. A rising edge of controlword bit 7 in fault → switch on disabled
  and an EMCY "error reset" (code 0x0000). Persistent faults (the rig's plant failure) survive it.
- **Watchdogs** (active in operational only): RPDO1 — armed by the first accepted RPDO1; trips at
  the SYNC that closes the ``rpdo_timeout_periods``-th consecutive period without one: EMCY 0x8250
  (RPDO timeout), manufacturer_info 1, manufacturer_data = missed periods. SYNC — armed by the first
  SYNC; a SYNC due at ``last + i·Ts`` counts as missing once the time given to :meth:`Drive.on_time`
  is ``>= last + (i + ½)·Ts`` (half a period of jitter tolerance); trips when
  ``sync_timeout_periods`` are missing: EMCY 0x8100 (communication; 0x8130 is reserved for
  heartbeat/life guarding), manufacturer_info 2. Both disarm on trip and re-arm by traffic.
- **Statusword** (0x6041): the standard state patterns (mask 0x4F/0x6F) with bit 4 (voltage
  enabled, the DC link is always up in the simulation) set in every state after boot, bit 5 (quick
  stop, 1 = not active) set in ready to switch on / switched on / operation enabled, bit 9 remote
  always, bit 7 warning while RPDO periods are missing below the trip count, bit 10 target reached
  (torque equals the commanded target in operation enabled; torque at zero in quick stop active),
  bit 11 internal limit active (clamped this period), bit 12 "drive follows the command value"
  (CiA 402 cyclic modes: 1 while the target torque is applied).
- **Fault-injection hooks** (:class:`DriveHooks`, ``Drive.hooks``; see ``redpar_hil.faults``): what a
  broken encoder, a derated power stage or a lasting fault cause does inside a real drive. An
  encoder offset is added to every latched position (a glitch is an offset for one period); a
  stuck encoder repeats the last latched position; a torque limit lowers the clamp (counted and
  flagged in bit 11 like any clamp); a fault condition makes a fault reset fail while it lasts
  (like a persistent fault, but it can go away). ``offline`` is honoured by the rig (the drive
  neither receives nor sends: bus-off). With the hooks at their defaults nothing changes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum

from firmware_model.cia402 import (
    SW_INTERNAL_LIMIT,
    SW_REMOTE,
    SW_TARGET_REACHED,
    SW_WARNING,
    EmcyCode,
    NmtCommand,
    NmtState,
    PowerState,
)
from firmware_model.codec import FrameCodec, FrameError, MessageSet
from firmware_model.units import DriveScaling

__all__ = [
    "SW_FOLLOWS_TARGET",
    "SW_INTERNAL_LIMIT",
    "Drive",
    "DriveConfig",
    "DriveCounters",
    "DriveHooks",
    "DriveState",
    "FaultDetail",
    "Frame",
    "error_register",
]

Frame = tuple[int, bytes]
"""A frame to send: (arbitration ID, payload)."""

SW_FOLLOWS_TARGET = 1 << 12
"""Statusword bit 12 in the cyclic synchronous modes: the drive follows the command value."""

# controlword bits (0x6040)
_CW_SWITCH_ON = 0x01
_CW_ENABLE_VOLTAGE = 0x02
_CW_QUICK_STOP = 0x04  # active low
_CW_ENABLE_OPERATION = 0x08
_CW_FAULT_RESET = 0x80

_P = PowerState
# statusword of each power state before the dynamic bits (see the module docstring)
_STATE_WORD: dict[PowerState, int] = {
    _P.NOT_READY_TO_SWITCH_ON: 0x0000,
    _P.SWITCH_ON_DISABLED: 0x0050 | SW_REMOTE,
    _P.READY_TO_SWITCH_ON: 0x0031 | SW_REMOTE,
    _P.SWITCHED_ON: 0x0033 | SW_REMOTE,
    _P.OPERATION_ENABLED: 0x0037 | SW_REMOTE,
    _P.QUICK_STOP_ACTIVE: 0x0017 | SW_REMOTE,
    _P.FAULT_REACTION_ACTIVE: 0x001F | SW_REMOTE,
    _P.FAULT: 0x0018 | SW_REMOTE,
}
_POWER_ON = (_P.OPERATION_ENABLED, _P.QUICK_STOP_ACTIVE)
_FAULTED = (_P.FAULT_REACTION_ACTIVE, _P.FAULT)
_EMCY_STATES = (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL)


TX_FRAMES = ("TPDO1", "TPDO2", "EMCY", "HEARTBEAT")
"""The frames a drive sends, by DBC name prefix (the name is prefix_NODE, e.g. TPDO1_DRIVE2)."""


def tx_codecs(messages: MessageSet, node: str) -> tuple[FrameCodec, ...]:
    """The codecs of the frames the drive `node` (e.g. "DRIVE2") sends, in TX_FRAMES order."""
    return tuple(messages.frame(f"{kind}_{node}") for kind in TX_FRAMES)


def missed_syncs(now: float, last_sync: float, period: float) -> int:
    """SYNC periods that have passed without a SYNC since one at ``last_sync`` (s): a SYNC counts
    as missing half a period after it was due (the 1e-9 keeps exact multiples on the right side)."""
    return math.floor((now - last_sync) / period - 0.5 + 1e-9)


class FaultDetail(IntEnum):
    """EMCY manufacturer_info byte: which simulated fault it is (0 = none)."""

    NONE = 0
    RPDO_TIMEOUT = 1
    SYNC_LOSS = 2
    PLANT = 3
    INJECTED = 4


def error_register(code: int) -> int:
    """CiA 301 error register (0x1001) for an emergency error code: bit 0 generic plus its class."""
    if code == 0:
        return 0
    reg = 0x01
    group = code >> 12
    if group == 0x2:
        reg |= 0x02  # current
    elif group == 0x3:
        reg |= 0x04  # voltage
    elif group == 0x4:
        reg |= 0x08  # temperature
    elif group == 0x8:
        reg |= 0x10  # communication
    elif group == 0xF:
        reg |= 0x80  # manufacturer specific
    return reg


@dataclass(frozen=True)
class DriveConfig:
    """Drive parameters (what a real drive keeps in its object dictionary)."""

    tpdo2_every: int = 20  # TPDO2 on every n-th SYNC in operational (the first one included)
    rpdo_timeout_periods: int = 5  # consecutive SYNC periods without RPDO1 that trip; 0 = off
    sync_timeout_periods: int = 5  # missing SYNC periods that trip; 0 = off
    heartbeat_time: float = 1.0  # s, heartbeat producer time (0x1017); 0 = off
    max_torque_permille: int | None = None  # 0x6072; None = the motor limit (DriveScaling)
    quick_stop_ramp_periods: int = 0  # 0 = cut the torque at once

    def __post_init__(self) -> None:
        for name in ("tpdo2_every",):
            if getattr(self, name) < 1:
                raise ValueError(f"DriveConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("rpdo_timeout_periods", "sync_timeout_periods", "quick_stop_ramp_periods"):
            if getattr(self, name) < 0:
                raise ValueError(f"DriveConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.heartbeat_time < 0:
            raise ValueError(f"DriveConfig.heartbeat_time must be >= 0 s, got {self.heartbeat_time}")
        if self.max_torque_permille is not None and self.max_torque_permille < 0:
            raise ValueError(f"DriveConfig.max_torque_permille must be >= 0, got {self.max_torque_permille}")


@dataclass(slots=True)
class DriveCounters:
    """Diagnostics of one drive (simulation bookkeeping: survive NMT resets)."""

    syncs: int = 0
    rpdo_accepted: int = 0
    rpdo_overwritten: int = 0  # a second RPDO1 in the same period replaced the first
    rpdo_ignored: int = 0  # received outside NMT operational
    rejected_dlc: int = 0
    rejected_range: int = 0
    torque_clamped: int = 0  # periods in which the target torque was clamped
    rpdo_timeouts: int = 0
    sync_timeouts: int = 0
    faults: int = 0
    emcy_sent: int = 0
    heartbeats_sent: int = 0


@dataclass(slots=True)
class DriveHooks:
    """Fault-injection hooks: drive-internal faults a test or ``redpar_hil.faults`` switches on and off.

    Kept apart from :class:`DriveState` (what the drive itself remembers) so that a snapshot of the
    state says what the drive did, and the hooks say what was done to it."""

    encoder_offset: int = 0  # increments added to every latched position (glitch / jump)
    encoder_stuck: bool = False  # the latched position stops changing (repeats the last one)
    torque_limit: int | None = None  # ‰ at the motor: a lower clamp than max_torque while set
    fault_condition: bool = False  # the cause of a fault persists: fault reset does not clear it
    offline: bool = False  # bus-off: the rig delivers nothing to this drive and sends nothing from it

    @property
    def active(self) -> bool:
        """Whether any hook changes the drive's behaviour (for inspection: the cycle reads each hook)."""
        return bool(
            self.encoder_offset
            or self.encoder_stuck
            or self.torque_limit is not None
            or self.fault_condition
            or self.offline
        )

    def clear(self) -> None:
        """Every hook back to its default (no injected fault)."""
        self.encoder_offset = 0
        self.encoder_stuck = False
        self.torque_limit = None
        self.fault_condition = False
        self.offline = False


@dataclass(slots=True)
class DriveState:
    """Everything a drive remembers between calls."""

    power: PowerState = PowerState.NOT_READY_TO_SWITCH_ON
    nmt: NmtState = NmtState.BOOT_UP  # BOOT_UP = not booted yet (initialising)
    now: float = 0.0  # latest time seen (s)
    controlword: int = 0  # last applied
    pending_controlword: int = 0  # from the RPDO1 received this period
    pending_torque: int = 0  # ‰, accepted but not yet active
    rpdo_fresh: bool = False  # an RPDO1 arrived since the last SYNC
    active_torque: int = 0  # ‰ at the motor, acting during the current period
    limited: bool = False  # active torque was clamped this period
    position: int = 0  # increments, latched at the last SYNC
    velocity: int = 0  # increments/s, latched at the last SYNC that sent TPDO2
    pdo_syncs: int = 0  # SYNCs since entering operational (TPDO2 divider)
    rpdo_armed: bool = False
    rpdo_missed: int = 0
    sync_armed: bool = False
    last_sync: float = 0.0
    next_heartbeat: float = math.inf
    quick_stop_from: int = 0  # torque when quick stop started (ramp)
    quick_stop_step: int = 0
    fault_code: int = 0
    fault_info: int = 0
    fault_data: int = 0
    fault_time: float = 0.0
    fault_persistent: bool = False
    counters: DriveCounters = field(default_factory=DriveCounters)


class Drive:
    """One CiA 402 drive node: NMT, power state machine, synchronous PDOs, watchdogs, EMCY."""

    def __init__(
        self,
        node_id: int,
        scaling: DriveScaling,
        message_set: MessageSet,
        period: float,
        config: DriveConfig | None = None,
        state: DriveState | None = None,
    ) -> None:
        """Resolve this node's frames (``*_DRIVEi`` of the DBC node whose NodeId is ``node_id``)."""
        names = {nid: name for name, nid in message_set.node_ids.items()}
        if node_id not in names:
            valid = ", ".join(f"{n} ({nid})" for nid, n in sorted(names.items()))
            raise ValueError(f"no DBC node has NodeId {node_id}; valid: {valid}")
        if period <= 0:
            raise ValueError(f"period must be > 0 s, got {period}")
        node = names[node_id]
        self.node_id = node_id
        self.name = node
        self.scaling = scaling
        self.period = period
        self.config = config or DriveConfig()
        self.state = state if state is not None else DriveState()
        self.hooks = DriveHooks()
        self._tpdo1 = message_set.frame(f"TPDO1_{node}")
        self._tpdo2 = message_set.frame(f"TPDO2_{node}")
        self._rpdo1 = message_set.frame(f"RPDO1_{node}")
        self._emcy = message_set.frame(f"EMCY_{node}")
        self._heartbeat = message_set.frame(f"HEARTBEAT_{node}")
        self.rpdo1_id = self._rpdo1.frame_id
        self.torque_range = self._rpdo1.signal("target_torque").raw_range
        lim = (
            scaling.limit_permille
            if self.config.max_torque_permille is None
            else self.config.max_torque_permille
        )
        self.max_torque = lim
        self._rad_per_inc = scaling.rad_per_increment
        self._tpdo2_every = self.config.tpdo2_every
        self._rpdo_timeout = self.config.rpdo_timeout_periods
        self._tpdo1_id, self._tpdo1_pack = self._tpdo1.frame_id, self._tpdo1.encode_raw
        self._tpdo2_id, self._tpdo2_pack = self._tpdo2.frame_id, self._tpdo2.encode_raw
        self._rpdo1_decode = self._rpdo1.decode_raw
        v_lo, v_hi = self._tpdo2.signal("velocity_actual").raw_range
        self._velocity_range = (v_lo, v_hi)

    def __repr__(self) -> str:
        s = self.state
        return f"Drive({self.name}, {s.nmt.name}, {s.power.name}, torque {s.active_torque} ‰)"

    # ------------------------------------------------------------------ what others read
    @property
    def statusword(self) -> int:
        """The statusword as TPDO1 reports it now."""
        s = self.state
        word = _STATE_WORD[s.power]
        p = s.power
        if p is _P.OPERATION_ENABLED:
            if s.nmt is NmtState.OPERATIONAL:
                word |= SW_FOLLOWS_TARGET
                if not s.limited and s.active_torque == s.pending_torque:
                    word |= SW_TARGET_REACHED
            if s.limited:
                word |= SW_INTERNAL_LIMIT
        elif p is _P.QUICK_STOP_ACTIVE and s.active_torque == 0:
            word |= SW_TARGET_REACHED
        if s.rpdo_missed and p not in _FAULTED:
            word |= SW_WARNING
        return word

    @property
    def arm_torque(self) -> float:
        """Active torque at the arm (N·m): what the plant gets for this period."""
        return self.state.active_torque * self.scaling.nm_per_permille

    @property
    def needs_velocity(self) -> bool:
        """Whether the next SYNC sends TPDO2 (so the caller must pass the arm rate)."""
        s = self.state
        return s.pdo_syncs % self._tpdo2_every == 0 and s.nmt is NmtState.OPERATIONAL

    @property
    def in_fault(self) -> bool:
        return self.state.power in _FAULTED

    # ------------------------------------------------------------------ NMT
    def boot(self, now: float = 0.0) -> list[Frame]:
        """Power-on: initialisation → (not ready → switch on disabled) → pre-operational; boot-up."""
        s = self.state
        s.now = now
        out: list[Frame] = []
        self._reset_application()
        self._reset_communication(out)
        return out

    def nmt(self, command: int, out: list[Frame]) -> str | None:
        """Apply an NMT command addressed to this node; the reject reason or None."""
        s = self.state
        if s.nmt is NmtState.BOOT_UP:
            return "not_booted"
        if command == NmtCommand.START:
            if s.nmt is not NmtState.OPERATIONAL:
                s.nmt = NmtState.OPERATIONAL
                s.pdo_syncs = 0
                s.rpdo_fresh = s.rpdo_armed = s.sync_armed = False
                s.rpdo_missed = 0
        elif command == NmtCommand.STOP:
            self._leave_operational()
            s.nmt = NmtState.STOPPED
        elif command == NmtCommand.ENTER_PRE_OPERATIONAL:
            self._leave_operational()
            s.nmt = NmtState.PRE_OPERATIONAL
        elif command == NmtCommand.RESET_NODE:
            self._leave_operational()
            self._reset_application()
            self._reset_communication(out)
        elif command == NmtCommand.RESET_COMMUNICATION:
            self._leave_operational()
            self._reset_communication(out)
        else:
            return "nmt_command"
        return None

    def _leave_operational(self) -> None:
        s = self.state
        if s.nmt is NmtState.OPERATIONAL and s.power in _POWER_ON:
            s.power = _P.SWITCH_ON_DISABLED  # abort connection: disable voltage
        s.active_torque = 0
        s.limited = False
        s.rpdo_fresh = s.rpdo_armed = s.sync_armed = False
        s.rpdo_missed = 0

    def _reset_application(self) -> None:
        s = self.state
        s.power = _P.NOT_READY_TO_SWITCH_ON
        s.controlword = s.pending_controlword = s.pending_torque = s.active_torque = 0
        s.limited = False
        # transition 1 (automatic after the self-test): a persistent fault is still there, though
        s.power = _P.FAULT if s.fault_persistent or self.hooks.fault_condition else _P.SWITCH_ON_DISABLED

    def _reset_communication(self, out: list[Frame]) -> None:
        s = self.state
        s.nmt = NmtState.PRE_OPERATIONAL
        s.rpdo_fresh = s.rpdo_armed = s.sync_armed = False
        s.rpdo_missed = 0
        s.pdo_syncs = 0
        out.append((self._heartbeat.frame_id, self._heartbeat.encode_raw(NmtState.BOOT_UP)))
        s.counters.heartbeats_sent += 1
        hb = self.config.heartbeat_time
        s.next_heartbeat = s.now + hb if hb > 0 else math.inf

    # ------------------------------------------------------------------ RPDO1
    def rpdo1_frame(self, data: bytes | bytearray) -> str | None:
        """An RPDO1 payload as received; the reject reason or None (accepted, pending)."""
        try:
            controlword, torque = self._rpdo1_decode(data)
        except FrameError:
            self.state.counters.rejected_dlc += 1
            return "dlc"
        return self.rpdo1(controlword, torque)

    def rpdo1(self, controlword: int, target_torque: int) -> str | None:
        """Buffer controlword and target torque (‰) for the next SYNC; the reject reason or None."""
        s = self.state
        c = s.counters
        if s.nmt is not NmtState.OPERATIONAL:
            c.rpdo_ignored += 1
            return "not_operational"
        lo, hi = self.torque_range
        if not lo <= target_torque <= hi:
            c.rejected_range += 1
            return "torque_range"
        if s.rpdo_fresh:
            c.rpdo_overwritten += 1
        s.pending_controlword = controlword
        s.pending_torque = target_torque
        s.rpdo_fresh = s.rpdo_armed = True
        c.rpdo_accepted += 1
        return None

    # ------------------------------------------------------------------ SYNC
    def on_sync(self, angle: float, rate: float | None, now: float, out: list[Frame]) -> None:
        """SYNC at time ``now``: latch the encoder (arm ``angle`` rad, ``rate`` rad/s or None when
        :attr:`needs_velocity` is false), apply the RPDO1 of the closed period, send TPDO1/TPDO2."""
        s = self.state
        s.now = now
        s.counters.syncs += 1
        h = self.hooks
        if not h.encoder_stuck:
            s.position = math.floor(angle / self._rad_per_inc) + h.encoder_offset
        p = s.power
        if p is _P.FAULT_REACTION_ACTIVE:
            p = s.power = _P.FAULT  # transition 14: the reaction (torque off) is complete
        elif p is _P.QUICK_STOP_ACTIVE and s.active_torque == 0:
            p = s.power = _P.SWITCH_ON_DISABLED  # transition 12
        if s.nmt is NmtState.OPERATIONAL:
            s.sync_armed = True
            s.last_sync = now
            if s.rpdo_fresh:
                s.rpdo_fresh = False
                s.rpdo_missed = 0
                cw = s.pending_controlword
                if p is _P.OPERATION_ENABLED and cw & 0x8F == 0x0F:
                    s.controlword = cw  # the cyclic case: enable operation held, no transition
                else:
                    self._command(cw, out)
                    p = s.power
            elif s.rpdo_armed:
                s.rpdo_missed += 1
                limit = self._rpdo_timeout
                if limit and s.rpdo_missed >= limit:
                    s.counters.rpdo_timeouts += 1
                    self._fault(EmcyCode.RPDO_TIMEOUT, FaultDetail.RPDO_TIMEOUT, s.rpdo_missed, False, out)
                    p = s.power
            if p is _P.OPERATION_ENABLED:
                tq = s.pending_torque
                lim = self.max_torque
                if h.torque_limit is not None and h.torque_limit < lim:
                    lim = h.torque_limit
                if tq > lim:
                    tq, s.limited = lim, True
                elif tq < -lim:
                    tq, s.limited = -lim, True
                else:
                    s.limited = False
                if s.limited:
                    s.counters.torque_clamped += 1
                s.active_torque = tq
            elif p is _P.QUICK_STOP_ACTIVE:
                self._quick_stop_ramp()
            else:
                s.active_torque = 0
                s.limited = False
            out.append((self._tpdo1_id, self._tpdo1_pack(self.statusword, s.position)))
            if s.pdo_syncs % self._tpdo2_every == 0:
                if rate is not None:
                    v = round(rate / self._rad_per_inc)
                    lo, hi = self._velocity_range
                    s.velocity = lo if v < lo else hi if v > hi else v
                out.append((self._tpdo2_id, self._tpdo2_pack(s.velocity, s.active_torque)))
            s.pdo_syncs += 1
        else:
            if p is _P.QUICK_STOP_ACTIVE:
                self._quick_stop_ramp()
            else:
                s.active_torque = 0
                s.limited = False
        if now >= s.next_heartbeat:
            self._send_heartbeat(out)

    def _quick_stop_ramp(self) -> None:
        s = self.state
        n = self.config.quick_stop_ramp_periods
        s.limited = False
        if n <= 0 or s.quick_stop_step >= n:
            s.active_torque = 0
            return
        s.quick_stop_step += 1
        s.active_torque = int(s.quick_stop_from * (n - s.quick_stop_step) / n)

    def _command(self, cw: int, out: list[Frame]) -> None:
        """The CiA 402 power state machine on one applied controlword (transition numbers in ())."""
        s = self.state
        prev = s.controlword
        s.controlword = cw
        p = s.power
        if p is _P.FAULT:
            if (
                cw & _CW_FAULT_RESET
                and not prev & _CW_FAULT_RESET
                and not s.fault_persistent
                and not self.hooks.fault_condition
            ):
                s.power = _P.SWITCH_ON_DISABLED  # (15)
                s.fault_code = s.fault_info = s.fault_data = 0
                self._send_emcy(EmcyCode.NO_ERROR, 0, 0, out)
            return
        if p is _P.FAULT_REACTION_ACTIVE or p is _P.NOT_READY_TO_SWITCH_ON or cw & _CW_FAULT_RESET:
            return
        if not cw & _CW_ENABLE_VOLTAGE:  # disable voltage (7, 9, 10, 12)
            if p is not _P.SWITCH_ON_DISABLED:
                s.power = _P.SWITCH_ON_DISABLED
        elif not cw & _CW_QUICK_STOP:  # quick stop
            if p is _P.OPERATION_ENABLED:  # (11)
                s.power = _P.QUICK_STOP_ACTIVE
                s.quick_stop_from = s.active_torque
                s.quick_stop_step = 0
            elif p is _P.READY_TO_SWITCH_ON or p is _P.SWITCHED_ON:  # (7, 10)
                s.power = _P.SWITCH_ON_DISABLED
        elif not cw & _CW_SWITCH_ON:  # shutdown (2, 6, 8)
            if p is _P.SWITCH_ON_DISABLED or p is _P.SWITCHED_ON or p is _P.OPERATION_ENABLED:
                s.power = _P.READY_TO_SWITCH_ON
        elif not cw & _CW_ENABLE_OPERATION:  # switch on (3) / disable operation (5)
            if p is _P.READY_TO_SWITCH_ON or p is _P.OPERATION_ENABLED:
                s.power = _P.SWITCHED_ON
        elif p is _P.SWITCHED_ON or p is _P.READY_TO_SWITCH_ON:  # enable operation (4), (3+4)
            s.power = _P.OPERATION_ENABLED

    # ------------------------------------------------------------------ time, faults
    def on_time(self, now: float, out: list[Frame]) -> None:
        """The time is now ``now`` (s): SYNC watchdog, end of a fault reaction, heartbeat."""
        s = self.state
        if now < s.now:
            return
        s.now = now
        limit = self.config.sync_timeout_periods
        if limit and s.sync_armed and s.nmt is NmtState.OPERATIONAL:
            missed = missed_syncs(now, s.last_sync, self.period)
            if missed >= limit:
                s.sync_armed = False
                s.counters.sync_timeouts += 1
                self._fault(EmcyCode.COMMUNICATION, FaultDetail.SYNC_LOSS, missed, False, out)
        if s.power is _P.FAULT_REACTION_ACTIVE and now >= s.fault_time + self.period - 1e-12:
            s.power = _P.FAULT
        if now >= s.next_heartbeat:
            self._send_heartbeat(out)

    def fault(
        self,
        code: int,
        info: int = FaultDetail.INJECTED,
        data: int = 0,
        *,
        persistent: bool = False,
    ) -> list[Frame]:
        """Fault injection: torque off, fault reaction active, EMCY ``code``; the frames to send.

        A ``persistent`` fault cannot be reset (its cause stays, e.g. the plant has failed)."""
        out: list[Frame] = []
        self._fault(code, info, data, persistent, out)
        return out

    def _fault(self, code: int, info: int, data: int, persistent: bool, out: list[Frame]) -> None:
        s = self.state
        s.counters.faults += 1
        s.fault_code, s.fault_info, s.fault_data = int(code), int(info), int(data) & 0xFFFFFFFF
        s.fault_persistent = s.fault_persistent or persistent
        s.active_torque = s.pending_torque = 0
        s.limited = False
        s.rpdo_armed = False
        s.rpdo_missed = 0
        if s.power is not _P.FAULT:
            s.power = _P.FAULT_REACTION_ACTIVE  # (13)
            s.fault_time = s.now
        self._send_emcy(s.fault_code, s.fault_info, s.fault_data, out)

    def _send_emcy(self, code: int, info: int, data: int, out: list[Frame]) -> None:
        s = self.state
        if s.nmt in _EMCY_STATES:
            out.append((self._emcy.frame_id, self._emcy.encode_raw(code, error_register(code), info, data)))
            s.counters.emcy_sent += 1

    def _send_heartbeat(self, out: list[Frame]) -> None:
        s = self.state
        out.append((self._heartbeat.frame_id, self._heartbeat.encode_raw(s.nmt)))
        s.counters.heartbeats_sent += 1
        hb = self.config.heartbeat_time
        nxt = s.next_heartbeat + hb
        s.next_heartbeat = nxt if nxt > s.now else s.now + hb
