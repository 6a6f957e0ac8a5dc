"""The dashboard driven by a recorded stream: a lockstep run's CAN log, replayed frame by frame into
the monitor model, renders the numbers of that run."""

from __future__ import annotations

from pathlib import Path

import can
import numpy as np
from rich.console import Console

from firmware_model.codec import MessageSet
from redpar_hil.runners.recorder import load_recording
from redpar_hil.runners.run import RunOptions, run
from redpar_hil.settings import load_run_config
from redpar_hil.ui.dashboard import render
from redpar_hil.ui.monitor import MonitorModel, MonitorSnapshot
from redpar_hil.wire.bus import BusSettings


def test_replayed_can_log_shows_the_runs_torques_s_channels_and_error(tmp_path: Path) -> None:
    cfg = load_run_config()
    log, rec = tmp_path / "run.log", tmp_path / "run.npz"
    run(
        cfg,
        RunOptions(
            mode="lockstep", periods=401, record=rec, can_log=log, bus=BusSettings("virtual", "replay")
        ),
    )
    ms = MessageSet.load()
    model = MonitorModel(
        ms, cfg.robot.period, scaling=cfg.robot.drive, mechanism=cfg.robot.nominal_mechanism()
    )
    for msg in can.LogReader(str(log)):
        model.feed(msg.timestamp, msg.arbitration_id, bytes(msg.data))
    snap = model.snapshot()
    arrays, _ = load_recording(rec)

    # the last command of the run (the recording's last row) is what the dashboard shows
    last_cmd = arrays["torque_cmd"][-1]
    assert [d.torque_nm for d in snap.drives] == [round(v / 0.02) * 0.02 for v in last_cmd]
    # S-channels: the last telemetry period (every 20th period, on the SYNC count, while running),
    # within the 2 mN·m wire LSB
    rows = np.flatnonzero((arrays["mode"] == 2) & (np.arange(len(arrays["mode"])) % 20 == 0))
    i_sent = arrays["s_channel"][rows[-1]]
    for d, v in zip(snap.drives, i_sent, strict=True):
        assert abs(d.s_channel - v) <= 0.001 + 1e-12
    text = _rendered(snap)
    for d in snap.drives:
        assert f"{d.torque_nm:+.2f}" in text
        assert f"{d.s_channel:+.3f}" in text
    assert snap.err_ctrl_um is not None and f"{snap.err_ctrl_um:.1f}" in text


def _rendered(snap: MonitorSnapshot) -> str:
    console = Console(record=True, width=110, color_system=None)
    console.print(render(snap))
    return console.export_text()
