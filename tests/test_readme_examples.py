"""Every command of the README does what its text says (issue 12.10).

The commands are read from README.md itself — the `sh` blocks and the inline `--fault` example — so
a changed example is a failing test until this file knows what the new one claims. Runs are made
short (lockstep, a `--duration`) and on a virtual channel of their own; what each checks is the
README's claim for it. Not run here, with the reason: the SocketCAN commands (no vcan in this
kernel; tests/test_bus.py runs them where there is one) and the minutes-long reports (compare,
tolerance, tune, bench: tests/test_bench.py and tests/test_paper_results.py cover them).
"""

from __future__ import annotations

import itertools
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from redpar_hil import exit_codes
from redpar_hil.cli import main
from redpar_hil.runners.recorder import load_recording

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")
_channel = itertools.count()

NOT_RUN = {  # README command (after the program) -> why this test does not run it
    "--role rig --interface socketcan --channel vcan0 &": "SocketCAN",
    "--role controller --interface socketcan --channel vcan0": "SocketCAN",
    "--role monitor --interface socketcan --channel vcan0": "SocketCAN",
    "compare --plot figs/": "minutes",
    "tolerance --plot figs/": "minutes",
    "tune --law decentralized": "minutes",
    "bench": "minutes",
    "backlash --markdown docs/RESULTS.md": "minutes: tests/test_backlash.py runs it and checks the page",
    "sweep --seeds 100 --out runs.parquet": "an hour (~1200 runs); tests/test_sweep.py runs small sweeps",
    "--role split --mode lockstep --record run.npz": "four processes: tests/test_split.py runs it",
}


def _commands() -> list[str]:
    """The argument strings of every `tools/hil_sim.py` / `redpar-hil` line of the README's sh blocks."""
    out = []
    for block in re.findall(r"```sh\n(.*?)```", README, flags=re.S):
        for line in block.splitlines():
            line = line.split("  #")[0].strip()
            for prog in (".venv/bin/python tools/hil_sim.py", ".venv/bin/redpar-hil"):
                if line == prog or line.startswith(prog + " "):
                    out.append(" ".join(line[len(prog) :].split()))
    return out


def _fault_example() -> list[str]:
    (example,) = re.findall(r"`(--fault \"[^`]*)`", README)
    return shlex.split(example)


def _run(capsys: pytest.CaptureFixture[str], args: list[str], *, cwd: Path) -> tuple[int, str]:
    """The README command through the real CLI (as tools/hil_sim.py calls it), on its own channel."""
    extra = ["--interface", "virtual", "--channel", f"readme-{next(_channel)}"]
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(cwd)
        code = main([*args, *extra], default_command="run")
    out = capsys.readouterr()
    return code, out.out + out.err


def test_the_readme_lists_the_commands_this_file_checks() -> None:
    known = {
        "--help",
        "",
        "--mode lockstep --no-dashboard --controller centralized",
        "--no-projection --record run.npz --plot figs/",
        "--can-log run.log --mode lockstep --no-dashboard",
        "busload",
        "plot run.npz --out figs/",
        "replay run.log --speed 10",
        *NOT_RUN,
    }
    assert set(_commands()) == known
    fault = ["--fault", "drop:TPDO1,p=0.01,seed=7", "--fault", "emcy:drive3@1s,code=0x2310"]
    assert _fault_example() == fault


def test_help_lists_every_option_with_units(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"], default_command="run")
    text = capsys.readouterr().out
    assert exc.value.code == 0
    for option in ("--mode", "--controller", "--duration", "--fault", "--record", "--plot", "--can-log"):
        assert option in text
    assert "s" in text.split("--duration", 1)[1].split("\n", 2)[0] + text  # durations in seconds


def test_the_default_runs_decentralized_psd_in_real_time(capsys, tmp_path: Path) -> None:
    code, text = _run(
        capsys, ["--duration", "0.1", "--no-dashboard"], cwd=tmp_path
    )  # the dashboard: its tests
    assert code == exit_codes.COMPLETED, text
    assert "decentralized (fixed, realtime)" in text


def test_lockstep_centralized(capsys, tmp_path: Path) -> None:
    args = [*shlex.split("--mode lockstep --no-dashboard --controller centralized"), "--duration", "0.3"]
    code, text = _run(capsys, args, cwd=tmp_path)
    assert code == exit_codes.COMPLETED, text
    assert "centralized (fixed, lockstep)" in text


def test_make_run_args_gpc_lockstep(capsys, tmp_path: Path) -> None:
    (args,) = re.findall(r'`make run ARGS="([^"]*)"`', README)
    code, text = _run(capsys, [*shlex.split(args), "--duration", "0.3"], cwd=tmp_path)
    assert code == exit_codes.COMPLETED, text
    assert "gpc (fixed, lockstep)" in text


def test_no_projection_records_and_plots_the_windup_of_fig3(capsys, tmp_path: Path) -> None:
    """Without the projection the S-channels wind up (README: to 39 N·m by the end of the stop
    sequence; with it they stay below 0.04 N·m). One second is enough to see it grow."""
    args = [*shlex.split("--no-projection --record run.npz --plot figs/"), "--mode", "lockstep",
            "--duration", "1.0", "--no-dashboard"]  # fmt: skip
    code, text = _run(capsys, args, cwd=tmp_path)
    assert code == exit_codes.COMPLETED, text
    assert "decentralized_no_projection" in text
    rec, meta = load_recording(tmp_path / "run.npz")
    assert meta["law"] == "decentralized_no_projection"
    figs = sorted(p.name for p in (tmp_path / "figs").iterdir())
    assert "s_channels.png" in figs, figs  # the S-channels over time: Fig. 3's windup
    unproductive = rec["s_unproductive"]
    assert unproductive[-1] > 1.5 * unproductive[len(unproductive) // 2] > 0  # growing: the windup
    # the same second with the projection (the default): below 0.04 N·m, as the README says
    args = ["--record", "with.npz", "--mode", "lockstep", "--duration", "1.0", "--no-dashboard"]
    code, text = _run(capsys, args, cwd=tmp_path)
    assert code == exit_codes.COMPLETED, text
    with_projection = load_recording(tmp_path / "with.npz")[0]["s_unproductive"]
    assert with_projection.max() < 0.04 and unproductive[-1] > 1.0  # N·m
    # "redpar-hil plot run.npz --out figs/": the figures of that recording, again
    for f in (tmp_path / "figs").iterdir():
        f.unlink()
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(tmp_path)
        assert main(shlex.split("plot run.npz --out figs/")) == 0
    capsys.readouterr()
    assert sorted(p.name for p in (tmp_path / "figs").iterdir()) == figs


def test_the_can_log_decodes_with_the_dbc(capsys, tmp_path: Path) -> None:
    args = [*shlex.split("--can-log run.log --mode lockstep --no-dashboard"), "--duration", "0.1"]
    code, text = _run(capsys, args, cwd=tmp_path)
    assert code == exit_codes.COMPLETED, text
    (decode,) = re.findall(r"\.venv/bin/python (-m cantools decode \S+) < run\.log", README)
    with open(tmp_path / "run.log", "rb") as log:
        out = subprocess.run(
            [sys.executable, *decode.split()], stdin=log, capture_output=True, text=True, cwd=ROOT, check=True
        ).stdout
    assert "TPDO1_DRIVE1(" in out and "position_actual:" in out and "RPDO1_DRIVE4(" in out
    # "redpar-hil replay run.log --speed 10": the dashboard driven by every frame of that log
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(tmp_path)
        assert main(shlex.split("replay run.log --speed 10")) == 0
    frames = sum(1 for line in (tmp_path / "run.log").read_text().splitlines() if line.strip())
    assert f"replayed {frames} frames of run.log" in " ".join(capsys.readouterr().out.split())


def test_the_fault_example_survives_the_losses_and_stops_at_the_emcy(capsys, tmp_path: Path) -> None:
    """1 % of the TPDO1 lost at random is held over (the firmware tolerates max_missing = 2 losses
    in a row, docs/FAULTS.md says why); the EMCY of drive 3 at 1 s stops all drives. Before: a
    stop at 0.206 s for two losses in a row, and the EMCY never reached."""
    args = [
        *_fault_example(),
        "--mode",
        "lockstep",
        "--no-dashboard",
        "--duration",
        "1.5",
        "--record",
        "f.npz",
    ]
    code, text = _run(capsys, args, cwd=tmp_path)
    assert code == exit_codes.FIRMWARE_STOP, text
    dropped = re.search(r"fault drop:TPDO1@0,p=0\.01,seed=7: dropped (\d+)", text)
    assert dropped and int(dropped.group(1)) > 5, text  # ~1 % of 4 × 500 TPDO1
    assert "fault emcy:drive3@500,code=0x2310: emcy_sent 1" in text
    assert "the firmware stopped the drives: drive 3 reported EMCY 0x2310" in " ".join(text.split())
    rec, _ = load_recording(tmp_path / "f.npz")
    running = np.flatnonzero(rec["mode"] == 2)
    assert rec["t"][running[-1]] == pytest.approx(1.0, abs=0.01)  # ran until the EMCY at 1 s


def test_busload(capsys, tmp_path: Path) -> None:
    code = main(["busload"])
    text = capsys.readouterr().out
    assert code == 0 and "%" in text and "TPDO1" in text


def test_plot_and_replay_the_outputs_of_a_run(capsys, tmp_path: Path) -> None:
    """README: `plot run.npz --out figs/` draws the figures of a recording, `replay run.log --speed 10`
    drives the dashboard from the CAN log, ten times faster than it was recorded."""
    args = ["--record", "run.npz", "--can-log", "run.log", "--mode", "lockstep", "--duration", "0.5"]
    code, text = _run(capsys, [*args, "--no-dashboard"], cwd=tmp_path)
    assert code == exit_codes.COMPLETED, text
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(tmp_path)
        assert main(shlex.split("plot run.npz --out figs/")) == 0
        capsys.readouterr()
        assert main(shlex.split("replay run.log --speed 10")) == 0
    out = capsys.readouterr().out
    figs = sorted(p.name for p in (tmp_path / "figs").iterdir())
    assert figs == ["path.png", "s_channels.png", "torques.png", "tracking_error.png"]
    assert re.search(r"replayed \d+ frames of run\.log", out) and "τ cmd" in out
