"""The controller's boot-up of its drives, as a CiA 302-style NMT master: frames only, no threads,
time-outs in control periods.

Per drive (all drives in parallel, one SDO transfer per drive and period):

1. NMT reset communication (or reset node, or none) to all nodes; wait for each drive's boot-up
   (heartbeat with state 0) - ``boot_timeout`` periods;
2. identity: read 0x1000 (device type) and 0x1018:1..3 (vendor-ID, product code, revision) and
   compare with the configuration (a value of None is not checked);
3. 0x6060 modes of operation = 10 (cyclic synchronous torque);
4. each PDO the DBC describes (RPDO1, TPDO1, TPDO2) by the CiA 301 mapping procedure: COB-ID
   invalid (bit 31), transmission type (and the RPDO deadline, event timer), mapping count 0, the
   entries (the DBC's signals, in order, as the objects ``objects`` names), count, COB-ID valid;
   the other PDOs (``unused_pdos``) invalid - a drive without them answers "object does not exist",
   which is accepted;
5. 0x1006 communication cycle period, 0x1017 producer heartbeat time, 0x1016:1 consumer heartbeat
   time for the controller's heartbeat, the quick stop (0x605A option code, 0x6085 deceleration),
   the drive's home offset 0x607C (``home_offsets``: a calibration's encoder zero correction, and
   the backlash flank the anti-backlash preload holds), then the ``extra`` writes;
6. NMT start to each drive, once every drive is configured. The CiA 402 enable sequence follows in
   ``cycle.Firmware``.

A drive that does not boot, does not answer an SDO within ``sdo_timeout`` periods, refuses a
write (its abort code) or has another identity stops the boot-up: :attr:`BootMaster.error` is one
line naming the drive, the object and the reason, and the cyclic phase never starts.
Every transfer is logged in :attr:`BootMaster.log`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .cia402 import NmtCommand, NmtState
from .codec import MessageSet
from .sdo import AbortCode, SdoClient, abort_text

__all__ = ["BootConfig", "BootMaster", "SdoLogEntry", "SdoStep", "drive_steps"]

Frame = tuple[int, bytes]

DEFAULT_OBJECTS: dict[str, tuple[int, int]] = {
    "controlword": (0x6040, 0),
    "target_torque": (0x6071, 0),
    "statusword": (0x6041, 0),
    "position_actual": (0x6064, 0),
    "velocity_actual": (0x606C, 0),
    "torque_actual": (0x6077, 0),
}
"""DBC signal -> CANopen object (index, subindex) the drives map it from (CiA 402)."""

RESETS = ("communication", "node", "none")
_COB_INVALID = 0x80000000


@dataclass(frozen=True)
class BootConfig:
    """What the controller configures in each drive at boot (data: TOML ``[boot]``, docs/CANOPEN.md)."""

    nodes: tuple[int, ...] = (1, 2, 3, 4)
    controller_node: int = 0x10
    reset: str = "communication"
    boot_timeout: int = 1000  # periods to wait for a boot-up
    sdo_timeout: int = 50  # periods to wait for one SDO response
    device_type: int | None = 0x00020192
    vendor_id: int | None = 0x5250484C
    product_code: int | None = 0x00000402
    revision: int | None = 0x00010000
    mode: int = 10
    sync_cycle_us: int = 2000  # 0x1006
    rpdo_deadline_ms: int = 10  # 0x1400:5 of the RPDO with the controlword (0: off)
    tpdo_types: dict[str, int] = field(default_factory=lambda: {"TPDO1": 1, "TPDO2": 20})
    rpdo_type: int = 1
    heartbeat_ms: int = 1000  # 0x1017 in each drive
    heartbeat_timeout_ms: int = 1500  # the controller's consumer time for each drive
    controller_heartbeat_timeout_ms: int = 1500  # 0x1016:1 in each drive (the controller's heartbeat)
    objects: dict[str, tuple[int, int]] = field(default_factory=lambda: dict(DEFAULT_OBJECTS))
    unused_pdos: tuple[str, ...] = ("RPDO2", "RPDO3", "RPDO4", "TPDO3", "TPDO4")
    quick_stop_option: int | None = 2  # 0x605A (None: not written)
    quick_stop_deceleration: int | None = None  # 0x6085, increments/s² (None: not written)
    home_offsets: tuple[int, ...] | None = None  # 0x607C per node (in `nodes` order), increments
    extra: tuple[tuple[int, int, int, int], ...] = ()  # (index, subindex, value, size in bytes)

    def __post_init__(self) -> None:
        if self.reset not in RESETS:
            raise ValueError(f"boot reset must be one of {', '.join(RESETS)}, got {self.reset!r}")
        for name in ("boot_timeout", "sdo_timeout"):
            if getattr(self, name) < 1:
                raise ValueError(f"boot {name} must be >= 1 period, got {getattr(self, name)}")
        if self.home_offsets is not None and len(self.home_offsets) != len(self.nodes):
            raise ValueError(
                f"boot home_offsets: {len(self.home_offsets)} values for {len(self.nodes)} nodes"
            )


@dataclass(frozen=True)
class SdoStep:
    """One SDO transfer of the boot-up: a write of ``data`` (or a read compared with ``expect``)."""

    index: int
    subindex: int
    what: str
    data: bytes | None = None  # None: upload
    expect: int | None = None
    absent_ok: bool = False  # "object does not exist" is accepted (disabling a PDO the drive lacks)

    def describe(self) -> str:
        where = f"0x{self.index:04X}:{self.subindex:02X} ({self.what})"
        if self.data is None:
            return f"read {where}"
        return f"write {where} = 0x{int.from_bytes(self.data, 'little'):X}"


@dataclass(frozen=True)
class SdoLogEntry:
    """One finished transfer: period, node, the step, the data read and the abort code (0 = ok)."""

    period: int
    node: int
    step: SdoStep
    data: bytes
    abort: int


def _u(value: int, size: int, signed: bool = False) -> bytes:
    return int(value).to_bytes(size, "little", signed=signed)


def _pdo_number(name: str) -> tuple[bool, int]:
    kind, number = name[:4], int(name[4:])
    if kind not in ("RPDO", "TPDO") or not 1 <= number <= 512:
        raise ValueError(f"not a PDO name: {name!r} (RPDO1..512, TPDO1..512)")
    return kind == "RPDO", number


def drive_steps(node: int, messages: MessageSet, cfg: BootConfig) -> list[SdoStep]:
    """The SDO transfers that configure drive ``node`` (see the module docstring)."""
    steps: list[SdoStep] = []
    for (index, sub, what), expect in zip(
        (
            (0x1000, 0, "device type"),
            (0x1018, 1, "vendor-ID"),
            (0x1018, 2, "product code"),
            (0x1018, 3, "revision number"),
        ),
        (cfg.device_type, cfg.vendor_id, cfg.product_code, cfg.revision),
        strict=True,
    ):
        if expect is not None:
            steps.append(SdoStep(index, sub, what, expect=expect))
    steps.append(SdoStep(0x6060, 0, "modes of operation", _u(cfg.mode, 1, signed=True)))
    name = next(n for n, nid in messages.node_ids.items() if nid == node)
    used = {"RPDO1": "RPDO1", "TPDO1": "TPDO1", "TPDO2": "TPDO2"}
    for pdo in used:
        receive, number = _pdo_number(pdo)
        codec = messages.frame(f"{pdo}_{name}")
        comm = (0x1400 if receive else 0x1800) + number - 1
        mapping = comm + 0x200
        cob = codec.frame_id
        ttype = cfg.rpdo_type if receive else cfg.tpdo_types.get(pdo, 1)
        steps.append(SdoStep(comm, 1, f"{pdo} COB-ID, invalid", _u(_COB_INVALID | cob, 4)))
        steps.append(SdoStep(comm, 2, f"{pdo} transmission type", _u(ttype, 1)))
        if receive:
            steps.append(SdoStep(comm, 5, f"{pdo} deadline (ms)", _u(cfg.rpdo_deadline_ms, 2)))
        steps.append(SdoStep(mapping, 0, f"{pdo} mapping count", _u(0, 1)))
        for i, sig in enumerate(codec.signals, start=1):
            if sig.name not in cfg.objects:
                raise ValueError(f"boot objects: no object for DBC signal {sig.name!r} of {codec.name}")
            index, sub = cfg.objects[sig.name]
            entry = index << 16 | sub << 8 | sig.length
            steps.append(SdoStep(mapping, i, f"{pdo} entry {i}: {sig.name}", _u(entry, 4)))
        steps.append(SdoStep(mapping, 0, f"{pdo} mapping count", _u(len(codec.signals), 1)))
        steps.append(SdoStep(comm, 1, f"{pdo} COB-ID, valid", _u(cob, 4)))
    for pdo in cfg.unused_pdos:
        receive, number = _pdo_number(pdo)
        comm = (0x1400 if receive else 0x1800) + number - 1
        base = (0x200 if receive else 0x180) + 0x100 * (number - 1)
        steps.append(SdoStep(comm, 1, f"{pdo} off", _u(_COB_INVALID | (base + node), 4), absent_ok=True))
    steps.append(SdoStep(0x1006, 0, "communication cycle period (µs)", _u(cfg.sync_cycle_us, 4)))
    steps.append(SdoStep(0x1017, 0, "producer heartbeat time (ms)", _u(cfg.heartbeat_ms, 2)))
    consumer = cfg.controller_node << 16 | cfg.controller_heartbeat_timeout_ms
    steps.append(SdoStep(0x1016, 1, "consumer heartbeat time", _u(consumer, 4)))
    if cfg.quick_stop_option is not None:
        steps.append(SdoStep(0x605A, 0, "quick stop option code", _u(cfg.quick_stop_option, 2, signed=True)))
    if cfg.quick_stop_deceleration is not None:
        steps.append(
            SdoStep(0x6085, 0, "quick stop deceleration (inc/s²)", _u(cfg.quick_stop_deceleration, 4))
        )
    if cfg.home_offsets is not None:
        offset = cfg.home_offsets[cfg.nodes.index(node)]
        steps.append(SdoStep(0x607C, 0, "home offset (increments)", _u(offset, 4, signed=True)))
    for index, sub, value, size in cfg.extra:
        steps.append(SdoStep(index, sub, "configured write", _u(value, size, signed=value < 0)))
    return steps


class _Node:
    __slots__ = ("booted", "client", "name", "node", "started", "step", "steps", "waited")

    def __init__(self, node: int, name: str, steps: list[SdoStep]) -> None:
        self.node = node
        self.name = name
        self.client = SdoClient(node)
        self.steps = steps
        self.step = 0
        self.booted = False
        self.started = False
        self.waited = 0  # periods waiting for the current thing


class BootMaster:
    """Boots and configures the drives (see the module docstring): call :meth:`start_frames` at the
    period boundary, hand every received frame to :meth:`on_frame`, and call :meth:`step` once the
    period's frames are in; ``done`` or ``error`` ends it."""

    def __init__(self, config: BootConfig, messages: MessageSet) -> None:
        self.config = config
        self._nmt = messages.frame("NMT")
        names = {nid: n for n, nid in messages.node_ids.items()}
        self.nodes = [
            _Node(n, names.get(n, f"node {n}"), drive_steps(n, messages, config)) for n in config.nodes
        ]
        self._by_response = {nd.client.response_id: nd for nd in self.nodes}
        self._by_heartbeat = {0x700 + nd.node: nd for nd in self.nodes}
        self.period = 0
        self.reset_sent = False
        self.done = False
        self.error: str | None = None
        self.log: list[SdoLogEntry] = []
        self._pending: list[Frame] = []  # segment requests answered within the period

    @property
    def transfers(self) -> int:
        """SDO transfers each drive needs (the longest list)."""
        return max(len(nd.steps) for nd in self.nodes)

    def start_frames(self) -> list[Frame]:
        """The period boundary: the NMT reset, once."""
        if self.reset_sent or self.done or self.error:
            return []
        self.reset_sent = True
        reset = self.config.reset
        if reset == "none":
            for nd in self.nodes:
                nd.booted = True  # a drive already up: configured from its present state
            return []
        command = NmtCommand.RESET_NODE if reset == "node" else NmtCommand.RESET_COMMUNICATION
        return [(self._nmt.frame_id, self._nmt.encode_raw(command, 0))]

    def on_frame(self, frame_id: int, data: bytes) -> bool:
        """A received frame; True if the boot-up took it (an SDO response or a boot-up)."""
        nd = self._by_response.get(frame_id)
        if nd is not None:
            follow = nd.client.on_frame(data)
            if follow is not None:
                self._pending.append(follow)
            return True
        nd = self._by_heartbeat.get(frame_id)
        if nd is not None and self.reset_sent and data == bytes([NmtState.BOOT_UP]):
            nd.booted = True
        return False

    def step(self) -> list[Frame]:
        """After the period's frames: next requests, time-outs, NMT start; the frames to send."""
        out, self._pending = self._pending, []
        if self.done or self.error:
            return out
        cfg = self.config
        for nd in self.nodes:
            if nd.started:
                continue
            if not nd.booted:
                nd.waited += 1
                if nd.waited >= cfg.boot_timeout:
                    self._fail(
                        nd, f"did not boot within {cfg.boot_timeout} periods (no boot-up after NMT reset)"
                    )
                    return []
                continue
            client = nd.client
            if client.busy:
                nd.waited += 1
                if nd.waited >= cfg.sdo_timeout:
                    out.append(client.abort_frame(AbortCode.TIMEOUT))
                    step = nd.steps[nd.step]
                    self._fail(nd, f"no SDO answer to {step.describe()} within {cfg.sdo_timeout} periods")
                    return out
                continue
            if client.result is not None:
                if not self._check(nd, client.result.data, client.result.abort):
                    return out
                client.result = None
                nd.step += 1
            if nd.step < len(nd.steps):
                step = nd.steps[nd.step]
                nd.waited = 0
                if step.data is None:
                    out.append(client.upload(step.index, step.subindex))
                else:
                    out.append(client.download(step.index, step.subindex, step.data))
            else:
                nd.started = True  # configured; started with the others
        if all(nd.started for nd in self.nodes):  # no drive starts before every drive is configured
            out += [
                (self._nmt.frame_id, self._nmt.encode_raw(NmtCommand.START, nd.node)) for nd in self.nodes
            ]
            self.done = True
        self.period += 1
        return out

    def _check(self, nd: _Node, data: bytes, abort: int) -> bool:
        step = nd.steps[nd.step]
        self.log.append(SdoLogEntry(self.period, nd.node, step, data, abort))
        if abort:
            if step.absent_ok and abort in (AbortCode.NO_OBJECT, AbortCode.NO_SUBINDEX):
                return True
            verb = "refused" if step.data is not None else "could not"
            self._fail(nd, f"{verb} {step.describe()}: SDO abort {abort_text(abort)}")
            return False
        if step.expect is not None:
            value = int.from_bytes(data, "little")
            if len(data) != 4 or value != step.expect:
                self._fail(
                    nd,
                    f"{step.what} (0x{step.index:04X}:{step.subindex:02X}) is 0x{value:08X}, the boot "
                    f"configuration expects 0x{step.expect:08X}",
                )
                return False
        return True

    def _fail(self, nd: _Node, why: str) -> None:
        name = nd.name.lower().replace("drive", "drive ") if nd.name.startswith("DRIVE") else nd.name
        self.error = f"boot-up: {name} (node {nd.node}) {why}"

    def awaited(self) -> frozenset[int]:
        """The COB-IDs the boot-up waits for now: the boot-up of each drive not seen since the NMT
        reset, and the SDO responses of the transfers under way (a driver that waits for feedback
        each period waits for these during the boot-up: no TPDO1 comes before NMT start)."""
        awaited = {nd.client.response_id for nd in self.nodes if nd.client.busy}
        if self.reset_sent:
            awaited.update(0x700 + nd.node for nd in self.nodes if not nd.booted)
        return frozenset(awaited)
