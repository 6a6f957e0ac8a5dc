"""The dashboard's true tracking error is the recording's (issue 12.3): a lockstep run's CAN log, fed
frame by frame into the monitor model, gives at every telemetry period the error the recording has
in that period's row, |x_des(t_k) - x_true(t_k)|, within the wire quantisation; after an EMCY stop
no stale pair is formed."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import can
import numpy as np

from firmware_model.codec import MessageSet
from redpar_hil.faults import parse_fault
from redpar_hil.runners.recorder import load_recording, running_rows
from redpar_hil.runners.run import RunOptions, run
from redpar_hil.settings import load_run_config
from redpar_hil.ui.monitor import MonitorModel
from redpar_hil.wire.bus import BusSettings

_channel = itertools.count()
CFG = load_run_config()
TS = CFG.robot.period
DIVIDER = CFG.firmware.telemetry_divider
# Wire quantisation of one sample: x_des and y_des travel with a 10 µm LSB (round to nearest: at
# most 5 µm off per axis), x_true and y_true with 10 nm (5 nm); the norm of the difference of two
# error vectors that differ by at most that much per axis is at most hypot(5.005, 5.005) µm.
QUANT_UM = math.hypot(5.0 + 0.005, 5.0 + 0.005) + 1e-6


def _replay(tmp_path: Path, name: str, periods: int | None, faults: tuple = ()):
    log, rec = tmp_path / f"{name}.log", tmp_path / f"{name}.npz"
    result = run(
        CFG,
        RunOptions(
            mode="lockstep",
            periods=periods,
            record=rec,
            can_log=log,
            bus=BusSettings("virtual", f"dash-track-{next(_channel)}"),
            faults=faults,
        ),
    )
    model = MonitorModel(
        MessageSet.load(),
        TS,
        trend_seconds=3600.0,  # keep every sample of the run
        scaling=CFG.robot.drive,
        mechanism=CFG.robot.nominal_mechanism(),
        telemetry_divider=DIVIDER,
    )
    for msg in can.LogReader(str(log)):
        model.feed(msg.timestamp, msg.arbitration_id, bytes(msg.data))
    arrays, _ = load_recording(rec)
    return result, model, arrays


def _recorded_error_um(arrays: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(per-row true error in µm, mask of the running rows the telemetry reports)."""
    err = np.linalg.norm(arrays["x_des"] - arrays["x_true"], axis=1) * 1e6
    rows = np.arange(len(err))
    return err, running_rows(arrays) & (rows % DIVIDER == 0)


def test_dashboard_true_error_is_the_recordings_at_every_telemetry_period(tmp_path: Path) -> None:
    result, model, arrays = _replay(tmp_path, "full", None)  # the reference trajectory, as `make run`
    assert result.ended_by == "completed"
    err, sampled = _recorded_error_um(arrays)
    shown = np.array(model.trends()["err_true_um"])
    assert len(shown) == sampled.sum() > 50
    assert np.max(np.abs(shown - err[sampled])) <= QUANT_UM
    snap = model.snapshot()
    assert snap.err_true_samples == sampled.sum()
    assert abs(snap.err_true_max_um - err[sampled].max()) <= QUANT_UM
    assert abs(snap.err_true_rms_um - math.sqrt(np.mean(err[sampled] ** 2))) <= QUANT_UM
    # the summary's figures are over every running period; the telemetry samples one in DIVIDER
    assert snap.err_true_max_um <= result.stats.max_error * 1e6 + QUANT_UM
    assert abs(snap.err_true_rms_um - result.stats.rms_error * 1e6) <= 0.05 * result.stats.rms_error * 1e6


def test_after_an_emcy_stop_the_dashboard_keeps_the_running_phase_figures(tmp_path: Path) -> None:
    fault = parse_fault("emcy:drive3@1s,code=0x2310", TS)
    result, model, arrays = _replay(tmp_path, "emcy", 1000, (fault,))
    assert result.ended_by.startswith("firmware stop")
    err, sampled = _recorded_error_um(arrays)
    snap = model.snapshot()
    assert snap.controller_state == "fault"
    assert snap.err_true_samples == sampled.sum() > 10
    assert abs(snap.err_true_max_um - err[sampled].max()) <= QUANT_UM
    # no desired point while the controller does not run: no "now" pairing it with the drifting truth
    assert snap.err_true_um is None and snap.err_ctrl_um is None
    assert snap.x_true is not None
