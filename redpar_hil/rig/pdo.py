"""PDO communication and mapping parameters of a drive (CiA 301 §7.5.2.35-38), checked as they are
written and compiled to one ``struct`` layout per PDO.

The mapping procedure of CiA 301 is enforced: a PDO's COB-ID can change only while it is invalid
(bit 31 set); its mapping only while it is invalid and its number of entries (sub-index 0) is 0;
writing the number of entries checks every entry (object exists, may be mapped in this direction,
whole object, at most 64 bits). Only 11-bit COB-IDs, and the transmission types the simulation
implements: RPDO 0-240 (applied at the next SYNC) and 254/255 (applied on reception); TPDO 1-240
(every n-th SYNC). Anything else is refused with abort 0x06090030 (invalid value).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from firmware_model.sdo import AbortCode

from .object_dictionary import ObjectDictionary, SdoAbort

__all__ = ["PdoLayout", "PdoParameters", "pdo_map_entry"]

COB_INVALID = 1 << 31
_COB_EXTENDED = 1 << 29
_RESTRICTED = (  # CiA 301 §7.3.5: COB-IDs no PDO may use
    (0x000, 0x000),
    (0x001, 0x07F),
    (0x101, 0x180),
    (0x581, 0x5FF),
    (0x601, 0x67F),
    (0x6E0, 0x6FF),
    (0x701, 0x77F),
    (0x780, 0x7FF),
)


def pdo_map_entry(value: int) -> tuple[int, int, int]:
    """(index, subindex, bit length) of a mapping entry 0xIIIISSLL."""
    return value >> 16, (value >> 8) & 0xFF, value & 0xFF


@dataclass(frozen=True)
class PdoLayout:
    """One PDO as its parameters define it now."""

    number: int  # 1..
    receive: bool
    cob_id: int  # 11-bit
    valid: bool
    transmission_type: int
    objects: tuple[tuple[int, int], ...]
    codec: struct.Struct

    @property
    def length(self) -> int:
        return self.codec.size

    @property
    def name(self) -> str:
        return f"{'RPDO' if self.receive else 'TPDO'}{self.number}"


class PdoParameters:
    """All RPDO (receive) or TPDO (transmit) parameter objects of a dictionary."""

    def __init__(self, od: ObjectDictionary, receive: bool) -> None:
        self.od = od
        self.receive = receive
        comm, mapping = (0x1400, 0x1600) if receive else (0x1800, 0x1A00)
        self.comm = tuple(comm + i for i in range(512) if (comm + i, 1) in od)
        self.map = tuple(mapping + i for i in range(len(self.comm)))
        self._channel = {idx: i for i, idx in enumerate(self.comm)}
        self._channel.update({idx: i for i, idx in enumerate(self.map)})
        # the mapping entries (sub-indices 1..) each mapping object has: found once, not per write
        self._entry_count = dict.fromkeys(self.map, 0)
        for idx, sub in od.entries:
            if sub > 0 and idx in self._entry_count:
                self._entry_count[idx] += 1
        self.layouts: list[PdoLayout] = [self._compile(i) for i in range(len(self.comm))]

    def owns(self, index: int) -> bool:
        return index in self._channel

    def recompile(self) -> None:
        """Layouts from the current values (after a reset of the dictionary)."""
        self.layouts = [self._compile(i) for i in range(len(self.comm))]

    def write(self, index: int, subindex: int, value: int) -> None:
        """Check and store one parameter write; SdoAbort if CiA 301 or the simulation refuses it."""
        i = self._channel[index]
        od = self.od
        comm, mapping = self.comm[i], self.map[i]
        cob = od[comm, 1]
        assert isinstance(cob, int)
        valid = not cob & COB_INVALID
        if index == comm:
            if subindex == 1:
                self._check_cob_id(cob, value)
            elif subindex == 2:
                self._check_transmission_type(value)
        else:
            count = od[mapping, 0]
            if valid:
                raise SdoAbort(AbortCode.DEVICE_STATE, f"{self._name(i)} is valid: set COB-ID bit 31 first")
            if subindex == 0:
                self._check_mapping(mapping, value)
            elif count:
                raise SdoAbort(
                    AbortCode.DEVICE_STATE, f"{self._name(i)} mapping in use: write sub-index 0 = 0"
                )
            elif value:
                self._check_entry(value)
        od[index, subindex] = value
        self.layouts[i] = self._compile(i)

    # ------------------------------------------------------------------ checks
    def _name(self, i: int) -> str:
        return f"{'RPDO' if self.receive else 'TPDO'}{i + 1}"

    def _check_cob_id(self, old: int, new: int) -> None:
        if new & _COB_EXTENDED:
            raise SdoAbort(AbortCode.INVALID_VALUE, "29-bit COB-IDs are not supported")
        if not new & COB_INVALID:
            cob = new & 0x7FF
            if not old & COB_INVALID and cob != old & 0x7FF:
                raise SdoAbort(AbortCode.INVALID_VALUE, "the COB-ID of a valid PDO cannot change")
            if any(lo <= cob <= hi for lo, hi in _RESTRICTED):
                raise SdoAbort(AbortCode.INVALID_VALUE, f"COB-ID 0x{cob:03X} is restricted")

    def _check_transmission_type(self, value: int) -> None:
        ok = (0 <= value <= 240 or value in (254, 255)) if self.receive else 1 <= value <= 240
        if not ok:
            raise SdoAbort(AbortCode.INVALID_VALUE, f"transmission type {value} is not simulated")

    def _check_entry(self, value: int) -> None:
        index, sub, bits = pdo_map_entry(value)
        e = self.od.entries.get((index, sub))
        if e is None:
            raise SdoAbort(AbortCode.NO_OBJECT, f"0x{index:04X}:{sub} to map does not exist")
        direction_ok = e.writable if self.receive else e.readable
        if not (e.mappable and direction_ok) or e.size is None or bits != e.bits:
            raise SdoAbort(AbortCode.CANNOT_BE_MAPPED, f"0x{index:04X}:{sub} ({bits} bits)")

    def _check_mapping(self, mapping: int, count: int) -> None:
        most = self._entry_count[mapping]
        if count > most:
            raise SdoAbort(AbortCode.VALUE_TOO_HIGH, f"{count} entries, at most {most}")
        total = 0
        for s in range(1, count + 1):
            value = self.od[mapping, s]
            assert isinstance(value, int)
            self._check_entry(value)
            total += value & 0xFF
        if total > 64:
            raise SdoAbort(AbortCode.PDO_LENGTH_EXCEEDED, f"{total} bits mapped, a PDO carries 64")

    # ------------------------------------------------------------------ layout
    def _compile(self, i: int) -> PdoLayout:
        od = self.od
        comm, mapping = self.comm[i], self.map[i]
        cob = od[comm, 1]
        ttype = od[comm, 2]
        count = od[mapping, 0]
        assert isinstance(cob, int) and isinstance(ttype, int) and isinstance(count, int)
        objects = []
        fmt = "<"
        for s in range(1, count + 1):
            value = od[mapping, s]
            assert isinstance(value, int)
            index, sub, _ = pdo_map_entry(value)
            objects.append((index, sub))
            fmt += od.entries[index, sub].struct_code
        return PdoLayout(
            i + 1, self.receive, cob & 0x7FF, not cob & COB_INVALID, ttype, tuple(objects), struct.Struct(fmt)
        )
