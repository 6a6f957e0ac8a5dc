"""Other nodes on the bus the parties share: a babbling node, steady 1 kHz traffic at start-up, a
second SYNC producer, another node sending a drive's TPDO1.  The other node is a real python-can
bus in its own process (vcan0 where it is up, else the interface-local udp_multicast group).

What is asserted is what does not depend on the wall clock: every party ends by itself (or on
SIGTERM) with its exit code and no traceback, the recording complete; a run under steady traffic
boots and completes; a foreign SYNC or TPDO1 stops the firmware with a reason naming the frames.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from firmware_model.cycle import Mode
from redpar_hil import exit_codes
from redpar_hil.runners.recorder import load_recording
from redpar_hil.wire.bus import BusSettings, open_bus

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT = 180.0  # s: a hang detector for a run on a busy machine, not a timing

pytestmark = pytest.mark.slow

SENDER = r"""
import sys, time, can
interface, channel, fid, data, gap, ready = sys.argv[1:7]
bus = can.Bus(interface=interface, channel=channel)
msg = can.Message(arbitration_id=int(fid, 0), data=bytes.fromhex(data), is_extended_id=False)
open(ready, "w").close()
gap = float(gap)
due = time.perf_counter()
while True:
    try:
        bus.send(msg)
    except can.CanError:
        pass  # a full transmit queue: the next one
    if gap:
        due += gap
        pause = due - time.perf_counter()
        if pause > 0:
            time.sleep(pause)
"""


@pytest.fixture
def bus(shared_bus: tuple[str, str]) -> tuple[str, str]:
    """The bus a split picks here (conftest.shared_bus)."""
    return shared_bus


class Sender:
    """Another node: sends one frame every `gap` s (0: back to back) until stopped."""

    def __init__(self, tmp: Path, bus: tuple[str, str], fid: int, data: bytes, gap: float) -> None:
        ready = tmp / f"sender-{fid:03x}.ready"
        self.proc = subprocess.Popen(
            [sys.executable, "-c", SENDER, *bus, hex(fid), data.hex(), repr(gap), str(ready)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        deadline = time.monotonic() + 60
        while not ready.exists():
            assert self.proc.poll() is None, self.proc.stderr.read() if self.proc.stderr else ""
            assert time.monotonic() < deadline, "the sender did not start"
            time.sleep(0.02)

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def _env(tmp: Path) -> dict[str, str]:
    env = dict(os.environ, TMPDIR=str(tmp), PYTHONPATH=str(ROOT))
    env.pop("CAN_INTERFACE", None)
    env.pop("CAN_CHANNEL", None)
    return env


def _run(tmp: Path, bus: tuple[str, str], *args: str, role: str = "split") -> subprocess.Popen[str]:
    cmd = [sys.executable, "-m", "redpar_hil.cli", "run", "--role", role, "--no-dashboard"]
    cmd += ["--interface", bus[0], "--channel", bus[1], *args]
    return subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=_env(tmp), cwd=tmp
    )


def _finish(proc: subprocess.Popen[str]) -> tuple[int, str]:
    try:
        out, _ = proc.communicate(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        pytest.fail(f"the run hung ({TIMEOUT:g} s):\n{out}")
    return proc.returncode, out


def _complete(record: Path) -> dict:
    arrays, meta = load_recording(record)
    assert len(arrays["t"]) == meta["periods"] > 0  # every period the controller ran is in it
    return meta


def _wait_running(parts: Path, proc: subprocess.Popen[str], periods: int = 100) -> None:
    """Until the controller is in its cyclic phase (its SYNCs counted by a listener on the bus)."""
    deadline = time.monotonic() + 90
    while not (parts / "parties.json").exists():
        assert proc.poll() is None and time.monotonic() < deadline, "the split did not start"
        time.sleep(0.05)
    info = json.loads((parts / "parties.json").read_text())
    with open_bus(BusSettings(info["interface"], info["channel"])) as listener:
        seen = 0
        while seen < 40 + periods:  # the boot-up and enabling take ~40 periods
            assert proc.poll() is None and time.monotonic() < deadline, f"only {seen} SYNCs"
            msg = listener.recv(0.5)
            seen += msg is not None and msg.arbitration_id == 0x080 and len(msg.data) == 1


def test_a_babbling_node_never_hangs_the_parties(tmp_path: Path, bus: tuple[str, str]) -> None:
    """A node sending back to back from before the start: the work of each period is bounded, so
    the run boots or stops safely and ends by itself, its recording complete."""
    babbler = Sender(tmp_path, bus, 0x7FF, bytes(8), 0.0)
    try:
        record = tmp_path / "r.npz"
        code, out = _finish(
            _run(tmp_path, bus, "--mode", "lockstep", "--duration", "0.5", "--record", str(record))
        )
    finally:
        babbler.stop()
    assert code in (exit_codes.COMPLETED, exit_codes.FIRMWARE_STOP), out
    assert "Traceback" not in out
    _complete(record)


def test_sigterm_is_taken_within_a_period_under_a_babbling_node(tmp_path: Path, bus: tuple[str, str]) -> None:
    """The old driver read until the queue was empty, which a babbling node never lets happen: the
    run stayed in period 0 and ignored SIGTERM.  Now a stop request ends the run at once.  (The
    flood on a medium without arbitration holds the TPDO1s back: the run tolerates missing ones
    here, so that it is still running, not already stopped by its firmware, when SIGTERM comes.)"""
    parts = tmp_path / "parts"
    record = tmp_path / "r.npz"
    config = tmp_path / "tolerant.toml"
    config.write_text("[firmware]\nmax_missing = 1000\n\n[rig]\nrpdo_timeout = 1000\nsync_timeout = 1000\n")
    proc = _run(
        tmp_path,
        bus,
        "--config",
        str(config),
        "--mode",
        "lockstep",
        "--duration",
        "120",
        "--split-dir",
        str(parts),
        "--record",
        str(record),
    )
    deadline = time.monotonic() + 90
    while not (parts / "parties.json").exists():
        assert proc.poll() is None and time.monotonic() < deadline, "the split did not start"
        time.sleep(0.05)
    babbler = Sender(tmp_path, bus, 0x7FF, bytes(8), 0.0)
    try:
        time.sleep(2.0)  # under the flood for a while
        proc.send_signal(signal.SIGTERM)
        code, out = _finish(proc)
    finally:
        babbler.stop()
    assert code == exit_codes.interrupted(signal.SIGTERM), out
    assert "Traceback" not in out
    ended_by = _complete(record)["ended_by"]
    # SIGTERM took the run down (the exit code above); a flood without arbitration can also have
    # made the firmware stop first (a late TPDO1 taken for another node's: see the closing note)
    assert ended_by == "interrupted" or ended_by.startswith("firmware stop: "), ended_by


def test_a_run_that_starts_under_1_khz_traffic_boots_and_completes(
    tmp_path: Path, bus: tuple[str, str]
) -> None:
    """Another node sending at 1 kHz while the parties start: each reads the bus from the moment it
    opens it, so no NMT reset and no boot-up is lost, and the run completes."""
    other = Sender(tmp_path, bus, 0x123, bytes(range(8)), 0.001)
    try:
        record = tmp_path / "r.npz"
        code, out = _finish(
            _run(tmp_path, bus, "--mode", "lockstep", "--duration", "0.3", "--record", str(record))
        )
    finally:
        other.stop()
    assert code == exit_codes.COMPLETED, out
    arrays, _ = load_recording(record)
    assert (arrays["mode"][-10:] == int(Mode.RUNNING)).all()


def test_a_short_run_whose_drives_never_booted_is_not_completed(tmp_path: Path, bus: tuple[str, str]) -> None:
    """`--duration 0.1` counts cyclic periods: under 1 kHz traffic and with no rig, the controller
    does not end "completed" - its boot time runs out (here 0.2 s) and it stops, saying why."""
    config = tmp_path / "boot.toml"
    config.write_text("[boot]\nboot_timeout = 0.2\n")
    other = Sender(tmp_path, bus, 0x123, bytes(8), 0.001)
    try:
        args = ("--mode", "realtime", "--duration", "0.1", "--config", str(config))
        code, out = _finish(_run(tmp_path, bus, *args, role="controller"))
    finally:
        other.stop()
    assert code == exit_codes.FIRMWARE_STOP, out
    assert "did not boot within 100 periods" in out and "completed" not in out


@pytest.mark.parametrize(
    ("fid", "data", "named"),
    [
        (0x080, b"\x01", "SYNC 0x080"),  # a second SYNC producer
        (0x181, bytes(6), "TPDO1 0x181"),  # another node with drive 1's TPDO1 COB-ID
    ],
)
def test_a_foreign_producer_of_a_controller_frame_stops_the_run_naming_it(
    tmp_path: Path, bus: tuple[str, str], fid: int, data: bytes, named: str
) -> None:
    """Frames no one else may send: the firmware cannot tell them from its own bus's, so the driver
    stops it (quick stop), the reason naming the frames; no traceback, the recording complete."""
    parts = tmp_path / "parts"
    record = tmp_path / "r.npz"
    proc = _run(
        tmp_path,
        bus,
        "--mode",
        "lockstep",
        "--duration",
        "120",
        "--split-dir",
        str(parts),
        "--record",
        str(record),
    )
    _wait_running(parts, proc)
    other = Sender(tmp_path, bus, fid, data, 0.005)
    try:
        code, out = _finish(proc)
    finally:
        other.stop()
    assert code == exit_codes.FIRMWARE_STOP, out
    assert "Traceback" not in out
    meta = _complete(record)
    assert meta["ended_by"].startswith(f"firmware stop: foreign frames on the bus: {named}"), meta["ended_by"]
    assert ("another node produces SYNC" if fid == 0x080 else "drive 1's COB-ID") in meta["ended_by"]
    arrays, _ = load_recording(record)
    assert np.flatnonzero(arrays["mode"] == int(Mode.RUNNING)).size > 100  # it ran before the stop


def test_the_rig_role_ends_after_its_duration(tmp_path: Path, bus: tuple[str, str]) -> None:
    """`--role rig --duration S`: the rig's clock (real time: the wall clock) reaches S, it ends."""
    code, out = _finish(_run(tmp_path, bus, "--mode", "realtime", "--duration", "0.5", role="rig"))
    assert code == exit_codes.COMPLETED, out
    assert "rig: ended after --duration 0.5 s" in out


def test_the_rig_role_ends_a_stated_time_after_its_controller(tmp_path: Path, bus: tuple[str, str]) -> None:
    """No signal: once its controller has ended the run (NMT stop) and no SYNC has come for
    RIG_GONE_AFTER s, the rig ends by itself."""
    from redpar_hil.runners.roles import RIG_GONE_AFTER

    ready = tmp_path / "rig.ready"
    rig = _run(tmp_path, bus, "--mode", "lockstep", "--ready-file", str(ready), role="rig")
    deadline = time.monotonic() + 90
    while not ready.exists():
        assert rig.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    code, out = _finish(_run(tmp_path, bus, "--mode", "lockstep", "--duration", "0.2", role="controller"))
    assert code == exit_codes.COMPLETED, out
    rig_code, rig_out = _finish(rig)
    assert rig_code == exit_codes.COMPLETED, rig_out
    assert "rig: the run ended normally" in rig_out
    assert "rig: ended: the controller is gone (its NMT stop came)" in rig_out
    assert f"{RIG_GONE_AFTER:g} s after the last SYNC" in rig_out
