"""The CAN message set, compiled from ``dbc/redpar_hil.dbc`` (the only place IDs, layouts and scaling live).

The DBC is loaded once with cantools (strict) and every message is compiled to a :class:`FrameCodec`:
a fast raw path (one precompiled :class:`struct.Struct`) for the control loop, and a physical path
(DBC scaling and range checks) for tools and tests. cantools stays available as the reference via
:attr:`MessageSet.database`. No python-can here: frames are ``(arbitration_id, bytes)``.

Supported subset (checked at load, anything else is rejected with a message naming the frame):
classic CAN, standard or extended IDs, little-endian (Intel) integer signals, no multiplexing.
"""

from __future__ import annotations

import functools
import math
import operator
import os
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cantools
from cantools.database.can import Database, Message, Signal

from .resources import data_file

__all__ = [
    "DBC_ENV_VAR",
    "FrameCodec",
    "FrameError",
    "MessageSet",
    "Saturator",
    "SignalSpec",
    "UnknownFrameError",
    "default_dbc_path",
    "value_table",
]

DBC_ENV_VAR = "REDPAR_HIL_DBC"
"""Environment variable that overrides the DBC file used by :func:`default_dbc_path`."""

# struct codes of byte-aligned little-endian integer fields, by bit length: (unsigned, signed)
_STRUCT_CODES: dict[int, tuple[str, str]] = {8: ("B", "b"), 16: ("H", "h"), 32: ("I", "i"), 64: ("Q", "q")}


class FrameError(ValueError):
    """A payload or value does not fit the DBC layout of a frame."""


class UnknownFrameError(FrameError, KeyError):
    """No frame of that name in the message set; the message lists the valid names."""

    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0]) if self.args else ""


def default_dbc_path() -> Path:
    """The project's DBC (``dbc/redpar_hil.dbc``: the checkout's, or the copy an installed wheel
    carries, see resources.py), or ``$REDPAR_HIL_DBC`` if set."""
    override = os.environ.get(DBC_ENV_VAR)
    if override:
        return Path(override).expanduser()
    return data_file("dbc", "redpar_hil.dbc")  # the checkout's dbc/, or the copy inside a wheel


@dataclass(frozen=True)
class SignalSpec:
    """One signal as the DBC defines it: layout, scaling, physical range and its raw equivalents."""

    name: str
    start: int  # least significant bit (Intel numbering)
    length: int  # bits
    signed: bool
    scale: float
    offset: float
    minimum: float | None  # physical, from the DBC
    maximum: float | None
    unit: str
    choices: Mapping[int, str] = field(default_factory=dict)

    @property
    def width_min(self) -> int:
        """Smallest raw value the bit width can hold."""
        return -(1 << (self.length - 1)) if self.signed else 0

    @property
    def width_max(self) -> int:
        """Largest raw value the bit width can hold."""
        return (1 << (self.length - 1)) - 1 if self.signed else (1 << self.length) - 1

    @property
    def raw_range(self) -> tuple[int, int]:
        """Raw values allowed by both the DBC min/max and the bit width, as ``(lo, hi)``."""
        lo, hi = self.width_min, self.width_max
        ends = [(v - self.offset) / self.scale for v in (self.minimum, self.maximum) if v is not None]
        if len(ends) == 2:
            lo = max(lo, math.ceil(min(ends) - 1e-6))
            hi = min(hi, math.floor(max(ends) + 1e-6))
        return lo, hi

    def raw_to_phys(self, raw: int) -> float:
        """Physical value of a raw integer: ``raw * scale + offset``."""
        return raw * self.scale + self.offset

    def phys_to_raw(self, phys: float) -> int:
        """Nearest raw integer of a physical value: ``round((phys - offset) / scale)`` (no range check)."""
        if not math.isfinite(phys):
            raise FrameError(f"signal {self.name!r}: value {phys!r} is not finite")
        return round((phys - self.offset) / self.scale)

    def saturator(self) -> Saturator:
        """phys -> raw saturated to :attr:`raw_range` (:class:`Saturator`), for informative signals."""
        return Saturator(self)

    @property
    def values(self) -> dict[str, int]:
        """The value table by name: name -> raw value (empty without one)."""
        return {label: raw for raw, label in self.choices.items()}


class Saturator:
    """A physical value to the raw value of one signal, saturated to the signal's raw range: for the
    informative signals (telemetry) whose values are sent at the range end rather than refused.

    One rule, in the firmware (model and C) and the rig alike: ``round((phys - offset) / scale)``
    (ties to even, as Python's ``round`` and C's ``nearbyint``), below the range its lower end, above
    it its upper end, ``±inf`` the end it points to, NaN (no value) the raw value of 0.
    Scaling and overflow: the quotient is compared with the range in float64 before it is rounded, so
    no value overflows the raw word; within the range the error is at most 0.5 LSB (``scale``)."""

    __slots__ = ("hi", "lo", "offset", "scale")

    def __init__(self, spec: SignalSpec) -> None:
        self.scale, self.offset = spec.scale, spec.offset
        self.lo, self.hi = spec.raw_range

    def raw(self, phys: float) -> int:
        """The saturated raw value of ``phys`` (see the class docstring)."""
        if phys != phys:  # NaN
            phys = 0.0
        q = (phys - self.offset) / self.scale
        if q <= self.lo:
            return self.lo
        if q >= self.hi:
            return self.hi
        return round(q)


def _signal_spec(sig: Signal) -> SignalSpec:
    choices = {int(k): str(v) for k, v in (sig.choices or {}).items()}
    return SignalSpec(
        name=sig.name,
        start=sig.start,
        length=sig.length,
        signed=sig.is_signed,
        scale=sig.scale,
        offset=sig.offset,
        minimum=sig.minimum,
        maximum=sig.maximum,
        unit=sig.unit or "",
        choices=choices,
    )


def _struct_format(length: int, signals: tuple[SignalSpec, ...]) -> str | None:
    """``struct`` format of the layout if every signal is a byte-aligned 8/16/32/64-bit field, else None."""
    fmt, pos = ["<"], 0
    for s in signals:
        if s.start % 8 or s.length not in _STRUCT_CODES or s.start < pos:
            return None
        fmt.append("x" * ((s.start - pos) // 8))
        fmt.append(_STRUCT_CODES[s.length][s.signed])
        pos = s.start + s.length
    fmt.append("x" * ((length * 8 - pos) // 8))
    return "".join(fmt)


class FrameCodec:
    """One compiled DBC message: fast raw encode/decode and the scaled physical path."""

    __slots__ = (
        "_index",
        "_pack",
        "_unpack",
        "cycle_time",
        "frame_id",
        "is_extended_frame",
        "length",
        "name",
        "senders",
        "signal_names",
        "signals",
        "struct_format",
    )

    def __init__(self, message: Message) -> None:
        """Compile ``message``; raises FrameError for layouts outside the supported subset."""
        self.name: str = message.name
        self.frame_id: int = message.frame_id
        self.is_extended_frame: bool = bool(message.is_extended_frame)
        self.length: int = message.length
        self.senders: tuple[str, ...] = tuple(message.senders)
        self.cycle_time: float | None = message.cycle_time / 1000.0 if message.cycle_time else None
        if message.is_fd or self.length > 8:
            raise FrameError(f"frame {self.name}: only classic CAN frames (<= 8 bytes) are supported")
        for sig in message.signals:
            if sig.byte_order != "little_endian" or sig.is_float or sig.is_multiplexer or sig.multiplexer_ids:
                raise FrameError(
                    f"frame {self.name}, signal {sig.name}: only little-endian, non-multiplexed "
                    "integer signals are supported"
                )
        self.signals: tuple[SignalSpec, ...] = tuple(
            sorted((_signal_spec(s) for s in message.signals), key=lambda s: s.start)
        )
        self.signal_names: tuple[str, ...] = tuple(s.name for s in self.signals)
        self._index: dict[str, SignalSpec] = {s.name: s for s in self.signals}
        self.struct_format: str | None = _struct_format(self.length, self.signals)
        self._pack: Callable[..., bytes]
        self._unpack: Callable[[Any], tuple[int, ...]]
        if self.struct_format is not None:
            compiled = struct.Struct(self.struct_format)
            self._pack, self._unpack = compiled.pack, compiled.unpack
        else:
            self._pack, self._unpack = self._pack_bits, self._unpack_bits

    def __repr__(self) -> str:
        return f"FrameCodec({self.name}, id=0x{self.frame_id:X}, dlc={self.length}, {self.signal_names})"

    # -- raw path (hot loop) -------------------------------------------------------------------

    def indices(self, *names: str) -> tuple[int, ...]:
        """Where the signals ``names`` are in :meth:`decode_raw`'s tuple: fields bound by DBC name."""
        return tuple(self._position(n) for n in names)

    def packer(self, *names: str) -> Callable[..., bytes]:
        """:meth:`encode_raw` taking the raw values in the order of ``names`` (every signal of the
        frame, by DBC name): the caller binds fields by name, not by the DBC's bit order."""
        if sorted(names) != sorted(self.signal_names):
            raise FrameError(
                f"frame {self.name}: a packer names every signal once; valid: {', '.join(self.signal_names)}"
            )
        if names == self.signal_names:
            return self.encode_raw
        take = tuple(names.index(n) for n in self.signal_names)
        encode = self.encode_raw
        return lambda *raw: encode(*[raw[i] for i in take])

    def _position(self, name: str) -> int:
        self.signal(name)  # FrameError naming the valid signals
        return self.signal_names.index(name)

    def encode_raw(self, *raw: int) -> bytes:
        """Payload from raw integers in :attr:`signal_names` order; FrameError if one overflows its bits."""
        try:
            return self._pack(*raw)
        except struct.error:
            raise self._raw_error(raw) from None

    def decode_raw(self, data: bytes | bytearray | memoryview) -> tuple[int, ...]:
        """Raw integers in :attr:`signal_names` order; FrameError if the DLC differs from the DBC."""
        if len(data) != self.length:
            raise FrameError(f"frame {self.name}: expected DLC {self.length}, received {len(data)}")
        return self._unpack(data)

    def _raw_error(self, raw: tuple[Any, ...]) -> FrameError:
        if len(raw) != len(self.signals):
            return FrameError(
                f"frame {self.name}: expected {len(self.signals)} raw values {self.signal_names}, "
                f"got {len(raw)}"
            )
        for s, value in zip(self.signals, raw, strict=True):
            if not hasattr(value, "__index__"):
                return FrameError(
                    f"frame {self.name}, signal {s.name}: raw value must be an int, got {value!r}"
                )
            if not s.width_min <= value <= s.width_max:
                return FrameError(
                    f"frame {self.name}, signal {s.name}: raw value {value} outside the {s.length}-bit "
                    f"{'signed' if s.signed else 'unsigned'} range [{s.width_min}, {s.width_max}]"
                )
        return FrameError(f"frame {self.name}: cannot encode raw values {raw!r}")

    def _pack_bits(self, *raw: int) -> bytes:
        """Generic bit packing for layouts struct cannot express (odd widths or offsets)."""
        if len(raw) != len(self.signals):
            raise struct.error("wrong number of values")
        word = 0
        for s, value in zip(self.signals, raw, strict=True):
            try:
                value = operator.index(value)
            except TypeError:
                raise struct.error("required argument is not an integer") from None
            if not s.width_min <= value <= s.width_max:
                raise struct.error("value out of range")
            word |= (value & ((1 << s.length) - 1)) << s.start
        return word.to_bytes(self.length, "little")

    def _unpack_bits(self, data: bytes | bytearray | memoryview) -> tuple[int, ...]:
        word = int.from_bytes(data, "little")
        out = []
        for s in self.signals:
            value = (word >> s.start) & ((1 << s.length) - 1)
            if s.signed and value >> (s.length - 1):
                value -= 1 << s.length
            out.append(value)
        return tuple(out)

    # -- physical path ---------------------------------------------------------------------------

    def signal(self, name: str) -> SignalSpec:
        """The :class:`SignalSpec` of ``name``; FrameError naming the valid signals if unknown."""
        try:
            return self._index[name]
        except KeyError:
            raise FrameError(
                f"frame {self.name} has no signal {name!r}; valid: {', '.join(self.signal_names)}"
            ) from None

    def raw_to_phys(self, signal: str, raw: int) -> float:
        """Physical value of one raw signal value."""
        return self.signal(signal).raw_to_phys(raw)

    def phys_to_raw(self, signal: str, phys: float | str) -> int:
        """Raw value of one physical value (or value-table name), range-checked against the DBC."""
        s = self.signal(signal)
        if isinstance(phys, str):
            for raw, label in s.choices.items():
                if label == phys:
                    return raw
            raise FrameError(
                f"frame {self.name}, signal {s.name}: unknown value name {phys!r}; "
                f"valid: {', '.join(s.choices.values()) or '(no value table)'}"
            )
        tol = abs(s.scale) * 1e-6  # the same tolerance cantools' strict range check uses
        too_low = s.minimum is not None and phys < s.minimum - tol
        too_high = s.maximum is not None and phys > s.maximum + tol
        if too_low or too_high:
            raise FrameError(
                f"frame {self.name}, signal {s.name}: {phys} {s.unit} outside the DBC range "
                f"[{s.minimum}, {s.maximum}]"
            )
        raw = s.phys_to_raw(phys)
        if not s.width_min <= raw <= s.width_max:
            raise FrameError(
                f"frame {self.name}, signal {s.name}: {phys} {s.unit} does not fit {s.length} bits"
            )
        return raw

    def encode(self, values: Mapping[str, float | str]) -> bytes:
        """Payload from physical values (every signal, by name); FrameError on a bad name or range."""
        unknown = set(values) - self._index.keys()
        missing = [n for n in self.signal_names if n not in values]
        if unknown or missing:
            problems = [f"missing {', '.join(missing)}"] if missing else []
            problems += [f"unknown {', '.join(sorted(unknown))}"] if unknown else []
            raise FrameError(
                f"frame {self.name}: {'; '.join(problems)}; valid signals: {', '.join(self.signal_names)}"
            )
        return self.encode_raw(*(self.phys_to_raw(n, values[n]) for n in self.signal_names))

    def decode(self, data: bytes | bytearray | memoryview) -> dict[str, float]:
        """Physical values by signal name (DBC scaling); FrameError if the DLC differs."""
        return {s.name: s.raw_to_phys(r) for s, r in zip(self.signals, self.decode_raw(data), strict=True)}


def value_table(frame: str, signal: str) -> dict[str, int]:
    """name -> raw value of one signal's value table in the default DBC (:func:`default_dbc_path`),
    read once per DBC: what the code names symbolically (controller modes, law IDs) the DBC numbers."""
    return dict(_value_tables(default_dbc_path())[frame, signal])


@functools.cache
def _value_tables(path: Path) -> dict[tuple[str, str], dict[str, int]]:
    messages = MessageSet.load(path)
    return {(f.name, s.name): s.values for f in messages.frames for s in f.signals if s.choices}


class MessageSet:
    """All frames of the DBC, compiled once; look them up by name or arbitration ID."""

    def __init__(self, database: Database, path: Path | None = None) -> None:
        """Compile every message of a loaded cantools ``database``."""
        self.database: Database = database
        self.path: Path | None = path
        self.frames: tuple[FrameCodec, ...] = tuple(FrameCodec(m) for m in database.messages)
        self._by_name: dict[str, FrameCodec] = {f.name: f for f in self.frames}
        self._by_id: dict[int, FrameCodec] = {f.frame_id: f for f in self.frames}
        self.node_ids: dict[str, int] = {}
        """CANopen node id of each DBC node (``NodeId`` attribute), where the DBC gives one."""
        for node in database.nodes:
            attr = node.dbc.attributes.get("NodeId") if node.dbc is not None else None
            if attr is not None:
                self.node_ids[node.name] = int(attr.value)

    @classmethod
    def load(cls, path: str | os.PathLike[str] | None = None) -> MessageSet:
        """Load and compile a DBC (strict); ``None`` means :func:`default_dbc_path`."""
        dbc = Path(path) if path is not None else default_dbc_path()
        try:
            database = cantools.database.load_file(dbc, database_format="dbc", strict=True)
        except OSError:
            raise
        except Exception as exc:  # cantools raises several parse/validation error types
            raise FrameError(f"cannot load DBC {dbc}: {exc}") from exc
        if not isinstance(database, Database):
            raise FrameError(f"{dbc} is not a CAN database")
        return cls(database, dbc)

    @property
    def names(self) -> tuple[str, ...]:
        """All frame names in DBC order."""
        return tuple(self._by_name)

    def frame(self, name: str) -> FrameCodec:
        """The frame called ``name``; UnknownFrameError listing the valid names otherwise."""
        try:
            return self._by_name[name]
        except KeyError:
            raise UnknownFrameError(
                f"no frame {name!r} in {self.path or 'the message set'}; valid: {', '.join(self.names)}"
            ) from None

    def by_id(self, arbitration_id: int) -> FrameCodec | None:
        """The frame with this arbitration ID, or None for IDs the DBC does not define."""
        return self._by_id.get(arbitration_id)

    def __contains__(self, name: object) -> bool:
        return name in self._by_name

    def __repr__(self) -> str:
        return f"MessageSet({self.path}, {len(self.frames)} frames)"
