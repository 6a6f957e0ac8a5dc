"""The C firmware built for the target (Cortex-M4F, arm-none-eabi-gcc -Werror) and run there under QEMU
(processor-in-the-loop, issue 22): for a whole reference run of each law, its output frames equal the
model's, period by period.  Where the toolchain or QEMU is missing the tests skip, naming the Debian
packages (.ci/run installs them)."""

from __future__ import annotations

import shutil
import statistics
import subprocess
from pathlib import Path

import pytest

from firmware_model import native
from redpar_hil.reports import pil
from redpar_hil.settings import load_run_config

MISSING = pil.missing_tools()
needs_target = pytest.mark.skipif(
    bool(MISSING), reason=f"the PIL needs the Debian packages {' '.join(MISSING)} (apt-get install)"
)
needs_c = pytest.mark.skipif(native.available() is not None, reason=f"C firmware: {native.available()}")


@pytest.fixture(scope="module")
def elf(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return pil.build(tmp_path_factory.mktemp("pil"))


@needs_target
def test_the_firmware_cross_compiles_for_the_cortex_m4f_with_werror(tmp_path: Path) -> None:
    """Every source, alone, with the target's flags (-Wall -Wextra -Werror, hard float); flash and
    RAM from arm-none-eabi-size: code and constants only, no data or bss (no globals)."""
    size = pil.firmware_size(tmp_path)
    assert 5_000 < size["text"] < 128 * 1024 and size["data"] == 0 and size["bss"] == 0
    probe = tmp_path / "probe.c"  # the flags really are -Werror: a warning fails the build
    probe.write_text("int f(int x) { int unused; return x; }\n")
    proc = subprocess.run(
        ["arm-none-eabi-gcc", *pil.TARGET_FLAGS, "-c", str(probe), "-o", str(tmp_path / "p.o")]
    )
    assert proc.returncode != 0


def test_the_firmware_compiles_on_the_host_with_werror_as_c99(tmp_path: Path) -> None:
    """The same sources with the host's gcc, strict ISO C99 and the warnings the target build has."""
    gcc = shutil.which("gcc") or shutil.which("cc")
    if gcc is None:
        pytest.skip("no C compiler on the host (apt-get install gcc)")
    for src in sorted(pil.FIRMWARE.glob("*.c")):
        cmd = [
            gcc,
            "-std=c99",
            "-pedantic",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-Wdouble-promotion",
            "-Wconversion",
        ]
        cmd += [
            "-Wshadow",
            "-O2",
            "-ffp-contract=off",
            f"-I{pil.FIRMWARE}",
            "-c",
            str(src),
            "-o",
            str(tmp_path / "x.o"),
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        assert proc.returncode == 0, (src.name, proc.stderr)


@needs_target
@needs_c
@pytest.mark.slow
@pytest.mark.parametrize("law", ["decentralized", "centralized", "gpc"])
def test_pil_output_frames_are_the_models_for_a_whole_reference_run(elf: Path, law: str) -> None:
    """The boot-up, the enable sequence and the whole reference trajectory with its hold on the
    ±0.5 mm robot: every frame the target's firmware sends equals the model's; the instruction
    counts are those of a real run (the SysTick calibrated against a loop of known length)."""
    ffi, _ = native._load()
    rec = pil.record(load_run_config().with_law(law))
    res = pil.run_qemu(elf, rec, ffi)
    assert res.mismatches == []
    assert res.periods == len(rec.periods) > 1800 and res.frames > 9000
    assert res.instructions_per_tick == pytest.approx(pil.INSTRUCTIONS_PER_TICK, rel=1e-4)
    running = res.running()
    assert len(running) > 1800
    assert 10_000 < statistics.median(running) < 2_000_000 and res.stack < 64 * 1024
    assert all(v > 0 for v in res.stages.values())


@needs_target
@needs_c
def test_a_divergence_would_be_seen(elf: Path) -> None:
    """The comparison is not vacuous: one output byte of the recorded model changed is reported."""
    ffi, _ = native._load()
    rec = pil.record(load_run_config(), max_periods=60)
    k = next(i for i, p in enumerate(rec.periods) if p.finish)
    fid, data = rec.periods[k].finish[0]
    rec.periods[k].finish[0] = (fid, bytes([data[0] ^ 1]) + data[1:])
    res = pil.run_qemu(elf, rec, ffi)
    assert len(res.mismatches) == 1 and res.mismatches[0].startswith(f"period {k} finish")
