"""Processor-in-the-loop: the C firmware cross-compiled for a Cortex-M4F, run under QEMU on the
per-period input frames of a recorded lockstep run, its output frames compared bit for bit with the
model's (`redpar-hil pil`, `make pil`; docs/FIRMWARE.md).

1. A lockstep run of the model firmware over the full reference trajectory, through the full CAN path
   (rig, python-can virtual bus): every period, the frames the firmware received and the model's
   output are kept.  The boot-up master (SDO) is Python on both sides: the frames it handles and
   sends are left out, its verdict per period is part of the input.
2. ``firmware/pil``: the firmware's sources and a bare-metal harness, built with ``arm-none-eabi-gcc
   -mcpu=cortex-m4 -mthumb -mfpu=fpv4-sp-d16 -mfloat-abi=hard -std=c99 -Wall -Wextra -Werror``.
3. ``qemu-system-arm -M mps2-an386 -icount shift=3`` (one instruction = 8 ns of virtual time, the
   core's SysTick at 25 MHz: 5 instructions per tick) runs it on the recorded input; its output
   frames are compared with the model's, period by period, and the ticks per period give the
   instructions per period (an instruction count, not a cycle count: a real Cortex-M4 at 170 MHz takes
   1-2 cycles for most instructions and more for loads, branches and the FPU's division and square
   root, so the time per period is an estimate).
"""

from __future__ import annotations

import argparse
import shutil
import struct
import subprocess
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import can
from rich.console import Console
from rich.table import Table

from firmware_model.codec import MessageSet
from firmware_model.cycle import Firmware, Mode
from firmware_model.native import CFirmware

from ..exit_codes import USAGE as EXIT_USAGE
from ..rig.drive import DriveConfig
from ..rig.rig import Rig
from ..runners.loop import HilLoop
from ..runners.session import build_firmware, build_reference
from ..settings import RunConfig

REPO = Path(__file__).resolve().parents[2]
FIRMWARE = REPO / "firmware"
TARGET_FLAGS = (
    "-mcpu=cortex-m4",
    "-mthumb",
    "-mfpu=fpv4-sp-d16",
    "-mfloat-abi=hard",
    "-std=c99",
    "-pedantic",
    "-Wall",
    "-Wextra",
    "-Werror",
    "-Wdouble-promotion",
    "-O2",
    "-ffp-contract=off",
    "-fno-fast-math",
)
ICOUNT_SHIFT = 3  # 2^3 ns of virtual time per instruction
TICK_NS = 40  # mps2's system clock, 25 MHz, clocks the SysTick
INSTRUCTIONS_PER_TICK = TICK_NS / 2**ICOUNT_SHIFT
TOOLS = {
    "arm-none-eabi-gcc": "gcc-arm-none-eabi libnewlib-arm-none-eabi",
    "qemu-system-arm": "qemu-system-arm",
}
NO_BOOT_STEP = 0xFFFFFFFF
PROFILE_CALLS = 100
STAGES = (  # the harness's profile, in its order
    "forward kinematics",
    "inverse kinematics",
    "inverse with angles",
    "model terms (Mr, n, R1)",
    "sin+cos",
    "sqrt (double, +1 mul, +1 add)",
    "division (double, +1 add)",
)
_FRAME = struct.Struct("<IB8s3x")  # fw_can_frame_t


class PilError(RuntimeError):
    """The PIL cannot run (a tool is missing, the build or QEMU failed); the message says which."""


def missing_tools() -> list[str]:
    """The Debian packages to install for the PIL (empty: everything is here)."""
    return sorted({pkg for tool, pkg in TOOLS.items() if shutil.which(tool) is None})


# ---------------------------------------------------------------------- the recorded run
@dataclass
class Period:
    """One period as the C part of the firmware sees it: its input frames, the boot-up master's
    verdict (NO_BOOT_STEP outside the boot-up) and the model's output without the boot-up's frames."""

    received: list[tuple[int, bytes]]
    boot: int
    start: list[tuple[int, bytes]]
    finish: list[tuple[int, bytes]]
    mode: Mode


@dataclass
class Recording:
    config: bytes
    reference: bytes
    n_reference: int
    periods: list[Period] = field(default_factory=list)


class _Recorder:
    """The model firmware, each period's C-side inputs and outputs kept (the loop sees the model)."""

    def __init__(self, model: Firmware) -> None:
        self.model = model
        self.periods: list[Period] = []
        self._boot_out: list[tuple[int, bytes]] | None = None
        if model.boot is not None:
            boot = model.boot
            start, step = boot.start_frames, boot.step

            def start_frames() -> list[tuple[int, bytes]]:
                out = start()
                self._boot_start = len(out)
                return out

            def boot_step() -> list[tuple[int, bytes]]:
                out = step()
                self._boot_out = list(out)  # a copy: the cycle appends its own frames to the list
                return out

            boot.start_frames, boot.step = start_frames, boot_step  # type: ignore[method-assign]
        self._boot_start = 0
        self._start: list[tuple[int, bytes]] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.model, name)

    def start_period(self) -> list[tuple[int, bytes]]:
        self._boot_start = 0
        out = self.model.start_period()
        self._start = out[self._boot_start :]
        return out

    def finish_period(self, frames: Iterable[tuple[int, bytes]]) -> list[tuple[int, bytes]]:
        frames = list(frames)
        model = self.model
        booting = model.status.mode is Mode.INIT and model.boot is not None
        seen = [f for f in frames if not (booting and f[0] in model._boot_ids)]
        self._boot_out = None
        out = model.finish_period(frames)
        boot, c_part = NO_BOOT_STEP, out
        if self._boot_out is not None:  # the boot-up master stepped: its verdict, its frames first
            b = model.boot
            assert b is not None
            boot = 2 if b.error else 1 if b.done else 0
            c_part = out[len(self._boot_out) :]
        self.periods.append(Period(seen, boot, self._start, c_part, model.status.mode))
        return out


def record(cfg: RunConfig, messages: MessageSet | None = None, max_periods: int | None = None) -> Recording:
    """A lockstep run of the model firmware over the whole reference trajectory (and its hold), each
    period's C-side inputs and the model's outputs kept, with the C firmware's configuration bytes."""
    messages = messages or MessageSet.load()
    cfg = replace(cfg, firmware=replace(cfg.firmware, implementation="model")).resolved()
    traj, reference = build_reference(cfg, None, False)
    c = build_firmware(replace(cfg, firmware=replace(cfg.firmware, implementation="c")), messages, reference)
    assert isinstance(c, CFirmware)
    positions, _ = reference.table()  # type: ignore[attr-defined]
    rec = Recording(bytes(c._ffi.buffer(c._cfg)), positions.astype("<f8").tobytes(), len(positions))
    with (
        can.Bus(interface="virtual", channel="pil-rig") as rig_bus,
        can.Bus(interface="virtual", channel="pil-rig") as ctrl_bus,
    ):
        dc = DriveConfig(rpdo_timeout_periods=cfg.rig.rpdo_timeout, sync_timeout_periods=cfg.rig.sync_timeout)
        rig = Rig(cfg.robot, rig_bus, messages, drive_config=dc)
        model = build_firmware(cfg, messages, reference)
        assert isinstance(model, Firmware)
        shim = _Recorder(model)
        loop = HilLoop(shim, rig, ctrl_bus)  # type: ignore[arg-type]
        limit = max_periods or 100_000
        while loop.n < limit and model.status.k < traj.n_samples:
            loop.step()
            if model.status.mode in (Mode.QUICK_STOP, Mode.FAULT):
                break
    rec.periods = shim.periods
    return rec


def write_input(rec: Recording, path: Path, ffi: Any) -> None:
    """pil_in.bin: header, the configuration struct, the reference, then per period its frames."""
    header = struct.pack(
        "<8I",
        0x4C495052,
        1,
        len(rec.config),
        ffi.sizeof("fw_can_frame_t"),
        rec.n_reference,
        len(rec.periods),
        0,
        0,
    )
    parts = [header, rec.config, rec.reference]
    for p in rec.periods:
        parts.append(struct.pack("<II", len(p.received), p.boot))
        parts += [_FRAME.pack(fid, len(data), bytes(data[:8]).ljust(8, b"\0")) for fid, data in p.received]
    path.write_bytes(b"".join(parts))


# ---------------------------------------------------------------------- build and run
def build(out_dir: Path) -> Path:
    """Cross-compile the firmware and the harness (-Werror) into out_dir/pil.elf."""
    missing = missing_tools()
    if missing:
        raise PilError(f"the PIL needs the Debian packages {' '.join(missing)} (apt-get install …)")
    out_dir.mkdir(parents=True, exist_ok=True)
    elf = out_dir / "pil.elf"
    sources = [*sorted(FIRMWARE.glob("*.c")), FIRMWARE / "pil" / "pil_main.c"]
    cmd = [
        "arm-none-eabi-gcc",
        *TARGET_FLAGS,
        f"-I{FIRMWARE}",
        "-nostartfiles",
        "-specs=nano.specs",
        "-specs=nosys.specs",
        f"-T{FIRMWARE / 'pil' / 'mps2_an386.ld'}",
        "-Wl,--gc-sections",
        *map(str, sources),
        "-lm",
        "-o",
        str(elf),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise PilError(f"arm-none-eabi-gcc failed: {proc.stderr.strip()}")
    return elf


def firmware_size(out_dir: Path) -> dict[str, int]:
    """Flash and RAM of the firmware alone (its objects, cross-compiled as for the board), by
    arm-none-eabi-size: text (code and constants: flash), data, bss; plus the structs a caller
    allocates (the state in RAM, the configuration in flash or RAM)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    objs = []
    for src in sorted(FIRMWARE.glob("*.c")):
        obj = out_dir / (src.stem + ".o")
        cmd = ["arm-none-eabi-gcc", *TARGET_FLAGS, f"-I{FIRMWARE}", "-ffunction-sections", "-c", str(src)]
        proc = subprocess.run([*cmd, "-o", str(obj)], capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise PilError(f"arm-none-eabi-gcc failed on {src.name}: {proc.stderr.strip()}")
        objs.append(str(obj))
    proc = subprocess.run(["arm-none-eabi-size", "-t", *objs], capture_output=True, text=True, check=True)
    total = proc.stdout.strip().splitlines()[-1].split()
    return {"text": int(total[0]), "data": int(total[1]), "bss": int(total[2])}


@dataclass
class PilResult:
    """The PIL run of one recorded run: periods, frames compared, instructions per period."""

    periods: int
    frames: int
    mismatches: list[str]
    instructions: list[float]  # per period
    modes: list[int]
    instructions_per_tick: float  # measured on a loop of known length (INSTRUCTIONS_PER_TICK expected)
    stack: int  # bytes of stack the run used at most (the harness's frames included)
    stages: dict[str, float]  # instructions per call of single stages, on the last period's values

    def running(self) -> list[float]:
        """Instructions of the periods in which the law ran."""
        return [n for n, m in zip(self.instructions, self.modes, strict=True) if m == 2]


def run_qemu(elf: Path, rec: Recording, ffi: Any, timeout: float = 1800.0) -> PilResult:
    """Run the harness under QEMU on the recording; compare its frames with the model's."""
    with tempfile.TemporaryDirectory(prefix="redpar-pil-") as tmp:
        work = Path(tmp)
        write_input(rec, work / "pil_in.bin", ffi)
        cmd = [
            "qemu-system-arm",
            "-M",
            "mps2-an386",
            "-cpu",
            "cortex-m4",
            "-nographic",
            "-monitor",
            "none",
            "-serial",
            "none",
            "-icount",
            f"shift={ICOUNT_SHIFT},align=off,sleep=off",
            "-semihosting-config",
            "enable=on,target=native",
            "-kernel",
            str(elf),
        ]
        proc = subprocess.run(cmd, cwd=work, capture_output=True, text=True, timeout=timeout, check=False)
        if proc.returncode != 0 or not (work / "pil_out.bin").exists():
            raise PilError(
                f"qemu-system-arm ended with {proc.returncode}: {(proc.stdout + proc.stderr).strip()}"
            )
        data = (work / "pil_out.bin").read_bytes()
    return _compare(data, rec)


def _compare(data: bytes, rec: Recording) -> PilResult:
    n, loop_n, loop_ticks = struct.unpack_from("<III", data, 0)
    at = 12
    mismatches: list[str] = []
    instructions: list[float] = []
    modes: list[int] = []
    frames = 0
    if n != len(rec.periods):
        mismatches.append(f"{n} periods run, {len(rec.periods)} recorded")
    for k, p in enumerate(rec.periods[:n]):
        ticks, mode = struct.unpack_from("<II", data, at)
        at += 8
        got = []
        for _ in range(2):
            (count,) = struct.unpack_from("<I", data, at)
            at += 4
            part = []
            for _ in range(count):
                fid, dlc, payload = _FRAME.unpack_from(data, at)
                at += _FRAME.size
                part.append((fid, payload[:dlc]))
            got.append(part)
        frames += len(got[0]) + len(got[1])
        for name, mine, model in (("start", got[0], p.start), ("finish", got[1], p.finish)):
            if mine != model and len(mismatches) < 10:
                mismatches.append(f"period {k} {name}: target {mine} model {model}")
        instructions.append(ticks * INSTRUCTIONS_PER_TICK)
        modes.append(mode)
    stack, n_stages = struct.unpack_from("<II", data, at)
    stage_ticks = struct.unpack_from(f"<{n_stages}I", data, at + 8)
    stages = {
        name: t * INSTRUCTIONS_PER_TICK / PROFILE_CALLS for name, t in zip(STAGES, stage_ticks, strict=True)
    }
    per_tick = (2 * loop_n + 2) / loop_ticks
    return PilResult(n, frames, mismatches, instructions, modes, per_tick, stack, stages)


# ---------------------------------------------------------------------- the command
CLOCK_HZ = 170e6  # a typical Cortex-M4F clock (e.g. STM32G4), for the estimate


def cmd_pil(args: argparse.Namespace, console: Console) -> int:
    from firmware_model import native

    from ..settings import load_run_config

    missing = missing_tools()
    if missing:
        console.print(f"redpar-hil pil: needs the Debian packages {' '.join(missing)} (apt-get install …)")
        return EXIT_USAGE
    why = native.available()
    if why:
        console.print(f"redpar-hil pil: {why}")
        return EXIT_USAGE
    ffi, _ = native._load()
    out = Path(args.out)
    try:
        elf = build(out)
        size = firmware_size(out / "objects")
    except PilError as exc:
        console.print(f"redpar-hil pil: {exc}")
        return EXIT_USAGE
    cfg = load_run_config(args.config)
    table = Table(title="PIL: the C firmware on an emulated Cortex-M4F (QEMU mps2-an386) vs the model")
    for col in (
        "law",
        "periods",
        "frames",
        "equal",
        "instructions / period: median",
        "p99",
        "max",
        "max @ 170 MHz",
    ):
        table.add_column(col, justify="right" if col not in ("law", "equal") else "left")
    failed = False
    for law in args.law or ("decentralized", "centralized", "gpc"):
        rec = record(cfg.with_law(law))
        res = run_qemu(elf, rec, ffi)
        failed = failed or bool(res.mismatches)
        running = sorted(res.running())
        p99 = running[min(len(running) - 1, int(0.99 * len(running)))]
        table.add_row(
            law,
            str(res.periods),
            str(res.frames),
            "yes" if not res.mismatches else f"NO: {res.mismatches[0]}",
            f"{running[len(running) // 2]:,.0f}",
            f"{p99:,.0f}",
            f"{running[-1]:,.0f}",
            f"{running[-1] / CLOCK_HZ * 1e3:.2f} ms",
        )
        console.print(
            f"{law}: stack {res.stack} B; per call: "
            + ", ".join(f"{k} {v:,.0f}" for k, v in res.stages.items())
            + f" instructions (calibration: {res.instructions_per_tick:.4f} per tick)"
        )
    console.print(table)
    console.print(
        f"firmware (arm-none-eabi-size, -O2): text {size['text']} B (flash), data {size['data']} B, "
        f"bss {size['bss']} B; fw_state_t {ffi.sizeof('fw_state_t')} B (RAM), "
        f"fw_config_t {ffi.sizeof('fw_config_t')} B (flash or RAM)"
    )
    console.print(
        "instructions, not cycles: at 170 MHz and one cycle per instruction; a Cortex-M4 spends more "
        "on loads, branches, FPU division/square root and the software double arithmetic (an estimate)"
    )
    return 1 if failed else 0


def register(sub: argparse._SubParsersAction, name: str) -> None:
    p = sub.add_parser(
        name,
        help="processor-in-the-loop: the C firmware cross-compiled for a Cortex-M4F, run under QEMU on a "
        "recorded run's input frames, its output compared with the model's; instructions per period "
        "(docs/FIRMWARE.md)",
    )
    p.add_argument(
        "--law",
        action="append",
        choices=("decentralized", "centralized", "gpc"),
        help="law (repeatable; default all three)",
    )
    p.add_argument("--config", type=Path, metavar="FILE.toml", help="run configuration over the defaults")
    p.add_argument(
        "--out", default=str(REPO / "build" / "pil"), metavar="DIR", help="where the target build goes"
    )
    p.set_defaults(func=cmd_pil)
