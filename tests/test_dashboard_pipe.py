"""Output through a pipe (issue 12.9): when standard output is not a terminal (`| tee`, CI), no live
dashboard frame is written to it - not by `run`, not by `bench`'s real-time runs with the dashboard,
not by the render process - while the render process still renders (a benchmark measures its cost)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from firmware_model.codec import MessageSet
from redpar_hil.ui.dashboard import DashboardProcess
from redpar_hil.ui.monitor import MonitorModel

ROOT = Path(__file__).resolve().parents[1]
# lines every dashboard frame has (redpar_hil.ui.dashboard.render)
FRAME_MARKS = ("drives (arm side", "tool point, tracking error", "S-channels, internal torque")


def test_run_through_a_pipe_prints_the_summary_and_no_dashboard_frame(tmp_path: Path) -> None:
    proc = subprocess.run(  # the dashboard is on by default; stdout is a pipe here
        [sys.executable, str(ROOT / "tools" / "hil_sim.py"), "--mode", "lockstep", "--duration", "0.2"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    assert "decentralized (fixed, lockstep)" in proc.stdout and "completed" in proc.stdout
    assert not any(mark in proc.stdout for mark in FRAME_MARKS), proc.stdout
    assert not any(mark in proc.stderr for mark in FRAME_MARKS), proc.stderr


def test_render_process_writes_no_frame_to_a_non_terminal(
    message_set: MessageSet, capfd: pytest.CaptureFixture[str]
) -> None:
    snap = MonitorModel(message_set).snapshot()
    # the timeouts bound a hang (a loaded host may take seconds to spawn the child), they measure nothing
    with DashboardProcess(width=100, join_timeout=60.0, ready_timeout=120.0) as dash:  # fd 1: no terminal
        assert dash.ready and not dash.to_terminal
        assert dash.update(snap)
        dash.stop(final=snap)
    assert dash.sent >= 1  # the child was fed (and rendered) as on a terminal
    assert capfd.readouterr().out == ""


def test_bench_real_time_with_the_dashboard_writes_no_frame(capfd: pytest.CaptureFixture[str]) -> None:
    from redpar_hil.reports.bench import realtime_once

    result = realtime_once("decentralized", 0.002, 0.1, dashboard=True)
    assert result["dashboard"] is True and "skipped" not in result
    out = capfd.readouterr().out
    assert not any(mark in out for mark in FRAME_MARKS), out
