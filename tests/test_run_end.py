"""How a run ends (issue 12.5, 12.8): a signal ends it as Ctrl-C does, at a period boundary, with one
count of periods everywhere (summary, recording rows and meta, CAN-log SYNCs, lateness samples), the
outputs complete and the exit code 128 + signal."""

from __future__ import annotations

import itertools
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import can
import pytest
from rich.console import Console

from firmware_model.codec import MessageSet
from redpar_hil.reports.summary import summary_table
from redpar_hil.runners.loop import HilLoop
from redpar_hil.runners.recorder import COLUMNS, load_recording
from redpar_hil.runners.run import RunOptions, RunResult, run
from redpar_hil.runners.signals import StopRequest, stop_on_signals
from redpar_hil.settings import load_run_config
from redpar_hil.wire.bus import BusSettings

ROOT = Path(__file__).resolve().parents[1]
CFG = load_run_config()
TS = CFG.robot.period
SYNC_ID = MessageSet.load().frame("SYNC").frame_id
_channel = itertools.count()


class _Quiet:
    """A dashboard-slot observer that does nothing (the factory below only plants the signal)."""

    def __call__(self, loop: HilLoop, n: int) -> None:
        pass

    def close(self) -> None:
        pass


def _signal_in_period(at: int, where: str, signum: int = signal.SIGINT) -> Callable[[HilLoop], _Quiet]:
    """A dashboard factory that raises ``signum`` in this process during period ``at``: while the rig
    computes (before the period is counted) or after it is counted, before the recorder has it."""

    def factory(loop: HilLoop) -> _Quiet:
        if where == "rig":
            poll = loop.rig.poll

            def poll_and_signal(*args: object, **kwargs: object) -> object:
                if loop.n == at:
                    signal.raise_signal(signum)
                return poll(*args, **kwargs)

            loop.rig.poll = poll_and_signal  # type: ignore[method-assign]
        else:

            def observe(_loop: HilLoop, n: int) -> None:
                if n == at:
                    signal.raise_signal(signum)

            loop.observers.insert(0, observe)  # before the recorder and the CAN log
        return _Quiet()

    return factory


def summary_rows(text: str) -> dict[str, str]:
    """The summary table's rows as printed: quantity -> value (one line per row at this width)."""
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.split("│")]
        if len(cells) == 5:
            rows[cells[1]] = cells[2]
    return rows


def _summary(result: RunResult) -> dict[str, str]:
    console = Console(record=True, width=200, color_system=None)
    console.print(summary_table(result))
    return summary_rows(console.export_text())


def _assert_one_count(result: RunResult, rec: Path, log: Path) -> int:
    arrays, meta = load_recording(rec)
    n = result.stats.periods
    assert set(arrays) == set(COLUMNS)
    assert all(len(a) == n for a in arrays.values())
    assert meta["periods"] == n and meta["ended_by"] == "interrupted"
    assert sum(1 for m in can.LogReader(str(log)) if m.arbitration_id == SYNC_ID) == n
    assert round(result.sim_time / TS) == n  # the simulated time is the periods run
    return n


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
@pytest.mark.parametrize("where", ["rig", "after accounting"])
def test_ctrl_c_inside_a_period_gives_one_count_everywhere(tmp_path: Path, mode: str, where: str) -> None:
    at = 120
    rec, log = tmp_path / "r.npz", tmp_path / "r.log"
    result = run(
        CFG,
        RunOptions(
            mode=mode,
            periods=400,
            record=rec,
            can_log=log,
            bus=BusSettings("virtual", f"run-end-{next(_channel)}"),
            dashboard=_signal_in_period(at, where),
        ),
    )
    assert result.ended_by == "interrupted" and result.signal == signal.SIGINT
    n = _assert_one_count(result, rec, log)
    assert n == at + 1  # the period the signal came in was completed, no other began
    rows = _summary(result)
    assert rows["periods (cyclic)"] == f"{n} ({result.stats.running_periods})"
    assert rows["ended by"] == "interrupted (SIGINT)"
    if mode == "realtime":
        assert len(result.lateness) == n
        assert rows["late periods (> Ts/2)"] == f"{result.late_periods} of {n}"


def test_stop_request_outside_the_main_thread_installs_nothing() -> None:
    import threading

    seen: list[StopRequest] = []

    def worker() -> None:
        with stop_on_signals() as stop:
            seen.append(stop)

    before = signal.getsignal(signal.SIGTERM)
    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert not seen[0]() and signal.getsignal(signal.SIGTERM) is before


def test_handlers_are_restored_and_a_stop_signal_is_remembered() -> None:
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    with stop_on_signals() as stop:
        assert signal.getsignal(signal.SIGTERM) == stop.handle
        with stop_on_signals() as inner:
            assert inner is stop  # nested: one request
        signal.raise_signal(signal.SIGHUP)  # deferred: no exception, remembered
        assert stop() and stop.name == "SIGHUP" and stop.exit_code == 129
        signal.raise_signal(signal.SIGTERM)  # within the grace time: only counted
        assert stop.signum == signal.SIGHUP and stop.count == 2
    assert {s: signal.getsignal(s) for s in before} == before


def _proc_catches(pid: int, signum: int) -> bool:
    """Whether process ``pid`` has a handler for ``signum`` (Linux /proc SigCgt mask)."""
    with open(f"/proc/{pid}/status") as fh:
        mask = next(int(line.split()[1], 16) for line in fh if line.startswith("SigCgt:"))
    return bool(mask >> (signum - 1) & 1)


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs Linux /proc")
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
def test_sigterm_and_sighup_end_a_run_as_ctrl_c_does(tmp_path: Path, signum: int) -> None:
    rec, log = tmp_path / "term.npz", tmp_path / "term.log"
    args = ["--mode", "lockstep", "--duration", "120", "--no-dashboard", "--record", str(rec)]
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "tools" / "hil_sim.py"), *args, "--can-log", str(log)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    try:
        deadline = time.monotonic() + 60
        # started: it handles the signal and the loop is writing frames into the CAN log
        while not (_proc_catches(proc.pid, signum) and log.exists() and log.stat().st_size > 0):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the run did not start within 60 s"
            time.sleep(0.02)
        os.kill(proc.pid, signum)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    name = signal.Signals(signum).name
    assert proc.returncode == 128 + signum, err
    assert "Traceback" not in err
    arrays, meta = load_recording(rec)
    n = meta["periods"]
    assert 0 < n < round(120 / TS)
    assert all(len(a) == n for a in arrays.values()) and set(arrays) == set(COLUMNS)
    assert meta["ended_by"] == "interrupted" and meta["signal"] == name
    assert sum(1 for m in can.LogReader(str(log)) if m.arbitration_id == SYNC_ID) == n
    rows = summary_rows(out)
    assert rows["ended by"] == f"interrupted ({name})", out
    assert re.fullmatch(rf"{n} \(\d+\)", rows["periods (cyclic)"]), out


def test_a_command_of_many_runs_stops_on_a_signal_instead_of_going_on(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """`compare` runs its cases one after another here (--workers 1): a signal inside the first run
    ends the command (exit 128 + signal), it does not go on with the next case."""
    from redpar_hil.cli import main

    steps = itertools.count(1)
    step = HilLoop.step

    def step_and_signal(self: HilLoop) -> None:
        if next(steps) == 100:
            signal.raise_signal(signal.SIGINT)
        step(self)

    monkeypatch.setattr(HilLoop, "step", step_and_signal)
    code = main(["compare", "--workers", "1", "--arith", "fixed"])
    assert code == 130, capsys.readouterr().out
    assert next(steps) <= 101  # the period the signal came in, no other, no further run
    assert "interrupted" in capsys.readouterr().err


def test_under_a_non_deferring_request_run_writes_its_outputs_then_raises(tmp_path: Path) -> None:
    rec, log = tmp_path / "r.npz", tmp_path / "r.log"
    opts = RunOptions(
        mode="lockstep",
        periods=400,
        record=rec,
        can_log=log,
        bus=BusSettings("virtual", f"run-end-{next(_channel)}"),
        dashboard=_signal_in_period(50, "after accounting"),
    )
    with stop_on_signals(defer=False) as stop, pytest.raises(KeyboardInterrupt):
        run(CFG, opts)
    assert stop.signum == signal.SIGINT
    arrays, meta = load_recording(rec)
    assert meta["ended_by"] == "interrupted" and set(arrays) == set(COLUMNS)
    assert all(len(a) == len(arrays["t"]) for a in arrays.values())
