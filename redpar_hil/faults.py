"""Fault injection: a schedule of faults (plain data) applied by one injector inside the HIL loop.

A :class:`Fault` says what goes wrong, where, when and for how long; a :class:`FaultInjector`
applies a list of them to one :class:`~redpar_hil.runners.loop.HilLoop` where a faulty cable,
transceiver or drive would act:

- **on the wire** - the frames still travel on the real python-can bus; the injector decides what
  each party sends (the controller's frames in ``HilLoop``, the rig's through ``Rig.tx_filter``)
  and, for bus-off, what it receives (the controller's drain, ``Rig.rx_filter``,
  ``Rig.set_drive_offline``). Frame faults act on the sending side, so every receiver, the CAN
  log and any monitor see the same faulty wire;
- **inside a drive** - through the drive's :class:`~redpar_hil.rig.drive.DriveHooks` (encoder
  offset or stuck, a lower torque limit, a fault cause that outlasts the EMCY);
- **at the operator's panel** - ``fault_reset`` calls :meth:`Firmware.fault_reset` at its time.

Time is simulated and counted in control periods of the run: period n starts with the n-th SYNC
at t = n·Ts, n = 0 at the first SYNC after start-up (the cyclic phase begins a few periods later,
once all drives report "operation enabled"; the recording's ``t`` column is the same clock).
A fault is active in the periods ``start <= n < start + duration``; without a duration it lasts to
the end of the run. Everything random comes from one ``random.Random`` per fault, seeded from the
fault's ``seed`` and its position in the list: the same schedule gives the same run, bit for bit.

Grammar (the CLI's ``--fault SPEC``; a TOML ``[[fault]]`` table has the same keys)::

    KIND[:TARGET][@AT][+FOR][,KEY=VALUE]...

    AT, FOR   an integer = periods, or seconds with a unit: 1.5s, 250ms (rounded to whole periods)
    TOML      kind = "drop", target = "TPDO1", at = 500 or "1s", for = 10 or "20ms", p = 0.01, ...

========================= ======================== ===============================================
kind                      target                   keys (defaults)
========================= ======================== ===============================================
``drop``                  frames                   ``p`` (1.0), ``count`` (no limit), ``seed`` (0)
``delay``                 frames                   ``n`` periods held back (1), ``p``, ``count``, ``seed``
``corrupt``               frames                   ``bits`` random bit flips (1 unless ``bit``/``dlc``),
                                                   ``bit`` (flip this bit, 0 = LSB of byte 0),
                                                   ``dlc`` (truncate / pad with random bytes), ``p``,
                                                   ``count``, ``seed``
``silent``                ``driveN``               (a drive that stops answering: it still receives)
``emcy``                  ``driveN``               ``code`` (0xFF00); FOR = how long the cause lasts
``encoder_glitch``        ``driveN``               ``inc`` increments added (FOR default 1 period)
``encoder_stuck``         ``driveN``               (the position repeats the last latched value)
``torque_limit``          ``driveN``               ``limit`` in ‰ of rated motor torque (required)
``sync_stall``            (none)                   (the controller's SYNC is not sent)
``bus_off``               ``controller``, ``rig``, (neither sends nor receives)
                          ``driveN``
``fault_reset``           (none)                   (the operator's explicit reset, at AT; no FOR)
========================= ======================== ===============================================

Frame targets: ``all`` (default); ``controller`` / ``rig`` / ``driveN`` = every frame that party
sends; a DBC frame name (``TPDO1_DRIVE2``); a group of the four drives' frames (``TPDO1``,
``TPDO2``, ``RPDO1``, ``EMCY``, ``HEARTBEAT``); a COB-ID of the message set (``0x182``). A frame is
handled by the first active frame fault that takes it (a ``p`` draw or a ``count`` can pass it on);
``corrupt`` changes it and passes it on. A delayed frame is sent n periods later at the same point
of the period (before the SYNC, after the law, or before the rig answers). A delayed SYNC therefore
arrives next to the next one: the rig advances the plant once per SYNC and its clock follows.
"""

from __future__ import annotations

import random
import re
from collections import Counter, deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, fields
from functools import cache
from typing import TYPE_CHECKING, Any

import can

from firmware_model.codec import MessageSet

from .config import ConfigError, Table
from .rig.drive import tx_codecs

if TYPE_CHECKING:
    from firmware_model.cycle import Firmware

    from .rig.rig import Rig

__all__ = [
    "KINDS",
    "Fault",
    "FaultError",
    "FaultEvent",
    "FaultInjector",
    "fault_party",
    "faults_from_toml",
    "parse_fault",
    "parse_time",
]

Frame = tuple[int, bytes]

EVENT_LOG_LENGTH = 1000
"""How many events :attr:`FaultInjector.events` keeps (starts, ends, one-shot actions)."""


class FaultError(ConfigError):
    """A fault that cannot be scheduled; the message names the fault and what is valid."""


@dataclass(frozen=True)
class KindSpec:
    """What a kind of fault acts on and which keys it takes."""

    target: str  # "frames", "drive", "party" or "none"
    keys: frozenset[str]
    summary: str
    default_duration: int | None = None  # periods; None = to the end of the run
    one_shot: bool = False  # no duration at all (happens at AT)


_FRAME_KEYS = frozenset({"p", "count", "seed"})
KINDS: dict[str, KindSpec] = {
    "drop": KindSpec("frames", _FRAME_KEYS, "frames are lost"),
    "delay": KindSpec("frames", _FRAME_KEYS | {"n"}, "frames arrive n periods late"),
    "corrupt": KindSpec("frames", _FRAME_KEYS | {"bits", "bit", "dlc"}, "payload bits flipped / wrong DLC"),
    "silent": KindSpec("drive", frozenset(), "the drive stops answering (it still receives)"),
    "emcy": KindSpec("drive", frozenset({"code"}), "the drive faults with an EMCY code"),
    "encoder_glitch": KindSpec("drive", frozenset({"inc"}), "encoder jumps by inc increments", 1),
    "encoder_stuck": KindSpec("drive", frozenset(), "encoder position stops changing"),
    "torque_limit": KindSpec("drive", frozenset({"limit"}), "the drive's torque limit is lowered"),
    "sync_stall": KindSpec("none", frozenset(), "the SYNC producer stops"),
    "bus_off": KindSpec("party", frozenset(), "a party neither sends nor receives"),
    "fault_reset": KindSpec("none", frozenset(), "the operator's fault reset", one_shot=True),
}

# key -> (type, low, high)
_KEY_RANGES: dict[str, tuple[type, float, float]] = {
    "p": (float, 0.0, 1.0),
    "count": (int, 1, 1 << 31),
    "seed": (int, 0, 1 << 63),
    "n": (int, 1, 100_000),
    "bits": (int, 0, 64),
    "bit": (int, 0, 63),
    "dlc": (int, 0, 8),
    "code": (int, 1, 0xFFFF),
    "inc": (int, -(1 << 31), (1 << 31) - 1),
    "limit": (int, 0, 32767),
}
_DRIVES = ("drive1", "drive2", "drive3", "drive4")
_PARTIES = ("controller", "rig", *_DRIVES)
DRIVE_GROUPS = ("TPDO1", "TPDO2", "RPDO1", "EMCY", "HEARTBEAT")


@dataclass(frozen=True)
class Fault:
    """One scheduled fault (see the module docstring for kinds, targets and keys).

    ``start`` and ``duration`` are control periods of the run (``duration`` None: to the end, or the
    kind's default); the other fields are the kind's keys, at their defaults when not used."""

    kind: str
    target: str = "all"
    start: int = 0
    duration: int | None = None
    p: float = 1.0
    count: int | None = None
    seed: int = 0
    n: int = 1
    bits: int = 0
    bit: int | None = None
    dlc: int | None = None
    code: int = 0xFF00
    inc: int = 0
    limit: int | None = None

    def __post_init__(self) -> None:
        spec = KINDS.get(self.kind)
        if spec is None:
            raise FaultError(f"unknown fault kind {self.kind!r}; valid: {', '.join(KINDS)}")
        target = self.target.strip()
        if spec.target in ("drive", "party"):
            target = target.lower()
            valid = _DRIVES if spec.target == "drive" else _PARTIES
            if target not in valid:
                raise FaultError(f"{self.kind}: target {self.target!r} is not one of {', '.join(valid)}")
        elif spec.target == "none":
            if target not in ("", "all"):
                raise FaultError(f"{self.kind} takes no target, got {self.target!r}")
            target = "all"
        elif not target:
            raise FaultError(f"{self.kind}: empty target")
        object.__setattr__(self, "target", target)
        if isinstance(self.start, bool) or not isinstance(self.start, int) or self.start < 0:
            raise FaultError(f"{self.kind}: start must be a whole number of periods >= 0, got {self.start!r}")
        if spec.one_shot and self.duration is not None:
            raise FaultError(f"{self.kind} happens at one instant: it takes no duration")
        duration = self.duration if self.duration is not None else spec.default_duration
        if duration is not None and (
            isinstance(duration, bool) or not isinstance(duration, int) or duration < 1
        ):
            raise FaultError(f"{self.kind}: duration must be >= 1 period, got {duration!r}")
        object.__setattr__(self, "duration", duration)
        for key, (kind_type, low, high) in _KEY_RANGES.items():
            value = getattr(self, key)
            if value is None:
                continue
            if kind_type is int and (isinstance(value, bool) or not isinstance(value, int)):
                raise FaultError(f"{self.kind}: {key} must be an integer, got {value!r}")
            if not low <= value <= high:
                raise FaultError(f"{self.kind}: {key} = {value!r} is outside [{low:g}, {high:g}]")
        if self.kind == "torque_limit" and self.limit is None:
            raise FaultError("torque_limit needs limit=PERMILLE (‰ of the rated motor torque)")
        if self.kind == "encoder_glitch" and self.inc == 0:
            raise FaultError("encoder_glitch needs inc=INCREMENTS (a non-zero jump)")
        if self.kind == "corrupt" and self.bits == 0 and self.bit is None and self.dlc is None:
            object.__setattr__(self, "bits", 1)
        used = spec.keys
        for f in fields(self):
            if f.name in _KEY_RANGES and f.name not in used and getattr(self, f.name) != f.default:
                raise FaultError(
                    f"{self.kind} takes no {f.name!r}; valid keys: {', '.join(sorted(used)) or '(none)'}"
                )

    @property
    def end(self) -> float:
        """First period after the fault (inf: to the end of the run)."""
        if KINDS[self.kind].one_shot:
            return self.start + 1
        return float("inf") if self.duration is None else self.start + self.duration

    def active(self, n: int) -> bool:
        """Whether the fault acts in period ``n``."""
        return self.start <= n < self.end

    @property
    def drive_index(self) -> int | None:
        """0..3 for a ``driveN`` target, else None."""
        return _DRIVES.index(self.target) if self.target in _DRIVES else None

    def spec(self) -> str:
        """The fault in the CLI grammar (what ``parse_fault`` reads back)."""
        spec = KINDS[self.kind]
        head = self.kind
        if spec.target != "none":
            head += f":{self.target}"
        head += f"@{self.start}"
        if self.duration is not None and self.duration != spec.default_duration:
            head += f"+{self.duration}"
        keys = []
        for f in fields(self):
            if f.name in spec.keys and getattr(self, f.name) != f.default:
                value = getattr(self, f.name)
                keys.append(f"{f.name}=0x{value:04X}" if f.name == "code" else f"{f.name}={value}")
        if self.kind == "corrupt" and self.bits == 1 and self.bit is None and self.dlc is None:
            keys = [k for k in keys if k != "bits=1"]
        return ",".join([head, *keys])

    def __str__(self) -> str:
        return self.spec()


# ---------------------------------------------------------------------------- parsing

_TIME = re.compile(r"^\s*(?:(?P<periods>\d+)|(?P<value>\d+(?:\.\d*)?|\.\d+)\s*(?P<unit>s|ms))\s*$")
_HEAD = re.compile(r"^(?P<kind>[A-Za-z_]+)(?::(?P<target>[^@+]*))?(?:@(?P<at>[^+]*))?(?:\+(?P<for>.*))?$")


def parse_time(value: object, period: float, what: str = "time") -> int:
    """Periods from an integer (periods) or a string: ``"250"`` periods, ``"1.5s"``, ``"20ms"``."""
    if isinstance(value, bool):
        raise FaultError(f"{what}: expected periods or seconds with a unit (1.5s, 20ms), got {value!r}")
    if isinstance(value, int):
        if value < 0:
            raise FaultError(f"{what}: {value} periods is negative")
        return value
    if isinstance(value, float):
        raise FaultError(
            f"{what}: {value!r} has no unit; give periods as an integer (250) or seconds with a "
            f"unit as a string ('{value}s')"
        )
    if not isinstance(value, str):
        raise FaultError(f"{what}: expected periods or seconds with a unit (1.5s, 20ms), got {value!r}")
    m = _TIME.match(value)
    if m is None:
        raise FaultError(
            f"{what}: {value!r} is not a time; use periods (250) or seconds with a unit (1.5s, 20ms)"
        )
    if m["periods"] is not None:
        return int(m["periods"])
    seconds = float(m["value"]) * (1e-3 if m["unit"] == "ms" else 1.0)
    return round(seconds / period)


def _number(key: str, text: str, where: str) -> int | float:
    kind_type = _KEY_RANGES[key][0]
    try:
        return float(text) if kind_type is float else int(text, 0)
    except ValueError:
        expected = "a number" if kind_type is float else "an integer (decimal or 0x hex)"
        raise FaultError(f"{where}: {key} must be {expected}, got {text!r}") from None


def _build(
    kind: str, target: Any, at: Any, duration: Any, keys: dict[str, Any], period: float, where: str
) -> Fault:
    if kind not in KINDS:
        raise FaultError(f"{where}: unknown fault kind {kind!r}; valid: {', '.join(KINDS)}")
    spec = KINDS[kind]
    unknown = sorted(set(keys) - spec.keys)
    if unknown:
        valid = ", ".join(["target", "at", "for", *sorted(spec.keys)])
        raise FaultError(f"{where}: {kind} takes no key {', '.join(map(repr, unknown))}; valid keys: {valid}")
    if target is not None and not isinstance(target, str | int):
        raise FaultError(f"{where}: target must be a name or a COB-ID, got {target!r}")
    start = 0 if at is None else parse_time(at, period, f"{where}: at")
    length = None if duration is None else parse_time(duration, period, f"{where}: for")
    if length is not None and length < 1:
        raise FaultError(f"{where}: for = {duration!r} is shorter than one period ({period * 1e3:g} ms)")
    try:
        return Fault(
            kind,
            "all" if target is None else (hex(target) if isinstance(target, int) else target),
            start,
            length,
            **keys,
        )
    except FaultError as exc:
        raise FaultError(f"{where}: {exc}") from None


def parse_fault(text: str, period: float, messages: MessageSet | None = None) -> Fault:
    """One fault from the CLI grammar ``KIND[:TARGET][@AT][+FOR][,KEY=VALUE]...``; frame targets
    are checked against the message set (the project's DBC by default)."""
    where = f"--fault {text!r}"
    head, *pairs = text.split(",")
    m = _HEAD.match(head.strip())
    if m is None:
        raise FaultError(f"{where}: expected KIND[:TARGET][@AT][+FOR][,KEY=VALUE]...")
    kind = m["kind"].lower()
    target, at, duration = m["target"], m["at"], m["for"]
    keys: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        key, value = key.strip().lower(), value.strip()
        if not sep or not key or not value:
            raise FaultError(f"{where}: {pair!r} is not KEY=VALUE")
        if key in ("target", "at", "for"):
            given = {"target": target, "at": at, "for": duration}[key]
            if given is not None:
                raise FaultError(f"{where}: {key} given twice")
            if key == "target":
                target = value
            elif key == "at":
                at = value
            else:
                duration = value
            continue
        if key in keys:
            raise FaultError(f"{where}: {key} given twice")
        if key not in _KEY_RANGES:
            valid = ", ".join(["target", "at", "for", *sorted(KINDS[kind].keys)]) if kind in KINDS else ""
            raise FaultError(f"{where}: unknown key {key!r}" + (f"; valid keys: {valid}" if valid else ""))
        keys[key] = _number(key, value, where)
    for name, value in (("target", target), ("at", at), ("for", duration)):
        if value is not None and not value.strip():
            raise FaultError(f"{where}: empty {name}")
    fault = _build(kind, target, at, duration, keys, period, where)
    check_targets([fault], messages or _default_messages(), where)
    return fault


def faults_from_toml(
    tables: object, period: float, source: str, messages: MessageSet | None = None
) -> tuple[Fault, ...]:
    """The ``[[fault]]`` array of tables of a run configuration, validated strictly."""
    if tables is None:
        return ()
    if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
        raise FaultError(f"{source}: fault: expected an array of tables [[fault]], got {tables!r}")
    out = []
    for i, data in enumerate(tables):
        t = Table(data, f"fault[{i}]", source)
        kind = t.choice("kind", tuple(KINDS))
        spec = KINDS[kind]
        target = t.value("target", None)
        at = t.value("at", None)
        duration = t.value("for", None)
        keys: dict[str, Any] = {}
        for key in sorted(spec.keys):
            if t.has(key):
                kind_type, low, high = _KEY_RANGES[key]
                keys[key] = t.number(key, integer=kind_type is int, low=low, high=high)
        t.finish()
        where = f"{source}: fault[{i}] ({kind})"
        fault = _build(kind, target, at, duration, keys, period, where)
        check_targets([fault], messages or _default_messages(), where)
        out.append(fault)
    return tuple(out)


@cache
def _default_messages() -> MessageSet:
    return MessageSet.load()


# ---------------------------------------------------------------------------- targets


@dataclass(frozen=True)
class _Route:
    """Which frames a frame fault takes: COB-IDs (None = any) sent by a party (None = any)."""

    ids: frozenset[int] | None
    sender: str | None  # "controller" or "rig"


def _drive_ids(messages: MessageSet, index: int) -> frozenset[int]:
    return frozenset(c.frame_id for c in tx_codecs(messages, f"DRIVE{index + 1}"))


def resolve_frames(target: str, messages: MessageSet) -> _Route:
    """The frames a frame target names; FaultError listing the valid targets otherwise."""
    t = target.strip()
    low = t.lower()
    if low == "all":
        return _Route(None, None)
    if low in ("controller", "rig"):
        return _Route(None, low)
    if low in _DRIVES:
        return _Route(_drive_ids(messages, _DRIVES.index(low)), "rig")
    by_name = {f.name.lower(): f for f in messages.frames}
    if low in by_name:
        return _Route(frozenset({by_name[low].frame_id}), None)
    if t.upper() in DRIVE_GROUPS:
        return _Route(frozenset(messages.frame(f"{t.upper()}_DRIVE{i}").frame_id for i in range(1, 5)), None)
    try:
        cob = int(t, 0)
    except ValueError:
        cob = None
    if cob is not None:
        if messages.by_id(cob) is None:
            raise FaultError(f"no frame of the message set has COB-ID 0x{cob:03X}")
        return _Route(frozenset({cob}), None)
    raise FaultError(
        f"unknown frame target {target!r}; valid: all, controller, rig, drive1..drive4, a group "
        f"({', '.join(DRIVE_GROUPS)}), a COB-ID (0x182) or a frame name ({', '.join(messages.names)})"
    )


def check_targets(faults: Iterable[Fault], messages: MessageSet, where: str = "") -> None:
    """Raise FaultError if a frame fault names frames the message set does not have."""
    for f in faults:
        if KINDS[f.kind].target == "frames":
            try:
                resolve_frames(f.target, messages)
            except FaultError as exc:
                raise FaultError(f"{where or f.spec()}: {exc}") from None


# ---------------------------------------------------------------------------- the injector


@dataclass(frozen=True)
class FaultEvent:
    """Something the injector did: in period ``period``, fault number ``fault``, ``what``."""

    period: int
    fault: int
    what: str

    def __str__(self) -> str:
        return f"period {self.period}: fault {self.fault}: {self.what}"


@dataclass
class _FrameRule:
    index: int
    fault: Fault
    route: _Route
    rng: random.Random
    taken: int = 0  # frames this fault has acted on (for count)


@dataclass
class _Held:
    due: int
    phase: str  # "pre", "post" (controller) or "rig"
    frame: Frame
    index: int


@dataclass
class InjectorCounters:
    """What the injector did to frames, in total (per fault in ``FaultInjector.per_fault``)."""

    dropped: int = 0
    delayed: int = 0
    released: int = 0
    corrupted: int = 0
    blocked_tx: int = 0  # not sent: the sender was bus-off
    blocked_rx: int = 0  # not received: the receiver was bus-off

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


PARTIES = ("controller", "rig")


def fault_party(fault: Fault, messages: MessageSet) -> str | None:
    """Where a fault acts: in the controller, in the rig, or (None) on the frames of both."""
    spec = KINDS[fault.kind]
    if spec.target == "frames":
        return resolve_frames(fault.target, messages).sender
    if fault.kind in ("sync_stall", "fault_reset") or (
        fault.kind == "bus_off" and fault.target == "controller"
    ):
        return "controller"
    return "rig"


class FaultInjector:
    """Applies a fault schedule to the parties of one process; build it from a list of
    :class:`Fault`, pass it to ``HilLoop(..., injector=...)`` (or a role's driver / rig), inspect
    :attr:`counters`, :attr:`per_fault` and :attr:`events`.

    ``local``: the parties in this process (the `all` role: both).  A fault acts where its party is:
    frame faults on the sending side, drive faults in the rig.  With one party here, the frames of
    the other (a real controller board, real drives) are faulted as they are received - unless
    ``peer_at_source``: the other party is a process of the same run that applies its own faults
    (``--role split``), and the faults of that party are skipped here.  A fault that can act only
    in an absent party (a drive fault without the rig, the operator's fault reset without the
    firmware) is refused with a FaultError naming the role that can take it."""

    def __init__(
        self,
        faults: Sequence[Fault],
        messages: MessageSet,
        local: Sequence[str] = PARTIES,
        peer_at_source: bool = False,
    ) -> None:
        self.faults: tuple[Fault, ...] = tuple(faults)
        check_targets(self.faults, messages)
        self.messages = messages
        self.local = frozenset(local)
        remote = [p for p in PARTIES if p not in self.local]
        self.remote: str | None = remote[0] if len(remote) == 1 and not peer_at_source else None
        self.elsewhere = [False] * len(self.faults)  # applied by the other process of the run
        for i, f in enumerate(self.faults):
            party = fault_party(f, messages)
            if party is None or party in self.local:
                continue
            if peer_at_source:
                self.elsewhere[i] = True
            elif KINDS[f.kind].target not in ("frames",) and f.kind != "sync_stall":
                raise FaultError(
                    f"{f.spec()}: a {f.kind} fault acts in the {party}, which this process does not "
                    f"run; give it to --role {party} (or --role split / all)"
                )
        self.counters = InjectorCounters()
        self.per_fault: list[Counter[str]] = [Counter() for _ in self.faults]
        self.events: deque[FaultEvent] = deque(maxlen=EVENT_LOG_LENGTH)
        self.n = -1
        self.rig: Rig | None = None
        self.firmware: Firmware | None = None
        self._rules: list[_FrameRule] = []
        for i, f in enumerate(self.faults):
            if self.elsewhere[i]:
                continue
            rng = random.Random(f"redpar-hil-fault/{f.seed}/{i}")
            if KINDS[f.kind].target == "frames":
                self._rules.append(_FrameRule(i, f, resolve_frames(f.target, messages), rng))
            elif f.kind == "silent":
                self._rules.append(
                    _FrameRule(i, f, _Route(_drive_ids(messages, f.drive_index or 0), "rig"), rng)
                )
            elif f.kind == "sync_stall":
                sync = messages.frame("SYNC").frame_id
                self._rules.append(_FrameRule(i, f, _Route(frozenset({sync}), "controller"), rng))
        self._active: list[_FrameRule] = []
        self._held: list[_Held] = []
        self._hook_drives = sorted(
            {
                f.drive_index
                for i, f in enumerate(self.faults)
                if KINDS[f.kind].target == "drive" and f.kind != "silent" and not self.elsewhere[i]
            }
            - {None}
        )  # type: ignore[type-var]
        self._offline = [False] * 4
        self._parties: set[str] = set()  # bus-off parties this period
        self.controller_off = False
        self.rig_off = False

    # ------------------------------------------------------------------ wiring
    def attach(self, rig: Rig | None = None, firmware: Firmware | None = None) -> None:
        """The parties the injector acts on in this process: the rig (its tx/rx filters and drive
        hooks) and the firmware (the operator's fault reset); the driver calls the rest itself."""
        if rig is not None:
            self.rig = rig
            rig.tx_filter = self.rig_tx
            rig.rx_filter = self.rig_rx
        if firmware is not None:
            self.firmware = firmware

    def _log(self, index: int, what: str) -> None:
        self.events.append(FaultEvent(self.n, index, what))

    # ------------------------------------------------------------------ period boundary
    def begin_period(self, n: int) -> None:
        """Period ``n`` begins (before the controller's SYNC): start and end faults, the operator's
        fault reset, the frame faults and bus-off of the period.  The rig's part follows with the SYNC
        (:meth:`begin_rig_period`), where the rig takes it: in-process and in the rig role alike."""
        self.n = n
        fw = self.firmware
        for i, f in enumerate(self.faults):
            if n == f.start:
                self._log(i, f"start {f.spec()}")
                if fw is not None and f.kind == "fault_reset":
                    before = fw.status.mode.name
                    fw.fault_reset()
                    self._log(i, f"fault reset: firmware {before} -> {fw.status.mode.name}")
            elif n == f.end:
                self._log(i, f"end {f.spec()}")
        self._active = [r for r in self._rules if r.fault.active(n)]
        self._parties = {
            f.target
            for i, f in enumerate(self.faults)
            if f.kind == "bus_off" and f.active(n) and not self.elsewhere[i]
        }
        self.controller_off = "controller" in self._parties
        self.rig_off = "rig" in self._parties

    def begin_rig_period(self, n: int) -> None:
        """The rig takes SYNC ``n``: the drive faults of the period (EMCY at the start, bus-off of a
        drive, the encoder and torque hooks), before the rig handles what came with the SYNC."""
        rig = self.rig
        if rig is None:
            return
        for i, f in enumerate(self.faults):
            if n == f.start and f.kind == "emcy" and not self.elsewhere[i]:
                rig.drive_fault(f.drive_index or 0, f.code, i)
                self.per_fault[i]["emcy_sent"] += 1
        for i in range(4):
            off = _DRIVES[i] in self._parties
            if off != self._offline[i]:
                self._offline[i] = off
                rig.set_drive_offline(i, off)
        for i in self._hook_drives:
            hooks = rig.drives[i].hooks
            offset, stuck, limit, cause = 0, False, None, False
            for f in self.faults:
                if f.drive_index != i or not f.active(n):
                    continue
                if f.kind == "encoder_glitch":
                    offset += f.inc
                elif f.kind == "encoder_stuck":
                    stuck = True
                elif f.kind == "torque_limit":
                    limit = f.limit if limit is None else min(limit, f.limit)  # type: ignore[type-var]
                elif f.kind == "emcy" and f.duration is not None:
                    cause = True
            hooks.encoder_offset, hooks.encoder_stuck = offset, stuck
            hooks.torque_limit, hooks.fault_condition = limit, cause

    # ------------------------------------------------------------------ frames
    @property
    def controller_listens(self) -> bool:
        """False while the controller is bus-off: its drain discards what arrives."""
        return not self.controller_off

    def controller_rx_blocked(self, count: int) -> None:
        """The loop discarded ``count`` frames the bus-off controller would have received."""
        self.counters.blocked_rx += count

    def controller_tx(self, frames: list[Frame], phase: str) -> list[Frame]:
        """What of the controller's frames goes on the wire (``phase``: "pre" = SYNC time, "post" =
        after the law), with frames held back from earlier periods in front."""
        released = self.release(phase)
        if self.controller_off:
            self.counters.blocked_tx += len(frames) + len(released)
            return []
        if not self._active:
            return released + frames if released else frames
        return released + self._apply(frames, "controller", phase)

    def rig_tx(self, frames: list[Frame]) -> list[Frame]:
        """The rig's tx filter: what of the rig's frames goes on the wire."""
        if self.rig_off:
            self.counters.blocked_tx += len(frames)
            return []
        if not self._active:
            return frames
        return self._apply(frames, "rig", "rig")

    def received(self, frame: Frame) -> list[Frame]:
        """A frame of the other party as this process receives it (``remote``: that party is not
        faulted at its source here): lost, corrupted, or held back until :meth:`release` ``"rx"``."""
        if self.remote is None or not self._active:
            return [frame]
        return self._apply([frame], self.remote, "rx")

    def rig_rx(self, msg: can.Message) -> bool:
        """The rig's rx filter: whether the rig receives ``msg``."""
        if self.rig_off:
            self.counters.blocked_rx += 1
            return False
        return True

    def release(self, phase: str) -> list[Frame]:
        """Held frames due now at this point of the period (``"rig"``: the loop sends them on the
        rig's handle before the rig answers; ``"rx"``: received frames held back, delivered at the
        start of the period by a lone controller, after the SYNC by a lone rig)."""
        if not self._held:
            return []
        due = [h for h in self._held if h.due <= self.n and h.phase == phase]
        if not due:
            return []
        self._held = [h for h in self._held if not (h.due <= self.n and h.phase == phase)]
        if phase == "rig" and self.rig_off:
            self.counters.blocked_tx += len(due)
            return []
        self.counters.released += len(due)
        for h in due:
            self.per_fault[h.index]["released"] += 1
        return [h.frame for h in due]

    def _apply(self, frames: list[Frame], sender: str, phase: str) -> list[Frame]:
        out: list[Frame] = []
        c = self.counters
        for fid, data in frames:
            keep = True
            for rule in self._active:
                route = rule.route
                if route.sender is not None and route.sender != sender:
                    continue
                if route.ids is not None and fid not in route.ids:
                    continue
                f = rule.fault
                if f.count is not None and rule.taken >= f.count:
                    continue
                if f.p < 1.0 and rule.rng.random() >= f.p:
                    continue
                rule.taken += 1
                stats = self.per_fault[rule.index]
                if f.kind == "delay":
                    self._held.append(_Held(self.n + f.n, phase, (fid, data), rule.index))
                    c.delayed += 1
                    stats["delayed"] += 1
                    keep = False
                    break
                if f.kind == "corrupt":
                    data = _corrupt(data, f, rule.rng)
                    c.corrupted += 1
                    stats["corrupted"] += 1
                    continue
                c.dropped += 1  # drop, silent, sync_stall
                stats["dropped"] += 1
                keep = False
                break
            if keep:
                out.append((fid, data))
        return out

    # ------------------------------------------------------------------ reporting
    def summary(self) -> dict[str, Any]:
        """Plain data for the recording's metadata and the run result."""
        return {
            "faults": [f.spec() for f in self.faults],
            "reached": [self.n >= f.start for f in self.faults],  # False: the run ended before it
            "elsewhere": self.elsewhere,  # True: the other process of the run applies it
            "counters": self.counters.as_dict(),
            "per_fault": [dict(c) for c in self.per_fault],
            "events": [str(e) for e in self.events],
            "held": len(self._held),
        }


def _corrupt(data: bytes, f: Fault, rng: random.Random) -> bytes:
    """The payload with a wrong DLC and/or flipped bits (bit 0 = LSB of byte 0)."""
    b = bytearray(data)
    if f.dlc is not None:
        if f.dlc < len(b):
            del b[f.dlc :]
        else:
            b.extend(rng.getrandbits(8) for _ in range(f.dlc - len(b)))
    nbits = 8 * len(b)
    flips: list[int] = []
    if f.bit is not None and f.bit < nbits:
        flips.append(f.bit)
    if f.bits and nbits:
        flips.extend(rng.sample(range(nbits), min(f.bits, nbits)))
    for pos in flips:
        b[pos >> 3] ^= 1 << (pos & 7)
    return bytes(b)
