"""Monitor model and dashboard: frames from the real codec, numbers checked in the snapshot and on screen."""

from __future__ import annotations

import io
import math
import os
import pickle
import signal
import threading
import uuid
from dataclasses import FrozenInstanceError

import can
import pytest
from rich.console import Console

from firmware_model.codec import MessageSet
from firmware_model.projection import unproductive
from redpar_hil.config import load_robot
from redpar_hil.ui.dashboard import DashboardProcess, render, run_monitor, sparkline, torque_bar
from redpar_hil.ui.monitor import EXTENDED_FLAG, MonitorModel, MonitorSnapshot, frame_bits_worst_case
from redpar_hil.wire.busload import frame_bits

TORQUES = (100, -250, 0, 2000)  # ‰ of rated motor torque -> 2, -5, 0, 40 N·m at the arm
S_CHANNELS = (1.234, -0.5, 0.25, 2.0)  # N·m arm side
STATUS_OPERATION_ENABLED = 0x0027
TS = 0.002


Frame = tuple[float, int, bytes]


def _frame(ms: MessageSet, name: str, t: float, *raw: int, **phys: float | str) -> Frame:
    codec = ms.frame(name)
    data = codec.encode(phys) if phys else codec.encode_raw(*raw)
    return (t, codec.frame_id, data)


def _period(
    ms: MessageSet, k: int, t: float, *, telemetry: bool, skip_tpdo: int | None = None
) -> list[Frame]:
    """One control period as the wire carries it: SYNC, four TPDO1, four RPDO1, telemetry every 20th."""
    out = [_frame(ms, "SYNC", t, k % 240 + 1)]
    for i in range(4):
        if i != skip_tpdo:
            out.append(_frame(ms, f"TPDO1_DRIVE{i + 1}", t, STATUS_OPERATION_ENABLED, 1000 * (i + 1)))
    for i, tq in enumerate(TORQUES):
        out.append(_frame(ms, f"RPDO1_DRIVE{i + 1}", t, 0x000F, tq))
    if telemetry:
        out += [
            _frame(ms, "CTRL_SCHANNEL", t, **{f"s_channel_{i + 1}": v for i, v in enumerate(S_CHANNELS)}),
            _frame(ms, "CTRL_TRACKING", t, x_des=0.01, y_des=-0.02, err_x=12.5e-6, err_y=0.0),
            _frame(
                ms,
                "CTRL_STATUS",
                t,
                state="running",
                law="decentralized",
                overruns=3,
                s_unproductive=0.123,
                cycle=k % 65536,
            ),
            _frame(ms, "RIG_POSITION", t, x_true=0.01 - 4e-6, y_true=-0.02 + 3e-6),  # error (4, -3) µm
            _frame(ms, "RIG_INTERNAL", t, internal_torque=1.5, sim_time=k * TS, rig_flags=0),
        ]
    return out


def _stream(ms: MessageSet, periods: int, t0: float = 1000.0, wall_per_period: float = TS) -> list[Frame]:
    frames: list[Frame] = []
    for k in range(periods):
        frames += _period(ms, k, t0 + k * wall_per_period, telemetry=k % 20 == 0)
    return frames


@pytest.fixture(scope="module")
def model_fed(message_set: MessageSet) -> tuple[MonitorModel, MonitorSnapshot]:
    model = MonitorModel(message_set, bus_load=0.45)
    for t, fid, data in _stream(message_set, 1000):
        model.feed(t, fid, data)
    return model, model.snapshot()


def test_snapshot_numbers(model_fed: tuple[MonitorModel, MonitorSnapshot]) -> None:
    _, snap = model_fed
    assert [d.torque_permille for d in snap.drives] == list(TORQUES)
    assert [d.torque_nm for d in snap.drives] == pytest.approx([2.0, -5.0, 0.0, 40.0])
    assert [d.torque_limited for d in snap.drives] == [False, False, False, True]
    assert snap.torque_limit_nm == pytest.approx(40.0)
    assert [d.state for d in snap.drives] == ["OPERATION_ENABLED"] * 4
    assert [d.controlword for d in snap.drives] == [0x000F] * 4
    assert [d.position_inc for d in snap.drives] == [1000, 2000, 3000, 4000]
    assert snap.drives[0].angle_rad == pytest.approx(1000 * 2 * math.pi / 655_360)
    assert [d.s_channel for d in snap.drives] == pytest.approx(S_CHANNELS)
    assert (snap.controller_state, snap.law, snap.overruns) == ("running", "decentralized", 3)
    assert snap.s_unproductive == pytest.approx(0.123)
    assert (snap.x_des, snap.y_des) == pytest.approx((0.01, -0.02))
    assert snap.err_ctrl_um == pytest.approx(12.5)
    assert (snap.err_ctrl_max_um, snap.err_ctrl_rms_um) == pytest.approx((12.5, 12.5))
    assert (snap.x_est, snap.y_est) == pytest.approx((0.01 - 12.5e-6, -0.02))
    assert (snap.err_true_x_um, snap.err_true_y_um, snap.err_true_um) == pytest.approx((4.0, -3.0, 5.0))
    assert (snap.err_true_max_um, snap.err_true_rms_um) == pytest.approx((5.0, 5.0))
    assert snap.err_true_samples == 50
    assert snap.internal_torque == pytest.approx(1.5)
    assert snap.sim_time == pytest.approx(980 * TS)
    assert snap.real_time_factor == pytest.approx(1.0)
    assert snap.real_time_factor_mean == pytest.approx(1.0)
    assert (snap.frames_total, snap.bad_frames, snap.unknown_frames, snap.missing_tpdo1) == (
        1000 * 9 + 50 * 5,
        0,
        0,
        0,
    )
    assert snap.syncs == 1000
    assert snap.bus_load_configured == 0.45


def test_rates_and_observed_bus_load(model_fed: tuple[MonitorModel, MonitorSnapshot]) -> None:
    _, snap = model_fed
    # the last second before the newest frame: 500 periods of SYNC + 4 TPDO1 + 4 RPDO1, 25 telemetry sets
    assert snap.frames_per_s == pytest.approx(500 * 9 + 25 * 5, rel=0.01)
    bits_per_period = frame_bits(1) + 4 * frame_bits(6) + 4 * frame_bits(4)
    expected = (500 * bits_per_period + 25 * 5 * frame_bits(8)) / 1e6
    assert snap.bus_load_observed == pytest.approx(expected, rel=0.01)
    assert [frame_bits_worst_case(n) for n in range(9)] == [frame_bits(n) for n in range(9)]
    assert frame_bits_worst_case(8, True) == frame_bits(8, extended=True)


def test_silent_bus_rates_drop_with_wall_time(model_fed: tuple[MonitorModel, MonitorSnapshot]) -> None:
    model, _ = model_fed
    later = model.snapshot(wall_time=(model.last_timestamp or 0.0) + 5.0)
    assert later.frames_per_s == 0.0 and later.bus_load_observed == 0.0


def test_trends_are_ring_buffers_of_trend_seconds(message_set: MessageSet) -> None:
    model = MonitorModel(message_set, trend_seconds=2.0)  # telemetry every 20 x 2 ms: 50 samples
    ich = message_set.frame("CTRL_SCHANNEL")
    for k in range(120):
        model.feed(k * 0.04, ich.frame_id, ich.encode_raw(k, 0, 0, -k))
    raw = model.trends()
    assert raw["s_channel_1"].maxlen == 50 and len(raw["s_channel_1"]) == 50
    assert raw["s_channel_1"][-1] == pytest.approx(119 * 0.002) and raw["s_channel_1"][0] == pytest.approx(
        70 * 0.002
    )
    snap = model.snapshot()
    trend = snap.drives[0].s_trend
    assert len(trend) <= 48 + 1 and trend[-1] == pytest.approx(119 * 0.002, abs=0.002)
    assert trend == tuple(sorted(trend))  # a rising ramp stays rising through the block means
    assert snap.drives[3].s_trend == tuple(sorted(snap.drives[3].s_trend, reverse=True))


def test_per_drive_split_matches_eq_11(model_fed: tuple[MonitorModel, MonitorSnapshot]) -> None:
    _, snap = model_fed
    mech = load_robot().nominal_mechanism()
    assert snap.x_est is not None and snap.y_est is not None
    r1 = mech.r1(mech.inverse(snap.x_est, snap.y_est))
    expected = unproductive(r1, [d.s_channel or 0.0 for d in snap.drives])
    assert [d.s_unproductive for d in snap.drives] == pytest.approx(expected)
    for d in snap.drives:
        assert d.s_productive is not None and d.s_unproductive is not None and d.s_channel is not None
        assert d.s_productive + d.s_unproductive == pytest.approx(d.s_channel)
    assert snap.s_unproductive_split_norm == pytest.approx(math.sqrt(sum(v * v for v in expected)))


def test_split_can_be_disabled(message_set: MessageSet) -> None:
    model = MonitorModel(message_set, split=False)
    for t, fid, data in _stream(message_set, 1):
        model.feed(t, fid, data)
    snap = model.snapshot()
    assert snap.drives[0].s_channel == pytest.approx(1.234)
    assert snap.drives[0].s_unproductive is None and snap.s_unproductive_split_norm is None


def test_render_shows_the_stream(model_fed: tuple[MonitorModel, MonitorSnapshot]) -> None:
    _, snap = model_fed
    console = Console(record=True, width=100)
    console.print(render(snap))
    text = console.export_text()
    lines = text.splitlines()
    assert len(lines) <= 30 and max(len(line) for line in lines) <= 100
    for shown in ("+2.00", "-5.00", "+0.00", "+40.00"):  # commanded torques, N·m arm side
        assert shown in text
    for shown in ("+1.234", "-0.500", "+0.250", "+2.000"):  # S-channels, N·m
        assert shown in text
    assert "12.5" in text  # controller tracking error, µm
    assert "5.0" in text  # true tracking error, µm
    assert "10.000" in text and "-20.000" in text  # desired tool point, mm
    assert "op enabled" in text and "running" in text and "decentralized" in text
    assert "0.123" in text and "1.500" in text  # unproductive norm, internal torque (N·m)
    assert "45.0" in text  # configured bus load (%)
    for unit in ("(N·m)", "(mm)", "(µm)", "(rad)", " %", "kbit/s", "frames/s"):  # angles in SI, as the rest
        assert unit in text


def test_render_before_any_frame(message_set: MessageSet) -> None:
    console = Console(record=True, width=100)
    console.print(render(MonitorModel(message_set).snapshot()))
    console.print(render(None))
    text = console.export_text()
    assert "—" in text and "waiting for frames" in text


def test_bad_dlc_and_unknown_ids_are_counted(message_set: MessageSet) -> None:
    model = MonitorModel(message_set)
    tpdo1 = message_set.frame("TPDO1_DRIVE1")
    model.feed(0.0, tpdo1.frame_id, tpdo1.encode_raw(STATUS_OPERATION_ENABLED, 5)[:4])  # DLC 4, not 6
    model.feed(0.001, message_set.frame("CTRL_SCHANNEL").frame_id, b"\x00" * 9)
    model.feed(0.002, 0x555, b"\x01\x02")
    model.feed(0.003, 0x555, b"")
    model.feed(0.004, 0x181 | EXTENDED_FLAG, tpdo1.encode_raw(STATUS_OPERATION_ENABLED, 5))  # 29-bit 0x181
    model.count_bad(0.005)  # an error frame
    snap = model.snapshot()
    assert (snap.bad_frames, snap.unknown_frames, snap.frames_total) == (3, 3, 6)
    assert snap.unknown_ids == (0x555, 0x181 | EXTENDED_FLAG)
    assert snap.drives[0].state is None and snap.drives[0].position_inc is None  # bad frame not applied
    console = Console(record=True, width=100)
    console.print(render(snap))
    text = console.export_text()
    assert "bad 3" in text and "unknown 3" in text and "0x555" in text


def test_missing_tpdo1_after_sync_is_counted(message_set: MessageSet) -> None:
    model = MonitorModel(message_set)
    frames = _period(message_set, 0, 0.0, telemetry=False)
    frames += _period(message_set, 1, TS, telemetry=False, skip_tpdo=2)  # drive 3 silent in period 1
    frames += _period(message_set, 2, 2 * TS, telemetry=False)
    frames += _period(message_set, 3, 3 * TS, telemetry=False, skip_tpdo=0)  # period 3 not yet closed
    for frame in frames:
        model.feed(*frame)
    assert model.snapshot().missing_tpdo1 == 1
    model.feed(*_frame(message_set, "SYNC", 4 * TS, 5))
    assert model.snapshot().missing_tpdo1 == 2


def test_the_boot_ups_sdo_periods_are_neither_unknown_frames_nor_missing_feedback(
    message_set: MessageSet,
) -> None:
    """During the controller's boot-up the drives are pre-operational: SYNCs go unanswered and the SDO
    channels (0x600/0x580 + node, not in the DBC) carry the configuration. Neither is a fault - also
    while the controller's and the rig's own nodes are operational already (they owe no TPDO1)."""
    model = MonitorModel(message_set)
    for node in ("CONTROLLER", "RIG"):
        model.feed(*_frame(message_set, f"HEARTBEAT_{node}", 0.0, 5))  # 5: operational
    for node in range(1, 5):
        model.feed(*_frame(message_set, f"HEARTBEAT_DRIVE{node}", 0.0, 127))  # 127: pre-operational
    for k in range(3):
        model.feed(*_frame(message_set, "SYNC", k * TS, k + 1))
        for node in range(1, 5):
            model.feed(k * TS, 0x600 + node, bytes([0x40, 0x18, 0x10, 0x01, 0, 0, 0, 0]))
            model.feed(k * TS, 0x580 + node, bytes([0x43, 0x18, 0x10, 0x01, 0x4C, 0x48, 0x50, 0x52]))
    snap = model.snapshot()
    assert (snap.unknown_frames, snap.missing_tpdo1, snap.bad_frames) == (0, 0, 0)
    for frame in _period(message_set, 3, 3 * TS, telemetry=False) + _period(
        message_set, 4, 4 * TS, telemetry=False, skip_tpdo=1
    ):
        model.feed(*frame)
    model.feed(*_frame(message_set, "SYNC", 5 * TS, 6))
    assert model.snapshot().missing_tpdo1 == 1  # once the drives run, a missing TPDO1 counts again


def test_reset_forgets_and_keeps_working(message_set: MessageSet) -> None:
    model = MonitorModel(message_set)
    for frame in _stream(message_set, 21):
        model.feed(*frame)
    model.reset()
    empty = model.snapshot()
    assert empty.frames_total == 0 and empty.drives[1].torque_nm is None and empty.s_unproductive is None
    for frame in _stream(message_set, 1):
        model.feed(*frame)
    snap = model.snapshot()
    assert snap.drives[1].torque_nm == pytest.approx(-5.0) and snap.err_ctrl_um == pytest.approx(12.5)
    assert snap.drives[0].s_channel == pytest.approx(1.234) and snap.syncs == 1


def test_emcy_and_heartbeat(message_set: MessageSet) -> None:
    model = MonitorModel(message_set)
    model.feed(*_frame(message_set, "EMCY_DRIVE3", 0.0, 0x2310, 0x02, 0, 1234))
    model.feed(*_frame(message_set, "HEARTBEAT_DRIVE1", 0.0, 5))
    model.feed(*_frame(message_set, "HEARTBEAT_CONTROLLER", 0.0, 127))
    model.feed(*_frame(message_set, "TPDO1_DRIVE2", 0.0, 0x0008, 0))  # fault
    snap = model.snapshot()
    d3 = snap.drives[2]
    assert (d3.emcy_code, d3.emcy_name, d3.emcy_register) == (0x2310, "overcurrent_torque_limit", 2)
    assert snap.drives[0].nmt_state == "operational"
    # drive 2 sent no heartbeat yet, but a TPDO1: PDOs come from operational nodes only
    expected = {"DRIVE1": "operational", "CONTROLLER": "pre_operational", "DRIVE2": "operational"}
    assert dict(snap.nmt) == expected
    assert snap.drives[1].state == "FAULT"
    console = Console(record=True, width=100)
    console.print(render(snap))
    text = console.export_text()
    assert "2310" in text and "overcurrent_torque_limit" in text and "FAULT" in text
    assert "d1:op" in text  # NMT states, short: drive1 operational


def test_snapshot_is_frozen_and_picklable(model_fed: tuple[MonitorModel, MonitorSnapshot]) -> None:
    _, snap = model_fed
    blob = pickle.dumps(snap, protocol=pickle.HIGHEST_PROTOCOL)
    assert pickle.loads(blob) == snap
    assert len(blob) < 16_000  # small enough for one pipe write
    with pytest.raises(FrozenInstanceError):
        snap.frames_total = 0  # type: ignore[misc]


def test_real_time_factor_of_a_slow_run(message_set: MessageSet) -> None:
    model = MonitorModel(message_set)
    for t, fid, data in _stream(message_set, 400, wall_per_period=2 * TS):  # half real time
        model.feed(t, fid, data)
    assert model.snapshot().real_time_factor == pytest.approx(0.5)


def test_sparkline_and_bar() -> None:
    assert sparkline([0, 1, 2, 3, 4, 5, 6, 7]) == "▁▂▃▄▅▆▇█"
    assert sparkline([2.0] * 5) == "▄▄▄▄▄" and sparkline([]) == ""
    assert len(sparkline(list(range(100)), 10)) == 10
    assert torque_bar(-5.0, 40.0).plain == "       █│        "
    assert torque_bar(40.0, 40.0).plain == "        │████████"
    assert torque_bar(None, 40.0).plain == "        ┆        "


@pytest.fixture
def channel() -> str:
    return f"test-dashboard-{uuid.uuid4().hex[:8]}"


def test_run_monitor_on_a_virtual_bus(message_set: MessageSet, channel: str) -> None:
    frames = _stream(message_set, 40)
    with (
        can.Bus(interface="virtual", channel=channel) as rx,
        can.Bus(interface="virtual", channel=channel) as tx,
    ):
        for _, fid, data in frames:
            tx.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x181, data=b"\x00", is_extended_id=False))  # bad DLC
        tx.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))  # unknown
        out = io.StringIO()
        model = MonitorModel(message_set)
        taken = len(frames) + 2
        # until it has taken every frame (stop_after only bounds a hang: how long the frames take to
        # drain is the machine's, not the test's)
        stop = lambda: model.frames_total >= taken  # noqa: E731
        snap = run_monitor(
            rx, message_set, stop_after=600, stop=stop, model=model, console=Console(file=out, width=100)
        )
    assert snap.frames_total == taken
    assert (snap.bad_frames, snap.unknown_frames, snap.syncs) == (1, 1, 40)
    assert [d.torque_nm for d in snap.drives] == pytest.approx([2.0, -5.0, 0.0, 40.0])
    assert snap.err_ctrl_um == pytest.approx(12.5)
    text = out.getvalue()
    assert "-5.00" in text and "+1.234" in text and "12.5" in text


def test_run_monitor_without_dashboard(message_set: MessageSet, channel: str) -> None:
    with (
        can.Bus(interface="virtual", channel=channel) as rx,
        can.Bus(interface="virtual", channel=channel) as tx,
    ):
        tx.send(can.Message(arbitration_id=0x80, data=b"\x01", is_extended_id=False))
        model = MonitorModel(message_set)
        snap = run_monitor(
            rx,
            message_set,
            stop_after=600,
            stop=lambda: model.frames_total >= 1,
            model=model,
            dashboard=False,
        )
    assert snap.syncs == 1 and snap.frames_total == 1


class _CtrlCAfterEachFrame(MonitorModel):
    """The real model, and Ctrl-C pressed as soon as a frame has been taken: a point in the run
    the test chooses, not one a timer on a loaded machine lands on."""

    def feed(self, timestamp: float, frame_id: int, data: bytes | bytearray | memoryview) -> None:
        super().feed(timestamp, frame_id, data)
        signal.raise_signal(signal.SIGINT)


def test_run_monitor_stops_cleanly_on_ctrl_c(message_set: MessageSet, channel: str) -> None:
    """Ctrl-C ends the monitor with the snapshot of what it took (stop_after, 600 s, only bounds a hang)."""
    with (
        can.Bus(interface="virtual", channel=channel) as rx,
        can.Bus(interface="virtual", channel=channel) as tx,
    ):
        tx.send(can.Message(arbitration_id=0x80, data=b"\x01", is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x80, data=b"\x02", is_extended_id=False))
        out = io.StringIO()
        model = _CtrlCAfterEachFrame(message_set)
        snap = run_monitor(rx, message_set, stop_after=600, model=model, console=Console(file=out, width=100))
    assert snap.syncs == 1 and snap.frames_total == 1  # the second SYNC was never taken


def test_dashboard_process_smoke(
    model_fed: tuple[MonitorModel, MonitorSnapshot], capfd: pytest.CaptureFixture[str]
) -> None:
    """The render child is fed without the caller ever waiting for it: with the child stopped
    (SIGSTOP: it takes nothing) a flood of updates still returns, one snapshot in the pipe and every
    other dropped.  No timing is asserted (a loaded machine may pause either process at any time);
    the timeouts are generous bounds on a hang."""
    _, snap = model_fed
    dash = DashboardProcess(width=100, join_timeout=60.0, ready_timeout=120.0, terminal_only=False)
    assert not dash.due() and dash.update(snap) is False  # not started: nothing sent
    assert not dash.ready
    with dash:
        assert dash.running and dash.ready  # start() returned once the child had drawn its first frame
        assert dash.due()
        assert dash.update(snap) is True
        dash.min_interval = 3600.0
        assert dash.update(snap) is False and not dash.due()  # rate-limited (not counted as dropped)
        dash.min_interval = 0.0  # flood it: whatever the child does, no call may wait for it
        child = dash._process.pid
        flood = threading.Thread(target=lambda: [dash.update(snap) for _ in range(200)])
        os.kill(child, signal.SIGSTOP)
        try:
            flood.start()
            flood.join(120.0)
            assert not flood.is_alive(), "update() waited for a stopped child"
        finally:
            os.kill(child, signal.SIGCONT)
            flood.join()
        assert dash.sent + dash.dropped == 201
        assert dash.sent <= 2  # into an empty pipe only: at most one more while the child was stopped
        dash.stop(final=snap)
        dash.stop()  # idempotent
    assert not dash.running
    assert dash.update(snap) is False  # after stop: dropped, no error
    out = capfd.readouterr().out
    assert "-5.00" in out and "+1.234" in out  # the child's last frame
