"""The simulated CiA 402 drive, cycle by cycle without a bus: NMT, power state machine, synchronous
torque, limits, rejected frames, watchdogs and EMCY."""

from __future__ import annotations

import math

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from firmware_model.cia402 import (
    SW_FAULT,
    SW_OPERATION_ENABLED,
    SW_QUICK_STOP,
    SW_READY_TO_SWITCH_ON,
    SW_REMOTE,
    SW_SWITCH_ON_DISABLED,
    SW_SWITCHED_ON,
    SW_TARGET_REACHED,
    SW_VOLTAGE_ENABLED,
    SW_WARNING,
    EmcyCode,
    NmtCommand,
    NmtState,
    PowerState,
    decode_statusword,
)
from firmware_model.codec import MessageSet
from redpar_hil.config import load_robot
from redpar_hil.rig.drive import (
    SW_FOLLOWS_TARGET,
    SW_INTERNAL_LIMIT,
    Drive,
    DriveConfig,
    DriveState,
    FaultDetail,
    Frame,
    _first_beyond,
    error_register,
)

ROBOT = load_robot()
TS = ROBOT.period
P = PowerState
SHUTDOWN, SWITCH_ON, ENABLE_OP, DISABLE_VOLTAGE, QUICK_STOP, FAULT_RESET = 0x06, 0x07, 0x0F, 0x00, 0x02, 0x80

# the seven state-defining statusword bits per state (CiA 402): RTSO, SO, OE, F, VE, QS, SOD
STATE_BITS = (
    SW_READY_TO_SWITCH_ON,
    SW_SWITCHED_ON,
    SW_OPERATION_ENABLED,
    SW_FAULT,
    SW_VOLTAGE_ENABLED,
    SW_QUICK_STOP,
    SW_SWITCH_ON_DISABLED,
)
EXPECTED_BITS = {
    P.NOT_READY_TO_SWITCH_ON: (0, 0, 0, 0, 0, 0, 0),
    P.SWITCH_ON_DISABLED: (0, 0, 0, 0, 1, 0, 1),
    P.READY_TO_SWITCH_ON: (1, 0, 0, 0, 1, 1, 0),
    P.SWITCHED_ON: (1, 1, 0, 0, 1, 1, 0),
    P.OPERATION_ENABLED: (1, 1, 1, 0, 1, 1, 0),
    P.QUICK_STOP_ACTIVE: (1, 1, 1, 0, 1, 0, 0),
    P.FAULT_REACTION_ACTIVE: (1, 1, 1, 1, 1, 0, 0),
    P.FAULT: (0, 0, 0, 1, 1, 0, 0),
}


class Bench:
    """One drive (node 1) and the frames it sends, stepped period by period."""

    def __init__(self, ms: MessageSet, config: DriveConfig | None = None, start: bool = True) -> None:
        self.ms = ms
        self.drive = Drive(1, ROBOT.drive, ms, TS, config)
        self.k = 0  # SYNC index; SYNC k at t = k·Ts
        self.frames: list[Frame] = self.drive.boot(0.0)
        if start:
            self.nmt(NmtCommand.START)

    @property
    def state(self) -> DriveState:
        return self.drive.state

    def nmt(self, command: int) -> str | None:
        out: list[Frame] = []
        reason = self.drive.nmt(command, out)
        self.frames += out
        return reason

    def sync(self, angle: float = 1.0, rate: float | None = 0.0) -> list[Frame]:
        """One SYNC; the frames it produced (also kept in self.frames)."""
        out: list[Frame] = []
        self.drive.on_sync(angle, rate, self.k * TS, out)
        self.k += 1
        self.frames += out
        return out

    def period(self, controlword: int | None, torque: int = 0) -> list[Frame]:
        """RPDO1 (if any) during the current period, then the next SYNC."""
        if controlword is not None:
            assert self.drive.rpdo1(controlword, torque) is None
        return self.sync()

    def tpdo1(self, frames: list[Frame]) -> tuple[int, int]:
        codec = self.ms.frame("TPDO1_DRIVE1")
        (data,) = [d for i, d in frames if i == codec.frame_id]
        return codec.decode_raw(data)

    def emcys(self) -> list[tuple[int, ...]]:
        codec = self.ms.frame("EMCY_DRIVE1")
        return [codec.decode_raw(d) for i, d in self.frames if i == codec.frame_id]

    def reach(self, target: PowerState) -> None:
        """Drive the state machine to ``target`` by the normal commands (torque 600 ‰ on the way)."""
        paths = {
            P.SWITCH_ON_DISABLED: [],
            P.READY_TO_SWITCH_ON: [SHUTDOWN],
            P.SWITCHED_ON: [SHUTDOWN, SWITCH_ON],
            P.OPERATION_ENABLED: [SHUTDOWN, SWITCH_ON, ENABLE_OP],
            P.QUICK_STOP_ACTIVE: [SHUTDOWN, SWITCH_ON, ENABLE_OP, QUICK_STOP],
        }
        if target is P.FAULT:
            self.frames += self.drive.fault(EmcyCode.INTERNAL_SOFTWARE)
            self.sync()
        else:
            for cw in paths[target]:
                self.period(cw, 600)  # a torque, so that a quick stop has something to ramp down
        assert self.state.power is target


@pytest.fixture
def bench(message_set: MessageSet) -> Bench:
    return Bench(message_set)


def state_bits(word: int) -> tuple[int, ...]:
    return tuple(int(bool(word & b)) for b in STATE_BITS)


# ---------------------------------------------------------------------------- NMT and boot


def test_boot_sends_boot_up_and_enters_pre_operational(message_set: MessageSet) -> None:
    drive = Drive(1, ROBOT.drive, message_set, TS)
    assert drive.state.power is P.NOT_READY_TO_SWITCH_ON
    assert decode_statusword(drive.statusword) is P.NOT_READY_TO_SWITCH_ON
    assert state_bits(drive.statusword) == EXPECTED_BITS[P.NOT_READY_TO_SWITCH_ON]
    assert drive.nmt(NmtCommand.START, []) == "not_booted"
    frames = drive.boot(0.0)
    assert frames == [(0x701, bytes([0]))]  # boot-up heartbeat (CiA 301)
    assert drive.state.nmt is NmtState.PRE_OPERATIONAL
    assert drive.state.power is P.SWITCH_ON_DISABLED  # transition 1, automatic
    assert state_bits(drive.statusword) == EXPECTED_BITS[P.SWITCH_ON_DISABLED]
    assert drive.statusword & SW_REMOTE


def test_no_pdos_outside_operational(message_set: MessageSet) -> None:
    b = Bench(message_set, start=False)
    b.frames.clear()
    assert b.drive.rpdo1(SHUTDOWN, 0) == "not_operational"
    assert b.sync() == []
    assert b.state.counters.rpdo_ignored == 1
    assert b.nmt(NmtCommand.START) is None
    assert b.state.nmt is NmtState.OPERATIONAL
    assert [i for i, _ in b.sync()] == [0x181, 0x281]  # TPDO1 + TPDO2 (the first SYNC is TPDO2's)
    assert b.nmt(NmtCommand.STOP) is None
    assert b.state.nmt is NmtState.STOPPED
    assert b.sync() == []
    assert b.nmt(NmtCommand.ENTER_PRE_OPERATIONAL) is None
    assert b.state.nmt is NmtState.PRE_OPERATIONAL
    assert b.nmt(0x55) == "nmt_command"


def test_leaving_operational_disables_voltage_and_cuts_torque(bench: Bench) -> None:
    bench.reach(P.OPERATION_ENABLED)
    bench.period(ENABLE_OP, 300)
    assert bench.state.active_torque == 300
    bench.nmt(NmtCommand.ENTER_PRE_OPERATIONAL)
    assert bench.state.power is P.SWITCH_ON_DISABLED
    assert bench.state.active_torque == 0
    bench.sync()
    assert bench.state.active_torque == 0


def test_reset_node_and_reset_communication(bench: Bench) -> None:
    bench.reach(P.SWITCHED_ON)
    bench.frames.clear()
    assert bench.nmt(NmtCommand.RESET_COMMUNICATION) is None
    assert bench.frames == [(0x701, bytes([0]))]
    assert bench.state.nmt is NmtState.PRE_OPERATIONAL
    assert bench.state.power is P.SWITCHED_ON  # communication reset leaves the application alone
    bench.nmt(NmtCommand.START)
    bench.frames.clear()
    assert bench.nmt(NmtCommand.RESET_NODE) is None
    assert bench.frames == [(0x701, bytes([0]))]
    assert bench.state.nmt is NmtState.PRE_OPERATIONAL
    assert bench.state.power is P.SWITCH_ON_DISABLED
    assert bench.state.counters.syncs == 2  # diagnostics survive the reset


def test_heartbeat_at_producer_time(message_set: MessageSet) -> None:
    b = Bench(message_set, start=False)
    b.frames.clear()
    out: list[Frame] = []
    b.drive.on_time(0.999, out)
    assert out == []
    b.drive.on_time(1.0, out)
    assert out == [(0x701, bytes([NmtState.PRE_OPERATIONAL]))]
    b.nmt(NmtCommand.START)
    out.clear()
    b.drive.on_time(1.5, out)
    b.drive.on_time(2.0, out)
    assert out == [(0x701, bytes([NmtState.OPERATIONAL]))]
    silent = Bench(message_set, DriveConfig(heartbeat_time=0.0))
    out.clear()
    silent.drive.on_time(10.0, out)
    assert out == []


# ---------------------------------------------------------------------------- power state machine

TRANSITIONS = [
    # (number, from, controlword, to)
    ("2", P.SWITCH_ON_DISABLED, SHUTDOWN, P.READY_TO_SWITCH_ON),
    ("3", P.READY_TO_SWITCH_ON, SWITCH_ON, P.SWITCHED_ON),
    ("3+4", P.READY_TO_SWITCH_ON, ENABLE_OP, P.OPERATION_ENABLED),
    ("4", P.SWITCHED_ON, ENABLE_OP, P.OPERATION_ENABLED),
    ("5", P.OPERATION_ENABLED, SWITCH_ON, P.SWITCHED_ON),
    ("6", P.SWITCHED_ON, SHUTDOWN, P.READY_TO_SWITCH_ON),
    ("7 disable voltage", P.READY_TO_SWITCH_ON, DISABLE_VOLTAGE, P.SWITCH_ON_DISABLED),
    ("7 quick stop", P.READY_TO_SWITCH_ON, QUICK_STOP, P.SWITCH_ON_DISABLED),
    ("8", P.OPERATION_ENABLED, SHUTDOWN, P.READY_TO_SWITCH_ON),
    ("9", P.OPERATION_ENABLED, DISABLE_VOLTAGE, P.SWITCH_ON_DISABLED),
    ("10 disable voltage", P.SWITCHED_ON, DISABLE_VOLTAGE, P.SWITCH_ON_DISABLED),
    ("10 quick stop", P.SWITCHED_ON, QUICK_STOP, P.SWITCH_ON_DISABLED),
    ("11", P.OPERATION_ENABLED, QUICK_STOP, P.QUICK_STOP_ACTIVE),
    ("12 disable voltage", P.QUICK_STOP_ACTIVE, DISABLE_VOLTAGE, P.SWITCH_ON_DISABLED),
    ("15", P.FAULT, FAULT_RESET, P.SWITCH_ON_DISABLED),
    # commands that are not valid in a state change nothing
    ("SOD: switch on", P.SWITCH_ON_DISABLED, SWITCH_ON, P.SWITCH_ON_DISABLED),
    ("SOD: enable operation", P.SWITCH_ON_DISABLED, ENABLE_OP, P.SWITCH_ON_DISABLED),
    ("SOD: shutdown with bit 7", P.SWITCH_ON_DISABLED, SHUTDOWN | FAULT_RESET, P.SWITCH_ON_DISABLED),
    ("RTSO: shutdown", P.READY_TO_SWITCH_ON, SHUTDOWN, P.READY_TO_SWITCH_ON),
    ("OE: enable operation", P.OPERATION_ENABLED, ENABLE_OP, P.OPERATION_ENABLED),
    ("QSA: enable operation", P.QUICK_STOP_ACTIVE, ENABLE_OP, P.QUICK_STOP_ACTIVE),
    ("Fault: enable operation", P.FAULT, ENABLE_OP, P.FAULT),
    ("Fault: shutdown", P.FAULT, SHUTDOWN, P.FAULT),
]


@pytest.mark.parametrize(
    ("number", "start", "controlword", "end"), TRANSITIONS, ids=[t[0] for t in TRANSITIONS]
)
def test_power_state_transition(
    message_set: MessageSet, number: str, start: PowerState, controlword: int, end: PowerState
) -> None:
    b = Bench(message_set)  # at rest: quick stop active lasts the 0x6070 standstill time (5 periods)
    b.reach(start)
    word_before = b.drive.statusword
    assert decode_statusword(word_before) is start
    assert state_bits(word_before) == EXPECTED_BITS[start]
    # applied at the next SYNC, and that SYNC's TPDO1 already reports it
    assert b.drive.rpdo1(controlword, 0) is None
    assert b.state.power is start
    statusword, _ = b.tpdo1(b.sync())
    assert b.state.power is end, number
    assert statusword == b.drive.statusword
    assert decode_statusword(statusword) is end
    assert state_bits(statusword) == EXPECTED_BITS[end]
    assert statusword & SW_REMOTE


def test_statusword_values_and_dynamic_bits(bench: Bench) -> None:
    words = {}
    for state in (P.SWITCH_ON_DISABLED, P.READY_TO_SWITCH_ON, P.SWITCHED_ON, P.OPERATION_ENABLED):
        bench.reach(state)
        words[state] = bench.drive.statusword
    assert words == {
        P.SWITCH_ON_DISABLED: 0x0250,
        P.READY_TO_SWITCH_ON: 0x0231,
        P.SWITCHED_ON: 0x0233,
        # bit 10 target reached, bit 12 drive follows the command value (CiA 402 cyclic modes)
        P.OPERATION_ENABLED: 0x0237 | SW_TARGET_REACHED | SW_FOLLOWS_TARGET,
    }


class Axis:
    """One rigid axis under the drive's torque: inertia J (arm side), its rate integrated exactly
    over each period (the torque is held): what the drive's quick stop velocity loop acts on."""

    def __init__(self, bench: Bench, rate: float, inertia: float = 0.05) -> None:
        self.bench, self.rate, self.inertia = bench, rate, inertia

    def period(self, controlword: int | None, torque: int = 0) -> tuple[PowerState, float, int]:
        """RPDO1, the SYNC with this rate, then the period under the torque it applies."""
        b = self.bench
        if controlword is not None:
            assert b.drive.rpdo1(controlword, torque) is None
        b.sync(rate=self.rate)
        self.rate += b.drive.arm_torque / self.inertia * TS
        return b.state.power, self.rate, b.state.active_torque


def _quick_stop_run(message_set: MessageSet, option: int, rate: float = 0.5, periods: int = 150):
    """A drive in operation enabled with its axis at `rate`, then quick stop: (power state, rate,
    torque ‰) per period."""
    b = Bench(message_set)
    assert _sdo_write(b.drive, 0x605A, 0, option, 2) == 0
    b.reach(P.OPERATION_ENABLED)
    axis = Axis(b, rate)
    axis.period(ENABLE_OP, 0)
    axis.rate = rate
    return b, [axis.period(QUICK_STOP) for _ in range(periods)]


def _od(b: Bench, key: tuple[int, int]) -> int:
    return int(b.drive.od[key])


def test_quick_stop_brakes_to_standstill_then_disables(message_set: MessageSet) -> None:
    """Option 2 (the default): the velocity follows the 0x6085 ramp down, under torque that opposes
    the motion; the drive is disabled only once |v| <= 0x606F has lasted 0x6070 ms."""
    b, rows = _quick_stop_run(message_set, 2)
    lsb = ROBOT.drive.rad_per_increment
    decel = _od(b, (0x6085, 0)) * lsb  # rad/s² at the arm
    window = _od(b, (0x606F, 0)) * lsb
    still = round(_od(b, (0x6070, 0)) * 1e-3 / TS)
    states = [r[0] for r in rows]
    assert states[0] is P.QUICK_STOP_ACTIVE
    first_off = states.index(P.SWITCH_ON_DISABLED)
    assert all(s is P.SWITCH_ON_DISABLED for s in states[first_off:])
    # braking torque against the motion while the axis still moves
    assert all(tq <= 0 for _, v, tq in rows[: first_off - still] if v > window)
    # the ramp: the rate lags the reference 0.5 - decel·t by the loop's lag J·a/Kv (+ one period)
    kv = _od(b, (0x2002, 0)) * 1e-6 * ROBOT.drive.nm_per_permille / lsb  # N·m·s/rad
    lag = 0.05 * decel / kv + decel * TS
    for k, (_, v, _) in enumerate(rows[:10]):
        assert abs(v - max(0.0, 0.5 - decel * (k + 1) * TS)) <= lag + 1e-9
    # disabled only at standstill: the standstill time at |v| <= window just before, never earlier
    assert all(abs(v) <= window for _, v, _ in rows[first_off - still : first_off])
    assert abs(rows[first_off - still - 1][1]) > window or first_off == still
    assert rows[first_off][2] == 0 and abs(rows[-1][1]) <= window
    t_stop = first_off * TS
    assert 0.5 / decel < t_stop < 0.5 / decel + 0.05  # the ramp's time, a few periods of lag and the wait


@pytest.mark.parametrize("option", [0, 1, 2, 3, 5, 6, 7])
def test_quick_stop_follows_0x605a(message_set: MessageSet, option: int) -> None:
    """Each simulated option code as docs/FAULTS.md says: 0 coasts (disabled at once); 1/5 brake on
    the profile deceleration 0x6084, 2/6 on the quick stop deceleration 0x6085, 3/7 on the torque
    limit alone (velocity reference zero at once); 1, 2, 3 then disable, 5, 6, 7 stay in quick stop
    active holding zero velocity, from which enable operation returns (transition 16)."""
    b, rows = _quick_stop_run(message_set, option, periods=300)
    lsb = ROBOT.drive.rad_per_increment
    window = _od(b, (0x606F, 0)) * lsb
    states = [r[0] for r in rows]
    if option == 0:
        assert states[0] is P.SWITCH_ON_DISABLED and all(tq == 0 for *_, tq in rows)
        assert rows[-1][1] == pytest.approx(0.5)  # nothing brakes it
        return
    moving = [k for k, (_, v, _) in enumerate(rows) if abs(v) > window]
    t_brake = (moving[-1] + 1) * TS
    if option in (1, 5):
        decel = _od(b, (0x6084, 0)) * lsb
    elif option in (2, 6):
        decel = _od(b, (0x6085, 0)) * lsb
    else:
        decel = math.inf
    if math.isfinite(decel):
        assert (0.5 - window) / decel - TS <= t_brake <= 0.5 / decel + 10 * TS
    else:  # the loop alone: faster than the quick stop ramp
        assert t_brake < 0.5 / (_od(b, (0x6085, 0)) * lsb)
    assert abs(rows[-1][1]) <= window
    if option < 5:
        assert states[-1] is P.SWITCH_ON_DISABLED
    else:
        assert all(s is P.QUICK_STOP_ACTIVE for s in states)
        assert b.drive.statusword & SW_TARGET_REACHED  # standstill reached
        b.period(ENABLE_OP, 100)
        assert (b.state.power, b.state.active_torque) == (P.OPERATION_ENABLED, 100)


def test_quick_stop_torque_is_clamped_to_the_max_torque(message_set: MessageSet) -> None:
    b, rows = _quick_stop_run(message_set, 3, rate=50.0, periods=5)
    assert [tq for *_, tq in rows[:2]] == [-b.drive.max_torque] * 2
    assert b.drive.statusword & SW_INTERNAL_LIMIT  # bit 11 shows the clamp in quick stop active too


def test_quick_stop_options_4_and_8_are_refused(bench: Bench) -> None:
    for option in (4, 8):  # slow down on the voltage limit: not simulated
        assert _sdo_write(bench.drive, 0x605A, 0, option, 2) == 0x06090030


def test_fault_reaction_then_fault_then_reset(bench: Bench) -> None:
    bench.reach(P.OPERATION_ENABLED)
    bench.period(ENABLE_OP, 500)
    bench.frames.clear()
    frames = bench.drive.fault(EmcyCode.OVERCURRENT, FaultDetail.INJECTED, 1234)
    assert bench.state.power is P.FAULT_REACTION_ACTIVE  # (13)
    assert bench.state.active_torque == 0  # torque off at once
    assert state_bits(bench.drive.statusword) == EXPECTED_BITS[P.FAULT_REACTION_ACTIVE]
    assert message_set_emcy(bench, frames) == [(0x2310, 0x03, FaultDetail.INJECTED, 1234)]
    bench.period(ENABLE_OP, 500)
    assert bench.state.power is P.FAULT  # (14) at the next SYNC
    assert bench.state.active_torque == 0
    bench.period(FAULT_RESET)
    assert bench.state.power is P.SWITCH_ON_DISABLED  # (15)
    assert bench.emcys()[-1] == (0, 0, 0, 0)  # EMCY "error reset"


def message_set_emcy(bench: Bench, frames: list[Frame]) -> list[tuple[int, ...]]:
    codec = bench.ms.frame("EMCY_DRIVE1")
    return [codec.decode_raw(d) for i, d in frames if i == codec.frame_id]


def test_fault_reset_needs_a_rising_edge_and_persistent_faults_stay(bench: Bench) -> None:
    bench.reach(P.FAULT)
    bench.state.controlword = FAULT_RESET  # bit 7 was already high: no edge
    bench.period(FAULT_RESET)
    assert bench.state.power is P.FAULT
    bench.period(0)
    bench.period(FAULT_RESET)
    assert bench.state.power is P.SWITCH_ON_DISABLED
    bench.frames += bench.drive.fault(EmcyCode.DEVICE_HARDWARE, FaultDetail.PLANT, persistent=True)
    bench.sync()
    bench.period(0)
    bench.period(FAULT_RESET)
    assert bench.state.power is P.FAULT
    bench.nmt(NmtCommand.RESET_NODE)
    assert bench.state.power is P.FAULT


def test_fault_in_every_state_goes_through_fault_reaction(message_set: MessageSet) -> None:
    for state in (P.SWITCH_ON_DISABLED, P.READY_TO_SWITCH_ON, P.SWITCHED_ON, P.OPERATION_ENABLED):
        b = Bench(message_set)
        b.reach(state)
        b.drive.fault(EmcyCode.SENSOR)
        assert b.state.power is P.FAULT_REACTION_ACTIVE
        out: list[Frame] = []
        b.drive.on_time(b.state.now + TS, out)  # the reaction also ends without a SYNC
        assert b.state.power is P.FAULT


# ---------------------------------------------------------------------------- torque


def test_torque_acts_one_period_late_and_only_in_operation_enabled(bench: Bench) -> None:
    bench.period(SHUTDOWN, 400)
    assert bench.state.active_torque == 0  # ready to switch on: zero torque
    bench.period(SWITCH_ON, 400)
    assert bench.state.active_torque == 0  # switched on: zero torque
    assert bench.drive.rpdo1(ENABLE_OP, 400) is None
    assert bench.state.active_torque == 0  # received, not yet active
    bench.sync()
    assert bench.state.active_torque == 400  # active from the next SYNC, with the enable command
    assert bench.drive.arm_torque == pytest.approx(400 * ROBOT.drive.nm_per_permille)
    bench.drive.rpdo1(ENABLE_OP, -250)
    assert bench.state.active_torque == 400
    bench.sync()
    assert bench.state.active_torque == -250
    bench.sync()  # no new RPDO1: the last target is held
    assert bench.state.active_torque == -250


def test_torque_clamped_to_drive_limit_and_counted(message_set: MessageSet) -> None:
    b = Bench(message_set, DriveConfig(max_torque_permille=500))
    b.reach(P.OPERATION_ENABLED)
    b.period(ENABLE_OP, 0)
    b.state.counters.torque_clamped = 0
    statusword, _ = b.tpdo1(b.period(ENABLE_OP, 1500))
    assert b.state.active_torque == 500
    assert b.state.counters.torque_clamped == 1
    assert statusword & SW_INTERNAL_LIMIT
    assert not statusword & SW_TARGET_REACHED
    b.period(ENABLE_OP, -1999)
    assert b.state.active_torque == -500
    statusword, _ = b.tpdo1(b.period(ENABLE_OP, 100))
    assert b.state.active_torque == 100
    assert not statusword & SW_INTERNAL_LIMIT
    assert b.state.counters.torque_clamped == 2


def test_torque_beyond_the_max_torque_is_limited_and_flagged_not_dropped(bench: Bench) -> None:
    """CiA 402: any INTEGER16 target torque is accepted and limited to 0x6072 (statusword bit 11)."""
    bench.reach(P.OPERATION_ENABLED)
    limit = bench.drive.max_torque
    assert limit == ROBOT.drive.limit_permille == bench.drive.od[0x6072, 0]
    for target, applied in ((limit + 1, limit), (-32768, -limit), (32767, limit)):
        statusword, _ = bench.tpdo1(bench.period(ENABLE_OP, target))
        assert bench.state.active_torque == applied
        assert statusword & SW_INTERNAL_LIMIT
    assert bench.state.counters.torque_clamped == 3


def test_a_wrong_length_rpdo_is_rejected_with_emcy_8210_and_never_applied(bench: Bench) -> None:
    bench.reach(P.OPERATION_ENABLED)
    bench.period(ENABLE_OP, 100)
    codec = bench.ms.frame("RPDO1_DRIVE1")
    good = codec.encode_raw(DISABLE_VOLTAGE, 700)
    out: list[Frame] = []
    assert bench.drive.rpdo1_frame(good[:3], out) == "dlc"
    assert bench.drive.rpdo1_frame(b"", out) == "dlc"
    assert bench.drive.rpdo1_frame(good + b"\0", out) == "dlc"
    emcy = bench.ms.frame("EMCY_DRIVE1")
    codes = [emcy.decode_raw(d)[0] for i, d in out if i == emcy.frame_id]
    assert codes == [0x8210, 0x8210, 0x8220]  # too short: not processed; too long: length exceeded
    bench.sync()
    assert bench.state.power is P.OPERATION_ENABLED
    assert bench.state.active_torque == 100
    assert bench.state.counters.rejected_dlc == 3


def test_encoder_latch_and_tpdo2(bench: Bench) -> None:
    scaling = ROBOT.drive
    for angle in (0.0, 1.5724672306431104, -1.5736377834461535, 3.1430633428798416, -1e-9, 2.5e-6):
        rate = 0.37 if bench.drive.needs_velocity else None
        frames = bench.sync(angle, rate)
        _, position = bench.tpdo1(frames)
        assert position == scaling.increments(angle)
        assert 0 <= angle / scaling.rad_per_increment - position < 1
    b = bench
    while not b.drive.needs_velocity:
        b.sync()
    frames = b.sync(0.5, -2.0)
    codec = b.ms.frame("TPDO2_DRIVE1")
    (data,) = [d for i, d in frames if i == codec.frame_id]
    velocity, torque = codec.decode_raw(data)
    assert velocity == round(-2.0 / scaling.rad_per_increment)
    assert torque == 0


def test_tpdo2_every_nth_sync(message_set: MessageSet) -> None:
    b = Bench(message_set, DriveConfig(tpdo2_every=5))
    sent = [0x281 in [i for i, _ in b.sync()] for _ in range(12)]
    assert [k for k, s in enumerate(sent) if s] == [0, 5, 10]


def test_drive_state_can_be_built_and_inspected(message_set: MessageSet) -> None:
    state = DriveState(
        power=P.OPERATION_ENABLED, nmt=NmtState.OPERATIONAL, pending_torque=-42, rpdo_fresh=True
    )
    drive = Drive(2, ROBOT.drive, message_set, TS, state=state)
    out: list[Frame] = []
    drive.rpdo1(ENABLE_OP, -42)
    drive.on_sync(0.0, None, 0.0, out)
    assert drive.state is state
    assert state.active_torque == -42
    assert [i for i, _ in out] == [0x182, 0x282]
    with pytest.raises(ValueError, match="NodeId 9"):
        Drive(9, ROBOT.drive, message_set, TS)


# ---------------------------------------------------------------------------- watchdogs


def test_rpdo_watchdog_trips_after_exactly_n_missing_periods(message_set: MessageSet) -> None:
    n = 3
    b = Bench(message_set, DriveConfig(rpdo_timeout_periods=n))
    b.reach(P.OPERATION_ENABLED)
    b.period(ENABLE_OP, 600)
    b.frames.clear()
    for missed in range(1, n):
        statusword, _ = b.tpdo1(b.sync())
        assert b.state.power is P.OPERATION_ENABLED, missed
        assert b.state.active_torque == 600  # held
        assert statusword & SW_WARNING
        assert b.emcys() == []
    statusword, _ = b.tpdo1(b.sync())  # the n-th period without RPDO1 closes
    assert b.state.power is P.FAULT_REACTION_ACTIVE
    assert decode_statusword(statusword) is P.FAULT_REACTION_ACTIVE
    assert b.state.active_torque == 0
    assert b.emcys() == [(EmcyCode.RPDO_TIMEOUT, 0x11, FaultDetail.RPDO_TIMEOUT, n)]
    assert b.state.counters.rpdo_timeouts == 1
    b.sync()
    assert b.state.power is P.FAULT
    b.sync()
    assert len(b.emcys()) == 1  # disarmed after the trip
    b.period(FAULT_RESET)
    assert b.state.power is P.SWITCH_ON_DISABLED
    assert b.emcys()[-1] == (0, 0, 0, 0)
    b.reach(P.OPERATION_ENABLED)
    assert b.state.power is P.OPERATION_ENABLED


def test_rpdo_watchdog_needs_arming_and_counts_only_accepted_frames(message_set: MessageSet) -> None:
    b = Bench(message_set, DriveConfig(rpdo_timeout_periods=2))
    for _ in range(10):
        b.sync()  # never received an RPDO1: not armed
    assert b.state.power is P.SWITCH_ON_DISABLED
    b.period(SHUTDOWN)
    b.drive.rpdo1_frame(b"\x06\x00\x00")  # wrong length, rejected: does not feed the watchdog
    b.sync()
    b.drive.rpdo1_frame(b"\x06")
    b.sync()
    assert b.state.power is P.FAULT_REACTION_ACTIVE


def test_sync_watchdog_trips_after_exactly_n_missing_periods(message_set: MessageSet) -> None:
    n = 3
    b = Bench(message_set, DriveConfig(sync_timeout_periods=n, heartbeat_time=0.0))
    b.reach(P.OPERATION_ENABLED)
    b.period(ENABLE_OP, 300)
    last = (b.k - 1) * TS
    out: list[Frame] = []
    # regular SYNCs with time running between them never trip
    for _ in range(10):
        b.drive.on_time(b.k * TS, out)
        b.period(ENABLE_OP, 300)
        b.drive.on_time((b.k - 0.5) * TS, out)
    assert out == []
    last = (b.k - 1) * TS
    b.drive.on_time(last + (n + 0.5) * TS - 1e-6, out)  # n - 1 SYNCs missing (the n-th within tolerance)
    assert b.state.power is P.OPERATION_ENABLED
    assert out == []
    b.drive.on_time(last + (n + 0.5) * TS, out)
    assert b.state.power is P.FAULT_REACTION_ACTIVE
    assert b.state.active_torque == 0
    codec = message_set.frame("EMCY_DRIVE1")
    assert [codec.decode_raw(d) for _, d in out] == [(EmcyCode.COMMUNICATION, 0x11, FaultDetail.SYNC_LOSS, n)]
    b.drive.on_time(last + (n + 2) * TS, out)
    assert b.state.power is P.FAULT
    assert len(out) == 1
    b.period(FAULT_RESET)
    assert b.state.power is P.SWITCH_ON_DISABLED


def test_error_register() -> None:
    assert error_register(0) == 0
    assert error_register(EmcyCode.RPDO_TIMEOUT) == 0x11
    assert error_register(EmcyCode.COMMUNICATION) == 0x11
    assert error_register(EmcyCode.OVERCURRENT) == 0x03
    assert error_register(EmcyCode.DEVICE_HARDWARE) == 0x01
    assert error_register(EmcyCode.MANUFACTURER) == 0x81


def test_config_is_validated() -> None:
    with pytest.raises(ValueError, match="tpdo2_every"):
        DriveConfig(tpdo2_every=0)
    with pytest.raises(ValueError, match="rpdo_timeout_periods"):
        DriveConfig(rpdo_timeout_periods=-1)
    assert math.isinf(DriveState().next_heartbeat)


# ---------------------------------------------------------------------------- fault-injection hooks


def test_hooks_default_off_and_clear(bench: Bench) -> None:
    hooks = bench.drive.hooks
    assert not hooks.active
    hooks.encoder_offset, hooks.torque_limit, hooks.offline = 5, 100, True
    assert hooks.active
    hooks.clear()
    assert not hooks.active and hooks.torque_limit is None and not hooks.offline


def test_encoder_offset_shifts_the_latched_position_while_set(bench: Bench) -> None:
    angle = 0.7
    true_inc = math.floor(angle / ROBOT.drive.rad_per_increment)
    bench.drive.hooks.encoder_offset = 5000
    _, position = bench.tpdo1(bench.sync(angle))
    assert position == true_inc + 5000
    bench.drive.hooks.encoder_offset = 0
    _, position = bench.tpdo1(bench.sync(angle))
    assert position == true_inc


def test_stuck_encoder_repeats_the_last_latched_position(bench: Bench) -> None:
    rpi = ROBOT.drive.rad_per_increment
    _, before = bench.tpdo1(bench.sync(0.5))
    bench.drive.hooks.encoder_stuck = True
    for angle in (0.6, 0.7, 0.8):
        _, position = bench.tpdo1(bench.sync(angle))
        assert position == before
    bench.drive.hooks.encoder_stuck = False
    _, position = bench.tpdo1(bench.sync(0.9))
    assert position == math.floor(0.9 / rpi)


def test_torque_limit_hook_clamps_counts_and_sets_bit_11(bench: Bench) -> None:
    bench.reach(P.OPERATION_ENABLED)
    bench.drive.hooks.torque_limit = 150
    clamped = bench.state.counters.torque_clamped
    sw, _ = bench.tpdo1(bench.period(ENABLE_OP, -700))
    assert bench.state.active_torque == -150
    assert sw & SW_INTERNAL_LIMIT
    assert bench.state.counters.torque_clamped == clamped + 1
    bench.drive.hooks.torque_limit = None
    sw, _ = bench.tpdo1(bench.period(ENABLE_OP, -700))
    assert bench.state.active_torque == -700 and not sw & SW_INTERNAL_LIMIT
    bench.drive.hooks.torque_limit = 5000  # above the drive's own limit: the drive's limit rules
    bench.period(ENABLE_OP, 1900)
    assert bench.state.active_torque == min(1900, bench.drive.max_torque)


def test_fault_condition_blocks_fault_reset_until_it_goes_away(bench: Bench) -> None:
    bench.reach(P.OPERATION_ENABLED)
    bench.frames += bench.drive.fault(0x7300)
    bench.drive.hooks.fault_condition = True
    bench.sync()
    assert bench.state.power is P.FAULT
    bench.period(FAULT_RESET)
    assert bench.state.power is P.FAULT  # the cause is still there
    bench.period(0)
    bench.drive.hooks.fault_condition = False
    bench.period(FAULT_RESET)
    assert bench.state.power is P.SWITCH_ON_DISABLED
    assert bench.emcys()[-1][0] == EmcyCode.NO_ERROR


def _sdo_write(drive, index: int, sub: int, value: int, size: int) -> int:
    """One expedited SDO download to the drive (the controller's own client); the abort code or 0."""
    from firmware_model.sdo import SdoClient

    client = SdoClient(drive.node_id)
    _, request = client.download(index, sub, value.to_bytes(size, "little", signed=value < 0))
    out: list[Frame] = []
    drive.sdo_frame(request, out)
    (response,) = [d for i, d in out if i == client.response_id]
    client.on_frame(response)
    assert client.result is not None
    return client.result.abort


def test_watchdog_and_heartbeat_times_are_objects_that_take_effect(message_set: MessageSet) -> None:
    b = Bench(message_set)
    assert _sdo_write(b.drive, 0x1400, 5, 6, 2) == 0  # RPDO deadline 6 ms = 3 periods of 2 ms
    assert _sdo_write(b.drive, 0x1017, 0, 20, 2) == 0  # heartbeat every 20 ms from now
    b.reach(P.OPERATION_ENABLED)
    b.period(ENABLE_OP, 100)
    b.frames.clear()
    for _ in range(3):
        b.sync()
    assert b.state.power is P.FAULT_REACTION_ACTIVE
    assert [e[0] for e in b.emcys()] == [EmcyCode.RPDO_TIMEOUT]
    hb = message_set.frame("HEARTBEAT_DRIVE1").frame_id
    c = Bench(message_set, start=False)
    assert _sdo_write(c.drive, 0x1017, 0, 20, 2) == 0  # at t = 0: heartbeats at 20 ms, 40 ms, ...
    c.frames.clear()
    for _ in range(30):  # SYNCs at 0 ... 58 ms
        c.sync()
    assert len([f for f in c.frames if f[0] == hb]) == 2
    assert _sdo_write(c.drive, 0x1017, 0, 0, 2) == 0  # producer off
    c.frames.clear()
    for _ in range(30):
        c.sync()
    assert not [f for f in c.frames if f[0] == hb]


@settings(max_examples=300, deadline=None)
@given(
    last=st.floats(min_value=0.0, max_value=1e7, allow_nan=False),
    limit=st.floats(min_value=1e-9, max_value=70.0, allow_nan=False),
    steps=st.integers(min_value=-4, max_value=4),
)
@example(last=0.998, limit=1.2 + 1e-9, steps=0)  # the controller's heartbeat of period 500
def test_the_consumer_trip_time_is_exactly_the_comparison_it_replaces(last, limit, steps) -> None:
    """The drive compares one precomputed float per SYNC instead of ``now - last > limit`` per
    consumed node: the two must agree at every time, above all within a few ulps of the trip."""
    trip = _first_beyond(last, limit)
    assert trip - last > limit
    assert not math.nextafter(trip, -math.inf) - last > limit  # the first such time
    now = last + limit
    for _ in range(abs(steps)):
        now = math.nextafter(now, math.copysign(math.inf, steps))
    for t in (now, trip, math.nextafter(trip, -math.inf), math.nextafter(trip, math.inf)):
        assert (t >= trip) == (t - last > limit)
