"""python-can bus factory: resolve which interface/channel/bitrate to use and open it with one clear error.

Precedence per setting: command line > project config file > python-can's own configuration (``can.rc``,
environment ``CAN_INTERFACE`` / ``CAN_CHANNEL`` / ``CAN_BITRATE``, ``~/.canrc`` and friends) > defaults.
Default: SocketCAN on ``vcan0`` when that network interface exists, else python-can's in-process
``virtual`` bus on channel ``redpar-hil``.
"""

from __future__ import annotations

import logging
import os
import queue
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import can.util
from can.interfaces import VALID_INTERFACES
from can.interfaces.virtual import VirtualBus, channels_lock

__all__ = [
    "DEFAULT_BITRATE",
    "DEFAULT_SOCKETCAN_CHANNEL",
    "DEFAULT_VIRTUAL_CHANNEL",
    "BusOpenError",
    "BusSettings",
    "data_frame",
    "frame_sender",
    "open_bus",
    "python_can_settings",
    "resolve_bus_settings",
    "socketcan_available",
]

DEFAULT_BITRATE = 1_000_000
DEFAULT_SOCKETCAN_CHANNEL = "vcan0"
DEFAULT_VIRTUAL_CHANNEL = "redpar-hil"
SYS_CLASS_NET = Path("/sys/class/net")

# Interfaces whose bitrate is not set through python-can (SocketCAN: `ip link`; virtual: none).
_NO_BITRATE = frozenset({"socketcan", "socketcand", "virtual", "udp_multicast"})

_VCAN_HINT = (
    "is {channel} up? `sudo modprobe vcan && sudo ip link add dev {channel} type vcan "
    "&& sudo ip link set up {channel}`"
)


class BusOpenError(RuntimeError):
    """A CAN bus could not be opened; the message is one line: what, why, and a hint."""


@dataclass(frozen=True)
class BusSettings:
    """Which CAN bus to open, in python-can's own terms; ``None`` means "not given here"."""

    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None

    def __str__(self) -> str:
        rate = f"{self.bitrate / 1000:g} kbit/s" if self.bitrate else "default bitrate"
        return f"{self.interface or '?'}:{self.channel or '?'} @ {rate}"


class _VirtualBus(VirtualBus):
    """python-can's ``virtual`` bus with the per-frame cost cut where python-can spends it needlessly.

    Same channel registry, same semantics: it talks to any stock python-can ``virtual`` bus on the
    channel (tests hold it to python-can's delivery field by field).  Measured here, one frame send +
    recv 17.3 µs (stock) → 9.2 (no deepcopy) → ≈ 3.5 µs (all three):

    - ``send`` builds each receiver's ``Message`` slot by slot instead of ``copy.deepcopy`` (same
      fields, an independent data buffer); ``send_data(id, payload)`` does so for a classic data
      frame without a sent ``Message`` at all (``frame_sender``: the HIL loop's and the rig's path);
    - the receive queue is a ``queue.SimpleQueue`` (C, no Python-level lock and condition: put + get
      0.34 vs 3.2 µs) when it is unbounded - python-can's default, and the only size ``open_bus`` uses;
    - ``recv`` without filters and without python-can's debug logging is one queue get (the general
      loop of ``BusABC.recv`` reduces to exactly that then); otherwise it is ``BusABC.recv``.
    """

    def __init__(self, channel: Any = None, **kwargs: Any) -> None:
        super().__init__(channel, **kwargs)
        if kwargs.get("rx_queue_size", 0) <= 0:
            with channels_lock:
                fast: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
                self.channel[self.channel.index(self.queue)] = fast
                self.queue = fast  # type: ignore[assignment]

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if not self._open:
            self._check_if_open()  # python-can's error for a closed bus
        q = self.queue
        if timeout == 0.0 and q.empty():  # polling an empty bus: None with or without filters and
            return None  # logging (no exception raised and caught, no logger asked)
        if self._filters is not None or _CAN_LOG.isEnabledFor(self.RECV_LOGGING_LEVEL):
            return super().recv(timeout)
        try:
            return q.get(True, timeout)
        except queue.Empty:
            return None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        all_sent = True
        own = self.queue
        for bus_queue in self.channel:
            if bus_queue is own and not self.receive_own_messages:
                continue
            copy = _new_message(_Message)
            copy.timestamp = timestamp
            copy.arbitration_id = msg.arbitration_id
            copy.is_extended_id = msg.is_extended_id
            copy.is_remote_frame = msg.is_remote_frame
            copy.is_error_frame = msg.is_error_frame
            copy.channel = self.channel_id
            copy.dlc = msg.dlc
            copy.data = bytearray(msg.data)
            copy.is_fd = msg.is_fd
            copy.is_rx = bus_queue is not own
            copy.bitrate_switch = msg.bitrate_switch
            copy.error_state_indicator = msg.error_state_indicator
            try:
                bus_queue.put(copy, True, timeout)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")

    def send_data(self, arbitration_id: int, data: bytes | bytearray) -> None:
        """``send(data_frame(arbitration_id, data))`` without the Message that is sent: each receiver's
        copy is made from the two values (the loop of ``send`` with data_frame's constant fields; the
        HIL loop's ~10 frames a period take this path, see frame_sender)."""
        if not self._open:
            self._check_if_open()  # python-can's error for a closed bus
        timestamp = 0.0 if self.preserve_timestamps else time.time()  # data_frame's timestamp is 0.0
        all_sent = True
        own = self.queue
        for bus_queue in self.channel:
            if bus_queue is own and not self.receive_own_messages:
                continue
            copy = _new_message(_Message)
            copy.timestamp = timestamp
            copy.arbitration_id = arbitration_id
            copy.is_extended_id = False
            copy.is_remote_frame = False
            copy.is_error_frame = False
            copy.channel = self.channel_id
            copy.dlc = len(data)
            copy.data = bytearray(data)
            copy.is_fd = False
            copy.is_rx = bus_queue is not own
            copy.bitrate_switch = False
            copy.error_state_indicator = False
            try:
                bus_queue.put(copy)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")


_new_message = object.__new__
_Message = can.Message
_CAN_LOG = logging.getLogger("can.bus")  # the logger BusABC.recv writes received frames to


def data_frame(arbitration_id: int, data: bytes) -> can.Message:
    """A classic CAN data frame with an 11-bit identifier, as ``can.Message(arbitration_id=...,
    data=..., is_extended_id=False)`` builds it, slot by slot (0.5 instead of 1.3 µs: the loop sends
    9-10 per period).  The caller guarantees what ``check=True`` would: id < 0x800, ≤ 8 bytes."""
    msg = _new_message(_Message)
    msg.timestamp = 0.0
    msg.arbitration_id = arbitration_id
    msg.is_extended_id = False
    msg.is_remote_frame = False
    msg.is_error_frame = False
    msg.channel = None
    msg.data = bytearray(data)
    msg.dlc = len(data)
    msg.is_fd = False
    msg.is_rx = True
    msg.bitrate_switch = False
    msg.error_state_indicator = False
    return msg


def frame_sender(bus: can.BusABC) -> Callable[[int, bytes], None]:
    """``send(arbitration_id, data)`` of a classic 11-bit data frame on ``bus``: open_bus's virtual
    bus makes the receivers' copies from the two values (``send_data``), any other bus is sent
    ``data_frame(arbitration_id, data)``.  Callers resolve it per batch of frames, so a ``send`` or
    ``send_data`` wrapped after the bus was opened (the bench's timers) is the one called."""
    send_data: Callable[[int, bytes], None] | None = getattr(bus, "send_data", None)
    if send_data is not None:
        return send_data
    send = bus.send
    return lambda arbitration_id, data: send(data_frame(arbitration_id, data))


def _netdev_exists(channel: str) -> bool:
    return (SYS_CLASS_NET / channel).exists()


def _netdev_up(channel: str) -> bool:
    try:
        return bool(int((SYS_CLASS_NET / channel / "flags").read_text(), 16) & 0x1)  # IFF_UP
    except (OSError, ValueError):
        return False


def python_can_settings(config_file: str | os.PathLike[str] | None = None) -> BusSettings:
    """Interface, channel and bitrate from python-can's own configuration sources.

    Same sources and order as ``can.util.load_config`` (``can.rc``, then the ``CAN_*`` environment
    variables, then the config files, or ``config_file`` instead of them), but without its validation,
    so a missing or misspelt interface surfaces later in :func:`open_bus` with the list of valid names.
    """
    sources: list[dict[str, Any]] = [
        dict(can.rc),
        can.util.load_environment_config(),
        can.util.load_file_config(config_file),
    ]
    found: dict[str, Any] = {}
    for source in sources:
        if "interface" not in source and "bustype" in source:  # python-can's legacy key
            source["interface"] = source["bustype"]
        for key in ("interface", "channel", "bitrate"):
            if source.get(key) not in (None, "") and key not in found:
                found[key] = source[key]
    bitrate = found.get("bitrate")
    return BusSettings(
        interface=str(found["interface"]) if "interface" in found else None,
        channel=str(found["channel"]) if "channel" in found else None,
        bitrate=int(bitrate) if bitrate is not None else None,
    )


def resolve_bus_settings(
    cli: BusSettings,
    config: BusSettings | None,
    *,
    can_config_file: str | os.PathLike[str] | None = None,
) -> BusSettings:
    """Complete settings: CLI over ``config`` over python-can's configuration over the defaults.

    ``can_config_file`` replaces python-can's default config-file locations (``~/.canrc`` ...).
    """
    layers = [cli, config or BusSettings(), python_can_settings(can_config_file)]

    def first(attr: str) -> Any:
        return next((getattr(s, attr) for s in layers if getattr(s, attr) is not None), None)

    interface, channel, bitrate = first("interface"), first("channel"), first("bitrate")
    if interface is None:
        candidate = channel or DEFAULT_SOCKETCAN_CHANNEL
        if sys.platform.startswith("linux") and _netdev_exists(candidate):
            interface, channel = "socketcan", candidate
        else:
            interface = "virtual"
    if channel is None:
        channel = DEFAULT_SOCKETCAN_CHANNEL if interface == "socketcan" else DEFAULT_VIRTUAL_CHANNEL
    return BusSettings(interface=interface, channel=channel, bitrate=bitrate or DEFAULT_BITRATE)


def _hint(settings: BusSettings) -> str:
    if settings.interface == "socketcan":
        return _VCAN_HINT.format(channel=settings.channel)
    if settings.interface == "virtual":
        return "the virtual interface needs no setup; this is unexpected"
    if settings.interface == "udp_multicast":
        if ":" not in str(settings.channel):
            return "the channel is an IPv6 multicast group: --channel ff11:7265:6470:6172::1"
        return "the group needs a network interface that is up with multicast (`ip link`)"
    return f"is the {settings.interface} driver installed and the adapter connected?"


def open_bus(settings: BusSettings, *, receive_own_messages: bool = False) -> can.BusABC:
    """Open the bus (resolving missing settings first); BusOpenError with one clear line on failure.

    The result is a python-can bus: a context manager whose ``shutdown()`` is idempotent.  On
    ``virtual`` it is python-can's VirtualBus with a cheaper copy of each delivered frame; on
    ``udp_multicast`` with an IPv6 group, :class:`redpar_hil.wire.udp.MulticastBus` (python-can's
    datagrams, bound to the group, no echo of its own frames).
    """
    if settings.interface is None or settings.channel is None:
        settings = resolve_bus_settings(settings, None)
    where = f"CAN interface {settings.interface!r} channel {settings.channel!r}"
    if settings.interface not in VALID_INTERFACES:
        valid = ", ".join(sorted(VALID_INTERFACES))
        raise BusOpenError(f"cannot open {where}: unknown interface; valid interfaces: {valid}")
    kwargs: dict[str, Any] = {"receive_own_messages": receive_own_messages}
    if settings.interface not in _NO_BITRATE and settings.bitrate is not None:
        kwargs["bitrate"] = settings.bitrate
    try:
        if settings.interface == "virtual":
            return _VirtualBus(settings.channel, **kwargs)
        if settings.interface == "udp_multicast" and ":" in str(settings.channel):  # an IPv6 group
            from .udp import MulticastBus

            return MulticastBus(str(settings.channel), **kwargs)
        return can.Bus(interface=settings.interface, channel=settings.channel, ignore_config=True, **kwargs)
    except Exception as exc:  # drivers raise OSError, CanError, NameError, ... when hardware is absent
        reason = " ".join(f"{type(exc).__name__}: {exc}".split())
        raise BusOpenError(f"cannot open {where}: {reason}; hint: {_hint(settings)}") from exc


def socketcan_available(channel: str = DEFAULT_SOCKETCAN_CHANNEL) -> tuple[bool, str]:
    """Whether a raw CAN socket can be bound to ``channel``, and why not (for test skips)."""
    if not sys.platform.startswith("linux") or not hasattr(socket, "AF_CAN"):
        return False, f"SocketCAN needs Linux (this is {sys.platform})"
    hint = _VCAN_HINT.format(channel=channel)
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return False, f"this kernel has no SocketCAN support ({exc.strerror or exc}); `sudo modprobe vcan`"
    with sock:
        if not _netdev_exists(channel):
            return False, f"no network interface {channel}; {hint}"
        if not _netdev_up(channel):
            return False, f"network interface {channel} is down; `sudo ip link set up {channel}`"
        try:
            sock.bind((channel,))
        except OSError as exc:
            return False, f"cannot bind a CAN socket to {channel} ({exc.strerror or exc}); {hint}"
    return True, f"SocketCAN {channel} is available"
