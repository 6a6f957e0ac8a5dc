"""python-can bus factory: resolve which interface/channel/bitrate to use and open it with one clear error.

Precedence per setting: command line > project config file > python-can's own configuration (``can.rc``,
environment ``CAN_INTERFACE`` / ``CAN_CHANNEL`` / ``CAN_BITRATE``, ``~/.canrc`` and friends) > defaults.
Default: SocketCAN on ``vcan0`` when that network interface exists, else python-can's in-process
``virtual`` bus on channel ``redpar-hil``.
"""

from __future__ import annotations

import errno
import logging
import os
import queue
import socket
import struct
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import can.util
from can.interfaces import VALID_INTERFACES
from can.interfaces.socketcan import SocketcanBus
from can.interfaces.socketcan.socketcan import build_can_frame
from can.interfaces.virtual import VirtualBus, channels_lock

__all__ = [
    "DEFAULT_BITRATE",
    "DEFAULT_SOCKETCAN_CHANNEL",
    "DEFAULT_VIRTUAL_CHANNEL",
    "BusCounters",
    "BusOpenError",
    "BusSettings",
    "bus_counters",
    "data_frame",
    "enlarge_receive_buffer",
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


# Linux's asm-generic socket option numbers (x86, ARM, RISC-V, ...), not in Python's socket module
SO_MEMINFO = 55  # the socket's memory figures, u32 each; index 8 (SK_MEMINFO_DROPS) its drop count
SO_RCVBUFFORCE = 33  # SO_RCVBUF beyond net.core.rmem_max (CAP_NET_ADMIN)
_MEMINFO = struct.Struct("=9I")
_SK_MEMINFO_DROPS = 8


@dataclass(frozen=True)
class BusCounters:
    """What the operating system did with one bus handle's frames that its user never saw."""

    rx_dropped: int = 0  # frames the kernel dropped: this handle's receive queue was full
    tx_dropped: int = 0  # frames not sent: the transmit queue (ENOBUFS) or socket buffer was full

    def __bool__(self) -> bool:
        """Whether anything was lost."""
        return bool(self.rx_dropped or self.tx_dropped)

    def describe(self) -> str:
        """One phrase naming the losses ("" if none)."""
        parts = []
        if self.rx_dropped:
            parts.append(f"{self.rx_dropped} received frames dropped by the kernel (receive queue full)")
        if self.tx_dropped:
            parts.append(f"{self.tx_dropped} frames not sent (transmit queue full: ENOBUFS)")
        return ", ".join(parts)


def bus_counters(bus: can.BusABC) -> BusCounters:
    """The handle's kernel-side losses; zeros on interfaces that have no kernel queue (virtual, ...)."""
    return BusCounters(getattr(bus, "rx_dropped", 0), getattr(bus, "tx_dropped", 0))


class _SocketcanBus(SocketcanBus):
    """python-can's SocketCAN bus with the kernel's losses counted instead of lost from sight
    (python-can 4.6 exposes neither).

    - Receive: a raw CAN socket's queue holds a few hundred frames (net.core.rmem_default); what
      comes while it is full the kernel drops and counts per socket.  ``rx_dropped`` reads that
      count (SO_MEMINFO's drops: the counter SO_RXQ_OVFL would attach to a later frame, readable
      at any time - also after a flood that ended, when no later frame carries it).
    - Send: a full transmit queue (ENOBUFS: the device's queue, e.g. a saturated or bus-off
      controller) or socket buffer (EAGAIN) loses that one frame, as a CAN controller's full
      mailbox does; it is counted in ``tx_dropped`` and the bus goes on (python-can raises
      CanOperationError, which the runners take for a lost bus).  One non-blocking send call
      instead of python-can's select + send.
    """

    def __init__(self, channel: str = "", **kwargs: Any) -> None:
        super().__init__(channel, **kwargs)
        self.tx_dropped = 0

    @property
    def rx_dropped(self) -> int:
        try:
            info = self.socket.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, _MEMINFO.size)
        except OSError:  # closed, or a kernel without SO_MEMINFO (before 3.17)
            return 0
        return _MEMINFO.unpack_from(info.ljust(_MEMINFO.size, b"\0"))[_SK_MEMINFO_DROPS]

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if timeout or self.channel == "":
            return self._send_waiting(msg, timeout)
        try:
            self.socket.send(build_can_frame(msg), socket.MSG_DONTWAIT)
        except OSError as error:
            if error.errno not in (errno.ENOBUFS, errno.EAGAIN):
                raise can.CanOperationError(f"Failed to transmit: {error.strerror}", error.errno) from error
            self.tx_dropped += 1
        return None

    def _send_waiting(self, msg: can.Message, timeout: float | None) -> None:
        """python-can's send (it waits up to ``timeout`` for room), a full queue counted."""
        try:
            super().send(msg, timeout)
        except can.CanOperationError as error:
            if error.error_code not in (None, errno.ENOBUFS, errno.EAGAIN):  # None: "Transmit buffer full"
                raise
            self.tx_dropped += 1


def enlarge_receive_buffer(bus: can.BusABC, nbytes: int) -> int:
    """Ask for a receive queue of ``nbytes`` on a SocketCAN handle (beyond net.core.rmem_max where
    this process may: root); the size the kernel granted, 0 on other interfaces."""
    sock = getattr(bus, "socket", None)
    if not isinstance(bus, _SocketcanBus) or not isinstance(sock, socket.socket):
        return 0
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, nbytes)
    except OSError:  # not permitted: as much as rmem_max allows
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, nbytes)
    return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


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
    datagrams, bound to the group, no echo of its own frames); on
    ``socketcan`` python-can's SocketcanBus with the kernel's losses counted (:func:`bus_counters`).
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
        if settings.interface == "socketcan":
            return _SocketcanBus(settings.channel, **kwargs)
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
