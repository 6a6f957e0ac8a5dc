"""Every role on a real kernel CAN bus (SocketCAN vcan0), with other nodes on it: the CAN log against
``candump -L`` of the same run, boot-up under traffic, a babbling node, foreign producers of SYNC and
TPDO1, a full transmit queue, and the rig role's own end.

The traffic comes from can-utils (``cangen``, ``candump``), as another node on the bus would send it.
Skipped where vcan0 is not up; tests/test_uml.py runs this file inside User-Mode Linux with vcan0
where this kernel has no CAN (one CPU, slow system calls: functional tests only, never timing; the
wall-clock bounds scale with REDPAR_TIMEOUT_SCALE there).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest
from rich.console import Console

from firmware_model.cycle import Mode
from redpar_hil import exit_codes
from redpar_hil.reports.summary import summary_table
from redpar_hil.runners.recorder import load_recording
from redpar_hil.runners.run import RunOptions, RunResult, run
from redpar_hil.settings import load_run_config
from redpar_hil.wire.bus import BusSettings, bus_counters, open_bus, socketcan_available

ROOT = Path(__file__).resolve().parents[1]
CHANNEL = "vcan0"
VCAN = BusSettings("socketcan", CHANNEL)
TIME_SCALE = float(os.environ.get("REDPAR_TIMEOUT_SCALE", "1"))
RUN_TIMEOUT = 60.0 * TIME_SCALE  # s for one short command (its interpreters' start-up included)
# the split under a back-to-back babbler wants more than one CPU: on one (User-Mode Linux) the flood's
# delivery to every socket leaves the three processes' start-up minutes; the same split under a babbler
# runs on the host over udp_multicast (tests/test_foreign_traffic.py)
SPLIT_UNDER_FLOOD = pytest.param(
    "split",
    marks=pytest.mark.skipif(
        len(os.sched_getaffinity(0)) < 2, reason="one CPU: the split under a flood is tested on the host"
    ),
)
STOP_WITHIN = 10.0 * TIME_SCALE  # s from SIGTERM to the end of a command: a period boundary, then files
MARKER = 0x7F3  # a frame ID no node of the project uses: where candump's view of a run starts and ends
FOREIGN = 0x7A5  # the ID of the other node's traffic (no CANopen function code, not in the DBC)
# the other node's gap (ms): 1 ms on the host; inside UML, where one CPU runs everything TIME_SCALE
# times slower, TIME_SCALE ms - the same traffic for what the program gets done meanwhile
OTHER_NODE_GAP_MS = str(max(1, round(TIME_SCALE)))

_OK, _WHY = socketcan_available(CHANNEL)
pytestmark = [
    pytest.mark.socketcan,
    pytest.mark.skipif(not _OK, reason=f"SocketCAN {CHANNEL} not usable: {_WHY}"),
]


def _need(tool: str) -> str:
    path = shutil.which(tool) or shutil.which(tool, path="/usr/sbin:/sbin")
    if path is None:
        package = "can-utils" if tool.startswith("can") else "iproute2"
        pytest.skip(f"{tool} is not installed: apt-get install {package}")
    return path


def _env(tmp: Path) -> dict[str, str]:
    env = dict(os.environ, TMPDIR=str(tmp), PYTHONPATH=str(ROOT))
    env.pop("CAN_INTERFACE", None)
    env.pop("CAN_CHANNEL", None)
    return env


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "redpar_hil.cli", "run", "--no-dashboard", *args]


def _run_cli(tmp: Path, *args: str) -> subprocess.CompletedProcess[str]:
    """One command to its end; a hang (past RUN_TIMEOUT) fails the test with what it printed."""
    try:
        return subprocess.run(
            _cli(*args), capture_output=True, text=True, timeout=RUN_TIMEOUT, env=_env(tmp), cwd=tmp
        )
    except subprocess.TimeoutExpired as exc:
        out = (exc.stdout or b"").decode(errors="replace") if isinstance(exc.stdout, bytes) else exc.stdout
        pytest.fail(f"{' '.join(args)} did not end within {RUN_TIMEOUT:g} s:\n{out}")


def _start_cli(tmp: Path, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        _cli(*args), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=_env(tmp), cwd=tmp
    )


def _finish(proc: subprocess.Popen[str], timeout: float = RUN_TIMEOUT) -> tuple[int, str]:
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        pytest.fail(f"the command did not end within {timeout:g} s:\n{out}")
    return proc.returncode, out


@contextlib.contextmanager
def _cangen(*args: str) -> Iterator[subprocess.Popen[bytes]]:
    """Another node on vcan0: can-utils' cangen with these options, ended on leaving."""
    proc = subprocess.Popen(
        [_need("cangen"), CHANNEL, *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    try:
        time.sleep(0.2)
        assert proc.poll() is None, (
            f"cangen {' '.join(args)} ended: {proc.stderr.read().decode() if proc.stderr else ''}"
        )
        yield proc
    finally:
        proc.terminate()
        proc.wait(10)


def _send_marker(data: bytes) -> None:
    with open_bus(VCAN) as bus:
        bus.send(can.Message(arbitration_id=MARKER, data=data, is_extended_id=False))


class _Candump:
    """``candump -L vcan0`` (line-buffered, a large receive queue, dropped frames reported) between
    two marker frames this test sends: exactly the frames the bus carried in between."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self._file = out.open("w")
        cmd = ["stdbuf", "-oL", _need("candump"), "-L", "-d", "-r", str(8 << 20), CHANNEL]
        self.proc = subprocess.Popen(cmd, stdout=self._file, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 10 * TIME_SCALE
        while "7F3#00" not in out.read_text():  # it is on the bus: the start marker came through
            assert time.monotonic() < deadline and self.proc.poll() is None, out.read_text()
            _send_marker(b"\x00")
            time.sleep(0.1)

    def frames(self) -> list[tuple[float, int, bytes]]:
        """Stop it (after the end marker came through) and read its frames between the markers."""
        deadline = time.monotonic() + 10 * TIME_SCALE
        _send_marker(b"\xff")
        while "7F3#FF" not in self.out.read_text():
            assert time.monotonic() < deadline, "candump did not see the end marker"
            time.sleep(0.05)
        self.proc.terminate()
        self.proc.wait(10)
        self._file.close()
        text = self.out.read_text()
        assert "DROPCOUNT" not in text and "dropped" not in text, "candump itself lost frames"
        frames = []
        for line in text.splitlines():
            m = re.fullmatch(r"\((\d+\.\d+)\) \S+ ([0-9A-F]{3})#([0-9A-F]*)", line.strip())
            assert m, f"not a candump -L frame: {line!r}"
            frames.append((float(m[1]), int(m[2], 16), bytes.fromhex(m[3])))
        start = max(i for i, f in enumerate(frames) if f[1:] == (MARKER, b"\x00"))
        end = next(i for i, f in enumerate(frames) if f[1:] == (MARKER, b"\xff"))
        return frames[start + 1 : end]

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._file.close()


@contextlib.contextmanager
def candump(out: Path) -> Iterator[_Candump]:
    dump = _Candump(out)
    try:
        yield dump
    finally:
        dump.close()


def _logged(path: Path) -> list[tuple[float, int, bytes]]:
    return [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(path))]


def _in_process(tmp: Path, name: str, mode: str = "lockstep", periods: int = 200, **kw: object) -> RunResult:
    """The `all` role on vcan0 in this process (no interpreter to start: fast inside UML)."""
    opts = RunOptions(
        mode=mode, periods=periods, bus=VCAN, record=tmp / f"{name}.npz", can_log=tmp / f"{name}.log", **kw
    )  # type: ignore[arg-type]
    return run(load_run_config(None), opts)


def _assert_recording_complete(path: Path, periods: int | None = None) -> dict[str, object]:
    arrays, meta = load_recording(path)
    n = meta["periods"]
    assert all(len(a) == n for a in arrays.values()), {k: len(a) for k, a in arrays.items()}
    if periods is not None:
        assert n == periods
    return meta


# ------------------------------------------------------------------ the bus layer on a kernel queue
def test_kernel_receive_queue_drops_are_counted() -> None:
    """2000 frames into a handle nobody reads: what the kernel kept plus what it counts as dropped
    is what was sent (SO_MEMINFO's drop count of the socket)."""
    with open_bus(VCAN) as reader, open_bus(VCAN) as writer:
        for i in range(2000):
            writer.send(
                can.Message(arbitration_id=FOREIGN, data=i.to_bytes(2, "little"), is_extended_id=False)
            )
        kept = 0
        while reader.recv(0.0) is not None:
            kept += 1
        dropped = bus_counters(reader).rx_dropped
        assert 0 < kept < 2000 and kept + dropped == 2000, (kept, dropped)
        assert bus_counters(writer).rx_dropped == 0  # it received nothing (its own frames are not echoed)
        assert "dropped by the kernel (receive queue full)" in bus_counters(reader).describe()


@pytest.fixture
def full_transmit_queue() -> Iterator[None]:
    """vcan0 with a transmit queue that holds nothing (pfifo, limit 0): every send is ENOBUFS."""
    tc = _need("tc")
    subprocess.run([tc, "qdisc", "replace", "dev", CHANNEL, "root", "pfifo", "limit", "0"], check=True)
    try:
        yield
    finally:
        subprocess.run([tc, "qdisc", "del", "dev", CHANNEL, "root"], check=True)


def test_a_full_transmit_queue_is_counted_not_raised(full_transmit_queue: None) -> None:
    frame = can.Message(arbitration_id=FOREIGN, data=b"\x01", is_extended_id=False)
    with (
        can.Bus(interface="socketcan", channel=CHANNEL) as stock,
        pytest.raises(can.CanOperationError) as exc,
    ):
        stock.send(frame)  # python-can's own bus: an exception the runners took for a lost bus
    assert exc.value.error_code == errno.ENOBUFS
    with open_bus(VCAN) as bus, open_bus(VCAN) as listener:
        for _ in range(10):
            bus.send(frame)
        assert bus_counters(bus).tx_dropped == 10
        assert listener.recv(0.1) is None  # not one of them reached the bus


def test_a_run_on_a_full_transmit_queue_ends_and_names_it(tmp_path: Path, full_transmit_queue: None) -> None:
    """Nothing the parties send leaves the host: the run ends (no drive ever boots), every frame not
    sent is counted, and the summary says so - the drives are not what failed."""
    result = _in_process(tmp_path, "enobufs", mode="realtime", periods=100)
    losses = result.bus_losses
    assert losses["controller"].tx_dropped >= 100  # at least one SYNC a period
    assert losses["rig"].tx_dropped >= 5  # the boot-up heartbeats of the rig and its four drives
    _assert_recording_complete(tmp_path / "enobufs.npz")
    console = Console(record=True, width=240)
    console.print(summary_table(result))
    assert "frames not sent (transmit queue full: ENOBUFS)" in console.export_text()


# ------------------------------------------------------------------ the CAN log is the wire
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_the_can_log_of_a_run_is_what_candump_saw(tmp_path: Path, mode: str) -> None:
    """The `all` role on vcan0: the project's CAN log has candump's frames in candump's order; in
    real time also at candump's times (both are the kernel's receive stamp, to the microsecond)."""
    with candump(tmp_path / "candump.log") as dump:
        result = _in_process(tmp_path, mode, mode=mode, periods=150)
        wire = dump.frames()
    assert result.ended_by == "completed", result.stop_reason
    logged = _logged(tmp_path / f"{mode}.log")
    assert [f[1:] for f in logged] == [f[1:] for f in wire]
    sync = [f for f in logged if f[1] == 0x080]
    assert len(sync) == result.stats.periods  # the boot-up's periods and the 150 cyclic ones
    assert len(logged) > 9 * 150  # SYNC, 4 TPDO1 and 4 RPDO1 each cyclic period, and more
    if mode == "realtime":  # candump prints the kernel's stamp cut to µs, the log rounds it
        micros = [np.round(np.array([f[0] for f in frames]) * 1e6) for frames in (logged, wire)]
        assert np.abs(micros[0] - micros[1]).max() <= 1
    else:
        assert [f[0] for f in sync] == pytest.approx([n * 0.002 for n in range(len(sync))], abs=1e-9)


def test_the_split_can_log_is_what_candump_saw(tmp_path: Path) -> None:
    """Controller, rig and monitor as processes on vcan0 in lockstep: the controller's CAN log has
    the wire's frames in the wire's order from the moment the controller is on the bus (the split
    starts the rig first: only the drives' power-on boot-ups go by before, and the log has the
    boot-ups after the controller's NMT reset)."""
    with candump(tmp_path / "candump.log") as dump:
        res = _run_cli(
            tmp_path, "--role", "split", "--mode", "lockstep", "--duration", "0.2", "--can-log", "split.log"
        )
        wire = dump.frames()
    assert res.returncode == exit_codes.COMPLETED, res.stdout + res.stderr
    assert "socketcan:vcan0" in res.stdout
    logged = _logged(tmp_path / "split.log")
    boot_up = [(0x720, b"\x00"), *((0x700 + n, b"\x00") for n in range(1, 5))]
    assert [f[1:] for f in wire[:5]] == boot_up  # the rig's power-on, before the controller was there
    assert [f[1:] for f in logged] == [f[1:] for f in wire[5:]]
    assert logged[0][1] == 0x000  # the controller's NMT reset, then the boot-ups it asked for


# ------------------------------------------------------------------ every role
def test_controller_rig_and_monitor_by_hand_on_vcan0(tmp_path: Path) -> None:
    """The three single-party roles as the docs start them on a shared bus: the controller first
    (lockstep starts at the drives' boot-up), the rig, the monitor; the controller completes, the
    others end on SIGTERM with everything written."""
    bus = ("--interface", "socketcan", "--channel", CHANNEL, "--mode", "lockstep")
    ready = tmp_path / "controller.ready"
    ctrl = _start_cli(
        tmp_path,
        "--role",
        "controller",
        *bus,
        "--duration",
        "0.2",
        "--record",
        "ctrl.npz",
        "--ready-file",
        str(ready),
        "--config",
        str(_long_boot(tmp_path)),
    )
    monitor = rig = None
    try:
        deadline = time.monotonic() + RUN_TIMEOUT
        while not ready.exists():
            assert time.monotonic() < deadline and ctrl.poll() is None, "the controller did not start"
            time.sleep(0.05)
        monitor = _start_cli(tmp_path, "--role", "monitor", *bus)
        rig = _start_cli(tmp_path, "--role", "rig", *bus, "--record", "rig.npz")
        code, out = _finish(ctrl)
        assert code == exit_codes.COMPLETED, out
        assert re.search(r"controller: \d+ periods, completed", out), out
        for proc, who in ((rig, "rig"), (monitor, "monitor")):
            proc.send_signal(signal.SIGTERM)
            code, text = _finish(proc, STOP_WITHIN)
            assert code == exit_codes.interrupted(signal.SIGTERM), text
            assert f"{who}:" in text and "Traceback" not in text
    finally:
        for proc in (ctrl, rig, monitor):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
    meta = _assert_recording_complete(tmp_path / "ctrl.npz")
    assert meta["ended_by"] == "completed"
    with np.load(tmp_path / "rig.npz") as z:  # the controller's SYNC 0 went before the rig was up:
        assert len(z["t"]) == int(meta["periods"]) - 1  # it saw every SYNC from SYNC 1 (its counter) on


def _long_boot(tmp: Path) -> Path:
    """A run file whose controller waits a minute for its drives' boot-up (CiA 302's boot time; the
    default 2 s is shorter than a rig process takes to start inside UML)."""
    path = tmp / "long_boot.toml"
    path.write_text("[boot]\nboot_timeout = 60.0\n")
    return path


# ------------------------------------------------------------------ other nodes on the bus
def test_a_run_boots_and_completes_while_another_node_sends_at_1khz(tmp_path: Path) -> None:
    """`cangen -g 1`: a frame every millisecond from another node (every TIME_SCALE ms inside UML)
    while the program starts and runs.  The receive queues must not drop the NMT reset or the
    boot-ups (the sockets are read from the moment they are open): the drives boot, the run
    completes, in one process (lockstep: UML is for function, not timing; the host's real-time runs
    under foreign traffic are tests/test_foreign_traffic.py's) ..."""
    with _cangen("-g", OTHER_NODE_GAP_MS, "-I", f"{FOREIGN:X}", "-L", "8", "-D", "i"):
        result = _in_process(tmp_path, "traffic", periods=500)
    assert result.ended_by == "completed", result.stop_reason
    arrays, _ = load_recording(tmp_path / "traffic.npz")
    assert (arrays["mode"] == int(Mode.RUNNING)).any(), "the drives never booted"


def test_a_split_boots_and_completes_while_another_node_sends_at_1khz(tmp_path: Path) -> None:
    """... and as three processes (each started while the traffic runs)."""
    with _cangen("-g", OTHER_NODE_GAP_MS, "-I", f"{FOREIGN:X}", "-L", "8", "-D", "i"):
        res = _run_cli(
            tmp_path, "--role", "split", "--mode", "lockstep", "--duration", "0.5", "--record", "s.npz"
        )
    assert res.returncode == exit_codes.COMPLETED, res.stdout + res.stderr
    arrays, meta = load_recording(tmp_path / "s.npz")
    assert meta["ended_by"] == "completed"
    assert (arrays["mode"] == int(Mode.RUNNING)).sum() >= 200  # 0.5 s of the cyclic phase


def _babbling() -> contextlib.AbstractContextManager[subprocess.Popen[bytes]]:
    """A babbling node: frames back to back at the lowest priority (`cangen -g 0 -I 7FF`)."""
    return _cangen("-g", "0", "-I", "7FF", "-L", "8")


@pytest.mark.parametrize("role", ["all", SPLIT_UNDER_FLOOD])
def test_a_babbling_node_never_hangs_a_party(tmp_path: Path, role: str) -> None:
    """Against a babbler each party's work per period is bounded: the run ends at its --duration (or
    in a safe stop), with its files complete, and the frames the kernel dropped from the full
    receive queues are counted and named - not blamed on the drives."""
    bus = ["--interface", "socketcan", "--channel", CHANNEL] if role == "all" else []
    with _babbling():
        res = _run_cli(
            tmp_path, "--role", role, *bus, "--mode", "lockstep", "--duration", "0.2", "--record", "b.npz"
        )
    out = res.stdout + res.stderr
    assert res.returncode in (exit_codes.COMPLETED, exit_codes.FIRMWARE_STOP), out
    assert "Traceback" not in out
    meta = _assert_recording_complete(tmp_path / "b.npz")
    if res.returncode == exit_codes.FIRMWARE_STOP:
        assert "dropped by the kernel" in out, out  # the cause is named where the drives are not to blame
    assert meta["periods"] > 0


@pytest.mark.parametrize("role", ["all", SPLIT_UNDER_FLOOD])
def test_sigterm_ends_a_run_within_a_period_while_a_node_babbles(tmp_path: Path, role: str) -> None:
    """A run of 600 s under a babbler: SIGTERM ends it within a period - or, where the flood made
    the kernel drop the boot-up's answers, the firmware has stopped it safely by itself already,
    naming those losses.  Never a hang; the recording complete either way."""
    bus = ["--interface", "socketcan", "--channel", CHANNEL] if role == "all" else []
    with _babbling():
        proc = _start_cli(
            tmp_path, "--role", role, *bus, "--mode", "realtime", "--duration", "600", "--record", "t.npz"
        )
        try:
            time.sleep(15 * TIME_SCALE)  # started and running (or stuck, which is the defect)
            ended_by_itself = proc.poll() is not None
            if not ended_by_itself:
                proc.send_signal(signal.SIGTERM)
            code, out = _finish(proc, STOP_WITHIN)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert "Traceback" not in out
    meta = _assert_recording_complete(tmp_path / "t.npz")
    if ended_by_itself:
        assert code == exit_codes.FIRMWARE_STOP and meta["ended_by"].startswith("firmware stop"), out
        assert "dropped by the kernel" in out, out
    else:
        assert code == exit_codes.interrupted(signal.SIGTERM), out


@pytest.mark.parametrize(
    ("cob_id", "length", "what"), [(0x080, 1, "SYNC"), (0x181, 6, "TPDO1 of drive 1")], ids=["SYNC", "TPDO1"]
)
def test_a_foreign_producer_ends_in_a_safe_stop_naming_it_or_is_harmless(
    tmp_path: Path, cob_id: int, length: int, what: str
) -> None:
    """Another node sends the controller's SYNC or a drive's TPDO1 (every 5 ms) once the run is
    going: the firmware stops safely with a reason that names the foreign frames, or carries on where
    they do no harm - never an exception; the recording complete either way."""
    cfg = load_run_config(None)
    opts = RunOptions(mode="lockstep", periods=600, bus=VCAN, record=tmp_path / "f.npz")
    with _cangen("-g", "5", "-I", f"{cob_id:X}", "-L", str(length), "-D", "r"):
        result = run(cfg, opts)
    meta = _assert_recording_complete(tmp_path / "f.npz")
    assert meta["ended_by"] == result.ended_by
    if result.ended_by.startswith("firmware stop"):
        reason = result.stop_reason
        assert f"0x{cob_id:03x}" in reason.lower() or "foreign" in reason.lower(), reason
        assert result.stats.stop_periods > 0  # it stopped the drives, and the run went on until safe
    else:
        assert result.ended_by == "completed", result.ended_by
    print(f"\nforeign {what} every 5 ms: {result.ended_by}")


# ------------------------------------------------------------------ the rig role ends by itself
def test_the_rig_role_honours_duration(tmp_path: Path) -> None:
    """`--role rig --duration 1` alone on the bus (no controller ever comes) ends by itself."""
    res = _run_cli(
        tmp_path,
        "--role",
        "rig",
        "--interface",
        "socketcan",
        "--channel",
        CHANNEL,
        "--mode",
        "realtime",
        "--duration",
        "1",
    )
    assert res.returncode == exit_codes.COMPLETED, res.stdout + res.stderr
    assert "rig:" in res.stdout and "Traceback" not in res.stdout + res.stderr


def test_the_rig_role_ends_by_itself_after_its_controller_is_gone(tmp_path: Path) -> None:
    """Controller and rig by hand in lockstep; the controller killed while running: the drives fault
    on their SYNC watchdog and the rig ends by itself (its recording written), no signal needed."""
    bus = ("--interface", "socketcan", "--channel", CHANNEL, "--mode", "lockstep")
    ready = tmp_path / "controller.ready"
    ctrl = _start_cli(
        tmp_path,
        "--role",
        "controller",
        *bus,
        "--duration",
        "600",
        "--ready-file",
        str(ready),
        "--config",
        str(_long_boot(tmp_path)),
    )
    rig = None
    try:
        deadline = time.monotonic() + RUN_TIMEOUT
        while not ready.exists():
            assert time.monotonic() < deadline and ctrl.poll() is None, "the controller did not start"
            time.sleep(0.05)
        with open_bus(VCAN) as watch:
            rig = _start_cli(tmp_path, "--role", "rig", *bus, "--record", "rig.npz")
            tpdo1 = 0
            while tpdo1 < 100:  # the drives answer SYNCs: the run is going
                assert time.monotonic() < deadline and ctrl.poll() is None and rig.poll() is None
                m = watch.recv(1.0)
                tpdo1 += m is not None and m.arbitration_id == 0x181
        ctrl.kill()
        ctrl.wait()
        gone = time.monotonic()
        code, out = _finish(rig)
    finally:
        for proc in (ctrl, rig):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
    assert code in (exit_codes.COMPLETED, exit_codes.FIRMWARE_STOP), out
    assert "controller is gone" in out and "Traceback" not in out, out
    last = out.strip().splitlines()[-1]
    print(f"\nthe rig ended {time.monotonic() - gone:.1f} s after its controller was killed: {last}")
    with np.load(tmp_path / "rig.npz") as z:
        assert json.loads(str(z["meta"]))["syncs"] >= 100
