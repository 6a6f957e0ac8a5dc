"""`--role split`: the controller, the rig and the monitor as separate OS processes on one bus -
the bus the split picks (SocketCAN vcan0 where it is up, else the interface-local udp_multicast
group), or the loopback bus server of python-can-remote where a test asks for it - started by one
command, compared with the in-process `all` run, each party killed in turn; the roles started by
hand in either order; a fault given to the rig against a controller in another process.

Every wait is bounded (subprocess timeouts, polling deadlines); the runs are shortened with
--duration where the full trajectory is not the point.  What depends on the wall clock (real-time
lateness, late feedback) is reported, not asserted.
"""

from __future__ import annotations

import json
import os
import re
import shutil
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
from redpar_hil.runners.pacer import SPLIT_RT_PRIORITY, fifo_permitted
from redpar_hil.runners.recorder import load_recording
from redpar_hil.runners.run import RunOptions, run
from redpar_hil.settings import load_run_config
from redpar_hil.wire.bus import BusSettings, open_bus, socketcan_available
from redpar_hil.wire.remote import BusServer, remote_available

needs_server = pytest.mark.skipif(not remote_available(), reason="python-can-remote is not installed")
pytestmark = (
    pytest.mark.uml
)  # and the whole file again inside User-Mode Linux, where vcan0 is up (tests/test_uml.py)

ROOT = Path(__file__).resolve().parents[1]
IN_UML = bool(os.environ.get("REDPAR_UML_REPORT"))  # the run inside User-Mode Linux (tests/test_uml.py)
# what the run inside UML leaves out: real time (one CPU, slow system calls: it does not hold there,
# docs/HARDWARE.md) and the loopback bus server (not SocketCAN, which is what the run there is for)
not_in_uml = pytest.mark.skipif(
    IN_UML, reason="inside User-Mode Linux: timing and the bus server run on the host"
)
# wall-clock bounds are multiplied by REDPAR_TIMEOUT_SCALE: tests/test_uml.py sets it for the run inside
# User-Mode Linux (one CPU, slow system calls: an interpreter starts there in seconds)
TIME_SCALE = float(os.environ.get("REDPAR_TIMEOUT_SCALE", "1"))
RUN_TIMEOUT = 120.0 * TIME_SCALE  # s: a split run (four interpreters started) on a busy 2-CPU machine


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


def _pids(parts: Path, timeout: float = 60.0 * TIME_SCALE) -> dict[str, int]:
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
    deadline = time.monotonic() + 60.0 * TIME_SCALE
    seen = 0
    with can.Bus(interface=info["interface"], channel=info["channel"]) as bus:
        while seen < syncs:
            assert time.monotonic() < deadline, f"only {seen} SYNCs in {60 * TIME_SCALE:g} s"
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
    # the bus the split picked: vcan0 where it is up, else an interface-local group of its own
    assert (pids["interface"], pids["channel"][:5]) in {("socketcan", "vcan0"), ("udp_multicast", "ff11:")}
    pids = {k: v for k, v in pids.items() if isinstance(v, int)}
    assert set(pids) == {"controller", "rig", "monitor"}  # and no server
    assert len(set(pids.values())) == 3 and os.getpid() not in pids.values()
    for role in ("controller", "rig", "monitor"):
        assert f"{role}:" in res.stdout
    assert "Traceback" not in res.stdout + res.stderr
    # the controller ends the run as a CANopen master does (NMT stop): no watchdog takes it for a loss
    assert "rig: the run ended normally: the controller stopped drives 1, 2, 3, 4 (NMT stop)" in res.stdout
    assert "SYNC watchdog" not in res.stdout
    # and its last line says so too: the split's SIGTERM after a completed run is no interruption
    ended = r"rig: ended normally \(the controller's NMT stop, then SIGTERM\) after \d+ SYNCs"
    assert re.search(ended, res.stdout), res.stdout
    assert "rig: interrupted" not in res.stdout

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
    # the CAN log, from the controller's first frame: the split's rig was on the bus before the
    # controller, and only its drives' power-on boot-ups went by before the controller's log opened
    all_log = (tmp_path / "all.log").read_bytes().splitlines(keepends=True)
    first = next(i for i, line in enumerate(all_log) if b") controller " in line)
    assert first > 0 and all(
        re.fullmatch(rb"\(0\.000000\) rig 7[0-2][0-9A-F]#00 R\n", ln) for ln in all_log[:first]
    )
    assert b"".join(all_log[first:]) == (tmp_path / "split.log").read_bytes()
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
    # ... and the rig powered up before the controller was on the bus (the split's order): its own
    # power-on heartbeat (node 0x20, foreign to the firmware) went by before the controller listened
    before = 1
    assert (
        a_meta["controller_foreign"] - before - in_flight
        <= s_meta["controller_foreign"]
        <= a_meta["controller_foreign"] - before
    )
    assert not _left_behind(parts, pids)


@pytest.mark.slow
@not_in_uml
def test_split_real_time_over_the_interface_local_bus_10_s(tmp_path: Path) -> None:
    """Real time across processes at Ts = 2 ms, 10 s of the trajectory repeated: the controller
    sleeps before each boundary and waits for frames in the kernel, the monitor runs niced, so no
    party starves another and the run completes - or, in a spell where the shared host did not
    keep real time, the firmware stops for frames that came too late.  How late the periods and
    the feedback came is the machine's (reported here, not asserted); the report and the recording
    agree period for period, and each party says its CPU time per period."""
    record = tmp_path / "rt.npz"
    res = _split(tmp_path, "--mode", "realtime", "--duration", "10", "--record", str(record))
    line = next((ln for ln in res.stdout.splitlines() if ln.startswith("controller:")), "")
    print("\n" + line)  # lateness, late periods, feedback later than 0.6 Ts: reported
    arrays, meta = load_recording(record)
    _assert_completed_or_stopped_by_a_late_bus(res, meta)
    assert "lateness p50/p99/max" in line and "periods late (> Ts/2)" in line, line
    assert re.search(r"\d+ without the four TPDO1 by 0.6 Ts", line), line
    assert re.search(r"CPU \d+\.\d+ ms per period", line), line
    rig_line = next(ln for ln in res.stdout.splitlines() if ln.startswith("rig:") and "CPU" in ln)
    assert re.search(r"CPU \d+\.\d+ ms per period", rig_line), rig_line
    assert len(arrays["t"]) == meta["periods"] > 0
    assert int(arrays["late"].sum()) == meta["late_periods"]
    assert f"{meta['late_periods']} of {meta['periods']} periods late" in line
    if res.returncode == exit_codes.COMPLETED:
        assert meta["periods"] > 5000  # the boot-up, then 10 s of cyclic periods
        assert (arrays["mode"][-10:] == int(Mode.RUNNING)).all()
    seen = np.isfinite(arrays["x_true"][:, 0])  # NaN: a SYNC the rig never got (reported, not asserted)
    print(f"rig truth in {seen.sum()} of {len(seen)} periods")
    assert seen.sum() > len(seen) // 2


@pytest.mark.slow
@not_in_uml
def test_split_real_time_holds_a_lost_tpdo1_and_runs_on(tmp_path: Path) -> None:
    """One TPDO1 lost in real time (the rig drops drive 2's once): that period is held, the
    answer is given up on at the window's end, and the next periods' answers are this period's
    again - the run completes.  (Counted without giving up, a lost frame made every later answer
    look a period old: all dropped as stale, and the firmware stopped on the missing TPDO1.)"""
    record = tmp_path / "rt.npz"
    res = _split(
        tmp_path,
        "--mode",
        "realtime",
        "--duration",
        "3",
        "--fault",
        "drop:TPDO1_DRIVE2@1s+1",
        "--record",
        str(record),
    )
    assert res.returncode == exit_codes.COMPLETED, res.stdout + res.stderr
    _, meta = load_recording(record)
    assert meta["rig_faults"]["per_fault"][0] == {"dropped": 1}  # the drive's frame: the rig's part
    assert meta["controller_feedback_timeouts"] >= 1
    assert meta["controller_unsolicited_feedback"] == 0


@pytest.mark.slow
def test_split_real_time_runs_and_reports_lateness(tmp_path: Path) -> None:
    """The same over the loopback bus server, which is not a real-time bus (docs/HARDWARE.md): how
    late its frames come depends on the machine and its load, so whether the run completes, and
    which timeout trips first if not, is not the test's to fix.  What is deterministic, and
    asserted: the run ends completed or by a firmware stop; the report and the recording agree
    period for period; and a stop is a reaction to frames that came too late - never one to
    feedback from an old period taken as new (an encoder jump, the workspace; a following error
    only after the firmware ran on held feedback). Those reactions, each a timeout the firmware or
    a drive keeps:

    - running: a drive's TPDO1 missing for more than max_missing periods;
    - enabling: the enable timeout (250 periods), whatever state it names.  A period without a
      drive's statusword commands that drive a shutdown (cycle.py ``_enable``), so feedback that
      keeps missing its period sends the drive back to ready to switch on, and it never gets through;
    - boot-up: no boot-up or no SDO answer within the boot configuration's periods; heartbeats
      later than the consumer time;
    - the drives' own watchdogs: no SYNC (EMCY 0x8100) or no RPDO1 (EMCY 0x8250) in time;
    - the following-error supervision, where answers given up on or stale left the PSD running on
      measurements several periods old (seen here: 141 stale of 157 periods, torques at the limit,
      the tool 17 mm off, stopped at 7.9 mm beyond the window)."""
    if not remote_available():
        pytest.skip("python-can-remote is not installed")
    record = tmp_path / "rt.npz"
    res = _split(
        tmp_path, "--mode", "realtime", "--duration", "1", "--interface", "remote", "--record", str(record)
    )
    line = next(ln for ln in res.stdout.splitlines() if ln.startswith("controller:"))
    assert "lateness p50/p99/max" in line and "periods late (> Ts/2)" in line, line
    arrays, meta = load_recording(record)
    _assert_completed_or_stopped_by_a_late_bus(res, meta)
    assert len(arrays["t"]) == meta["periods"] > 0
    assert int(arrays["late"].sum()) == meta["late_periods"]
    assert f"{meta['late_periods']} of {meta['periods']} periods late" in line
    if res.returncode == exit_codes.COMPLETED:
        assert (arrays["mode"][-10:] == int(Mode.RUNNING)).all()


_LATE_BUS_STOP = (
    r"firmware stop: (drive \d: TPDO1 missing for \d+ periods|enable timeout after \d+ periods"
    r"|boot-up: .* within \d+ periods.*|drive \d: heartbeat lost.*"
    r"|drive \d reported EMCY 0x(8100|8250))"
)


def _assert_completed_or_stopped_by_a_late_bus(res: subprocess.CompletedProcess[str], meta: dict) -> None:
    """A real-time run on a shared machine completes, or the firmware stops for frames that came too
    late - whether the host kept real time is the machine's, not the test's.  Never a stop for
    feedback from an old period taken as new (an encoder jump, the workspace); a following error
    only where the firmware ran on held feedback (answers given up on or stale): a loop fed
    measurements several periods old loses its damping, and the supervision stops it, as it must."""
    assert res.returncode in (exit_codes.COMPLETED, exit_codes.FIRMWARE_STOP), res.stdout + res.stderr
    if res.returncode == exit_codes.COMPLETED:
        return
    held = meta["controller_feedback_timeouts"] + meta["controller_stale_feedback"]
    late_bus = _LATE_BUS_STOP + (r"|firmware stop: following error: .*" if held else "")
    assert re.match(late_bus, meta["ended_by"]), (meta["ended_by"], held)
    assert meta["controller_unsolicited_feedback"] == 0, meta  # no answer taken for another period's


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
    # each period from the loss on waited for the TPDO1 in vain (the first LOCKSTEP_ANSWER_TIMEOUT,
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
@needs_server
@not_in_uml
def test_killing_the_bus_server_ends_every_party_with_one_line(tmp_path: Path) -> None:
    """The loopback bus server (`--interface remote` without a channel starts one) killed: every
    party says "CAN bus lost" once and writes its files."""
    parts = tmp_path / "parts"
    record = tmp_path / "r.npz"
    args = ("--mode", "lockstep", "--duration", "120", "--interface", "remote", "--record", str(record))
    proc = _start(tmp_path, parts, *args)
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
    deadline = time.monotonic() + 30.0 * TIME_SCALE
    while (alive := _left_behind(parts, pids)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not alive


# ------------------------------------------------------------------------------ pieces
@needs_server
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
        timeout=60 * TIME_SCALE,
        env=_env(tmp_path),
    )
    assert res.returncode == exit_codes.USAGE
    assert "Traceback" not in res.stderr and len(res.stderr.strip().splitlines()) == 1


def _role(
    tmp: Path, role: str, bus: tuple[str, str], *args: str, mode: str = "lockstep"
) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [
            *(sys.executable, "-m", "redpar_hil.cli", "run", "--role", role),
            *("--interface", bus[0], "--channel", bus[1], "--no-dashboard", "--mode", mode),
            *args,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=_env(tmp),
        cwd=tmp,
    )


def _await_file(path: Path, proc: subprocess.Popen[str], timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        assert time.monotonic() < deadline and proc.poll() is None, f"no {path.name}"
        time.sleep(0.05)


@pytest.mark.slow
@needs_server
def test_single_party_roles_on_a_bus_server_record_and_log(tmp_path: Path) -> None:
    """The roles by hand on the loopback server (the docs' recipe): the controller honours --record
    and --can-log on its own, the rig records the plant's truth at every SYNC."""
    with BusServer(log=tmp_path / "server.log") as server:
        bus = ("remote", server.channel)
        ready = tmp_path / "controller.ready"
        ctrl = _role(
            tmp_path,
            "controller",
            bus,
            "--duration",
            "0.2",
            "--record",
            str(tmp_path / "ctrl.npz"),
            "--can-log",
            str(tmp_path / "ctrl.asc"),
            "--ready-file",
            str(ready),
            "--config",
            str(_long_boot(tmp_path)),
        )
        _await_file(ready, ctrl)  # the controller first: its first SYNC waits for the drives' boot-up
        rig = _role(tmp_path, "rig", bus, "--record", str(tmp_path / "rig.npz"))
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
    with np.load(tmp_path / "rig.npz") as z:  # the controller's SYNC 0 went before the rig was up:
        assert len(z["t"]) == n - 1 and np.isfinite(z["x_true"]).all()  # it joined at SYNC 1 (its counter)
        assert np.array_equal(z["t"], arrays["t"][1:])


def _long_boot(tmp: Path, seconds: float = 60.0) -> Path:
    """A run file whose controller waits `seconds` for its drives' boot-up (CiA 302 boot time):
    long enough for a rig process started after it on a busy machine."""
    path = tmp / "long_boot.toml"
    path.write_text(f"[boot]\nboot_timeout = {seconds}\n")
    return path


# ------------------------------------------------------------------------------ start order
@pytest.mark.slow
@pytest.mark.parametrize("mode", ["lockstep", pytest.param("realtime", marks=not_in_uml)])
@pytest.mark.parametrize("first", ["rig", "controller"])
def test_the_roles_start_in_either_order(
    tmp_path: Path, mode: str, first: str, shared_bus: tuple[str, str]
) -> None:
    """Rig first (the order hardware powers up): the controller's NMT reset boots the drives that
    are already up.  Controller first: it resets the bus, waits its boot time for the boot-ups, and
    boots the drives when they come.  Either way the run completes, and in lockstep the rig saw
    every SYNC (its rows are the controller's periods)."""
    bus = shared_bus
    ready = {r: tmp_path / f"{r}.ready" for r in ("rig", "controller")}
    args = {
        "rig": ["--record", str(tmp_path / "rig.npz")],
        "controller": ["--duration", "0.3", "--record", str(tmp_path / "ctrl.npz")],
    }
    args["controller"] += ["--config", str(_long_boot(tmp_path))]
    if mode == "realtime" and fifo_permitted(SPLIT_RT_PRIORITY):  # as the split runs them
        for role in args:
            args[role] += ["--rt-priority", str(SPLIT_RT_PRIORITY)]
    second = "controller" if first == "rig" else "rig"
    procs = {first: _role(tmp_path, first, bus, *args[first], "--ready-file", str(ready[first]), mode=mode)}
    _await_file(ready[first], procs[first])
    procs[second] = _role(tmp_path, second, bus, *args[second], mode=mode)
    code, out = _finish(procs["controller"])
    procs["rig"].send_signal(signal.SIGTERM)
    _rig_code, rig_out = _finish(procs["rig"])
    assert code == exit_codes.COMPLETED, out + rig_out
    assert "Traceback" not in out + rig_out
    assert "rig: the run ended normally" in rig_out, rig_out
    arrays, _meta = load_recording(tmp_path / "ctrl.npz")
    assert (arrays["mode"][-10:] == int(Mode.RUNNING)).all()
    with np.load(tmp_path / "rig.npz") as z:
        joined = round(z["t"][0] / 0.002)  # the first SYNC the rig saw
        if first == "rig":
            assert joined == 0
        if mode == "lockstep":  # the controller waited in period 0 for the boot-ups of a rig after it
            assert joined == (0 if first == "rig" else 1)
            assert np.array_equal(z["t"], arrays["t"][joined:])  # and the rig saw every SYNC from there


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_controller_whose_drives_never_come_says_so_in_one_line(
    tmp_path: Path, mode: str, shared_bus: tuple[str, str]
) -> None:
    """No rig on the bus: the controller waits its boot time (here 0.2 s) for the boot-ups, then
    stops with the firmware-stop code and one line naming the drive."""
    bus = shared_bus
    config = _long_boot(tmp_path, 0.2)
    ctrl = _role(tmp_path, "controller", bus, "--duration", "5", "--config", str(config), mode=mode)
    code, out = _finish(ctrl)
    assert code == exit_codes.FIRMWARE_STOP, out
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in out, out
    assert re.search(r"firmware stop: boot-up: drive 1 \(node 1\) did not boot within 100 periods", out), out


# ------------------------------------------------------------------------------ faults in every role
@pytest.mark.slow
def test_a_fault_given_to_the_rig_stops_a_separate_controller_as_in_the_all_role(
    tmp_path: Path, shared_bus: tuple[str, str]
) -> None:
    """`--role rig --fault "emcy:drive3@1s,code=0x2310"` against a controller in another process:
    drive 3 faults at its 500th SYNC, and the controller stops on the EMCY in the same period and
    with the same reason as the in-process run with the same fault."""
    spec = "emcy:drive3@1s,code=0x2310"
    ref = run(
        load_run_config(None),
        RunOptions(mode="lockstep", faults=(_fault(spec),), record=tmp_path / "all.npz"),
    )
    assert ref.ended_by == "firmware stop: drive 3 reported EMCY 0x2310"
    bus = shared_bus
    ready = tmp_path / "rig.ready"
    rig = _role(tmp_path, "rig", bus, "--fault", spec, "--ready-file", str(ready))
    _await_file(ready, rig)
    ctrl = _role(tmp_path, "controller", bus, "--record", str(tmp_path / "ctrl.npz"))
    code, out = _finish(ctrl)
    rig.send_signal(signal.SIGTERM)
    _, rig_out = _finish(rig)
    assert code == exit_codes.FIRMWARE_STOP, out + rig_out
    assert "firmware stop: drive 3 reported EMCY 0x2310" in out
    a, _ = load_recording(tmp_path / "all.npz")
    c, meta = load_recording(tmp_path / "ctrl.npz")
    assert meta["ended_by"] == ref.ended_by
    first_stop = {
        name: int(np.flatnonzero(x["mode"] == int(Mode.FAULT))[0]) for name, x in (("a", a), ("c", c))
    }
    assert first_stop["a"] == first_stop["c"] == 500  # the period of the fault's SYNC
    assert a["torque_cmd"].tobytes() == c["torque_cmd"].tobytes()  # the same commands throughout


@pytest.mark.slow
def test_the_split_takes_faults_and_each_party_applies_its_own(tmp_path: Path) -> None:
    """`--role split --fault …`: the drive fault acts in the rig process, the dropped RPDO1 in the
    controller's; the lockstep recording is the in-process run's with the same faults."""
    specs = ("drop:RPDO1_DRIVE1@300+2", "emcy:drive3@1s,code=0x2310")
    res = _split(
        tmp_path,
        "--mode",
        "lockstep",
        *(a for sp in specs for a in ("--fault", sp)),
        "--record",
        str(tmp_path / "s.npz"),
    )
    assert res.returncode == exit_codes.FIRMWARE_STOP, res.stdout + res.stderr
    ref = run(
        load_run_config(None),
        RunOptions(mode="lockstep", faults=tuple(_fault(sp) for sp in specs), record=tmp_path / "a.npz"),
    )
    a, _ = load_recording(tmp_path / "a.npz")
    s, meta = load_recording(tmp_path / "s.npz")
    assert meta["ended_by"] == ref.ended_by == "firmware stop: drive 3 reported EMCY 0x2310"
    for name in a:
        assert a[name].tobytes() == s[name].tobytes(), name
    assert meta["faults"]["per_fault"][0] == {"dropped": 2}  # the controller's part
    assert meta["rig_faults"]["per_fault"][1] == {"emcy_sent": 1}  # the rig's


@pytest.mark.slow
def test_a_tpdo1_lost_in_a_lockstep_split_is_held_as_in_the_all_role(tmp_path: Path) -> None:
    """The rig drops one TPDO1: the controller waits its answer timeout, holds that period and runs
    on, as the in-process run does - bit for bit.  (The rig's watchdog on a silent controller once
    ran out together with that wait: the drives faulted on their SYNC watchdog.)"""
    spec = "drop:TPDO1_DRIVE2@1s+1"
    res = _split(
        tmp_path,
        "--mode",
        "lockstep",
        "--duration",
        "1.2",
        "--fault",
        spec,
        "--record",
        str(tmp_path / "s.npz"),
    )
    assert res.returncode == exit_codes.COMPLETED, res.stdout + res.stderr
    ref = run(
        load_run_config(None),
        RunOptions(mode="lockstep", periods=600, faults=(_fault(spec),), record=tmp_path / "a.npz"),  # 1.2 s
    )
    a, _ = load_recording(tmp_path / "a.npz")
    s, meta = load_recording(tmp_path / "s.npz")
    assert meta["ended_by"] == ref.ended_by == "completed"
    for name in a:
        assert a[name].tobytes() == s[name].tobytes(), name
    assert meta["rig_faults"]["per_fault"][0] == {"dropped": 1}
    assert meta["controller_feedback_timeouts"] == 1


def _fault(spec: str):  # type: ignore[no-untyped-def]
    from redpar_hil.faults import parse_fault

    return parse_fault(spec, load_run_config(None).robot.period)


# ------------------------------------------------------------------------------ the driver's count
def test_a_tpdo1_answering_an_earlier_sync_is_never_used(message_set: MessageSet) -> None:
    """The per-drive count of SYNCs and TPDO1 when frames cross processes: with an answer still owed
    for an earlier SYNC, the next TPDO1 is that old answer - dropped, counted; the one after it is
    this period's; one more answers no SYNC (another node's) - dropped, counted, named."""
    from redpar_hil.runners.driver import ControllerDriver
    from redpar_hil.runners.session import build_firmware, build_reference

    cfg = load_run_config(None).resolved()
    _, reference = build_reference(cfg, None, False)
    fw = build_firmware(cfg, message_set, reference)
    with open_bus(BusSettings("virtual", "stale-test", 1_000_000)) as bus:
        driver = ControllerDriver(fw, bus, message_set, count_answers=True)
        fid = message_set.frame("TPDO1_DRIVE2").frame_id
        msg = can.Message(arbitration_id=fid, data=bytes(6), is_extended_id=False)
        driver.expected.operational = {2}
        driver.expected.owed[fid] = 2  # two SYNCs sent, no answer yet: the first TPDO1 is the older one's
        frames: list[tuple[int, bytes]] = []
        driver._take(msg, frames, window=True)
        assert frames == [] and driver.driver_stats.stale_feedback == 1
        driver._take(msg, frames, window=True)
        assert frames == [(fid, bytes(6))]
        driver._take(msg, frames, window=True)
        assert frames == [(fid, bytes(6))] and driver.driver_stats.unsolicited_feedback == 1
        driver.expected.owed[fid] = 1  # the last SYNC's answer still owed, and this period's SYNC not
        driver._take(msg, frames, window=False)  # out yet: the TPDO1 is that late answer
        assert frames == [(fid, bytes(6))] and driver.driver_stats.stale_feedback == 2


def test_an_answer_given_up_on_at_the_deadline_is_late_when_it_comes_not_foreign(
    message_set: MessageSet,
) -> None:
    """Lost or late, the wire cannot tell: an answer not in by the deadline is owed no more (else a
    lost frame would make every later answer look a period old), and when it comes after all it is
    dropped as late; only a TPDO1 beyond what was given up on is another node's."""
    from redpar_hil.runners.driver import LATE_ALLOWED, ControllerDriver
    from redpar_hil.runners.session import build_firmware, build_reference

    cfg = load_run_config(None).resolved()
    _, reference = build_reference(cfg, None, False)
    fw = build_firmware(cfg, message_set, reference)
    with open_bus(BusSettings("virtual", "late-test", 1_000_000)) as bus:
        driver = ControllerDriver(fw, bus, message_set, count_answers=True)
        exp, st = driver.expected, driver.driver_stats
        fid = message_set.frame("TPDO1_DRIVE2").frame_id
        msg = can.Message(arbitration_id=fid, data=bytes(6), is_extended_id=False)
        exp.operational = {2}
        sync = message_set.frame("SYNC").frame_id
        frames: list[tuple[int, bytes]] = []
        for _ in range(LATE_ALLOWED + 1):  # three SYNCs whose answers the deadline gave up on
            exp.sent(sync, b"\x01")
            exp.forget()
        assert exp.owed[fid] == 0 and exp.late[fid] == LATE_ALLOWED
        exp.sent(sync, b"\x01")  # this period's SYNC: its answer comes and is used
        driver._take(msg, frames, window=True)
        assert frames == [(fid, bytes(6))]
        for _ in range(LATE_ALLOWED):  # the late ones, after it: dropped, not foreign
            driver._take(msg, frames, window=True)
        assert len(frames) == 1 and st.stale_feedback == LATE_ALLOWED and st.unsolicited_feedback == 0
        driver._take(msg, frames, window=True)  # one more: answers nothing, another node's
        assert len(frames) == 1 and st.unsolicited_feedback == 1
        exp.sent(sync, b"\x01")
        exp.forget()
        assert exp.late[fid] == 1
        exp.took(message_set.frame("HEARTBEAT_DRIVE2").frame_id, b"\x00")  # a boot-up: owes nothing
        assert exp.owed[fid] == exp.late[fid] == 0


def test_the_rigs_rows_are_matched_to_the_controllers_periods_by_the_sync_counter() -> None:
    """The rig's SYNCs by their counter (period n sends n mod 240 + 1): a SYNC the rig never got
    leaves its period empty; one it got so late that it had coasted over that period (its own count
    ran ahead) still lands on the period that sent it; a rig that came late starts where it came."""
    from redpar_hil.runners.split import _sync_rows

    lost = _sync_rows(np.array([1, 2, 4, 5]), np.array([0, 1, 2, 3]), 10)
    coasted = _sync_rows(np.array([1, 2, 3, 4]), np.array([0, 1, 3, 4]), 10)
    late_rig = _sync_rows(np.array([2, 3]), np.array([1, 2]), 10)
    lap = _sync_rows(np.array([240, 1, 2]), np.array([239, 240, 241]), 300)
    assert lost.tolist() == [0, 1, 3, 4]
    assert coasted.tolist() == [0, 1, 2, 3]
    assert late_rig.tolist() == [1, 2]
    assert lap.tolist() == [239, 240, 241]


@pytest.mark.slow
@needs_server
@pytest.mark.skipif(not shutil.which("unshare") or not shutil.which("ip"), reason="needs unshare and ip")
@pytest.mark.skipif(socketcan_available()[0], reason="vcan0 is up: the split takes it before any other bus")
def test_a_host_with_loopback_only_falls_back_to_the_bus_server_in_one_line(tmp_path: Path) -> None:
    """In a network namespace of its own (loopback only, no interface that carries multicast) the
    split cannot join an interface-local group: it says so in one line and runs on the loopback
    bus server."""
    probe = subprocess.run(["unshare", "-n", "true"], capture_output=True, timeout=30)
    if probe.returncode != 0:
        pytest.skip(f"cannot make a network namespace here: {probe.stderr.decode().strip()}")
    cmd = " ".join(_cmd("--mode", "lockstep", "--duration", "0.1"))
    res = subprocess.run(
        ["unshare", "-n", "sh", "-c", f"ip link set lo up && {cmd}"],
        capture_output=True,
        text=True,
        timeout=RUN_TIMEOUT,
        env=_env(tmp_path),
        cwd=tmp_path,
    )
    assert res.returncode == exit_codes.COMPLETED, res.stdout + res.stderr
    fallback = [ln for ln in res.stdout.splitlines() if "using a loopback bus server instead" in ln]
    assert len(fallback) == 1 and "no network interface is up with multicast" in fallback[0], res.stdout
    assert "on remote:ws://127.0.0.1:" in res.stdout
