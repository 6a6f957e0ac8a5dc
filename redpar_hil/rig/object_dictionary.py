"""A drive's object dictionary, read from the shipped EDS (``eds/redpar_drive.eds``) with canopen's
``import_od`` (the parser; nothing of canopen's network runs here).

:class:`ObjectDictionary` is the table of entries (type, access, limits, PDO mappability) and the
current value of every parameter, by ``(index, subindex)``. Values are Python ints (or str for
VISIBLE_STRING); :meth:`Entry.encode` / :meth:`Entry.decode` turn them into the little-endian bytes
SDO and PDOs carry. Objects whose value lives in the drive's state (statusword, position, ...) are
read through the drive (see ``redpar_hil.rig.drive``); their table value is only the EDS default.
"""

from __future__ import annotations

import functools
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from firmware_model.resources import data_file
from firmware_model.sdo import AbortCode

__all__ = ["EDS_ENV_VAR", "Entry", "ObjectDictionary", "SdoAbort", "default_eds_path"]

EDS_ENV_VAR = "REDPAR_HIL_EDS"
"""Environment variable that overrides the EDS the simulated drives load."""

# CiA 301 data types -> struct code (little-endian); VISIBLE_STRING has none
_STRUCT = {0x1: "?", 0x2: "b", 0x3: "h", 0x4: "i", 0x5: "B", 0x6: "H", 0x7: "I", 0x15: "q", 0x1B: "Q"}
VISIBLE_STRING = 0x9


class SdoAbort(Exception):
    """An SDO access refused with a CiA 301 abort code."""

    def __init__(self, code: int, why: str = "") -> None:
        super().__init__(f"0x{code:08X} {why}".strip())
        self.code = int(code)


def default_eds_path() -> Path:
    """The drive EDS (``eds/redpar_drive.eds``, packaged in a wheel: firmware_model.resources), or
    ``$REDPAR_HIL_EDS`` if set."""
    override = os.environ.get(EDS_ENV_VAR)
    if override:
        return Path(override).expanduser()
    return data_file("eds", "redpar_drive.eds")


@dataclass(frozen=True, slots=True)
class Entry:
    """One sub-object as the EDS describes it."""

    index: int
    subindex: int
    name: str
    data_type: int
    access: str  # ro, wo, rw, rww, rwr, const
    mappable: bool
    default: int | str
    low: int | None = None
    high: int | None = None

    @property
    def readable(self) -> bool:
        return "r" in self.access or self.access == "const"

    @property
    def writable(self) -> bool:
        return "w" in self.access

    @property
    def size(self) -> int | None:
        """Bytes of a fixed-size value, None for strings."""
        code = _STRUCT.get(self.data_type)
        return struct.calcsize("<" + code) if code else None

    @property
    def bits(self) -> int:
        size = self.size
        return 8 * size if size is not None else 0

    @property
    def signed(self) -> bool:
        return _STRUCT.get(self.data_type, "B").islower()

    @property
    def struct_code(self) -> str:
        """The struct code of the value (KeyError for strings: they cannot be mapped)."""
        return _STRUCT[self.data_type]

    def encode(self, value: int | str) -> bytes:
        if self.data_type == VISIBLE_STRING:
            return str(value).encode("ascii")
        return struct.pack("<" + _STRUCT[self.data_type], value)

    def decode(self, data: bytes) -> int | str:
        """The value of ``data``; SdoAbort (wrong length) if it does not have the type's size."""
        if self.data_type == VISIBLE_STRING:
            return data.decode("ascii", errors="replace")
        size = self.size
        if size is None:
            raise SdoAbort(AbortCode.UNSUPPORTED_ACCESS, f"data type 0x{self.data_type:X}")
        if len(data) != size:
            code = AbortCode.LENGTH_TOO_HIGH if len(data) > size else AbortCode.LENGTH_TOO_LOW
            raise SdoAbort(code, f"{self.name}: {len(data)} bytes, the type has {size}")
        (value,) = struct.unpack("<" + _STRUCT[self.data_type], data)
        return int(value)

    def check_range(self, value: int | str) -> None:
        """SdoAbort (value too high / too low) outside the EDS limits or the type's range."""
        if isinstance(value, str):
            return
        lo, hi = self.low, self.high
        if lo is not None and value < lo:
            raise SdoAbort(AbortCode.VALUE_TOO_LOW, f"{self.name}: {value} < {lo}")
        if hi is not None and value > hi:
            raise SdoAbort(AbortCode.VALUE_TOO_HIGH, f"{self.name}: {value} > {hi}")


class ObjectDictionary:
    """Entries and current values of one node's dictionary."""

    def __init__(self, entries: dict[tuple[int, int], Entry], source: str = "") -> None:
        self.entries = entries
        self.source = source
        self.indexes = frozenset(i for i, _ in entries)
        self.values: dict[tuple[int, int], int | str] = {k: e.default for k, e in entries.items()}
        self.power_on: dict[tuple[int, int], int | str] = dict(self.values)
        """What a reset restores (the EDS defaults, overwritten by the drive's stored parameters)."""

    @classmethod
    def load(cls, node_id: int, path: str | os.PathLike[str] | None = None) -> ObjectDictionary:
        """Parse the EDS (``$NODEID`` resolved for ``node_id``) with canopen's ``import_od``; each
        file is parsed once per node id and modification time (the entries are immutable)."""
        eds = Path(path) if path is not None else default_eds_path()
        try:
            stamp = eds.stat().st_mtime_ns
        except OSError as exc:
            raise OSError(f"cannot read the EDS {eds}: {exc.strerror or exc}") from None
        return cls(dict(_parse(str(eds), node_id, stamp)), str(eds))

    def __contains__(self, key: object) -> bool:
        return key in self.entries

    def __iter__(self) -> Iterator[tuple[int, int]]:
        return iter(self.entries)

    def entry(self, index: int, subindex: int) -> Entry:
        """The entry, or SdoAbort "object does not exist" / "sub-index does not exist"."""
        e = self.entries.get((index, subindex))
        if e is None:
            if index in self.indexes:
                raise SdoAbort(AbortCode.NO_SUBINDEX, f"0x{index:04X}:{subindex}")
            raise SdoAbort(AbortCode.NO_OBJECT, f"0x{index:04X}")
        return e

    def __getitem__(self, key: tuple[int, int]) -> int | str:
        return self.values[key]

    def __setitem__(self, key: tuple[int, int], value: int | str) -> None:
        self.values[key] = value

    def store(self, key: tuple[int, int], value: int | str) -> None:
        """Set a value and make it the power-on value too (a stored parameter, CiA 301 0x1010)."""
        self.values[key] = self.power_on[key] = value

    def reset(self, low: int = 0x0000, high: int = 0xFFFF) -> None:
        """Back to the power-on values for indexes in [low, high] (reset communication: 0x1000-0x1FFF)."""
        for key, value in self.power_on.items():
            if low <= key[0] <= high:
                self.values[key] = value


@functools.lru_cache(maxsize=32)
def _parse(eds: str, node_id: int, _stamp: int) -> tuple[tuple[tuple[int, int], Entry], ...]:
    from canopen.objectdictionary import ODArray, ODRecord, ODVariable, import_od

    try:
        od = import_od(eds, node_id)
    except Exception as exc:  # the parser raises several types
        raise ValueError(f"cannot read the EDS {eds}: {exc}") from exc
    entries: dict[tuple[int, int], Entry] = {}

    def add(var: ODVariable) -> None:
        default = var.default if var.default is not None else (0 if var.data_type != VISIBLE_STRING else "")
        if isinstance(default, bytes):
            raise ValueError(f"EDS {eds}: 0x{var.index:04X}:{var.subindex}: DOMAIN/OCTET_STRING unsupported")
        entries[var.index, var.subindex] = Entry(
            var.index,
            var.subindex,
            var.name,
            int(var.data_type),
            var.access_type,
            bool(var.pdo_mappable),
            default,
            var.min,
            var.max,
        )

    for obj in od.values():
        if isinstance(obj, ODVariable):
            add(obj)
        elif isinstance(obj, ODRecord | ODArray):
            for sub in obj.values():
                add(sub)
    return tuple(entries.items())
