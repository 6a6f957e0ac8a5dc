"""Worst-case bus load of the configured message set, from the DBC (DESIGN.md §4).

Rates: the SYNC-locked frames (DBC cycle time = the base period, i.e. SYNC, TPDO1, RPDO1) go every control
period Ts; TPDO2 every ``tpdo2_divider`` periods; controller and rig telemetry (CTRL_*, RIG_*) every
``telemetry_divider`` periods; other cyclic frames (heartbeats) at their DBC cycle time in wall-clock
time. Event-driven frames (NMT, EMCY) carry no steady load and are listed apart.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from firmware_model.codec import FrameCodec, MessageSet

__all__ = [
    "WARN_LOAD",
    "BusLoadError",
    "BusLoadReport",
    "BusLoadRow",
    "bus_load",
    "frame_bits",
]

WARN_LOAD = 0.80
"""Load fraction above which :attr:`BusLoadReport.warning` is set."""

_TPDO2_PREFIX = ("TPDO2_",)
_TELEMETRY_PREFIXES = ("CTRL_", "RIG_")


class BusLoadError(RuntimeError):
    """The configured message set needs more than 100 % of the bus."""


def frame_bits(data_bytes: int, *, extended: bool = False) -> int:
    """Worst-case bits on the wire of one classic data frame, stuff bits and interframe space included.

    Standard (11-bit) ID: ``47 + 8s + floor((34 + 8s - 1) / 4)``; extended (29-bit): ``67 + 8s +
    floor((54 + 8s - 1) / 4)``.
    """
    if not 0 <= data_bytes <= 8:
        raise ValueError(f"a classic CAN frame carries 0..8 data bytes, not {data_bytes}")
    return frame_bits_worst_case(data_bytes, extended)


def frame_bits_worst_case(data_bytes: int, extended: bool = False) -> int:
    """`frame_bits` without the range check: the bus monitor applies it as is to longer (CAN FD)
    payloads, where it is only a rough figure."""
    fixed, stuffable = (67, 54) if extended else (47, 34)
    return fixed + 8 * data_bytes + (stuffable + 8 * data_bytes - 1) // 4


@dataclass(frozen=True)
class BusLoadRow:
    """Load of one cyclic frame."""

    name: str
    frame_id: int
    dlc: int
    bits: int  # worst case per frame
    frames_per_s: float
    rate: str  # how the rate was derived, for the table

    @property
    def bits_per_s(self) -> float:
        """Worst-case bits per second of this frame."""
        return self.bits * self.frames_per_s

    @property
    def group(self) -> str:
        """The frame's family, e.g. ``TPDO1_DRIVEn`` for the four TPDO1 frames."""
        return re.sub(r"DRIVE\d+$", "DRIVEn", self.name)


@dataclass(frozen=True)
class BusLoadReport:
    """Per-frame worst-case load of a message set at one bitrate and control period."""

    bitrate: int
    period_s: float
    rows: tuple[BusLoadRow, ...]
    event_frames: tuple[str, ...]  # not counted: no steady rate

    @property
    def bits_per_s(self) -> float:
        """Total worst-case bits per second."""
        return sum(r.bits_per_s for r in self.rows)

    @property
    def load(self) -> float:
        """Total worst-case load as a fraction of the bitrate."""
        return self.bits_per_s / self.bitrate

    @property
    def warning(self) -> str | None:
        """A warning text if the load exceeds 80 %, else None."""
        if self.load <= WARN_LOAD:
            return None
        return (
            f"worst-case CAN bus load {self.load:.1%} at {self.bitrate / 1000:g} kbit/s and Ts = "
            f"{self.period_s * 1e3:g} ms exceeds {WARN_LOAD:.0%}: frames may be delayed past the period"
        )

    def check(self, force: bool = False) -> str | None:
        """Raise BusLoadError above 100 % unless ``force``; return :attr:`warning`."""
        if self.load > 1.0 and not force:
            raise BusLoadError(
                f"worst-case CAN bus load {self.load:.1%} at {self.bitrate / 1000:g} kbit/s and Ts = "
                f"{self.period_s * 1e3:g} ms exceeds 100 %; raise the bitrate, lengthen Ts or the "
                "telemetry dividers, or run it anyway with `redpar-hil run --force`"
            )
        return self.warning

    def format_table(self, per_frame: bool = False) -> str:
        """Plain-text table (one line per frame family, or per frame) with the total."""
        groups: dict[str, list[BusLoadRow]] = {}
        for row in sorted(self.rows, key=lambda r: r.frame_id):
            groups.setdefault(row.name if per_frame else row.group, []).append(row)
        header = ("frame", "id", "n", "DLC", "bits", "rate", "frames/s", "kbit/s", "load")
        lines = [header]
        for name, rows in groups.items():
            first, bps = rows[0], sum(r.bits_per_s for r in rows)
            lines.append(
                (
                    name,
                    f"0x{first.frame_id:03X}" + (f"-0x{rows[-1].frame_id:03X}" if len(rows) > 1 else ""),
                    str(len(rows)),
                    str(first.dlc),
                    str(first.bits),
                    first.rate,
                    f"{sum(r.frames_per_s for r in rows):g}",
                    f"{bps / 1000:.2f}",
                    f"{bps / self.bitrate:.1%}",
                )
            )
        total = ("total", "", str(len(self.rows)), "", "", "", f"{sum(r.frames_per_s for r in self.rows):g}")
        lines.append((*total, f"{self.bits_per_s / 1000:.2f}", f"{self.load:.1%}"))
        widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
        left = {0, 1, 5}

        def fmt(line: tuple[str, ...]) -> str:
            cells = (
                c.ljust(w) if i in left else c.rjust(w)
                for i, (c, w) in enumerate(zip(line, widths, strict=True))
            )
            return "  ".join(cells).rstrip()

        rule = "  ".join("-" * w for w in widths)
        out = [
            f"CAN bus load, worst case: {self.bitrate / 1000:g} kbit/s, Ts = {self.period_s * 1e3:g} ms"
            " (frames in arbitration order)",
            fmt(lines[0]),
            rule,
            *(fmt(line) for line in lines[1:-1]),
            rule,
            fmt(lines[-1]),
        ]
        if self.event_frames:
            out.append(f"not counted (event-driven): {', '.join(self.event_frames)}")
        if self.warning:
            out.append(f"WARNING: {self.warning}")
        return "\n".join(out)


def _rate(
    frame: FrameCodec, base_cycle: float, period_s: float, telemetry_divider: int, tpdo2_divider: int
) -> tuple[float, str]:
    assert frame.cycle_time is not None
    if frame.name.startswith(_TPDO2_PREFIX):
        return 1.0 / (period_s * tpdo2_divider), f"Ts x {tpdo2_divider}"
    if frame.name.startswith(_TELEMETRY_PREFIXES):
        return 1.0 / (period_s * telemetry_divider), f"Ts x {telemetry_divider}"
    if abs(frame.cycle_time - base_cycle) < 1e-9:
        return 1.0 / period_s, "Ts"
    return 1.0 / frame.cycle_time, f"{frame.cycle_time * 1e3:g} ms"


def bus_load(
    message_set: MessageSet,
    period_s: float,
    bitrate: int,
    telemetry_divider: int = 20,
    tpdo2_divider: int = 20,
) -> BusLoadReport:
    """Worst-case load of ``message_set`` at control period ``period_s`` (s) and ``bitrate`` (bit/s)."""
    if not period_s > 0:
        raise ValueError(f"control period must be > 0 s, got {period_s}")
    if not bitrate > 0:
        raise ValueError(f"bitrate must be > 0 bit/s, got {bitrate}")
    for name, divider in (("telemetry_divider", telemetry_divider), ("tpdo2_divider", tpdo2_divider)):
        if not (isinstance(divider, int) and divider >= 1):
            raise ValueError(f"{name} must be an integer >= 1, got {divider!r}")
    cyclic = [f for f in message_set.frames if f.cycle_time]
    events = tuple(f.name for f in message_set.frames if not f.cycle_time)
    if not cyclic:
        return BusLoadReport(bitrate, period_s, (), events)
    base_cycle = min(f.cycle_time for f in cyclic)
    rows = []
    for f in cyclic:
        fps, how = _rate(f, base_cycle, period_s, telemetry_divider, tpdo2_divider)
        rows.append(
            BusLoadRow(
                f.name, f.frame_id, f.length, frame_bits(f.length, extended=f.is_extended_frame), fps, how
            )
        )
    return BusLoadReport(bitrate, period_s, tuple(rows), events)
