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
- **Object dictionary** (``rig.object_dictionary``, read from ``eds/redpar_drive.eds``): every
  parameter below is an object a master reads and writes over SDO (``rig.sdo_server``, request
  COB-ID 0x600 + node, response 0x580 + node); writes take effect at once. :class:`DriveConfig` is
  what the drive has stored (its power-on values, restored by NMT resets); docs/CANOPEN.md lists it.
- **PDOs** (``rig.pdo``): what the drive sends and accepts is its PDO mapping (0x1600.., 0x1A00..),
  by default the DBC's RPDO1 (controlword, target torque), TPDO1 (statusword, position) and TPDO2
  (velocity, torque actual, transmission type 20: every 20th SYNC).
- **Synchronous RPDO** (transmission type 0-240): controlword and target torque received during
  period k are buffered and take effect together at the SYNC that starts period k+1 (the last one
  received wins; overwrites are counted); types 254/255 take effect on reception. The statusword in
  the TPDO1 sent at that SYNC already reflects the controlword. A frame whose length is not the
  mapped length is rejected as a whole (EMCY 0x8210 too short / 0x8220 too long), counted and never
  applied, and does not feed the RPDO watchdog. Without a new RPDO the previous target is held until
  the watchdog trips.
- **Position**: the latched encoder count plus the home offset 0x607C (a calibration's zero
  correction, written by the boot-up): position actual value 0x6064 = count + 0x607C.
- **Torque**: the target, applied only in operation enabled while NMT operational; the drive's own
  braking torque in quick stop active (below); else zero. Any INTEGER16 target is accepted and
  clamped to the max torque (0x6072, ``max_torque_permille``, default the motor limit), clamps
  counted and shown in statusword bit 11 (internal limit active).
- **Quick stop** (from operation enabled) follows 0x605A (docs/FAULTS.md): 0 torque off and switch
  on disabled at once (the axis coasts); otherwise the drive brakes its own axis to standstill under
  its own velocity control, a P loop on its motor's velocity (gain 0x2002; torque clamped to 0x6072)
  toward a reference that starts at the velocity when the quick stop began and ramps to zero at the
  profile deceleration 0x6084 (1, 5) or the quick stop deceleration 0x6085 (2, 6), or is zero at once
  (3, 7: "on the current limit", the torque limit alone bounds the braking). Standstill: |velocity|
  <= 0x606F for 0x6070 ms with the reference at zero (statusword bit 10 in quick stop active). Then
  1, 2, 3 disable (switch on disabled, transition 12: torque off, a holding brake closes); 5, 6, 7
  stay in quick stop active holding zero velocity (enable operation returns, transition 16). 4, 8
  (voltage limit) are not simulated: the write is refused. The loop runs once per SYNC on the velocity
  the rig passes (the motor's, what 0x606C reports), the torque held over the period.
- **Heartbeat consumer** (0x1016): once a consumed node's heartbeat has been seen, silence longer
  than its consumer time faults the drive (EMCY 0x8130, manufacturer_info 5, data = node id).
  Heartbeats received and a producer restarted by a write of 0x1017 are timed from the last SYNC
  (the period grid), so that a lockstep run does not depend on when in a period a frame arrives.
- **Fault**: any fault (watchdog, :meth:`Drive.fault`) cuts the torque at once and enters fault
  reaction active; the reaction is complete at the next SYNC (or one period later in
  :meth:`Drive.on_time`) → fault. A rising edge of controlword bit 7 in fault → switch on disabled
  and an EMCY "error reset" (code 0x0000). Persistent faults (the rig's plant failure) survive it.
- **Watchdogs** (active in operational only): RPDO1 — armed by the first accepted RPDO1; trips at
  the SYNC that closes the ``rpdo_timeout_periods``-th consecutive period without one: EMCY 0x8250
  (RPDO timeout), manufacturer_info 1, manufacturer_data = missed periods. SYNC — armed by the first
  SYNC; a SYNC due at ``last + i·Ts`` counts as missing once the time given to :meth:`Drive.on_time`
  is ``>= last + (i + ½)·Ts`` (half a period of jitter tolerance); trips when
  ``sync_timeout_periods`` (0x2000) are missing: EMCY 0x8100 (communication; 0x8130 is reserved
  for heartbeat/life guarding), manufacturer_info 2. Both disarm on trip and re-arm by traffic.
  The RPDO deadline is 0x1400:5 (ms, rounded up to whole SYNC cycles); the SYNC period is 0x1006.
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

import functools
import math
import struct
from collections.abc import Callable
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
from firmware_model.codec import FrameCodec, MessageSet
from firmware_model.sdo import AbortCode
from firmware_model.units import DriveScaling

from .object_dictionary import ObjectDictionary, SdoAbort
from .pdo import PdoLayout, PdoParameters
from .sdo_server import SdoServer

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


def _members(enum_type: type[IntEnum]) -> type:
    """An enum's members as plain class attributes, for the cyclic path: in CPython 3.11 reading
    ``PowerState.FAULT`` goes through EnumType's attribute hook, ≈ 900 machine instructions (callgrind)
    against ≈ 200 for a plain class attribute - and a drive reads a dozen per SYNC."""
    return type(f"_{enum_type.__name__}Members", (), dict(enum_type.__members__))


_P = _members(PowerState)  # the same member objects: `p is _P.FAULT` is `p is PowerState.FAULT`
_NMT = _members(NmtState)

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

# objects the drive's own logic reads or writes (CiA 301 / 402 and this drive's 0x2000 range)
OBJ_CONTROLWORD = (0x6040, 0)
OBJ_TARGET_TORQUE = (0x6071, 0)
OBJ_VELOCITY = (0x606C, 0)
MODE_CST = 10  # 0x6060: cyclic synchronous torque, the only mode simulated (0x6502 bit 9)
_QUICK_STOP_OPTIONS = (0, 1, 2, 3, 5, 6, 7)  # 0x605A codes simulated (4, 8: voltage limit, not simulated)
_QS_PROFILE = (1, 5)  # ramp at the profile deceleration 0x6084 (the others with a ramp: 0x6085)
_QS_CURRENT_LIMIT = (3, 7)  # reference zero at once: braking bounded by the torque limit only
_QS_GAIN_UNIT = 1e-6  # 0x2002: per-mille of rated torque per increment/s, in this unit
EMCY_PDO_LENGTH = 0x8210  # PDO not processed due to length error
EMCY_PDO_LENGTH_EXCEEDED = 0x8220


TX_FRAMES = ("TPDO1", "TPDO2", "EMCY", "HEARTBEAT")
"""The frames a drive sends, by DBC name prefix (the name is prefix_NODE, e.g. TPDO1_DRIVE2)."""


def tx_codecs(messages: MessageSet, node: str) -> tuple[FrameCodec, ...]:
    """The codecs of the frames the drive `node` (e.g. "DRIVE2") sends, in TX_FRAMES order."""
    return tuple(messages.frame(f"{kind}_{node}") for kind in TX_FRAMES)


def _first_beyond(last: float, limit: float) -> float:
    """The smallest time t with ``t - last > limit`` in floating point (t - last rounds monotonically
    in t, so ``now >= _first_beyond(last, limit)`` is exactly ``now - last > limit``)."""
    t = last + limit
    while t - last > limit:
        t = math.nextafter(t, -math.inf)
    while not t - last > limit:
        t = math.nextafter(t, math.inf)
    return t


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
    HEARTBEAT = 5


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

    def __post_init__(self) -> None:
        for name in ("tpdo2_every",):
            if getattr(self, name) < 1:
                raise ValueError(f"DriveConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("rpdo_timeout_periods", "sync_timeout_periods"):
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
    torque_clamped: int = 0  # periods in which the target torque was clamped
    rpdo_timeouts: int = 0
    sync_timeouts: int = 0
    faults: int = 0
    emcy_sent: int = 0
    heartbeats_sent: int = 0
    heartbeat_losses: int = 0
    sdo_requests: int = 0
    sdo_aborts: int = 0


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
    quick_stop_ref: float | None = None  # increments/s, the quick stop's velocity reference (None: not begun)
    quick_stop_still: int = 0  # consecutive SYNCs at standstill in quick stop
    fault_code: int = 0
    fault_info: int = 0
    fault_data: int = 0
    fault_time: float = 0.0
    fault_persistent: bool = False
    heartbeats_seen: dict[int, float] = field(default_factory=dict)  # consumed node -> last seen (s)
    sync_seen: float = 0.0  # time of the last SYNC received in any NMT state (s): the period grid
    counters: DriveCounters = field(default_factory=DriveCounters)


class Drive:
    """One CiA 402 drive node: object dictionary, SDO, NMT, power state machine, PDOs, watchdogs, EMCY."""

    def __init__(
        self,
        node_id: int,
        scaling: DriveScaling,
        message_set: MessageSet,
        period: float,
        config: DriveConfig | None = None,
        state: DriveState | None = None,
        eds: str | None = None,
    ) -> None:
        """Load the dictionary from the EDS (``eds``; default the shipped one), store ``config`` in it,
        and resolve this node's EMCY and heartbeat frames (``*_DRIVEi`` of the DBC node ``node_id``)."""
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
        self._emcy = message_set.frame(f"EMCY_{node}")
        self._heartbeat = message_set.frame(f"HEARTBEAT_{node}")
        self._rad_per_inc = scaling.rad_per_increment
        v_lo, v_hi = message_set.frame(f"TPDO2_{node}").signal("velocity_actual").raw_range
        self._velocity_range = (v_lo, v_hi)
        self.od = ObjectDictionary.load(node_id, eds)
        # the heartbeat consumer entries (0x1016:1..), in the dictionary's order: its keys never change
        self._consumer_keys = tuple(k for k in self.od.values if k[0] == 0x1016 and k[1])
        self._rx_signature: tuple[object, ...] | None = None
        self._store_config(scaling)
        self.rpdos = PdoParameters(self.od, receive=True)
        self.tpdos = PdoParameters(self.od, receive=False)
        self.sdo = SdoServer(self._sdo_read, self._sdo_write)
        self.sdo_request_id = int(self.od[0x1200, 1]) & 0x7FF
        self.sdo_response_id = int(self.od[0x1200, 2]) & 0x7FF
        self._out: list[Frame] = []  # frames an SDO write causes (EMCY of a fault reset)
        self._getters = {
            (0x6041, 0): lambda: self.statusword,
            (0x6064, 0): lambda: self.state.position,
            (0x606C, 0): lambda: self.state.velocity,
            (0x6077, 0): lambda: self.state.active_torque,
            (0x6061, 0): lambda: self.od[0x6060, 0],
            (0x603F, 0): lambda: self.state.fault_code,
            (0x1001, 0): lambda: error_register(self.state.fault_code),
            OBJ_CONTROLWORD: lambda: self.state.controlword,
            OBJ_TARGET_TORQUE: lambda: self.state.pending_torque,
        }
        self.rx_changed = True  # the rig re-reads rx_ids() when set
        self._configure()

    def _store_config(self, scaling: DriveScaling) -> None:
        """The stored parameters: EDS defaults overwritten by the DriveConfig (where the EDS has them)."""
        c, od = self.config, self.od
        cycle_us = round(self.period * 1e6)
        rpdo_ms = c.rpdo_timeout_periods * cycle_us // 1000
        if -(-rpdo_ms * 1000 // cycle_us) != c.rpdo_timeout_periods:
            raise ValueError(
                f"an RPDO timeout of {c.rpdo_timeout_periods} periods of {cycle_us} µs is not a whole number "
                "of ms (0x1400:5)"
            )
        lim = scaling.limit_permille if c.max_torque_permille is None else c.max_torque_permille
        stored = {
            (0x1006, 0): cycle_us,
            (0x1017, 0): round(c.heartbeat_time * 1000),
            (0x1400, 5): rpdo_ms,
            (0x1801, 2): c.tpdo2_every,
            (0x2000, 0): c.sync_timeout_periods,
            (0x6072, 0): lim,
            (0x1018, 4): self.node_id,  # serial number: one per simulated drive
        }
        for key, value in stored.items():
            if key in od:
                e = od.entries[key]
                if e.size is not None and not 0 <= value < 1 << e.bits:
                    raise ValueError(
                        f"DriveConfig: 0x{key[0]:04X}:{key[1]} = {value} does not fit {e.bits} bits"
                    )
                od.store(key, value)

    def _configure(self) -> None:
        """Everything the cyclic code reads, derived from the dictionary (after any write or reset)."""
        od = self.od
        cycle_us = int(od[0x1006, 0]) if (0x1006, 0) in od else round(self.period * 1e6)
        self._cycle = cycle_us / 1e6 if cycle_us else 0.0
        deadline_ms = int(od[0x1400, 5]) if (0x1400, 5) in od else 0
        base_us = cycle_us or round(self.period * 1e6)
        self._rpdo_timeout = -(-deadline_ms * 1000 // base_us) if deadline_ms else 0
        self._sync_timeout = int(od[0x2000, 0]) if (0x2000, 0) in od else 0
        # no trip is possible before this long after the last SYNC (missed_syncs needs
        # sync_timeout + ½ periods): on_time skips the count until then
        self._sync_trip_after = self._sync_timeout * self._cycle
        self._hb_time = int(od[0x1017, 0]) / 1000.0 if (0x1017, 0) in od else 0.0
        self._qs_option = int(od[0x605A, 0]) if (0x605A, 0) in od else 2
        # quick stop: velocity loop gain (‰ per increment/s), reference deceleration (increments/s per
        # SYNC; 0: reference zero at once), standstill window (increments/s) and time (SYNCs, >= 1)
        self._qs_gain = int(od[0x2002, 0]) * _QS_GAIN_UNIT if (0x2002, 0) in od else 0.0
        decel = (0x6084, 0) if self._qs_option in _QS_PROFILE else (0x6085, 0)
        self._qs_decel = 0.0 if self._qs_option in _QS_CURRENT_LIMIT else _od_int(od, decel) * self.period
        self._qs_window = _od_int(od, (0x606F, 0))
        self._qs_still_syncs = max(1, math.ceil(_od_int(od, (0x6070, 0)) * 1e-3 / self.period - 1e-9))
        self._home_offset = _od_int(od, (0x607C, 0))
        self.max_torque = int(od[0x6072, 0])
        consumers: dict[int, float] = {}
        values = od.values
        for key in self._consumer_keys:
            value = values[key]
            if isinstance(value, int) and value >> 16 & 0x7F and value & 0xFFFF:
                consumers[value >> 16 & 0x7F] = (value & 0xFFFF) / 1000.0
        self.consumers = consumers
        seen = self.state.heartbeats_seen
        for n in [n for n in seen if n not in consumers]:
            del seen[n]
        self._arm_consumers()
        tx: list[tuple[int, int, tuple[tuple[int, int], ...], str]] = []
        velocity_every = []
        for lay in self.tpdos.layouts:
            if lay.valid and lay.objects:
                tx.append((lay.cob_id, lay.transmission_type, lay.objects, lay.codec.format))
                if OBJ_VELOCITY in lay.objects:
                    velocity_every.append(lay.transmission_type)
        self._send_tpdos = _tpdo_sender(tuple(tx))
        # the SYNC divider of the one TPDO with the velocity (the usual case), else 0 and the list
        self._velocity_every = tuple(velocity_every)
        self._velocity_n = velocity_every[0] if len(velocity_every) == 1 else 0
        self._rx = tuple(
            (_rpdo_reader(lay), lay.length, lay.transmission_type >= 254) for lay in self.rpdos.layouts
        )
        # what rx_ids() and the rig's dispatch read: a write that changes none of it (most of the
        # boot-up's SDO writes) does not make the rig rebuild its dispatch table
        signature = (
            self.sdo_request_id,
            tuple((lay.cob_id, lay.valid) for lay in self.rpdos.layouts),
            tuple(consumers),
        )
        if signature != self._rx_signature:
            self._rx_signature = signature
            self.rx_changed = True

    def _velocity_due(self, k: int) -> bool:
        n = self._velocity_n
        if n:
            return k % n == 0
        return any(k % n == 0 for n in self._velocity_every)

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
            if s.nmt is _NMT.OPERATIONAL:
                word |= SW_FOLLOWS_TARGET
                if not s.limited and s.active_torque == s.pending_torque:
                    word |= SW_TARGET_REACHED
            if s.limited:
                word |= SW_INTERNAL_LIMIT
        elif p is _P.QUICK_STOP_ACTIVE:
            if s.quick_stop_still >= self._qs_still_syncs:
                word |= SW_TARGET_REACHED  # standstill reached
            if s.limited:
                word |= SW_INTERNAL_LIMIT
        if s.rpdo_missed and p not in _FAULTED:
            word |= SW_WARNING
        return word

    @property
    def arm_torque(self) -> float:
        """Active torque at the arm (N·m): what the plant gets for this period."""
        return self.state.active_torque * self.scaling.nm_per_permille

    @property
    def needs_velocity(self) -> bool:
        """Whether the next SYNC needs the motor velocity (so the caller must pass it): a TPDO with
        the velocity is due, or the quick stop's velocity loop runs."""
        s = self.state
        if s.nmt is not _NMT.OPERATIONAL:
            return s.power is _P.QUICK_STOP_ACTIVE
        if s.power is _P.QUICK_STOP_ACTIVE or (
            s.rpdo_fresh and s.pending_controlword & 0x86 == _CW_ENABLE_VOLTAGE
        ):  # the quick stop's velocity loop runs (or starts at this SYNC)
            return True
        n = self._velocity_n  # the usual case (one TPDO carries the velocity) without a call
        return s.pdo_syncs % n == 0 if n else self._velocity_due(s.pdo_syncs)

    @property
    def powered(self) -> bool:
        """The power stage is on: operation enabled or quick stop active (a holding brake is open)."""
        return self.state.power in _POWER_ON

    @property
    def standstill_rate(self) -> float:
        """The standstill window 0x606F as a rate, rad/s at the arm."""
        return self._qs_window * self._rad_per_inc

    @property
    def in_fault(self) -> bool:
        return self.state.power in _FAULTED

    def rx_ids(self) -> dict[int, tuple[str, int]]:
        """What this drive receives now: COB-ID -> ("rpdo", PDO index) or ("sdo", 0) (the rig's dispatch)."""
        self.rx_changed = False
        ids: dict[int, tuple[str, int]] = {self.sdo_request_id: ("sdo", 0)}
        for i, lay in enumerate(self.rpdos.layouts):
            if lay.valid:
                ids.setdefault(lay.cob_id, ("rpdo", i))
        return ids

    # ------------------------------------------------------------------ SDO
    def sdo_frame(self, data: bytes | bytearray, out: list[Frame]) -> None:
        """An SDO request as received; its response (if any) and what the access caused go to ``out``."""
        s = self.state
        if s.nmt is NmtState.BOOT_UP or s.nmt is NmtState.STOPPED:
            return  # CiA 301: no SDO before boot-up or in stopped
        s.counters.sdo_requests += 1
        self._out = out
        before = self.sdo.aborts
        response = self.sdo.request(data)
        if self.sdo.aborts != before:
            s.counters.sdo_aborts += 1
        if response is not None:
            out.append((self.sdo_response_id, response))

    def _sdo_read(self, index: int, sub: int) -> bytes:
        e = self.od.entry(index, sub)
        if not e.readable:
            raise SdoAbort(AbortCode.WRITE_ONLY, e.name)
        getter = self._getters.get((index, sub))
        return e.encode(getter() if getter is not None else self.od[index, sub])

    def _sdo_write(self, index: int, sub: int, data: bytes) -> None:
        e = self.od.entry(index, sub)
        if not e.writable:
            raise SdoAbort(AbortCode.READ_ONLY, e.name)
        value = e.decode(data)
        e.check_range(value)
        key = (index, sub)
        if self.rpdos.owns(index) or self.tpdos.owns(index):
            assert isinstance(value, int)
            (self.rpdos if self.rpdos.owns(index) else self.tpdos).write(index, sub, value)
        else:
            self._check_parameter(key, value)
            if key == OBJ_CONTROLWORD:
                assert isinstance(value, int)
                self.od[key] = value
                self._command(value, self._out)  # an SDO controlword acts at once
                return
            if key == OBJ_TARGET_TORQUE:
                assert isinstance(value, int)
                self.state.pending_torque = value
            self.od[key] = value
        self._configure()
        if key == (0x1017, 0):  # the producer restarts with its new time, from the last SYNC: when in
            s = self.state  # the period the write arrives does not matter (lockstep bit-identity)
            s.next_heartbeat = s.sync_seen + self._hb_time if self._hb_time > 0 else math.inf

    def _check_parameter(self, key: tuple[int, int], value: int | str) -> None:
        """What this drive refuses beyond type and EDS limits (abort 0x06090030 and friends)."""
        index, sub = key
        if index == 0x6060 and value != MODE_CST:
            raise SdoAbort(AbortCode.INVALID_VALUE, f"mode {value} is not simulated (only 10, CST)")
        if index == 0x605A and value not in _QUICK_STOP_OPTIONS:
            raise SdoAbort(AbortCode.INVALID_VALUE, f"quick stop option {value} is not simulated")
        if index == 0x1005 and isinstance(value, int) and (value & 0x7FF != 0x080 or value & 1 << 30):
            raise SdoAbort(AbortCode.INVALID_VALUE, "the drive consumes SYNC 0x080 only")
        if index == 0x1016 and isinstance(value, int) and value & 0xFFFF:
            node = value >> 16 & 0xFF
            if not 1 <= node <= 127:
                raise SdoAbort(AbortCode.INVALID_VALUE, f"consumer node {node}")
            values = self.od.values
            for i, s in self._consumer_keys:
                other = values[i, s]
                same = isinstance(other, int) and other & 0xFFFF and other >> 16 & 0xFF == node
                if s != sub and same:
                    raise SdoAbort(AbortCode.PARAMETER_INCOMPATIBILITY, f"node {node} consumed twice")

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
            if s.nmt is not _NMT.OPERATIONAL:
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
        self.od.reset(0x2000, 0xFFFF)  # manufacturer and profile area: power-on values
        # transition 1 (automatic after the self-test): a persistent fault is still there, though
        s.power = _P.FAULT if s.fault_persistent or self.hooks.fault_condition else _P.SWITCH_ON_DISABLED

    def _reset_communication(self, out: list[Frame]) -> None:
        s = self.state
        s.nmt = NmtState.PRE_OPERATIONAL
        s.rpdo_fresh = s.rpdo_armed = s.sync_armed = False
        s.rpdo_missed = 0
        s.pdo_syncs = 0
        s.heartbeats_seen.clear()
        self.od.reset(0x1000, 0x1FFF)  # communication area: power-on values (CiA 301)
        self.rpdos.recompile()
        self.tpdos.recompile()
        self._configure()
        out.append((self._heartbeat.frame_id, self._heartbeat.encode_raw(NmtState.BOOT_UP)))
        s.counters.heartbeats_sent += 1
        hb = self._hb_time
        s.next_heartbeat = s.now + hb if hb > 0 else math.inf

    # ------------------------------------------------------------------ heartbeat consumer
    def heartbeat_received(self, node: int) -> None:
        """A heartbeat of ``node`` arrived now: (re-)arms its consumer if this drive consumes it."""
        if node in self.consumers and self.state.nmt is not NmtState.BOOT_UP:
            self.state.heartbeats_seen[node] = self.state.sync_seen  # stamped on the period grid
            self._arm_consumers()

    def _arm_consumers(self) -> None:
        """The earliest time a consumed heartbeat is overdue (inf: none is watched), after every change
        of what was seen: the SYNC and the time updates then compare one float (twice per period)."""
        limits = self.consumers
        self._consumer_trip = min(
            (_first_beyond(last, limits[node] + 1e-9) for node, last in self.state.heartbeats_seen.items()),
            default=math.inf,
        )

    def _check_consumers(self, out: list[Frame]) -> None:
        s = self.state
        for node, last in list(s.heartbeats_seen.items()):
            if s.now - last > self.consumers[node] + 1e-9:
                del s.heartbeats_seen[node]  # re-armed by the next heartbeat
                s.counters.heartbeat_losses += 1
                self._fault(EmcyCode.HEARTBEAT, FaultDetail.HEARTBEAT, node, False, out)
        self._arm_consumers()

    # ------------------------------------------------------------------ RPDO
    def rpdo1_frame(self, data: bytes | bytearray, out: list[Frame] | None = None) -> str | None:
        """An RPDO1 payload as received; the reject reason or None (accepted, pending)."""
        return self.rpdo_frame(0, data, out if out is not None else [])

    def rpdo_frame(self, i: int, data: bytes | bytearray, out: list[Frame]) -> str | None:
        """RPDO ``i`` (0 = RPDO1) as received, decoded by its mapping; the reject reason or None."""
        s = self.state
        if s.nmt is not _NMT.OPERATIONAL:
            s.counters.rpdo_ignored += 1
            return "not_operational"
        read, length, on_reception = self._rx[i]
        n = len(data)
        if n != length:
            s.counters.rejected_dlc += 1
            code = EMCY_PDO_LENGTH if n < length else EMCY_PDO_LENGTH_EXCEEDED
            self._send_emcy(code, 0, n, out)
            return "dlc"
        cw, tq = read(data, s, self.od)
        reason = self.rpdo1(cw, tq)
        if reason is None and on_reception:  # event-driven: acts on reception
            s.rpdo_fresh = False
            if s.controlword != cw:
                self._command(cw, out)
        return reason

    def rpdo1(self, controlword: int, target_torque: int) -> str | None:
        """Buffer controlword and target torque (‰) for the next SYNC; the reject reason or None."""
        s = self.state
        c = s.counters
        if s.nmt is not _NMT.OPERATIONAL:
            c.rpdo_ignored += 1
            return "not_operational"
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
        :attr:`needs_velocity` is false), apply the RPDO of the closed period, send the TPDOs due."""
        s = self.state
        s.now = s.sync_seen = now
        s.counters.syncs += 1
        h = self.hooks
        if not h.encoder_stuck:
            s.position = math.floor(angle / self._rad_per_inc) + h.encoder_offset + self._home_offset
        p = s.power
        if p is _P.FAULT_REACTION_ACTIVE:
            p = s.power = _P.FAULT  # transition 14: the reaction (torque off) is complete
        if s.nmt is _NMT.OPERATIONAL:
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
                self._quick_stop_control(rate)
            else:
                s.active_torque = 0
                s.limited = False
            k = s.pdo_syncs
            if rate is not None and self._velocity_due(k):
                v = round(rate / self._rad_per_inc)
                lo, hi = self._velocity_range
                s.velocity = lo if v < lo else hi if v > hi else v
            self._send_tpdos(self, s, self.od, k, out)
            s.pdo_syncs += 1
        else:
            if p is _P.QUICK_STOP_ACTIVE:
                self._quick_stop_control(rate)
            else:
                s.active_torque = 0
                s.limited = False
        if now >= self._consumer_trip:
            self._check_consumers(out)
        if now >= s.next_heartbeat:
            self._send_heartbeat(out)

    def _quick_stop_control(self, rate: float | None) -> None:
        """One SYNC of the quick stop (module docstring): the velocity reference one ramp step nearer
        zero, the P loop's torque for the period, and, once at standstill long enough, transition 12
        (options 1, 2, 3) or holding zero velocity (5, 6, 7)."""
        s = self.state
        if rate is None:
            raise ValueError(
                f"{self.name}: a quick stop needs the motor velocity at every SYNC (needs_velocity)"
            )
        v = rate / self._rad_per_inc  # increments/s
        ref = s.quick_stop_ref
        if ref is None:  # the first SYNC of the stop: from the velocity it began with (3, 7: zero)
            ref = 0.0 if not self._qs_decel else v
        if ref > 0.0:
            ref = max(0.0, ref - self._qs_decel)
        elif ref < 0.0:
            ref = min(0.0, ref + self._qs_decel)
        s.quick_stop_ref = ref
        if ref == 0.0 and abs(v) <= self._qs_window:
            s.quick_stop_still += 1
        else:
            s.quick_stop_still = 0
        if s.quick_stop_still >= self._qs_still_syncs and self._qs_option < 5:
            s.power = _P.SWITCH_ON_DISABLED  # (12) at standstill: torque off, the brake holds
            s.active_torque = 0
            s.limited = False
            return
        tq = round(-self._qs_gain * (v - ref))
        lim = self.max_torque
        if self.hooks.torque_limit is not None and self.hooks.torque_limit < lim:
            lim = self.hooks.torque_limit
        s.limited = not -lim <= tq <= lim
        s.active_torque = lim if tq > lim else -lim if tq < -lim else tq

    @property
    def at_standstill(self) -> bool:
        """Quick stop active and the axis at standstill (bit 10 in that state); False in any other."""
        return (
            self.state.power is _P.QUICK_STOP_ACTIVE and self.state.quick_stop_still >= self._qs_still_syncs
        )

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
                if self._qs_option == 0:  # disable drive function: torque off, (11 + 12) at once
                    s.power = _P.SWITCH_ON_DISABLED
                    s.active_torque = 0
                    return
                s.power = _P.QUICK_STOP_ACTIVE
                s.quick_stop_ref = None
                s.quick_stop_still = 0
            elif p is _P.READY_TO_SWITCH_ON or p is _P.SWITCHED_ON:  # (7, 10)
                s.power = _P.SWITCH_ON_DISABLED
        elif not cw & _CW_SWITCH_ON:  # shutdown (2, 6, 8)
            if p is _P.SWITCH_ON_DISABLED or p is _P.SWITCHED_ON or p is _P.OPERATION_ENABLED:
                s.power = _P.READY_TO_SWITCH_ON
        elif not cw & _CW_ENABLE_OPERATION:  # switch on (3) / disable operation (5)
            if p is _P.READY_TO_SWITCH_ON or p is _P.OPERATION_ENABLED:
                s.power = _P.SWITCHED_ON
        elif (
            p is _P.SWITCHED_ON
            or p is _P.READY_TO_SWITCH_ON
            or (p is _P.QUICK_STOP_ACTIVE and self._qs_option >= 5)
        ):  # enable operation (4), (3+4)
            s.power = _P.OPERATION_ENABLED

    # ------------------------------------------------------------------ time, faults
    def on_time(self, now: float, out: list[Frame]) -> None:
        """The time is now ``now`` (s): SYNC watchdog, heartbeat consumers, end of a fault reaction,
        heartbeat."""
        s = self.state
        if now < s.now:
            return
        s.now = now
        limit = self._sync_timeout
        if (
            limit
            and self._cycle
            and s.sync_armed
            and s.nmt is _NMT.OPERATIONAL
            and now - s.last_sync >= self._sync_trip_after
        ):
            missed = missed_syncs(now, s.last_sync, self._cycle)
            if missed >= limit:
                s.sync_armed = False
                s.counters.sync_timeouts += 1
                self._fault(EmcyCode.COMMUNICATION, FaultDetail.SYNC_LOSS, missed, False, out)
        if now >= self._consumer_trip:
            self._check_consumers(out)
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
        hb = self._hb_time
        if hb <= 0:
            s.next_heartbeat = math.inf
            return
        nxt = s.next_heartbeat + hb
        s.next_heartbeat = nxt if nxt > s.now else s.now + hb


# Where a mapped object's value comes from when a TPDO is built (drive state, else the dictionary).
_TX_SOURCE = {
    (0x6041, 0): "self.statusword",
    (0x6064, 0): "s.position",
    (0x606C, 0): "s.velocity",
    (0x6077, 0): "s.active_torque",
    (0x6061, 0): "od[(0x6060, 0)]",
    (0x603F, 0): "s.fault_code",
    (0x1001, 0): "error_register(s.fault_code)",
    OBJ_CONTROLWORD: "s.controlword",
    OBJ_TARGET_TORQUE: "s.pending_torque",
}


def _od_int(od: ObjectDictionary, key: tuple[int, int]) -> int:
    """An integer object's value, 0 where the dictionary (another EDS) does not have it."""
    return int(od[key]) if key in od else 0


@functools.cache
def _tpdo_sender(
    tpdos: tuple[tuple[int, int, tuple[tuple[int, int], ...], str], ...],
) -> Callable[[Drive, DriveState, ObjectDictionary, int, list[Frame]], None]:
    """``send(drive, state, od, k, out)``: the TPDOs due at the drive's k-th SYNC in operational,
    appended to ``out`` in PDO order - one compiled function for the whole mapping (``tpdos``: COB-ID,
    transmission type = every n-th SYNC, mapped objects, struct format of each valid TPDO), so the
    cyclic path makes one call per drive.  Compiled once per process and mapping: the drives re-derive
    it on every SDO write of the boot-up, and ``exec`` costs ≈ 0.2 ms."""
    namespace: dict[str, object] = {"error_register": error_register}
    lines = ["def send(self, s, od, k, out):"]
    for j, (cob_id, every, objects, fmt) in enumerate(tpdos):
        namespace[f"pack{j}"] = struct.Struct(fmt).pack
        exprs = ", ".join(_TX_SOURCE.get(o, f"od[{o!r}]") for o in objects)
        send = f"out.append(({cob_id}, pack{j}({exprs})))"
        lines += [f"    {send}"] if every == 1 else [f"    if k % {every} == 0:", f"        {send}"]
    exec("\n".join(lines if len(lines) > 1 else [*lines, "    pass"]) + "\n", namespace)
    return namespace["send"]  # type: ignore[return-value]


def _rpdo_reader(lay: PdoLayout) -> Callable[..., tuple[int, int]]:
    """``read(data, state, od) -> (controlword, target torque)`` for an RPDO layout: the mapped
    objects other than those two are written to the dictionary; the two default to their pending
    values when not mapped."""
    unpack = lay.codec.unpack
    objects = lay.objects
    if objects == (OBJ_CONTROLWORD, OBJ_TARGET_TORQUE):
        return lambda data, s, od: unpack(data)  # the DBC's RPDO1

    def read(data: bytes | bytearray, s: DriveState, od: ObjectDictionary) -> tuple[int, int]:
        cw, tq = s.pending_controlword, s.pending_torque
        for obj, value in zip(objects, unpack(data), strict=True):
            if obj == OBJ_CONTROLWORD:
                cw = value
            elif obj == OBJ_TARGET_TORQUE:
                tq = value
            else:
                od[obj] = value
        return cw, tq

    return read
