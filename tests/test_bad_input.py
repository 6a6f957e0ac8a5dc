"""Bad input through the real command line: one clear line on stderr, exit code 2, no traceback, and
nothing already recorded lost (an earlier recording at the same path is left as it was)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from redpar_hil.cli import main

ROOT = Path(__file__).resolve().parents[1]
RUN = ["run", "--mode", "lockstep", "--no-dashboard", "--interface", "virtual", "--duration", "0.01"]


def refused(capsys: pytest.CaptureFixture[str], *args: str, expect: str) -> str:
    """Run the CLI with `args`; assert exit 2, one line naming `expect`, no traceback."""
    code = main([*RUN, *args])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "error" in lines[0] and expect in lines[0], lines[0]
    return lines[0]


@pytest.fixture
def cfg_file(tmp_path: Path):
    def write(text: str, name: str = "run.toml") -> str:
        path = tmp_path / name
        path.write_text(text)
        return str(path)

    return write


# ---------------------------------------------------------------------------- command-line values


@pytest.mark.parametrize(
    ("args", "expect"),
    [
        (["--duration", "-1"], "argument --duration: must be > 0"),
        (["--duration", "abc"], "expected a number of seconds"),
        (["--duration", "1e9"], "use --repeat for longer runs"),
        (["--seed", "-3"], "argument --seed: must be >= 0"),
        (["--busy-wait", "-0.001"], "argument --busy-wait: must be between 0 and 1 s"),
        (["--bitrate", "5"], "argument --bitrate: 5 bit/s is outside"),
        (["--controller", "pid"], "invalid choice: 'pid'"),
        (["--mode", "fast"], "argument --mode"),
        (["--frobnicate"], "unrecognized arguments: --frobnicate"),
        (["--controller", "gpc", "--no-projection"], "--no-projection applies to the decentralized"),
        (["--repeat"], "--repeat runs until interrupted"),
        (["--fault", "explode"], "unknown fault kind 'explode'"),
        (["--fault", "drop:TPDO9"], "unknown frame target 'TPDO9'"),
        (["--fault", "drop:TPDO1,p=2"], "p = 2.0 is outside [0, 1]"),
        (["--fault", "torque_limit:drive2"], "needs limit="),
        (["--fault", "emcy:drive7"], "is not one of drive1"),
    ],
)
def test_bad_command_line_values(capsys, args: list[str], expect: str) -> None:
    refused(capsys, *args, expect=expect)


# ---------------------------------------------------------------------------- configuration files


@pytest.mark.parametrize(
    ("text", "expect"),
    [
        ("[controller\nlaw =", "TOML syntax error"),
        ('[controller]\nlaww = "gpc"\n', "unknown key(s) 'laww' in [controller]; valid keys"),
        ("[controller]\nlaw = 3\n", "controller.law: 3 is not one of"),
        ("[firmware]\nmax_missing = 1.5\n", "firmware.max_missing: expected an integer"),
        ("[robot.geometry]\nproximal_length = -0.3\n", "proximal_length: -0.3 is outside"),
        (
            "[robot.geometry]\nbase_points = [[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]\n",
            "cannot serve the workspace",
        ),
        ("[robot.workspace]\nhalf_width = 0.3\n", "cannot serve the workspace"),
        ('[bus]\nbitrate = "fast"\n', "bus.bitrate: expected an integer"),
        ('[[fault]]\nkind = "drop"\nprob = 0.5\n', "unknown key(s) 'prob' in [fault[0]]"),
        ('[[fault]]\nkind = "drop"\nat = 1.5\n', "1.5 has no unit"),
        ('[[fault]]\nkind = "bus_off"\ntarget = "monitor"\n', "is not one of controller, rig"),
        ('[firmware]\nmax_forward_residual = "big"\n', 'expected metres or "auto"'),
    ],
)
def test_bad_config_files(capsys, cfg_file, text: str, expect: str) -> None:
    path = cfg_file(text)
    line = refused(capsys, "--config", path, expect=expect)
    assert path in line  # the message names the file


def test_missing_config_file(capsys, tmp_path: Path) -> None:
    refused(capsys, "--config", str(tmp_path / "nope.toml"), expect="no such configuration file")


def test_config_that_is_a_directory(capsys, tmp_path: Path) -> None:
    refused(capsys, "--config", str(tmp_path), expect="cannot read")


def test_user_trajectory_leaving_the_workspace(capsys, cfg_file) -> None:
    cfg_file('[[segment]]\ntype = "line"\nstart = [0.0, 0.0]\nend = [0.15, 0.0]\n', "path.toml")
    path = cfg_file('[trajectory]\npath = "path.toml"\n')
    refused(capsys, "--config", path, expect="leaves the workspace |x|, |y| <= 0.08 m")


@pytest.mark.parametrize(
    ("text", "expect"),
    [
        ("[controller.decentralized]\nkd = 1e6\n", "controller.decentralized.kd: 1e+06 N·m·s/rad is too"),
        ("[controller.decentralized]\nkp = 1e9\n", "controller.decentralized.kp: 1e+09 N·m/rad is too large"),
        ("[controller.decentralized]\nki = 1e14\n", "controller.decentralized.ki: 1e+14"),
        ("[controller.centralized]\nkp = [1e12, 1e12]\n", "controller.centralized.kp: 1e+12 N/m (x)"),
        ("[controller.centralized]\nkd = [0.0, 1e9]\n", "controller.centralized.kd: 1e+09 N·s/m (y)"),
        ("[robot.drive]\ntorque_limit = 10.0\n", "drive.torque_limit: 10.0 N·m is over 16.383 × rated"),
        ("[robot.drive]\ntorque_limit = 2.0\n", "drive.torque_limit = 2.0 N·m is beyond the DBC's"),
        ("[robot.drive]\nrated_torque = 0.4\ntorque_limit = 0.8\n", "drive.rated_torque = 0.4 N·m does not"),
        ("[robot.drive]\nencoder_increments = 4096\n", "drive.encoder_increments = 4096 increments"),
    ],
)
def test_values_the_fixed_point_datapath_or_the_wire_cannot_hold(
    capsys, cfg_file, text: str, expect: str
) -> None:
    """Issue 12.4: these passed validation and ended in a traceback (exit 1)."""
    line = refused(capsys, "--config", cfg_file(text), expect=expect)
    assert "Q15.16" in line or "DBC" in line  # the limit and why


def test_user_trajectory_that_does_not_start_where_the_tool_is(capsys, cfg_file) -> None:
    """Issue 12.11: it ran 'completed' with a 10 mm reference step and saturated drives."""
    cfg_file('[[segment]]\ntype = "line"\nstart = [0.01, 0.0]\nend = [0.05, 0.0]\n', "path.toml")
    path = cfg_file('[trajectory]\npath = "path.toml"\n')
    line = refused(capsys, "--config", path, expect="the path starts at (0.01, 0) m, 10 mm from where")
    assert "start = [0, 0], end = [0.01, 0]" in line  # the segment to put first


def test_user_trajectory_that_starts_where_the_tool_is_runs(capsys, cfg_file) -> None:
    cfg_file('[[segment]]\ntype = "line"\nstart = [0.0, 0.0]\nend = [0.01, 0.0]\n', "path.toml")
    assert main([*RUN, "--config", cfg_file('[trajectory]\npath = "path.toml"\n')]) == 0


def test_user_trajectory_that_does_not_exist(capsys, cfg_file) -> None:
    path = cfg_file('[trajectory]\npath = "missing.toml"\n')
    refused(capsys, "--config", path, expect="cannot read path file")


# ---------------------------------------------------------------------------- buses and roles


def test_unknown_interface(capsys) -> None:
    refused(capsys, "--interface", "nosuchcan", expect="unknown interface; valid interfaces:")


def test_unknown_channel(capsys) -> None:
    refused(capsys, "--interface", "socketcan", "--channel", "nosuch7", expect="cannot open CAN interface")


def test_single_party_role_on_the_virtual_bus(capsys) -> None:
    refused(capsys, "--role", "rig", expect="needs a bus shared with another process")


def test_a_fault_is_refused_where_its_party_is_not(capsys) -> None:
    """Faults act in every role, but a drive fault needs the rig and the monitor takes none."""
    from redpar_hil.wire.udp import interface_local_group

    bus = ("--interface", "udp_multicast", "--channel", interface_local_group())
    refused(capsys, "--role", "controller", *bus, "--fault", "emcy:drive3@5", expect="give it to --role rig")
    refused(capsys, "--role", "rig", *bus, "--fault", "fault_reset@5", expect="give it to --role controller")
    refused(capsys, "--role", "monitor", *bus, "--fault", "sync_stall@5", expect="the monitor only listens")


# ---------------------------------------------------------------------------- outputs


def test_record_into_a_missing_directory(capsys, tmp_path: Path) -> None:
    refused(capsys, "--record", str(tmp_path / "no" / "run.npz"), expect="does not exist")
    assert not (tmp_path / "no").exists()


def test_record_onto_a_directory(capsys, tmp_path: Path) -> None:
    refused(capsys, "--record", str(tmp_path), expect="it is a directory")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes anywhere")
def test_record_into_a_read_only_directory(capsys, tmp_path: Path) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        refused(capsys, "--record", str(ro / "run.npz"), expect="is not writable")
    finally:
        ro.chmod(0o700)


def test_unknown_can_log_format_leaves_an_earlier_recording_alone(capsys, tmp_path: Path) -> None:
    earlier = tmp_path / "run.npz"
    earlier.write_bytes(b"an earlier recording")
    refused(
        capsys, "--record", str(earlier), "--can-log", str(tmp_path / "x.xyz"), expect="unknown format '.xyz'"
    )
    assert earlier.read_bytes() == b"an earlier recording"
    assert not (tmp_path / "x.xyz").exists()


def test_plot_directory_that_cannot_be_created(capsys, tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    refused(capsys, "--plot", str(blocker / "figs"), expect="cannot create the directory")


# ---------------------------------------------------------------------------- the real entry point


@pytest.mark.parametrize(
    ("args", "expect"),
    [
        (["--duration", "0"], "must be > 0"),
        (["--fault", "drop:TPDO1,p=1.5"], "p = 1.5 is outside"),
        (["--interface", "nosuchcan"], "unknown interface"),
    ],
)
def test_tools_hil_sim_in_a_subprocess(args: list[str], expect: str) -> None:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "hil_sim.py"), "--mode", "lockstep", "--no-dashboard", *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and expect in proc.stderr


def test_a_good_run_with_a_fault_runs_and_exits_with_the_firmware_stop_code(capsys, tmp_path: Path) -> None:
    """The checks above refuse bad input only: a valid --fault runs and reports the stop (exit code
    3, the firmware stopped the drives: not 2, not a usage error)."""
    code = main(
        [*RUN[:-1], "0.2", "--fault", "emcy:drive1@50,code=0x7300", "--record", str(tmp_path / "r.npz")]
    )
    out = capsys.readouterr().out
    assert code == 3
    assert "drive 1 reported EMCY 0x7300" in out and (tmp_path / "r.npz").exists()
