"""Bus factory: real python-can virtual buses, settings precedence, one-line open errors."""

from __future__ import annotations

import threading
import uuid
from pathlib import Path

import can
import pytest
from can.interfaces import virtual

from redpar_hil.wire.bus import (
    DEFAULT_BITRATE,
    DEFAULT_SOCKETCAN_CHANNEL,
    DEFAULT_VIRTUAL_CHANNEL,
    SYS_CLASS_NET,
    BusOpenError,
    BusSettings,
    data_frame,
    frame_sender,
    open_bus,
    python_can_settings,
    resolve_bus_settings,
    socketcan_available,
)

CAN_ENV = ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG")


@pytest.fixture
def channel() -> str:
    """A virtual channel name no other test uses."""
    return f"test-{uuid.uuid4().hex[:8]}"


@pytest.fixture
def no_can_config(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    """Clear python-can's environment and in-process config; return an empty config file to use instead
    of ~/.canrc."""
    for var in CAN_ENV:
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(can, "rc", {})
    empty = tmp_path / "empty.canrc"
    empty.write_text("")
    return empty


def test_virtual_bus_exchanges_a_frame(channel: str) -> None:
    settings = BusSettings(interface="virtual", channel=channel)
    with open_bus(settings) as a, open_bus(settings) as b:
        assert len(virtual.channels[channel]) == 2
        a.send(can.Message(arbitration_id=0x181, data=bytes.fromhex("3706feffffff"), is_extended_id=False))
        msg = b.recv(timeout=1.0)
        assert msg is not None
        assert (msg.arbitration_id, bytes(msg.data), msg.is_extended_id) == (
            0x181,
            bytes.fromhex("3706feffffff"),
            False,
        )
        assert a.recv(timeout=0.0) is None  # no echo without receive_own_messages
    assert channel not in virtual.channels  # both handles shut down by the context managers


FIELDS = (
    "arbitration_id",
    "is_extended_id",
    "is_remote_frame",
    "is_error_frame",
    "channel",
    "dlc",
    "data",
    "is_fd",
    "is_rx",
    "bitrate_switch",
    "error_state_indicator",
)


@pytest.mark.parametrize(
    "frame",
    [
        can.Message(arbitration_id=0x181, data=bytes.fromhex("3706feffffff"), is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDE, data=b"\x01\x02", is_extended_id=True),
        can.Message(arbitration_id=0x701, is_remote_frame=True, dlc=1, is_extended_id=False),
        can.Message(is_error_frame=True, data=b"\x00" * 8),
        can.Message(arbitration_id=0x123, data=bytes(range(12)), is_fd=True, bitrate_switch=True),
    ],
)
def test_fast_virtual_bus_delivers_what_python_cans_deep_copy_delivers(channel: str, frame) -> None:
    """open_bus's virtual bus builds each receiver's copy directly: every field as python-can's
    VirtualBus delivers it, an independent buffer, and it talks to stock virtual buses."""
    settings = BusSettings(interface="virtual", channel=channel)
    with (
        open_bus(settings, receive_own_messages=True) as fast,
        can.Bus(interface="virtual", channel=channel, receive_own_messages=True) as stock,
    ):
        sent = can.Message(**{f: getattr(frame, f) for f in FIELDS if f != "channel"})
        fast.send(sent)
        via_fast = [fast.recv(1.0), stock.recv(1.0)]
        stock.send(sent)
        via_stock = [fast.recv(1.0), stock.recv(1.0)]
        if not frame.is_remote_frame:
            sent.data[0] ^= 0xFF  # the receivers' copies do not share the sender's buffer
        # the sender's own echo against the other's, the received frame against the other's
        for a, b in zip(via_fast, reversed(via_stock), strict=True):
            assert a is not None and b is not None
            assert {f: getattr(a, f) for f in FIELDS} == {f: getattr(b, f) for f in FIELDS}
            assert a.data is not sent.data
        assert via_fast[0].is_rx is False and via_fast[1].is_rx is True  # own echo vs received
        for name in can.Message.__slots__:  # every slot set, also one a newer python-can adds
            assert name == "__weakref__" or hasattr(via_fast[1], name)


def test_fast_virtual_bus_keeps_filters_bounded_queues_and_blocking_recv(channel: str) -> None:
    """The fast paths of open_bus's virtual bus leave python-can's semantics alone: software filters
    still filter, a bounded rx queue still reports Full, a blocking recv wakes for a frame sent from
    another thread, and an empty poll returns None."""
    settings = BusSettings(interface="virtual", channel=channel)
    with open_bus(settings) as tx, open_bus(settings) as rx:
        assert rx.recv(0.0) is None and rx.recv(0.01) is None
        rx.set_filters([{"can_id": 0x181, "can_mask": 0x7FF, "extended": False}])
        for fid in (0x182, 0x181):
            tx.send(can.Message(arbitration_id=fid, data=b"\x01", is_extended_id=False))
        got = rx.recv(1.0)
        assert got is not None and got.arbitration_id == 0x181
        assert rx.recv(0.0) is None
        rx.set_filters(None)
        timer = threading.Timer(0.05, tx.send, [can.Message(arbitration_id=0x080, is_extended_id=False)])
        timer.start()
        got = rx.recv(5.0)
        timer.join()
        assert got is not None and got.arbitration_id == 0x080
    with (
        can.Bus(interface="virtual", channel=channel) as tx,
        _open_virtual(channel, rx_queue_size=1) as rx,
    ):
        tx.send(can.Message(arbitration_id=0x001, is_extended_id=False))
        with pytest.raises(can.CanOperationError):
            tx.send(can.Message(arbitration_id=0x002, is_extended_id=False), timeout=0.01)
        got = rx.recv(0.0)
        assert got is not None and got.arbitration_id == 0x001


def _open_virtual(channel: str, **kwargs):
    from redpar_hil.wire.bus import _VirtualBus

    return _VirtualBus(channel, **kwargs)


@pytest.mark.parametrize("data", [b"", b"\x01", bytes(range(8))])
def test_data_frame_is_the_message_python_can_builds(data: bytes) -> None:
    fast, stock = data_frame(0x7FF, data), can.Message(arbitration_id=0x7FF, data=data, is_extended_id=False)
    assert {f: getattr(fast, f) for f in (*FIELDS, "timestamp")} == {
        f: getattr(stock, f) for f in (*FIELDS, "timestamp")
    }
    assert type(fast.data) is bytearray
    slots = [name for name in can.Message.__slots__ if name != "__weakref__"]
    assert all(hasattr(fast, name) for name in slots)  # a slot a newer python-can adds would be unset


@pytest.mark.parametrize("data", [b"", b"\x01", bytes(range(8))])
@pytest.mark.parametrize("preserve_timestamps", [False, True])
def test_frame_sender_delivers_what_sending_a_data_frame_delivers(
    channel: str, data: bytes, preserve_timestamps: bool
) -> None:
    """frame_sender's shortcut on open_bus's virtual bus (no sent Message) hands a stock python-can
    receiver and the sender's own echo the same frame as send(data_frame(...)), timestamp aside
    (wall-clock); on any other bus it is send(data_frame(...))."""
    with (
        open_bus(BusSettings("virtual", channel), receive_own_messages=True) as fast,
        can.Bus(interface="virtual", channel=channel) as stock,
    ):
        fast.preserve_timestamps = preserve_timestamps
        send = frame_sender(fast)
        assert send == fast.send_data
        got = []
        for deliver in (lambda: send(0x181, data), lambda: fast.send(data_frame(0x181, data))):
            deliver()
            got.append((fast.recv(1.0), stock.recv(1.0)))
        (echo_a, rx_a), (echo_b, rx_b) = got
        for a, b in ((echo_a, echo_b), (rx_a, rx_b)):
            assert a is not None and b is not None
            assert {f: getattr(a, f) for f in FIELDS} == {f: getattr(b, f) for f in FIELDS}
            assert type(a.data) is bytearray
            assert (a.timestamp == b.timestamp == 0.0) if preserve_timestamps else a.timestamp > 0.0
        assert echo_a.is_rx is False and rx_a.is_rx is True
        sent = []
        stock.send = sent.append  # type: ignore[method-assign]
        frame_sender(stock)(0x701, data)  # a bus without send_data: the Message is built and sent
        assert [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in sent] == [(0x701, data, False)]


def test_receive_own_messages(channel: str) -> None:
    with open_bus(BusSettings("virtual", channel), receive_own_messages=True) as bus:
        bus.send(can.Message(arbitration_id=0x080, data=b"\x01", is_extended_id=False))
        echo = bus.recv(timeout=1.0)
        assert echo is not None and echo.arbitration_id == 0x080


def test_shutdown_is_idempotent(channel: str) -> None:
    bus = open_bus(BusSettings("virtual", channel))
    bus.shutdown()
    bus.shutdown()
    assert channel not in virtual.channels


def test_unknown_interface_names_the_valid_ones() -> None:
    with pytest.raises(BusOpenError) as info:
        open_bus(BusSettings(interface="vitrual", channel="x"))
    text = str(info.value)
    assert "\n" not in text
    assert "'vitrual'" in text and "'x'" in text
    assert "virtual" in text.split("valid interfaces:")[1] and "socketcan" in text


def test_socketcan_failure_is_one_line_with_a_hint() -> None:
    missing = "vcanmissing9"
    assert not (SYS_CLASS_NET / missing).exists()
    with pytest.raises(BusOpenError) as info:
        open_bus(BusSettings(interface="socketcan", channel=missing))
    text = str(info.value)
    assert "\n" not in text
    assert text.startswith(f"cannot open CAN interface 'socketcan' channel '{missing}': ")
    assert f"sudo ip link add dev {missing} type vcan" in text
    assert isinstance(info.value.__cause__, Exception)


def test_precedence_cli_over_config_over_python_can(
    monkeypatch: pytest.MonkeyPatch, no_can_config: Path
) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "from-env")
    monkeypatch.setenv("CAN_BITRATE", "500000")
    env_only = resolve_bus_settings(BusSettings(), None, can_config_file=no_can_config)
    assert env_only == BusSettings("virtual", "from-env", 500_000)

    config = BusSettings(channel="from-config", bitrate=250_000)
    assert resolve_bus_settings(BusSettings(), config, can_config_file=no_can_config) == BusSettings(
        "virtual", "from-config", 250_000
    )
    cli = BusSettings(interface="pcan", bitrate=125_000)
    assert resolve_bus_settings(cli, config, can_config_file=no_can_config) == BusSettings(
        "pcan", "from-config", 125_000
    )


def test_python_can_config_file_and_env(
    monkeypatch: pytest.MonkeyPatch, no_can_config: Path, tmp_path: Path
) -> None:
    canrc = tmp_path / "canrc"
    canrc.write_text("[default]\nbustype = virtual\nchannel = from-file\nbitrate = 250000\n")
    assert python_can_settings(canrc) == BusSettings("virtual", "from-file", 250_000)
    monkeypatch.setenv("CAN_CHANNEL", "from-env")  # python-can: environment beats the file
    assert python_can_settings(canrc) == BusSettings("virtual", "from-env", 250_000)
    config = BusSettings(interface="socketcan")
    assert resolve_bus_settings(BusSettings(), config, can_config_file=canrc) == BusSettings(
        "socketcan", "from-env", 250_000
    )


def test_defaults_without_any_configuration(no_can_config: Path) -> None:
    got = resolve_bus_settings(BusSettings(), None, can_config_file=no_can_config)
    if (SYS_CLASS_NET / DEFAULT_SOCKETCAN_CHANNEL).exists():
        assert got == BusSettings("socketcan", DEFAULT_SOCKETCAN_CHANNEL, DEFAULT_BITRATE)
    else:
        assert got == BusSettings("virtual", DEFAULT_VIRTUAL_CHANNEL, DEFAULT_BITRATE)
    assert DEFAULT_BITRATE == 1_000_000
    # an explicit virtual interface gets the project's channel, not vcan0
    assert resolve_bus_settings(BusSettings("virtual"), None, can_config_file=no_can_config).channel == (
        DEFAULT_VIRTUAL_CHANNEL
    )


def test_open_bus_resolves_missing_settings(
    monkeypatch: pytest.MonkeyPatch, no_can_config: Path, channel: str
) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    with open_bus(BusSettings(channel=channel)) as bus:
        assert isinstance(bus, virtual.VirtualBus)
        assert bus.channel_id == channel


def test_socketcan_available_explains_itself() -> None:
    ok, reason = socketcan_available("vcanmissing9")
    assert ok is False
    assert "vcanmissing9" in reason or "SocketCAN" in reason


@pytest.mark.socketcan
def test_socketcan_vcan0_exchange() -> None:
    ok, reason = socketcan_available(DEFAULT_SOCKETCAN_CHANNEL)
    if not ok:
        pytest.skip(reason)
    settings = BusSettings("socketcan", DEFAULT_SOCKETCAN_CHANNEL)
    with open_bus(settings) as a, open_bus(settings) as b:
        a.send(can.Message(arbitration_id=0x201, data=bytes.fromhex("0f0018fc"), is_extended_id=False))
        msg = b.recv(timeout=1.0)
        assert msg is not None
        assert (msg.arbitration_id, bytes(msg.data)) == (0x201, bytes.fromhex("0f0018fc"))


def test_udp_multicast_waits_to_the_microsecond_not_the_millisecond() -> None:
    """The interface-local udp_multicast bus waits in select(), not in a socket timeout (poll():
    whole milliseconds, rounded up): a real-time answer window of 1.2 ms must not last 2 ms - with
    a drive silent, every period then took longer than Ts = 2 ms and the controller fell behind for
    good.  A frame sent is received in the wait; the wait is never shorter than asked."""
    import statistics
    import time

    from redpar_hil.wire.remote import shutdown_quietly
    from redpar_hil.wire.udp import interface_local_group

    settings = BusSettings("udp_multicast", interface_local_group(), DEFAULT_BITRATE)
    try:
        rx = open_bus(settings)
    except BusOpenError as exc:
        pytest.skip(f"no interface-local multicast here: {exc}")
    tx = open_bus(settings)
    try:
        tx.send(data_frame(0x181, b"\x01\x02"))
        got = rx.recv(1.0)
        assert got is not None and got.arbitration_id == 0x181 and bytes(got.data) == b"\x01\x02"
        waits = []
        for _ in range(15):
            t0 = time.perf_counter()
            assert rx.recv(0.0012) is None
            waits.append(time.perf_counter() - t0)
        assert min(waits) >= 0.0012
        assert statistics.median(waits) < 0.0019, waits  # poll()'s rounding made each one >= 2 ms
        assert rx.recv(0.0) is None  # a poll returns at once
    finally:
        shutdown_quietly(tx)
        shutdown_quietly(rx)
