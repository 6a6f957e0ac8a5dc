"""The rig over a real python-can bus (virtual; SocketCAN where the kernel has it): the test is the
controller, the rig serves the four drive nodes and the plant."""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from dataclasses import replace

import can
import pytest

from firmware_model.cia402 import EmcyCode, NmtCommand, NmtState, PowerState, decode_statusword
from firmware_model.codec import MessageSet
from firmware_model.units import DriveScaling
from redpar_hil.config import RobotConfig, load_robot
from redpar_hil.rig.drive import DriveConfig, FaultDetail
from redpar_hil.rig.rig import RIG_FLAG_BITS, Rig
from redpar_hil.wire.bus import socketcan_available

ROBOT = load_robot()
SCALING = ROBOT.drive
SHUTDOWN, SWITCH_ON, ENABLE_OP, FAULT_RESET = 0x06, 0x07, 0x0F, 0x80
_channels = itertools.count()


class Controller:
    """The test's side of the bus: NMT master and SYNC producer, sends RPDO1, reads everything."""

    def __init__(self, bus: can.BusABC, rig: Rig, ms: MessageSet, wait: float = 0.0) -> None:
        self.bus, self.rig, self.ms = bus, rig, ms
        self.wait = wait  # how long the rig waits for the first frame (0 on the in-process bus)
        self.counter = 0
        self.rpdo = [ms.frame(f"RPDO1_DRIVE{i}") for i in range(1, 5)]

    def send(self, frame_id: int, data: bytes, **kw: bool) -> None:
        self.bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False, **kw))

    def nmt(self, command: int, node: int = 0) -> None:
        self.send(0x000, self.ms.frame("NMT").encode_raw(command, node))
        self.rig.poll(self.wait)

    def rpdos(self, controlword: int, torques: tuple[int, ...] = (0, 0, 0, 0)) -> None:
        for codec, torque in zip(self.rpdo, torques, strict=True):
            self.send(codec.frame_id, codec.encode_raw(controlword, torque))
        self.rig.poll(self.wait)

    def sync(self) -> list[can.Message]:
        """One SYNC; the frames the rig answered with."""
        self.counter = self.counter % 240 + 1
        self.send(0x080, bytes([self.counter]))
        self.rig.poll(self.wait)
        return self.drain()

    def drain(self) -> list[can.Message]:
        out = []
        while (msg := self.bus.recv(0.0)) is not None:
            out.append(msg)
        return out

    def frames(self, msgs: list[can.Message], name: str) -> list[tuple[int, ...]]:
        codec = self.ms.frame(name)
        return [codec.decode_raw(m.data) for m in msgs if m.arbitration_id == codec.frame_id]

    def tpdo1(self, msgs: list[can.Message]) -> list[tuple[int, int]]:
        out = []
        for i in range(1, 5):
            (values,) = self.frames(msgs, f"TPDO1_DRIVE{i}")
            out.append(values)
        return out

    def emcy(self, msgs: list[can.Message]) -> list[tuple[int, ...]]:
        return [v for i in range(1, 5) for v in self.frames(msgs, f"EMCY_DRIVE{i}")]

    def enable(self) -> list[can.Message]:
        """NMT start and shutdown / switch on / enable operation, one SYNC each; the last answer."""
        self.nmt(NmtCommand.START)
        msgs = self.sync()
        for cw in (SHUTDOWN, SWITCH_ON, ENABLE_OP):
            self.rpdos(cw)
            msgs = self.sync()
        states = [decode_statusword(sw) for sw, _ in self.tpdo1(msgs)]
        assert states == [PowerState.OPERATION_ENABLED] * 4
        return msgs


@pytest.fixture
def channel(request: pytest.FixtureRequest) -> str:
    return f"test-rig-{request.node.name}-{next(_channels)}"


@pytest.fixture
def make(message_set: MessageSet, channel: str) -> Iterator:
    """Factory: a rig and a controller on a fresh virtual channel; everything closed afterwards."""
    opened: list[can.BusABC] = []
    rigs: list[Rig] = []

    def factory(robot: RobotConfig = ROBOT, **kw: object) -> Controller:
        rig_bus = can.Bus(interface="virtual", channel=channel)
        ctl_bus = can.Bus(interface="virtual", channel=channel)
        opened.extend((rig_bus, ctl_bus))
        rig = Rig(robot, rig_bus, message_set, **kw)  # type: ignore[arg-type]
        rigs.append(rig)
        return Controller(ctl_bus, rig, message_set)

    yield factory
    for rig in rigs:
        rig.close()
    for bus in opened:
        bus.shutdown()


def assert_positions_match(ctl: Controller, msgs: list[can.Message], angles: tuple[float, ...]) -> None:
    for (_, position), angle in zip(ctl.tpdo1(msgs), angles, strict=True):
        assert position == SCALING.increments(angle)
        assert abs(position - angle / SCALING.rad_per_increment) < 1.0


# ---------------------------------------------------------------------------- the scenarios


def test_boot_up_heartbeats_on_start(make) -> None:
    ctl = make()
    msgs = ctl.drain()
    assert [(m.arbitration_id, bytes(m.data)) for m in msgs] == [
        (0x720, b"\x00"),
        (0x701, b"\x00"),
        (0x702, b"\x00"),
        (0x703, b"\x00"),
        (0x704, b"\x00"),
    ]
    # pre-operational: no PDOs, only the rig's own telemetry (simulation-only node, always on)
    assert [m.arbitration_id for m in ctl.sync()] == [0x1A0, 0x2A0]
    assert ctl.rig.stats.syncs == 1


def test_sync_gives_four_tpdo1_with_the_plant_positions(make) -> None:
    ctl = make()
    ctl.drain()
    ctl.enable()
    ctl.rpdos(ENABLE_OP, (300, -200, 100, 0))
    for _ in range(30):  # some motion, so that positions are not the start pose
        ctl.sync()
        ctl.rpdos(ENABLE_OP, (300, -200, 100, 0))
    angles = ctl.rig.plant.drive_angles()  # the state at the coming SYNC instant
    msgs = ctl.sync()
    assert sorted(m.arbitration_id for m in msgs if 0x181 <= m.arbitration_id <= 0x184) == [
        0x181,
        0x182,
        0x183,
        0x184,
    ]
    assert_positions_match(ctl, msgs, angles)
    assert ctl.rig.plant.drive_angles() != angles  # the plant has advanced after the TPDO1s


def test_torque_sent_in_period_k_acts_from_period_k_plus_1(make) -> None:
    ctl = make()
    ctl.drain()
    ctl.enable()  # at rest, zero torque: the plant does not move
    ctl.rpdos(ENABLE_OP)
    start = [p for _, p in ctl.tpdo1(ctl.sync())]
    ctl.rpdos(ENABLE_OP, (500, 0, 0, 0))  # period k: sent after SYNC k
    at_k1 = [p for _, p in ctl.tpdo1(ctl.sync())]  # SYNC k+1: activates it, the plant integrates period k+1
    assert ctl.rig.plant.applied == pytest.approx([500 * SCALING.nm_per_permille, 0.0, 0.0, 0.0])
    assert ctl.rig.drives[0].state.active_torque == 500
    assert at_k1 == start  # positions at t_{k+1}: nothing acted during period k
    ctl.rpdos(ENABLE_OP, (500, 0, 0, 0))
    at_k2 = [p for _, p in ctl.tpdo1(ctl.sync())]
    assert at_k2[0] > start[0]  # arm 1 turned forward during period k+1


def test_plant_sees_zero_torque_until_operation_enabled(make) -> None:
    ctl = make()
    ctl.drain()
    ctl.nmt(NmtCommand.START)
    for cw in (SHUTDOWN, SWITCH_ON):
        ctl.rpdos(cw, (900, 900, 900, 900))
        ctl.sync()
        assert ctl.rig.plant.applied == [0.0] * 4
    ctl.rpdos(ENABLE_OP, (900, 0, 0, 0))
    ctl.sync()
    assert ctl.rig.plant.applied[0] == pytest.approx(900 * SCALING.nm_per_permille)


def test_malformed_frames_counted_and_never_applied(make) -> None:
    ctl = make()
    ctl.drain()
    ctl.enable()
    ctl.rpdos(ENABLE_OP, (100, 100, 100, 100))
    ctl.sync()
    good = ctl.rpdo[0].encode_raw(ENABLE_OP, 1900)
    ctl.send(0x201, good[:3])  # wrong DLC
    ctl.send(0x201, good + b"\x00\x00")  # wrong DLC
    ctl.send(0x204, b"", is_remote_frame=True)
    ctl.send(0x000, b"\x01")  # NMT with DLC 1
    ctl.send(0x000, bytes([0x33, 0]))  # unknown NMT command
    ctl.send(0x123, b"\x01\x02")  # nobody's frame: ignored, not rejected
    ctl.send(0x190, bytes(8))  # another party's frame (controller telemetry)
    ctl.rig.poll()
    msgs = ctl.sync()
    stats = ctl.rig.stats
    assert stats.rejected == {"dlc": 3, "remote_frame": 1, "nmt_command": 1}
    assert stats.ignored == 2
    assert [d.state.active_torque for d in ctl.rig.drives] == [100] * 4  # the last valid targets
    assert [decode_statusword(sw) for sw, _ in ctl.tpdo1(msgs)] == [PowerState.OPERATION_ENABLED] * 4
    assert ctl.rig.plant.applied == pytest.approx([100 * SCALING.nm_per_permille] * 4)
    t = ctl.rig.plant.state.t
    ctl.send(0x080, b"\x00")  # SYNC counter 0 is not valid (1..240)
    ctl.send(0x080, b"\x01\x02")  # SYNC with DLC 2
    ctl.rig.poll()
    assert ctl.drain() == []
    assert ctl.rig.plant.state.t == t  # no period passed
    assert stats.rejected["sync_counter"] == 1
    assert stats.rejected["dlc"] == 4


def test_rig_telemetry_every_nth_sync(make) -> None:
    ctl = make(telemetry_every=5)
    ctl.drain()
    ctl.enable()
    pos_codec, int_codec = ctl.ms.frame("RIG_POSITION"), ctl.ms.frame("RIG_INTERNAL")
    seen = []
    for k in range(4, 15):  # SYNC indices 4..14 (four SYNCs so far)
        state = ctl.rig.plant.state
        x, y, t = state.x, state.y, state.t
        norm = ctl.rig.plant.internal_torque_norm()
        ctl.rpdos(ENABLE_OP, (400, -300, 200, 100))
        msgs = ctl.sync()
        pos = [m for m in msgs if m.arbitration_id == pos_codec.frame_id]
        internal = [m for m in msgs if m.arbitration_id == int_codec.frame_id]
        assert len(pos) == len(internal)
        if pos:
            seen.append(k)
            p = pos_codec.decode(pos[0].data)
            assert p["x_true"] == pytest.approx(x, abs=1e-8)
            assert p["y_true"] == pytest.approx(y, abs=1e-8)
            i = int_codec.decode(internal[0].data)
            assert i["sim_time"] == pytest.approx(t, abs=1e-3)
            assert i["internal_torque"] == pytest.approx(norm, abs=1e-3)
            assert int(i["rig_flags"]) & RIG_FLAG_BITS["ideal_geometry"] == 0  # inaccurate robot
    assert seen == [5, 10]
    assert ctl.rig.plant.internal_torque_norm() > 0.1  # these torques do fight each other


def test_rpdo_watchdog_over_the_bus(make) -> None:
    ctl = make(drive_config=DriveConfig(rpdo_timeout_periods=4))
    ctl.drain()
    ctl.enable()
    ctl.rpdos(ENABLE_OP, (200, 200, 200, 200))
    ctl.sync()
    for _ in range(3):
        assert ctl.emcy(ctl.sync()) == []
    msgs = ctl.sync()  # the 4th period without RPDO1
    assert ctl.emcy(msgs) == [(EmcyCode.RPDO_TIMEOUT, 0x11, FaultDetail.RPDO_TIMEOUT, 4)] * 4
    assert ctl.rig.plant.applied == [0.0] * 4
    ctl.sync()
    ctl.rpdos(FAULT_RESET)
    msgs = ctl.sync()
    assert ctl.emcy(msgs) == [(0, 0, 0, 0)] * 4
    assert [decode_statusword(sw) for sw, _ in ctl.tpdo1(msgs)] == [PowerState.SWITCH_ON_DISABLED] * 4


def test_sync_loss_and_heartbeats_in_simulated_time(make) -> None:
    ctl = make(drive_config=DriveConfig(sync_timeout_periods=3))
    ctl.drain()
    ctl.enable()  # four SYNCs: t = 0 .. 3·Ts
    ts = ROBOT.period
    ctl.rig.on_time(4 * ts)
    ctl.rig.on_time(6.4 * ts)
    assert ctl.drain() == []
    ctl.rig.on_time(6.5 * ts)  # SYNCs due at 4, 5, 6 Ts missing
    msgs = ctl.drain()
    assert ctl.emcy(msgs) == [(EmcyCode.COMMUNICATION, 0x11, FaultDetail.SYNC_LOSS, 3)] * 4
    assert all(d.in_fault for d in ctl.rig.drives)
    ctl.rig.on_time(1.0)
    hb = sorted((m.arbitration_id, bytes(m.data)) for m in ctl.drain())
    assert hb == [(0x701, b"\x05"), (0x702, b"\x05"), (0x703, b"\x05"), (0x704, b"\x05"), (0x720, b"\x05")]


def test_nmt_addresses_single_nodes(make) -> None:
    ctl = make()
    ctl.drain()
    ctl.nmt(NmtCommand.START, 3)
    assert [d.state.nmt for d in ctl.rig.drives] == [NmtState.PRE_OPERATIONAL] * 2 + [
        NmtState.OPERATIONAL,
        NmtState.PRE_OPERATIONAL,
    ]
    # the frames of one batch go out together, the TPDO1 a controller waits for last (Rig.process_batch)
    assert [m.arbitration_id for m in ctl.sync()] == [0x283, 0x1A0, 0x2A0, 0x183]
    ctl.nmt(NmtCommand.RESET_NODE, 3)
    assert [(m.arbitration_id, bytes(m.data)) for m in ctl.drain()] == [(0x703, b"\x00")]
    ctl.nmt(NmtCommand.START, 0x20)  # the rig's own telemetry node: always operational
    ctl.nmt(NmtCommand.START, 0x10)  # somebody else
    assert not ctl.rig.stats.rejected


def test_plant_failure_faults_the_drives_and_the_rig_survives(make) -> None:
    ctl = make()
    ctl.drain()
    ctl.enable()
    push = (2000, 0, 0, 0)  # one arm at full torque drives the tool point out of the workspace
    emcys: list[tuple[int, ...]] = []
    for _ in range(2000):
        ctl.rpdos(ENABLE_OP, push)
        emcys += ctl.emcy(ctl.sync())
        if not ctl.rig.plant_alive:
            break
    stats = ctl.rig.stats
    assert stats.plant_fault is not None and "WorkspaceError" in stats.plant_fault
    assert [e[:3] for e in emcys] == [(EmcyCode.DEVICE_HARDWARE, 0x01, FaultDetail.PLANT)] * 4
    frozen = ctl.rig.plant.state.t, ctl.rig.plant.state.x
    for _ in range(3):
        ctl.rpdos(FAULT_RESET, push)
        msgs = ctl.sync()
        assert [decode_statusword(sw) for sw, _ in ctl.tpdo1(msgs)] == [PowerState.FAULT] * 4
    assert (ctl.rig.plant.state.t, ctl.rig.plant.state.x) == frozen
    state = ctl.rig.plant.state  # the last valid state, consistent with the pose the encoders report
    assert ctl.rig.plant.mechanism.inverse(state.x, state.y).q1 == ctl.rig.plant.drive_angles()
    assert ctl.rig.flags() & RIG_FLAG_BITS["plant_fault"]
    assert ctl.rig.flags() & RIG_FLAG_BITS["drive_fault"]


def test_close_is_idempotent_and_owns_bus(message_set: MessageSet, channel: str) -> None:
    with can.Bus(interface="virtual", channel=channel) as ctl_bus:
        rig_bus = can.Bus(interface="virtual", channel=channel)
        with Rig(ROBOT, rig_bus, message_set, owns_bus=True) as rig:
            assert rig.poll() == 0
        rig.close()
        assert rig.poll() == 0
        ctl_bus.send(can.Message(arbitration_id=0x80, data=b"\x01", is_extended_id=False))
        with pytest.raises(can.CanOperationError):
            rig_bus.send(can.Message(arbitration_id=0x80, data=b"\x01", is_extended_id=False))
        with can.Bus(interface="virtual", channel=channel) as other:
            rig2 = Rig(ROBOT, other, message_set)  # owns_bus=False: close leaves the bus open
            rig2.close()
            other.send(can.Message(arbitration_id=0x80, data=b"\x01", is_extended_id=False))


def test_dbc_and_robot_scaling_must_agree(message_set: MessageSet, channel: str) -> None:
    other = replace(ROBOT, drive=DriveScaling(40.0, 4096, 0.5, 1.0))
    with (
        can.Bus(interface="virtual", channel=channel) as bus,
        pytest.raises(ValueError, match="position_actual"),
    ):
        Rig(other, bus, message_set)


# ---------------------------------------------------------------------------- SocketCAN

_SOCKETCAN_OK, _SOCKETCAN_WHY = socketcan_available("vcan0")


@pytest.mark.socketcan
@pytest.mark.skipif(not _SOCKETCAN_OK, reason=f"SocketCAN vcan0 not usable: {_SOCKETCAN_WHY}")
def test_sync_to_tpdo1_on_vcan0(message_set: MessageSet) -> None:
    with (
        can.Bus(interface="socketcan", channel="vcan0") as rig_bus,
        can.Bus(interface="socketcan", channel="vcan0") as ctl_bus,
        Rig(ROBOT, rig_bus, message_set) as rig,
    ):
        sync_to_tpdo1(Controller(ctl_bus, rig, message_set, wait=0.5))  # the kernel delivers asynchronously


def sync_to_tpdo1(ctl: Controller) -> None:
    """NMT start, one SYNC: four TPDO1 with the plant's positions (any bus; waits as ctl.wait says)."""
    _drain_until(ctl.bus, 0, ctl.wait / 10)  # boot-up heartbeats
    ctl.nmt(NmtCommand.START)
    angles = ctl.rig.plant.drive_angles()
    ctl.send(0x080, b"\x01")
    ctl.rig.poll(ctl.wait)
    msgs = _drain_until(ctl.bus, 4, max(ctl.wait, 0.01))
    assert_positions_match(ctl, msgs, angles)
    assert ctl.rig.stats.syncs == 1
    assert [decode_statusword(sw) for sw, _ in ctl.tpdo1(msgs)] == [PowerState.SWITCH_ON_DISABLED] * 4


def test_sync_to_tpdo1_scenario_on_virtual(make) -> None:
    """The SocketCAN scenario below, on the in-process bus (so its code runs everywhere)."""
    sync_to_tpdo1(make())


def _drain_until(bus: can.BusABC, tpdo1: int, timeout: float) -> list[can.Message]:
    """Frames until ``tpdo1`` TPDO1s have arrived (or nothing comes for ``timeout`` s)."""
    out: list[can.Message] = []
    while (msg := bus.recv(timeout)) is not None:
        out.append(msg)
        if tpdo1 and sum(0x181 <= m.arbitration_id <= 0x184 for m in out) >= tpdo1:
            break
    return out


# ---------------------------------------------------------------------------- fault-injection hooks


def test_rejections_are_logged_with_reason_in_a_bounded_log(make) -> None:
    from redpar_hil.rig.rig import REJECTION_LOG_LENGTH

    ctl = make()
    ctl.drain()
    ctl.enable()
    ctl.send(0x202, b"\x0f\x00\x01")  # wrong DLC
    ctl.rig.poll()
    (entry,) = ctl.rig.stats.rejection_log
    assert (entry.arbitration_id, entry.data, entry.reason) == (0x202, b"\x0f\x00\x01", "dlc")
    assert "0x202" in str(entry) and "dlc" in str(entry)
    for _ in range(REJECTION_LOG_LENGTH + 20):
        ctl.send(0x203, b"\x0f\x00")
    ctl.send(0x000, bytes([0x33, 0]))  # unknown NMT command: the most recent entry
    ctl.rig.poll()
    log = ctl.rig.stats.rejection_log
    assert len(log) == REJECTION_LOG_LENGTH  # the most recent ones
    assert all(e.arbitration_id == 0x203 for e in list(log)[:-1]) and log[-1].reason == "nmt_command"
    assert ctl.rig.stats.rejected == {"dlc": REJECTION_LOG_LENGTH + 21, "nmt_command": 1}


def test_plant_coasts_with_the_held_torques_while_sync_is_missing(message_set, channel) -> None:
    """Without SYNC the mechanism keeps moving: a missed SYNC period is integrated with the torques
    the drives hold, exactly as if the SYNC had come with the same targets."""
    ts = ROBOT.period
    with (
        can.Bus(interface="virtual", channel=channel + "a") as ra,
        can.Bus(interface="virtual", channel=channel + "a") as ca,
        can.Bus(interface="virtual", channel=channel + "b") as rb,
        can.Bus(interface="virtual", channel=channel + "b") as cb,
    ):
        with_sync = Controller(ca, Rig(ROBOT, ra, message_set), message_set)
        without = Controller(cb, Rig(ROBOT, rb, message_set), message_set)
        for ctl in (with_sync, without):
            ctl.drain()
            ctl.enable()  # SYNCs 0..3
            ctl.rpdos(ENABLE_OP, (600, -400, 300, 200))
            ctl.rig.on_time(4 * ts)
            ctl.sync()  # SYNC 4: the torques act from here
            ctl.rpdos(ENABLE_OP, (600, -400, 300, 200))
        with_sync.rig.on_time(5 * ts)
        with_sync.sync()  # SYNC 5 with the same targets
        with_sync.rig.on_time(6 * ts)
        without.rig.on_time(5 * ts)  # SYNC 5 is not overdue yet: nothing moves
        assert without.rig.stats.coasted == 0
        without.rig.on_time(6 * ts)  # SYNC 5 overdue by a period: the plant coasts over [5, 6]·Ts
        assert without.rig.stats.coasted == 1
        a, b = with_sync.rig.plant.state, without.rig.plant.state
        assert (b.x, b.y, b.vx, b.vy) == (a.x, a.y, a.vx, a.vy)
        assert math.hypot(b.vx, b.vy) > 0  # it did move
        assert without.rig.drives[0].state.counters.syncs == 5  # the drives latched nothing
        msgs = without.sync()  # the next SYNC is stamped t = 6·Ts and steps on from there
        assert len(without.tpdo1(msgs)) == 4
        assert without.rig.plant.state.t == pytest.approx(7 * ts)
        assert without.rig.now == pytest.approx(6 * ts)


def test_offline_drive_gets_nothing_and_sends_nothing(make) -> None:
    ctl = make(drive_config=DriveConfig(sync_timeout_periods=3))
    ctl.drain()
    ctl.enable()
    ctl.rpdos(ENABLE_OP, (100, 200, 300, 400))
    ctl.sync()
    ctl.rig.set_drive_offline(1, True)
    assert ctl.rig.drives[1].hooks.offline
    ctl.rpdos(ENABLE_OP, (100, 999, 300, 400))  # drive 2 does not get its RPDO1
    msgs = ctl.sync()
    assert {m.arbitration_id for m in msgs} & {0x182, 0x282, 0x82} == set()
    assert len([m for m in msgs if m.arbitration_id in (0x181, 0x183, 0x184)]) == 3
    assert ctl.rig.stats.rx_blocked == 1
    assert ctl.rig.drives[1].state.active_torque == 200  # holds the last target it got
    ts = ROBOT.period
    emcys = []
    for k in range(6, 10):  # SYNCs go on for the others; the offline drive's SYNC watchdog trips
        ctl.rig.on_time(k * ts)
        ctl.rpdos(ENABLE_OP, (100, 200, 300, 400))
        emcys += ctl.emcy(ctl.sync())
    assert ctl.rig.drives[1].in_fault and ctl.rig.drives[1].state.active_torque == 0
    assert ctl.rig.drives[1].state.counters.sync_timeouts == 1
    assert emcys == []  # its EMCY could not go out
    assert not any(d.in_fault for i, d in enumerate(ctl.rig.drives) if i != 1)
    assert ctl.rig.stats.tx_blocked >= 1
    ctl.rig.set_drive_offline(1, False)
    ctl.rig.on_time(1.0)  # heartbeats again from every node
    assert 0x702 in {m.arbitration_id for m in ctl.drain()}


def test_tx_and_rx_filters_see_every_frame(make) -> None:
    ctl = make()
    ctl.drain()
    ctl.enable()
    ctl.rig.rx_filter = lambda msg: msg.arbitration_id != 0x080  # the rig hears no SYNC
    assert ctl.sync() == []
    assert ctl.rig.stats.rx_blocked == 1
    ctl.rig.rx_filter = None
    seen: list[int] = []

    def tx(frames: list[tuple[int, bytes]]) -> list[tuple[int, bytes]]:
        seen.extend(fid for fid, _ in frames)
        return [f for f in frames if f[0] != 0x183]

    ctl.rig.tx_filter = tx
    msgs = ctl.sync()
    assert 0x183 in seen and 0x183 not in {m.arbitration_id for m in msgs}
    ctl.rig.transmit([(0x183, bytes(6))])  # transmit() bypasses the filter
    assert [m.arbitration_id for m in ctl.drain()] == [0x183]


def test_drive_fault_sends_the_emcy_code_and_cuts_the_torque(make) -> None:
    ctl = make()
    ctl.drain()
    ctl.enable()
    ctl.rpdos(ENABLE_OP, (500, 500, 500, 500))
    ctl.sync()
    ctl.rig.drive_fault(2, 0x7300, 42)
    assert ctl.emcy(ctl.drain()) == [(0x7300, 0x01, FaultDetail.INJECTED, 42)]
    assert ctl.rig.drives[2].state.active_torque == 0
    assert ctl.rig.arm_torques()[2] == 0.0 and ctl.rig.arm_torques()[0] != 0.0


def test_another_nodes_nmt_is_counted_as_ignored(make) -> None:
    ctl = make()
    ctl.drain()
    before = ctl.rig.stats.ignored
    ctl.nmt(NmtCommand.STOP, 0x55)  # somebody else's node: not ours to act on, nor to reject
    ctl.nmt(0x33, 0x10)  # even with a command the drives would refuse
    assert ctl.rig.stats.ignored == before + 2
    assert not ctl.rig.stats.rejected
    assert all(d.state.nmt is NmtState.PRE_OPERATIONAL for d in ctl.rig.drives)
