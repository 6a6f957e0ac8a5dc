"""The SDO server of a simulated drive (CiA 301 §7.2.4): one request frame in, one response out.

Expedited and segmented upload and download; block transfer is answered with abort 0x05040001
(command specifier unknown). What is read or written is the drive's business: the server calls
``read(index, subindex) -> bytes`` and ``write(index, subindex, data)``, which raise
:class:`~redpar_hil.rig.object_dictionary.SdoAbort` to refuse; the abort code goes back to the
client. One transfer at a time; a new initiate request ends any segmented transfer under way.
Pure logic, no time: a client that stops mid-transfer simply leaves it open until the next initiate.
"""

from __future__ import annotations

import struct
from collections.abc import Callable

from firmware_model.sdo import AbortCode

from .object_dictionary import SdoAbort

__all__ = ["SdoServer"]

_HEAD = struct.Struct("<BHB")
_ABORT = struct.Struct("<BHBI")
_U32 = struct.Struct("<I")


class SdoServer:
    """Protocol state of one SDO channel (see the module docstring)."""

    def __init__(
        self,
        read: Callable[[int, int], bytes],
        write: Callable[[int, int, bytes], None],
    ) -> None:
        self._read = read
        self._write = write
        self._mode = ""  # "", "upload", "download": a segmented transfer under way
        self._index = self._sub = 0
        self._toggle = 0
        self._data = bytearray()
        self._size: int | None = None
        self.requests = 0
        self.aborts = 0

    def request(self, data: bytes | bytearray) -> bytes | None:
        """One frame received on the server's request COB-ID; the response payload (8 bytes), or
        None where CiA 301 sends none (an abort from the client)."""
        self.requests += 1
        if len(data) != 8:
            return None  # CiA 301: an SDO frame is always 8 bytes; anything else is not answered
        cmd = data[0]
        ccs = cmd >> 5
        try:
            if ccs == 1:
                return self._download_initiate(cmd, data)
            if ccs == 0:
                return self._download_segment(cmd, data)
            if ccs == 2:
                return self._upload_initiate(data)
            if ccs == 3:
                return self._upload_segment(cmd)
            if ccs == 4:  # abort from the client
                self._mode = ""
                return None
            _, index, sub = _HEAD.unpack_from(data)
            self._index, self._sub = index, sub
            raise SdoAbort(AbortCode.COMMAND_SPECIFIER, "block transfer is not supported")
        except SdoAbort as exc:
            self._mode = ""
            self.aborts += 1
            return _ABORT.pack(0x80, self._index, self._sub, exc.code)

    # ------------------------------------------------------------------ download (write)
    def _download_initiate(self, cmd: int, data: bytes | bytearray) -> bytes:
        _, index, sub = _HEAD.unpack_from(data)
        self._index, self._sub = index, sub
        self._mode = ""
        expedited, sized = cmd & 0x02, cmd & 0x01
        if expedited:
            n = 4 - ((cmd >> 2) & 0x3) if sized else 4
            self._write(index, sub, bytes(data[4 : 4 + n]))
        else:
            self._size = _U32.unpack_from(data, 4)[0] if sized else None
            self._data = bytearray()
            self._toggle = 0
            self._mode = "download"
        return _HEAD.pack(0x60, index, sub) + bytes(4)

    def _download_segment(self, cmd: int, data: bytes | bytearray) -> bytes:
        if self._mode != "download":
            raise SdoAbort(AbortCode.COMMAND_SPECIFIER, "no segmented download under way")
        toggle = (cmd >> 4) & 1
        if toggle != self._toggle:
            raise SdoAbort(AbortCode.TOGGLE_BIT)
        n = 7 - ((cmd >> 1) & 0x7)
        self._data += data[1 : 1 + n]
        if cmd & 0x01:  # last segment
            self._mode = ""
            if self._size is not None and len(self._data) != self._size:
                raise SdoAbort(AbortCode.WRONG_LENGTH, f"{len(self._data)} bytes, {self._size} announced")
            self._write(self._index, self._sub, bytes(self._data))
        self._toggle ^= 1
        return bytes([0x20 | (toggle << 4)]) + bytes(7)

    # ------------------------------------------------------------------ upload (read)
    def _upload_initiate(self, data: bytes | bytearray) -> bytes:
        _, index, sub = _HEAD.unpack_from(data)
        self._index, self._sub = index, sub
        self._mode = ""
        value = self._read(index, sub)
        n = len(value)
        if n <= 4:
            cmd = 0x40 | ((4 - n) << 2) | 0x03 if n else 0x42  # expedited, size indicated
            return _HEAD.pack(cmd, index, sub) + value.ljust(4, b"\0")
        self._data = bytearray(value)
        self._toggle = 0
        self._mode = "upload"
        return _HEAD.pack(0x41, index, sub) + _U32.pack(n)

    def _upload_segment(self, cmd: int) -> bytes:
        if self._mode != "upload":
            raise SdoAbort(AbortCode.COMMAND_SPECIFIER, "no segmented upload under way")
        toggle = (cmd >> 4) & 1
        if toggle != self._toggle:
            raise SdoAbort(AbortCode.TOGGLE_BIT)
        chunk, self._data = bytes(self._data[:7]), self._data[7:]
        last = not self._data
        if last:
            self._mode = ""
        self._toggle ^= 1
        head = (toggle << 4) | ((7 - len(chunk)) << 1) | (1 if last else 0)
        return bytes([head]) + chunk.ljust(7, b"\0")
