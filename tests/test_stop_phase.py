"""The summary reports the running phase and the stop phase apart (issue 12.13): after a firmware
stop the tool's movement and its distance to the last desired point are the recording's figures for
the stopped rows; the tracking error is that of the running rows only."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from firmware_model.cycle import Mode
from redpar_hil.cli import main
from redpar_hil.faults import parse_fault
from redpar_hil.reports.summary import summary_table
from redpar_hil.runners.recorder import load_recording, running_rows
from redpar_hil.runners.run import RunOptions, run
from redpar_hil.settings import load_run_config
from redpar_hil.wire.bus import BusSettings

CFG = load_run_config()
TS = CFG.robot.period
_channel = itertools.count()
REL = 1e-12  # the same float64 numbers, summed in another order (math.dist vs numpy): rounding only


def _rows(result) -> dict[str, str]:
    console = Console(record=True, width=200, color_system=None)
    console.print(summary_table(result))
    rows = {}
    for line in console.export_text().splitlines():
        cells = [c.strip() for c in line.split("│")]
        if len(cells) == 5:
            rows[cells[1]] = cells[2]
    return rows


@pytest.mark.parametrize("stop_on_fault", [True, False], ids=["run ends when safe", "run goes on"])
def test_stop_phase_figures_are_the_recordings_stopped_rows(tmp_path: Path, stop_on_fault: bool) -> None:
    rec = tmp_path / "r.npz"
    result = run(
        CFG,
        RunOptions(
            mode="lockstep",
            periods=800,
            record=rec,
            bus=BusSettings("virtual", f"stop-phase-{next(_channel)}"),
            faults=(parse_fault("emcy:drive3@1s,code=0x2310", TS),),
            stop_on_fault=stop_on_fault,
        ),
    )
    a, _ = load_recording(rec)
    stopped = np.isin(a["mode"], [int(Mode.QUICK_STOP), int(Mode.FAULT)])
    first = int(np.flatnonzero(stopped)[0])
    assert stopped[first:].all()  # one stop, to the end of the run
    drift = np.linalg.norm(a["x_true"][stopped] - a["x_true"][first], axis=1).max()
    to_desired = np.linalg.norm(a["x_des"][stopped] - a["x_true"][stopped], axis=1).max()
    running = running_rows(a)
    err_running = np.linalg.norm(a["x_des"][running] - a["x_true"][running], axis=1).max()
    st = result.stats
    assert st.stop_periods == stopped.sum()
    assert st.stop_max_drift == pytest.approx(drift, rel=REL) and drift > 0
    assert st.stop_max_error == pytest.approx(to_desired, rel=REL)
    assert st.max_error == pytest.approx(err_running, rel=REL)
    if not stop_on_fault:  # the drives are off for ~0.4 s: the tool coasts well beyond the running error
        assert st.stop_periods > 300 and st.stop_max_drift > st.max_error
    rows = _rows(result)
    assert rows["stop phase: periods"] == str(st.stop_periods)
    assert float(rows["stop phase: tool moved (max)"]) == pytest.approx(drift * 1e6, abs=0.051)
    assert float(rows["stop phase: to last x_des (max)"]) == pytest.approx(to_desired * 1e6, abs=0.051)
    assert float(rows["max true tracking error, running"]) == pytest.approx(err_running * 1e6, abs=0.051)
    assert math.isfinite(float(rows["tool speed at the end"]))


def test_a_run_without_a_stop_has_no_stop_phase_rows(capsys: pytest.CaptureFixture[str]) -> None:
    assert (
        main(["run", "--mode", "lockstep", "--no-dashboard", "--interface", "virtual", "--duration", "0.1"])
        == 0
    )
    out = capsys.readouterr().out
    assert "stop phase" not in out and "true tracking error, running" in " ".join(out.split())
