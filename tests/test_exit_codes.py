"""Exit codes of `redpar-hil run` (issue 12.6): completed 0, firmware stop 3 whatever stopped it,
interrupted 128 + signal; each through the real command line (lockstep, virtual bus)."""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path

import pytest

from redpar_hil import exit_codes
from redpar_hil.cli import main
from redpar_hil.runners.recorder import load_recording
from redpar_hil.runners.signals import StopRequest
from redpar_hil.settings import load_run_config

RUN = ["run", "--mode", "lockstep", "--no-dashboard", "--interface", "virtual"]
CFG = load_run_config()


def test_a_completed_run_exits_0(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    code = main([*RUN, "--duration", "0.1", "--record", str(tmp_path / "r.npz")])
    assert code == exit_codes.COMPLETED == 0
    assert load_recording(tmp_path / "r.npz")[1]["ended_by"] == "completed"
    assert "completed" in capsys.readouterr().out


def _workspace_faults() -> list[str]:
    """All four encoders drift together towards the nominal angles of (0.12, 0) m, each step below
    the jump limit (as tests/test_faults.py): the estimate leaves the workspace."""
    mech, rpi = CFG.robot.nominal_mechanism(), CFG.robot.drive.rad_per_increment
    q0, q1 = mech.inverse(0.0, 0.0).q1, mech.inverse(0.12, 0.0).q1
    start, steps = 6, 12
    return [
        f"encoder_glitch:drive{i + 1}@{start + j}+1000,inc={round((q1[i] - q0[i]) / rpi / steps)}"
        for i in range(4)
        for j in range(steps)
    ]


@pytest.mark.parametrize(
    ("faults", "config", "reason"),
    [
        (["emcy:drive1@50,code=0x7300"], "", "drive 1 reported EMCY 0x7300"),
        (["drop:TPDO1_DRIVE2@50"], "", "drive 2: TPDO1 missing"),
        (["encoder_glitch:drive3@50,inc=6000"], "", "drive 3: encoder jump"),
        (_workspace_faults(), "[firmware]\nmax_forward_residual = 0.0\n", "outside the workspace"),
    ],
    ids=["drive fault", "missing TPDO1", "encoder fault", "workspace"],
)
def test_a_firmware_stop_exits_3(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, faults: list[str], config: str, reason: str
) -> None:
    args = [*RUN, "--duration", "0.2", "--record", str(tmp_path / "r.npz")]
    if config:
        (tmp_path / "c.toml").write_text(config)
        args += ["--config", str(tmp_path / "c.toml")]
    for f in faults:
        args += ["--fault", f]
    code = main(args)
    out = capsys.readouterr().out
    assert code == exit_codes.FIRMWARE_STOP == 3, out
    assert reason in " ".join(out.split())
    meta = load_recording(tmp_path / "r.npz")[1]
    assert meta["ended_by"].startswith("firmware stop") and reason in meta["ended_by"]


def test_ctrl_c_exits_130(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """SIGINT once the command handles it (the other signals: tests/test_run_end.py, a subprocess)."""

    def interrupt_once_handled() -> None:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            handler = signal.getsignal(signal.SIGINT)
            if isinstance(getattr(handler, "__self__", None), StopRequest):
                signal.raise_signal(signal.SIGINT)  # delivered to the main thread
                return
            time.sleep(0.001)

    thread = threading.Thread(target=interrupt_once_handled)
    thread.start()
    try:
        code = main([*RUN, "--duration", "60", "--record", str(tmp_path / "r.npz")])
    finally:
        thread.join()
    out = capsys.readouterr().out
    assert code == exit_codes.interrupted(signal.SIGINT) == 130
    assert "interrupted (SIGINT)" in out
    arrays, meta = load_recording(tmp_path / "r.npz")
    assert meta["ended_by"] == "interrupted" and len(arrays["t"]) == meta["periods"] < 30000


def test_the_exit_codes_are_documented_in_the_help(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for line in ("0 completed", "2 bad input", "3 the firmware stopped the drives", "128+N interrupted"):
        assert line in text
    assert "SIGTERM 143" in text and "Ctrl-C 130" in text
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert "| 3 | the firmware stopped the drives" in readme and "| 128 + N | interrupted" in readme
