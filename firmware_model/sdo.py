"""CiA 301 SDO: abort codes and a frames-only SDO client (expedited and segmented upload,
expedited download), as the controller's boot-up uses it.

One :class:`SdoClient` talks to one server over the predefined connection set (request COB-ID
0x600 + node, response 0x580 + node, CiA 301 §7.3.5). It holds one transfer at a time: the caller
hands it each received response with :meth:`SdoClient.on_frame` and asks once per period whether
the transfer is done; time-outs are counted in periods by the caller. No python-can, no threads.
Block transfer is not implemented (the client never asks for it).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

__all__ = [
    "SDO_REQUEST_BASE",
    "SDO_RESPONSE_BASE",
    "AbortCode",
    "SdoClient",
    "SdoResult",
    "abort_text",
]

SDO_REQUEST_BASE = 0x600
"""Default SDO client → server COB-ID minus the node id (CiA 301 predefined connection set)."""
SDO_RESPONSE_BASE = 0x580
"""Default SDO server → client COB-ID minus the node id."""


class AbortCode(IntEnum):
    """SDO abort codes of CiA 301 (Table 22) that the drives and the controller use."""

    TOGGLE_BIT = 0x05030000
    TIMEOUT = 0x05040000
    COMMAND_SPECIFIER = 0x05040001
    UNSUPPORTED_ACCESS = 0x06010000
    WRITE_ONLY = 0x06010001
    READ_ONLY = 0x06010002
    NO_OBJECT = 0x06020000
    CANNOT_BE_MAPPED = 0x06040041
    PDO_LENGTH_EXCEEDED = 0x06040042
    PARAMETER_INCOMPATIBILITY = 0x06040043
    WRONG_LENGTH = 0x06070010
    LENGTH_TOO_HIGH = 0x06070012
    LENGTH_TOO_LOW = 0x06070013
    NO_SUBINDEX = 0x06090011
    INVALID_VALUE = 0x06090030
    VALUE_TOO_HIGH = 0x06090031
    VALUE_TOO_LOW = 0x06090032
    GENERAL_ERROR = 0x08000000
    CANNOT_STORE = 0x08000020
    DEVICE_STATE = 0x08000022


_ABORT_TEXT = {
    AbortCode.TOGGLE_BIT: "toggle bit not alternated",
    AbortCode.TIMEOUT: "SDO protocol timed out",
    AbortCode.COMMAND_SPECIFIER: "command specifier not valid or unknown",
    AbortCode.UNSUPPORTED_ACCESS: "unsupported access to an object",
    AbortCode.WRITE_ONLY: "attempt to read a write-only object",
    AbortCode.READ_ONLY: "attempt to write a read-only object",
    AbortCode.NO_OBJECT: "object does not exist in the object dictionary",
    AbortCode.CANNOT_BE_MAPPED: "object cannot be mapped to the PDO",
    AbortCode.PDO_LENGTH_EXCEEDED: "mapped objects would exceed the PDO length",
    AbortCode.PARAMETER_INCOMPATIBILITY: "general parameter incompatibility",
    AbortCode.WRONG_LENGTH: "data type does not match, length of service parameter does not match",
    AbortCode.LENGTH_TOO_HIGH: "data type does not match, length of service parameter too high",
    AbortCode.LENGTH_TOO_LOW: "data type does not match, length of service parameter too low",
    AbortCode.NO_SUBINDEX: "sub-index does not exist",
    AbortCode.INVALID_VALUE: "invalid value for parameter",
    AbortCode.VALUE_TOO_HIGH: "value of parameter written too high",
    AbortCode.VALUE_TOO_LOW: "value of parameter written too low",
    AbortCode.GENERAL_ERROR: "general error",
    AbortCode.CANNOT_STORE: "data cannot be transferred or stored to the application",
    AbortCode.DEVICE_STATE: "data cannot be transferred or stored because of the present device state",
}


def abort_text(code: int) -> str:
    """``0x06090030 invalid value for parameter``: the code and its CiA 301 meaning."""
    try:
        return f"0x{code:08X} {_ABORT_TEXT[AbortCode(code)]}"
    except ValueError:
        return f"0x{code:08X}"


# command specifiers (byte 0, bits 5..7)
_CCS_DOWNLOAD_INITIATE = 1 << 5
_CCS_UPLOAD_INITIATE = 2 << 5
_CCS_UPLOAD_SEGMENT = 3 << 5
_CS_ABORT = 4 << 5
_SCS_UPLOAD_SEGMENT = 0 << 5
_SCS_DOWNLOAD_INITIATE = 3 << 5
_SCS_UPLOAD_INITIATE = 2 << 5
_HEAD = struct.Struct("<BHB")
_ABORT = struct.Struct("<BHBI")


@dataclass(frozen=True)
class SdoResult:
    """A finished transfer: the data uploaded (b"" for a download), or the abort code (0: none)."""

    index: int
    subindex: int
    data: bytes = b""
    abort: int = 0

    @property
    def ok(self) -> bool:
        return self.abort == 0


class SdoClient:
    """SDO client for one server node: one transfer at a time, frames in and out."""

    def __init__(self, node_id: int) -> None:
        if not 1 <= node_id <= 127:
            raise ValueError(f"SDO server node id must be 1..127, got {node_id}")
        self.node_id = node_id
        self.request_id = SDO_REQUEST_BASE + node_id
        self.response_id = SDO_RESPONSE_BASE + node_id
        self._index = self._sub = 0
        self._upload = False
        self._busy = False
        self._toggle = 0
        self._buffer = bytearray()
        self._size: int | None = None
        self.result: SdoResult | None = None

    @property
    def busy(self) -> bool:
        """A transfer is under way (no result yet)."""
        return self._busy

    def download(self, index: int, subindex: int, data: bytes) -> tuple[int, bytes]:
        """The request frame of an expedited download (write) of 1..4 bytes."""
        n = len(data)
        if not 1 <= n <= 4:
            raise ValueError(f"expedited download takes 1..4 bytes, got {n}")
        self._start(index, subindex, upload=False)
        cmd = _CCS_DOWNLOAD_INITIATE | ((4 - n) << 2) | 0x03  # expedited, size indicated
        return self.request_id, _HEAD.pack(cmd, index, subindex) + data.ljust(4, b"\0")

    def upload(self, index: int, subindex: int) -> tuple[int, bytes]:
        """The request frame of an upload (read); the server chooses expedited or segmented."""
        self._start(index, subindex, upload=True)
        return self.request_id, _HEAD.pack(_CCS_UPLOAD_INITIATE, index, subindex) + bytes(4)

    def abort_frame(self, code: int = AbortCode.TIMEOUT) -> tuple[int, bytes]:
        """Abort the transfer under way (e.g. on a time-out) and say so to the server."""
        frame = self.request_id, _ABORT.pack(_CS_ABORT, self._index, self._sub, int(code))
        self._finish(abort=int(code))
        return frame

    def on_frame(self, data: bytes) -> tuple[int, bytes] | None:
        """A frame received on :attr:`response_id`; the next request to send, if any."""
        if not self._busy or len(data) != 8:
            return None
        cmd = data[0]
        scs = cmd & 0xE0
        if scs == _CS_ABORT:
            _, index, sub, code = _ABORT.unpack(data)
            if (index, sub) == (self._index, self._sub):
                self._finish(abort=code)
            return None
        if self._upload and self._size is not None and scs == _SCS_UPLOAD_SEGMENT:
            if (cmd >> 4) & 1 != self._toggle:
                return self.abort_frame(AbortCode.TOGGLE_BIT)
            n = 7 - ((cmd >> 1) & 0x7)
            self._buffer += data[1 : 1 + n]
            if cmd & 0x01:  # last segment
                self._finish(data=bytes(self._buffer[: self._size] if self._size else self._buffer))
                return None
            self._toggle ^= 1
            return self.request_id, bytes([_CCS_UPLOAD_SEGMENT | (self._toggle << 4)]) + bytes(7)
        _, index, sub = _HEAD.unpack_from(data)
        if (index, sub) != (self._index, self._sub):
            return None  # not an answer to this transfer
        if not self._upload and scs == _SCS_DOWNLOAD_INITIATE:
            self._finish()
        elif self._upload and scs == _SCS_UPLOAD_INITIATE:
            if cmd & 0x02:  # expedited
                n = 4 - ((cmd >> 2) & 0x3) if cmd & 0x01 else 4
                self._finish(data=bytes(data[4 : 4 + n]))
            else:  # segmented: the size (if indicated) follows
                self._size = struct.unpack_from("<I", data, 4)[0] if cmd & 0x01 else 0
                self._toggle = 0
                return self.request_id, bytes([_CCS_UPLOAD_SEGMENT]) + bytes(7)
        else:
            return self.abort_frame(AbortCode.COMMAND_SPECIFIER)
        return None

    def _start(self, index: int, subindex: int, upload: bool) -> None:
        self._index, self._sub, self._upload = index, subindex, upload
        self._busy = True
        self._buffer = bytearray()
        self._size = None
        self._toggle = 0
        self.result = None

    def _finish(self, data: bytes = b"", abort: int = 0) -> None:
        self._busy = False
        self.result = SdoResult(self._index, self._sub, data, abort)
