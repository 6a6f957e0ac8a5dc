"""`--role split`: the controller, the rig and the monitor as separate OS processes on one bus -
here the loopback bus server of python-can-remote (no SocketCAN in this kernel) - started by one
command, compared with the in-process `all` run, and each party killed in turn.

Every wait is bounded (subprocess timeouts, polling deadlines); the runs are shortened with
--duration where the full trajectory is not the point.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from firmware_model.codec import MessageSet
from firmware_model.cycle import Mode
from redpar_hil import exit_codes
from redpar_hil.runners.recorder import load_recording
from redpar_hil.runners.run import RunOptions, run
from redpar_hil.settings import load_run_config
from redpar_hil.wire.remote import BusServer, remote_available

pytestmark = pytest.mark.skipif(not remote_available(), reason="python-can-remote is not installed")

ROOT = Path(__file__).resolve().parents[1]
RUN_TIMEOUT = 120.0  # s: a split run (start-up of four interpreters included) on a busy 2-CPU machine


def _cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "redpar_hil.cli", "run", "--role", "split", "--no-dashboard", *args]


def _env(tmp: Path) -> dict[str, str]:
    env = dict(os.environ, TMPDIR=str(tmp), PYTHONPATH=str(ROOT))
    env.pop("CAN_INTERFACE", None)
    env.pop("CAN_CHANNEL", None)
    return env


def _split(tmp: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        _cmd(*args), capture_output=True, text=True, timeout=RUN_TIMEOUT, env=_env(tmp), cwd=tmp
    )


def _start(tmp: Path, parts: Path, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        _cmd("--split-dir", str(parts), *args),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=_env(tmp),
        cwd=tmp,
    )


def _pids(parts: Path, timeout: float = 60.0) -> dict[str, int]:
    """The parties' process IDs, once all of them are on the bus."""
    deadline = time.monotonic() + timeout
    f = parts / "parties.json"
    while not f.exists():
        assert time.monotonic() < deadline, "the split did not start its parties"
        time.sleep(0.05)
    return json.loads(f.read_text())


def _running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


def _left_behind(parts: Path, pids: dict[str, int]) -> list[str]:
    """Processes of this split still alive: by ID, and any whose command line names its folder."""
    alive = [f"{role} {pid}" for role, pid in pids.items() if isinstance(pid, int) and _running(pid)]
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if str(parts) in cmdline and _running(int(proc.name)):
                alive.append(f"{proc.name}: {cmdline}")
    return alive


def _finish(proc: subprocess.Popen[str]) -> tuple[int, str]:
    try:
        out, _ = proc.communicate(timeout=RUN_TIMEOUT)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        pytest.fail(f"the split did not end in {RUN_TIMEOUT} s:\n{out}")
    return proc.returncode, out


def _wait_for_periods(parts: Path, proc: subprocess.Popen[str], syncs: int = 100) -> None:
    """Let the run get going: a fifth client on the bus counts the controller's SYNCs."""
    info = _pids(parts)
    sync_id = MessageSet.load().frame("SYNC").frame_id
    deadline = time.monotonic() + 60.0
    seen = 0
    with can.Bus(interface=info["interface"], channel=info["channel"]) as bus:
        while seen < syncs:
            assert time.monotonic() < deadline, f"only {seen} SYNCs in 60 s"
            assert proc.poll() is None, "the split ended before the party could be killed"
            msg = bus.recv(0.5)
            seen += msg is not None and msg.arbitration_id == sync_id


# ------------------------------------------------------------------------------ equal to `all`
@pytest.mark.slow
def test_split_lockstep_reference_trajectory_is_bit_identical_to_the_in_process_run(
    tmp_path: Path, message_set: MessageSet
) -> None:
    """Bus server, controller, rig and monitor as four OS processes; the reference trajectory in
    lockstep; the recording and the CAN log byte for byte those of the `all` run."""
    parts = tmp_path / "parts"
    res = subprocess.run(
        _cmd(
            "--mode",
            "lockstep",
            "--record",
            str(tmp_path / "split.npz"),
            "--can-log",
            str(tmp_path / "split.log"),
            "--split-dir",
            str(parts),
        ),
        capture_output=True,
        text=True,
        timeout=RUN_TIMEOUT,
        env=_env(tmp_path),
        cwd=tmp_path,
    )
    assert res.returncode == exit_codes.COMPLETED, res.stdout + res.stderr
    pids = json.loads((parts / "parties.json").read_text())
    assert pids["interface"] == "remote" and pids["channel"].startswith("ws://127.0.0.1:")
    pids = {k: v for k, v in pids.items() if isinstance(v, int)}
    assert set(pids) == {"server", "controller", "rig", "monitor"}
    assert len(set(pids.values())) == 4 and os.getpid() not in pids.values()
    for role in ("controller", "rig", "monitor"):
        assert f"{role}:" in res.stdout
    assert "Traceback" not in res.stdout + res.stderr

    cfg = load_run_config(None)
    ref = run(
        cfg,
        RunOptions(mode="lockstep", record=tmp_path / "all.npz", can_log=tmp_path / "all.log"),
    )
    assert ref.ended_by == "completed"
    a, a_meta = load_recording(tmp_path / "all.npz")
    s, s_meta = load_recording(tmp_path / "split.npz")
    assert set(a) == set(s)
    for name in a:
        assert a[name].dtype == s[name].dtype and a[name].tobytes() == s[name].tobytes(), name
    assert len(a["t"]) > 1800  # the whole trajectory and its hold
    assert (a["mode"][-100:] == int(Mode.RUNNING)).all()
    assert (tmp_path / "all.log").read_bytes() == (tmp_path / "split.log").read_bytes()
    # every key of the `all` run's metadata agrees (true geometry, counters) but the bus, another one
    # by design; the split adds its own (the controller's lateness, stale and missing feedback, the rig's)
    differ = {k for k in a_meta if a_meta[k] != s_meta.get(k)}
    assert differ <= {"bus", "controller_foreign"}, differ
    # ... and the frames the rig sends after the fourth TPDO1 of the LAST period (its telemetry,
    # which the firmware counts as foreign) may still be in flight when the controller ends
    last = a["t"][-1]
    log = can.LogReader(str(tmp_path / "all.log"))
    tail = [m for m in log if abs(m.timestamp - last) < 1e-6 and m.channel == "rig"]
    names = ("TPDO1", "TPDO2", "EMCY", "HEARTBEAT")
    known = {message_set.frame(f"{k}_DRIVE{i}").frame_id for k in names for i in range(1, 5)}
    tpdo1_ids = {message_set.frame(f"TPDO1_DRIVE{i}").frame_id for i in range(1, 5)}
    tpdo1 = [i for i, m in enumerate(tail) if m.arbitration_id in tpdo1_ids]
    in_flight = sum(m.arbitration_id not in known for m in tail[tpdo1[-1] + 1 :])
    assert (
        a_meta["controller_foreign"] - in_flight
        <= s_meta["controller_foreign"]
        <= a_meta["controller_foreign"]
    )
    assert not _left_behind(parts, pids)


@pytest.mark.slow
def test_split_real_time_runs_and_reports_lateness(tmp_path: Path) -> None:
    """Real time across processes: the periods are paced by the controller's wall clock and the
    lateness and missed deadlines are reported.  The loopback bus server is not a real-time bus
    (docs/HARDWARE.md): how late its frames come depends on the machine and its load, so whether the
    run completes, and which timeout trips first if not, is not the test's to fix.  What is
    deterministic, and asserted: the run ends completed or by a firmware stop; the report and the
    recording agree period for period; and a stop is a reaction to frames that came too late - never
    one to feedback from an old period taken as new (an encoder jump, a following error, the
    workspace).  Those reactions, each a timeout the firmware or a drive keeps:

    - running: a drive's TPDO1 missing for more than max_missing periods;
    - enabling: the enable timeout (250 periods), whatever state it names.  A period without a
      drive's statusword commands that drive a shutdown (cycle.py ``_enable``), so feedback that
      keeps missing its period sends the drive back to ready to switch on, and it never gets through;
    - boot-up: no boot-up or no SDO answer within the boot configuration's periods; heartbeats
      later than the consumer time;
    - the drives' own watchdogs: no SYNC (EMCY 0x8100) or no RPDO1 (EMCY 0x8250) in time."""
    record = tmp_path / "rt.npz"
    res = _split(
        tmp_path, "--mode", "realtime", "--duration", "1", "--busy-wait", "0.0005", "--record", str(record)
    )
    assert res.returncode in (exit_codes.COMPLETED, exit_codes.FIRMWARE_STOP), res.stdout + res.stderr
    line = next(ln for ln in res.stdout.splitlines() if ln.startswith("controller:"))
    assert "lateness p50/p99/max" in line and "periods late (> Ts/2)" in line, line
    arrays, meta = load_recording(record)
    assert len(arrays["t"]) == meta["periods"] > 0
    assert int(arrays["late"].sum()) == meta["late_periods"]
    assert f"{meta['late_periods']} of {meta['periods']} periods late" in line
    if res.returncode == exit_codes.FIRMWARE_STOP:  # the reactions to a late bus, nothing else
        late_bus = (
            r"firmware stop: (drive \d: TPDO1 missing for \d+ periods|enable timeout after \d+ periods"
            r"|boot-up: .* within \d+ periods.*|drive \d: heartbeat lost.*"
            r"|drive \d reported EMCY 0x(8100|8250))"
        )
        assert re.match(late_bus, meta["ended_by"]), meta["ended_by"]
    else:
        assert (arrays["mode"][-10:] == int(Mode.RUNNING)).all()


# ------------------------------------------------------------------------------ a party dies
@pytest.mark.slow
def test_killing_the_rig_quick_stops_the_controller(tmp_path: Path) -> None:
    """The rig dies mid-run: the four TPDO1 stop, the firmware holds max_missing periods and then
    quick-stops (docs/FAULTS.md: detection at T + max_missing); the controller exits with the
    firmware-stop code and its recording is complete."""
    parts = tmp_path / "parts"
    record = tmp_path / "run.npz"
    proc = _start(tmp_path, parts, "--mode", "lockstep", "--duration", "120", "--record", str(record))
    _wait_for_periods(parts, proc)
    pids = _pids(parts)
    os.kill(pids["rig"], signal.SIGKILL)
    code, out = _finish(proc)
    max_missing = load_run_config(None).firmware.max_missing
    assert code == exit_codes.FIRMWARE_STOP, out
    assert f"TPDO1 missing for {max_missing + 1} periods" in out
    assert "Traceback" not in out
    arrays, meta = load_recording(record)
    assert meta["ended_by"].startswith("firmware stop: drive")
    assert len(arrays["t"]) == meta["periods"]  # every period the controller ran is in it
    mode = arrays["mode"]
    running = np.flatnonzero(mode == int(Mode.RUNNING))
    first_stop = int(np.flatnonzero(mode == int(Mode.QUICK_STOP))[0])
    lost = meta["controller_feedback_lost_at"]
    assert running[-1] == first_stop - 1  # RUNNING up to the stop (the held periods included)
    assert first_stop == lost + max_missing
    # each period from the loss on waited for the TPDO1 in vain (the first LOCKSTEP_FEEDBACK_TIMEOUT,
    # then short waits) and none before: a count, where a bound on the wall time since the kill was
    # the machine's to keep
    assert meta["controller_feedback_timeouts"] == meta["periods"] - lost
    assert not _left_behind(parts, pids)


@pytest.mark.slow
def test_killing_the_controller_faults_the_drives_on_their_sync_watchdog(tmp_path: Path) -> None:
    parts = tmp_path / "parts"
    proc = _start(
        tmp_path, parts, "--mode", "lockstep", "--duration", "120", "--record", str(tmp_path / "r.npz")
    )
    _wait_for_periods(parts, proc)
    pids = _pids(parts)
    os.kill(pids["controller"], signal.SIGKILL)
    code, out = _finish(proc)
    assert code == 128 + signal.SIGKILL, out
    assert "rig: drives 1, 2, 3, 4 faulted on the SYNC watchdog" in out
    assert "Traceback" not in out
    with np.load(parts / "rig.npz") as z:
        rig_meta = json.loads(str(z["meta"]))
    assert rig_meta["sync_timeouts"] == [1, 1, 1, 1]
    assert not _left_behind(parts, pids)


@pytest.mark.slow
def test_killing_the_bus_server_ends_every_party_with_one_line(tmp_path: Path) -> None:
    parts = tmp_path / "parts"
    record = tmp_path / "r.npz"
    proc = _start(tmp_path, parts, "--mode", "lockstep", "--duration", "120", "--record", str(record))
    _wait_for_periods(parts, proc)
    pids = _pids(parts)
    os.kill(pids["server"], signal.SIGKILL)
    code, out = _finish(proc)
    assert code == exit_codes.BUS_LOST, out
    for role in ("controller", "rig", "monitor"):
        lost = [ln for ln in out.splitlines() if ln.startswith(f"{role}: CAN bus lost")]
        assert len(lost) == 1, out
    assert "Traceback" not in out
    arrays, meta = load_recording(record)  # written by the controller before it ended
    assert meta["ended_by"].startswith("bus lost")
    assert len(arrays["t"]) == meta["periods"] > 0
    assert not _left_behind(parts, pids)


@pytest.mark.slow
def test_sigterm_stops_every_party_cleanly(tmp_path: Path) -> None:
    parts = tmp_path / "parts"
    record = tmp_path / "r.npz"
    proc = _start(tmp_path, parts, "--mode", "lockstep", "--duration", "120", "--record", str(record))
    _wait_for_periods(parts, proc)
    pids = _pids(parts)
    proc.send_signal(signal.SIGTERM)
    code, out = _finish(proc)
    assert code == exit_codes.interrupted(signal.SIGTERM), out
    assert "Traceback" not in out
    arrays, meta = load_recording(record)
    assert meta["ended_by"] == "interrupted" and len(arrays["t"]) == meta["periods"] > 0
    assert not _left_behind(parts, pids)


@pytest.mark.slow
def test_killing_the_split_command_leaves_no_party_behind(tmp_path: Path) -> None:
    """SIGKILL of the command itself (nothing of it runs any more): every party and the bus server
    get SIGTERM from the kernel (PR_SET_PDEATHSIG) and end."""
    parts = tmp_path / "parts"
    proc = _start(tmp_path, parts, "--mode", "lockstep", "--duration", "120")
    _wait_for_periods(parts, proc)
    pids = _pids(parts)
    proc.kill()
    proc.communicate(timeout=RUN_TIMEOUT)
    deadline = time.monotonic() + 30.0
    while (alive := _left_behind(parts, pids)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not alive


# ------------------------------------------------------------------------------ pieces
def test_bus_server_binds_loopback_only(tmp_path: Path) -> None:
    with BusServer(log=tmp_path / "server.log") as server:
        assert server.channel.startswith("ws://127.0.0.1:")
        listening = Path("/proc/net/tcp").read_text().splitlines()[1:]
        port = f"{server.port:04X}"
        local = [
            ln.split()[1] for ln in listening if ln.split()[1].endswith(":" + port) and ln.split()[3] == "0A"
        ]
        assert local == ["0100007F:" + port], local  # 127.0.0.1 only, not 0.0.0.0
    assert not server.alive


def test_single_party_roles_need_a_shared_bus(tmp_path: Path) -> None:
    res = subprocess.run(
        [sys.executable, "-m", "redpar_hil.cli", "run", "--role", "split", "--interface", "virtual"],
        capture_output=True,
        text=True,
        timeout=60,
        env=_env(tmp_path),
    )
    assert res.returncode == exit_codes.USAGE
    assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1


def _role(tmp: Path, role: str, channel: str, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [
            *(sys.executable, "-m", "redpar_hil.cli", "run", "--role", role),
            *("--interface", "remote", "--channel", channel, "--no-dashboard", "--mode", "lockstep"),
            *args,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=_env(tmp),
        cwd=tmp,
    )


@pytest.mark.slow
def test_single_party_roles_on_a_bus_server_record_and_log(tmp_path: Path) -> None:
    """The roles by hand on the loopback server (the docs' recipe): the controller honours --record
    and --can-log on its own, the rig records the plant's truth at every SYNC."""
    with BusServer(log=tmp_path / "server.log") as server:
        ready = tmp_path / "controller.ready"
        ctrl = _role(
            tmp_path,
            "controller",
            server.channel,
            "--duration",
            "0.2",
            "--record",
            str(tmp_path / "ctrl.npz"),
            "--can-log",
            str(tmp_path / "ctrl.asc"),
            "--ready-file",
            str(ready),
        )
        deadline = time.monotonic() + 60
        while not ready.exists():  # the controller first: lockstep starts at the drives' boot-up
            assert time.monotonic() < deadline and ctrl.poll() is None
            time.sleep(0.05)
        rig = _role(tmp_path, "rig", server.channel, "--record", str(tmp_path / "rig.npz"))
        code, out = _finish(ctrl)
        rig.send_signal(signal.SIGTERM)
        rig_code, rig_out = _finish(rig)
    assert code == exit_codes.COMPLETED, out
    assert rig_code == exit_codes.interrupted(signal.SIGTERM), rig_out
    arrays, meta = load_recording(tmp_path / "ctrl.npz")
    n = meta["periods"]
    assert len(arrays["t"]) == n and (arrays["mode"][-1] == int(Mode.RUNNING))
    assert np.isnan(arrays["x_true"]).all()  # no plant in the controller's process
    sync_id = MessageSet.load().frame("SYNC").frame_id
    logged = list(can.LogReader(str(tmp_path / "ctrl.asc")))
    assert sum(m.arbitration_id == sync_id for m in logged) == n
    with np.load(tmp_path / "rig.npz") as z:
        assert len(z["t"]) == n and np.isfinite(z["x_true"]).all()
        assert np.array_equal(z["t"], arrays["t"])


def test_a_tpdo1_answering_an_earlier_sync_is_never_used(tmp_path: Path, message_set: MessageSet) -> None:
    """The per-drive count of SYNCs and TPDO1: with an answer still owed for an earlier SYNC, the
    next TPDO1 is that old answer - dropped, counted; the one after it is this period's."""
    import argparse

    from rich.console import Console

    from redpar_hil.runners.roles import ControllerRole, _Outputs
    from redpar_hil.wire.bus import BusSettings, open_bus

    cfg = load_run_config(None).resolved()
    args = argparse.Namespace(mode="lockstep", duration=0.1, repeat=False, busy_wait=None, wait_boot=False)
    settings = BusSettings("virtual", "stale-test", 1_000_000)
    with open_bus(settings) as bus:
        role = ControllerRole(cfg, message_set, bus, settings, args, _Outputs(None, None, None), Console())
        fid = message_set.frame("TPDO1_DRIVE2").frame_id
        msg = can.Message(arbitration_id=fid, data=bytes(6), is_extended_id=False)
        role._owed[fid] = 2  # two SYNCs sent, no answer yet: the first TPDO1 is the older one's
        frames: list[tuple[int, bytes]] = []
        assert role._take(msg, frames) is False and frames == [] and role.stale_feedback == 1
        assert role._take(msg, frames) is True and frames == [(fid, bytes(6))]
        assert role._take(msg, frames) is False and role.stale_feedback == 2  # answers no SYNC
