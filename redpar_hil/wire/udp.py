"""A CAN bus between processes on one machine without a kernel CAN stack and without a server:
python-can's ``udp_multicast`` wire format on an IPv6 **interface-local** multicast group (``ff11::/16``).

Interface-local scope (RFC 4291 scope 1) is the multicast that never leaves the node: the kernel
loops the datagrams back to the members on this machine and transmits nothing on the device (counted
on this VM: 0 packets on eth0 for 6 000 frames).  python-can's own default groups are site-local
(``ff15::``) or administratively scoped IPv4 and do go out on the LAN; they are never used here.

What this class does beyond python-can's ``UdpMulticastBus`` (same datagrams: a stock bus on the same
group and port sees these frames and sends frames these buses take):

- the receiving socket is bound to the group itself on its interface, so a unicast datagram sent
  to this machine's port from the network is never taken for a frame (python-can binds ``[::]``);
- frames are sent from a second socket with its own port, so a party does not receive its own
  frames back (SocketCAN's default; python-can's bus returns every frame it sent);
- a datagram that is not a CAN frame is counted in :attr:`MulticastBus.malformed` and skipped,
  never raised (anyone on the machine can send to the group);
- one frame costs one system call each way and no ``select``; the receive buffer is enlarged so a
  party that looks away for a moment does not lose frames (what the kernel still drops is read
  with :meth:`MulticastBus.kernel_drops`).

Several runs on one machine each take their own group (:func:`interface_local_group`), so their
frames never meet.  Where no interface can carry the group (a host with loopback only) opening fails
with :class:`MulticastUnavailable`; ``--role split`` then falls back to the loopback bus server.
"""

from __future__ import annotations

import contextlib
import errno
import ipaddress
import os
import secrets
import select
import socket
import struct
import time
from pathlib import Path
from typing import Any

import can
import msgpack
from can import CanProtocol

__all__ = [
    "DEFAULT_PORT",
    "GROUP_PREFIX",
    "MulticastBus",
    "MulticastUnavailable",
    "interface_local_group",
    "is_interface_local",
]

DEFAULT_PORT = 43113  # python-can's udp_multicast port: a stock bus on the group needs no option
GROUP_PREFIX = "ff11:7265:6470:6172"  # interface-local scope, then "redpar" in ASCII
RECEIVE_BUFFER = 4 << 20  # bytes asked for (the kernel caps it at net.core.rmem_max)
_MAX_DATAGRAM = 512
_new_message = object.__new__
_Message = can.Message
_packb = msgpack.packb
_unpackb = msgpack.unpackb


class MulticastUnavailable(can.CanInitializationError):
    """No interface of this machine can carry the multicast group (e.g. a host with loopback only)."""


def interface_local_group(tag: int | None = None) -> str:
    """A fresh interface-local group for one run: the project's prefix, then 64 bits of ``tag``
    (default: this process ID and 32 random bits), so concurrent runs never share a bus."""
    if tag is None:
        tag = os.getpid() << 32 | secrets.randbits(32)
    tail = tag & (1 << 64) - 1
    return f"{GROUP_PREFIX}:{tail >> 48:x}:{tail >> 32 & 0xFFFF:x}:{tail >> 16 & 0xFFFF:x}:{tail & 0xFFFF:x}"


def is_interface_local(channel: object) -> bool:
    """Whether ``channel`` is an IPv6 multicast group of interface-local scope (``ff11::/16``-like)."""
    try:
        addr = ipaddress.IPv6Address(str(channel))
    except ValueError:
        return False
    return addr.is_multicast and addr.packed[1] & 0x0F == 1


def _route(group: str) -> tuple[str, int]:
    """The interface the kernel sends the group's datagrams on (its route for ff00::/8, else the
    first interface up with multicast) and that interface's link-local address (their source)."""
    index = None
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/net/ipv6_route").read_text().splitlines():
            f = line.split()
            if len(f) >= 10 and f[0] == "ff" + "0" * 30 and f[1] == "08" and f[9] != "lo":
                index = socket.if_nametoindex(f[9])
                break
    if index is None:
        index = _default_multicast_interface()
    name = socket.if_indextoname(index)
    source = "::"
    with contextlib.suppress(OSError):
        for line in Path("/proc/net/if_inet6").read_text().splitlines():
            f = line.split()
            if len(f) == 6 and f[5] == name and f[3] == "20":  # scope 0x20: link-local
                source = str(ipaddress.IPv6Address(bytes.fromhex(f[0])))
                break
    return source, index


def _default_multicast_interface() -> int:
    for index, name in socket.if_nameindex():
        try:
            flags = int((Path("/sys/class/net") / name / "flags").read_text(), 16)
        except (OSError, ValueError):
            continue
        if flags & 0x1 and flags & 0x1000 and not flags & 0x8:  # IFF_UP, IFF_MULTICAST, not loopback
            return index
    raise MulticastUnavailable("no network interface is up with multicast (loopback only?)")


class MulticastBus(can.BusABC):
    """A python-can bus on an IPv6 multicast group of this machine (see the module docstring)."""

    def __init__(
        self,
        channel: str,
        port: int = DEFAULT_PORT,
        receive_own_messages: bool = False,
        **kwargs: Any,
    ) -> None:
        try:
            group = ipaddress.IPv6Address(str(channel))
        except ValueError:
            raise can.CanInitializationError(f"{channel!r} is not an IPv6 multicast group") from None
        if not group.is_multicast:
            raise can.CanInitializationError(f"{channel} is not a multicast address (ff00::/8)")
        self.group = str(group)
        self.port = int(port)
        self.receive_own_messages = receive_own_messages
        self.malformed = 0  # datagrams on the group that were not CAN frames
        source, self.ifindex = _route(self.group)
        self.interface = socket.if_indextoname(self.ifindex)
        self._rx = self._rx_socket()
        try:
            self._tx = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
            self._tx.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_IF, self.ifindex)
            self._tx.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, 1)
            self._tx.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_LOOP, 1)
            self._tx.bind((source, 0, 0, self.ifindex if source != "::" else 0))
            self._own = self._tx.getsockname()[:2]
        except OSError as exc:
            self._rx.close()
            raise can.CanInitializationError(f"cannot send to {self.group}: {exc.strerror or exc}") from None
        self._dest = (self.group, self.port, 0, self.ifindex)
        # non-blocking, waits in select(): a socket timeout waits in poll(), whole milliseconds
        # rounded up - a 1.2 ms answer window became 2 ms, a whole period at Ts = 2 ms
        self._rx.setblocking(False)
        scope = "interface-local" if is_interface_local(self.group) else "multicast"
        self.channel_info = f"udp_multicast {self.group} port {self.port} ({scope}, via {self.interface})"
        self._can_protocol = CanProtocol.CAN_20
        super().__init__(channel=self.group, **kwargs)

    def _rx_socket(self) -> socket.socket:
        rx = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
        try:
            rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            with contextlib.suppress(OSError):
                rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER)
            rx.bind((self.group, self.port, 0, self.ifindex))  # the group only: no unicast to this port
            mreq = socket.inet_pton(socket.AF_INET6, self.group) + struct.pack("@I", self.ifindex)
            rx.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_JOIN_GROUP, mreq)
        except OSError as exc:
            rx.close()
            why = exc.strerror or str(exc)
            if exc.errno in (errno.ENODEV, errno.EADDRNOTAVAIL, errno.ENETUNREACH, errno.EINVAL):
                raise MulticastUnavailable(f"cannot join {self.group} on {self.interface}: {why}") from None
            raise can.CanInitializationError(f"cannot join {self.group} port {self.port}: {why}") from None
        return rx

    # ------------------------------------------------------------------ python-can API
    def _open(self) -> None:
        if self._is_shutdown:
            raise can.CanOperationError(f"the bus on {self.group} is shut down")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._open()
        data = _packb(
            {
                "timestamp": msg.timestamp,
                "arbitration_id": msg.arbitration_id,
                "is_extended_id": msg.is_extended_id,
                "is_remote_frame": msg.is_remote_frame,
                "is_error_frame": msg.is_error_frame,
                "channel": None,
                "dlc": msg.dlc,
                "data": bytes(msg.data),
                "is_fd": msg.is_fd,
                "bitrate_switch": msg.bitrate_switch,
                "error_state_indicator": msg.error_state_indicator,
            },
            use_bin_type=True,
        )
        try:
            self._tx.sendto(data, self._dest)
        except OSError as exc:
            raise can.CanOperationError(
                f"cannot send to {self.group}: {exc.strerror or exc}", exc.errno
            ) from exc

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame of another party, or None after ``timeout`` s (0: only what is there)."""
        if self._filters is not None:
            return super().recv(timeout)
        msg, _ = self._recv_internal(timeout)
        return msg

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        self._open()
        deadline = None if timeout is None or timeout <= 0 else time.monotonic() + timeout
        rx, own, keep_own = self._rx, self._own, self.receive_own_messages
        while True:
            try:
                data, sender = rx.recvfrom(_MAX_DATAGRAM)
            except BlockingIOError:  # nothing there: wait for it, to the microsecond
                if timeout is not None and timeout <= 0:
                    return None, False
                wait = None if deadline is None else deadline - time.monotonic()
                if wait is not None and wait <= 0:
                    return None, False
                try:
                    ready, _, _ = select.select([rx], [], [], wait)
                except (OSError, ValueError) as exc:  # the socket closed under the wait (shutdown)
                    raise can.CanOperationError(f"cannot receive from {self.group}: {exc}") from exc
                if not ready:
                    return None, False
                continue
            except OSError as exc:
                raise can.CanOperationError(
                    f"cannot receive from {self.group}: {exc.strerror or exc}"
                ) from exc
            if sender[:2] == own and not keep_own:
                continue
            msg = self._decode(data)
            if msg is not None:
                return msg, False
            if deadline is not None and time.monotonic() >= deadline:
                return None, False

    def _decode(self, data: bytes) -> can.Message | None:
        """A datagram as python-can's udp_multicast packs a frame; None (counted) if it is not one."""
        try:
            d = _unpackb(data, raw=False)
            fid = d["arbitration_id"]
            payload = d["data"]
            ext = bool(d["is_extended_id"])
            fd = bool(d.get("is_fd", False))
            if not (type(fid) is int and 0 <= fid < (1 << 29 if ext else 1 << 11)):
                raise ValueError
            if not isinstance(payload, bytes) or len(payload) > (64 if fd else 8):
                raise ValueError
        except Exception:  # anything on the group that is not a frame: msgpack, key, type errors
            self.malformed += 1
            return None
        msg = _new_message(_Message)
        msg.timestamp = time.time()
        msg.arbitration_id = fid
        msg.is_extended_id = ext
        msg.is_remote_frame = bool(d.get("is_remote_frame", False))
        msg.is_error_frame = bool(d.get("is_error_frame", False))
        msg.channel = self.group
        msg.data = bytearray(payload)
        dlc = d.get("dlc")
        msg.dlc = dlc if type(dlc) is int and 0 <= dlc <= 64 else len(payload)
        msg.is_fd = fd
        msg.is_rx = True
        msg.bitrate_switch = bool(d.get("bitrate_switch", False))
        msg.error_state_indicator = bool(d.get("error_state_indicator", False))
        return msg

    def fileno(self) -> int:
        return self._rx.fileno()

    def kernel_drops(self) -> int | None:
        """Datagrams the kernel dropped for this bus's receiving socket (its queue was full), from
        /proc/net/udp6; None where that is not readable."""
        try:
            inode = os.fstat(self._rx.fileno()).st_ino
            for line in Path("/proc/net/udp6").read_text().splitlines()[1:]:
                fields = line.split()
                if len(fields) > 12 and fields[9] == str(inode):
                    return int(fields[-1])
        except (OSError, ValueError):
            return None
        return None

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        for sock in (self._rx, self._tx):
            with contextlib.suppress(OSError):
                sock.close()
