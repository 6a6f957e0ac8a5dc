"""The CAN log (--can-log): every frame the wire carried, in the wire's order, from a bus handle of
its own - as ``candump -L`` sees the bus, not as one party reassembles it.

The log's handle is opened before any party sends (the drives' power-on boot-up included) and read
at the end of every period and at the end of the run.  It sees what every sender put on the bus:
the controller and the rig of this run, another process's parties, a foreign node.  On SocketCAN
its receive queue is enlarged (as far as the kernel lets this process) and the frames the kernel
still dropped from it are counted in :attr:`CanLog.dropped`.

Stamps: in real time the moment the frame was received (SocketCAN: the kernel's receive time, as
candump's; the in-process bus: the send time); in lockstep the simulated time of the controller's
period the frame belongs to.  A lockstep period's frames are those on the wire up to the
controller's last frame of the period: the log waits (``LOCKSTEP_ECHO_WAIT`` at most) until that
frame has come back to it, so a bus that relays frames (the loopback bus server) stamps them as
the in-process bus does.

Who sent a frame a CAN bus does not say; the log names the node the DBC has transmit it (channel
``controller``, direction Tx; ``rig`` for the drives and the rig's node, Rx; ``other``, Rx, for IDs
of neither) - on a healthy bus that is the sender.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Protocol

import can

from firmware_model.codec import MessageSet
from firmware_model.sdo import SDO_REQUEST_BASE, SDO_RESPONSE_BASE

from ..wire.bus import BusSettings, bus_counters, enlarge_receive_buffer, open_bus
from ..wire.remote import shutdown_quietly
from .recorder import RecorderError

LISTENER_QUEUE = 4 << 20  # bytes asked for the log's SocketCAN receive queue (~ 5000 frames)
LOCKSTEP_ECHO_WAIT = 0.25  # s of wall time a lockstep period waits for the controller's last frame
_STAMPED_ON_RECEIPT = frozenset({"socketcan", "virtual"})  # the frame's timestamp is its receive time


class _Period(Protocol):
    """What the log reads of a period: the controller's frames as they went on the wire."""

    sent_before_rig: list[tuple[int, bytes]]
    sent_after_rig: list[tuple[int, bytes]]


def senders(messages: MessageSet) -> tuple[frozenset[int], frozenset[int]]:
    """The standard IDs the controller transmits and those the drives and the rig transmit (the
    DBC's transmitter of each frame, and the SDO requests and responses of the drives' nodes)."""
    controller, rig = set(), set()
    for name in messages.names:
        codec = messages.frame(name)
        (controller if "CONTROLLER" in codec.senders else rig).add(codec.frame_id)
    nodes = [messages.frame(f"HEARTBEAT_DRIVE{i}").frame_id - 0x700 for i in range(1, 5)]
    controller.update(SDO_REQUEST_BASE + node for node in nodes)
    rig.update(SDO_RESPONSE_BASE + node for node in nodes)
    return frozenset(controller), frozenset(rig)


class CanLog:
    """The wire into a can.Logger; an observer of the HIL loop (``log(loop, n)`` after period n)."""

    def __init__(
        self, path: Path, bus: BusSettings, *, lockstep: bool, period: float, messages: MessageSet
    ) -> None:
        try:
            self.logger = can.Logger(str(path))
        except (ValueError, ImportError, OSError) as exc:
            raise RecorderError(f"cannot log CAN frames to {path}: {exc}") from None
        try:
            self.listener = open_bus(bus)
        except BaseException:
            self.logger.stop()
            raise
        enlarge_receive_buffer(self.listener, LISTENER_QUEUE)
        self.controller_ids, self.rig_ids = senders(messages)
        self.lockstep = lockstep
        self.period = period
        self.receive_stamps = bus.interface in _STAMPED_ON_RECEIPT
        # an .asc dates its trigger block by the first stamp: lockstep stamps from the run's start
        self.origin = time.time() if lockstep and path.suffix.lower() == ".asc" else 0.0
        self.frames = 0
        self.dropped = 0  # frames the kernel dropped from the log's receive queue (SocketCAN)
        self.n = 0
        self._closed = False

    def __call__(self, loop: _Period, n: int) -> None:
        self.n = n
        last = None
        if self.lockstep:
            sent = loop.sent_after_rig or loop.sent_before_rig
            last = sent[-1] if sent else None
        self._drain(last)

    def _drain(self, until: tuple[int, bytes] | None) -> None:
        """Write what the log's handle has; in lockstep on until the controller's frame ``until``."""
        recv, write = self.listener.recv, self._write
        deadline = time.monotonic() + LOCKSTEP_ECHO_WAIT if until is not None else 0.0
        while True:
            msg = recv(0.0)
            if msg is None:
                if until is None:
                    return
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return
                msg = recv(remaining)
                if msg is None:
                    return
            write(msg)
            if until is not None and msg.arbitration_id == until[0] and msg.data == until[1]:
                until = None  # the controller's last frame: the rest of what is there is this period's

    def _write(self, msg: can.Message) -> None:
        fid = msg.arbitration_id
        if self.lockstep:
            stamp = self.origin + self.n * self.period
        else:
            stamp = msg.timestamp if self.receive_stamps else time.time()
        standard = not msg.is_extended_id
        sender = "controller" if standard and fid in self.controller_ids else None
        if sender is None:
            sender = "rig" if standard and fid in self.rig_ids else "other"
        self.logger(
            can.Message(
                timestamp=stamp,
                arbitration_id=fid,
                is_extended_id=msg.is_extended_id,
                is_remote_frame=msg.is_remote_frame,
                is_error_frame=msg.is_error_frame,
                dlc=msg.dlc,
                data=msg.data,
                channel=sender,
                is_rx=sender != "controller",
            )
        )
        self.frames += 1

    def close(self, last_sent: tuple[int, bytes] | None = None) -> None:
        """Write what is still on the way (stamped with the last period) - up to the controller's
        ``last_sent`` frame at least (the NMT stop that ends the run), waited for as a lockstep
        period's last frame is - then close the file."""
        if self._closed:
            return
        self._closed = True
        try:
            self._drain(last_sent)
            self.dropped = bus_counters(self.listener).rx_dropped
        finally:
            try:
                self.logger.stop()
            finally:
                shutdown_quietly(self.listener)

    def __enter__(self) -> CanLog:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
