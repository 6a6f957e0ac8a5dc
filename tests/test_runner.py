"""The lockstep runner end to end: reproducibility, the recording, the CAN log."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import can
import numpy as np
import pytest

from firmware_model.codec import MessageSet
from redpar_hil.runners.recorder import COLUMNS, load_recording
from redpar_hil.runners.run import RunOptions, run
from redpar_hil.settings import load_run_config
from redpar_hil.wire.bus import BusSettings

_channel = itertools.count()
PERIODS = 150


def _run(tmp_path: Path, name: str, law: str = "decentralized", **kw):
    cfg = load_run_config().with_law(law)
    opts = RunOptions(
        mode="lockstep",
        periods=PERIODS,
        record=tmp_path / f"{name}.npz",
        bus=BusSettings("virtual", f"runner-{next(_channel)}"),
        **kw,
    )
    return run(cfg, opts)


@pytest.mark.parametrize("law", ["decentralized", "centralized"])
def test_lockstep_runs_are_bit_identical(tmp_path: Path, law: str) -> None:
    a = _run(tmp_path, "a", law)
    b = _run(tmp_path, "b", law)
    ra, ma = load_recording(a.record)
    rb, mb = load_recording(b.record)
    for name in COLUMNS:
        assert ra[name].tobytes() == rb[name].tobytes(), name
    ma.pop("bus"), mb.pop("bus")  # each run used its own virtual channel name
    assert ma == mb


@pytest.mark.parametrize("busy_wait", [None, 0.0003])
def test_realtime_runner_paces_every_period_by_the_wall_clock(busy_wait: float | None) -> None:
    """Spinning the whole period or sleeping to 0.3 ms before it: every period is started no earlier
    than its boundary and its lateness kept (nothing here depends on how fast the machine is)."""
    cfg = load_run_config()
    periods = 60
    opts = RunOptions(
        mode="realtime",
        periods=periods,
        bus=BusSettings("virtual", f"runner-{next(_channel)}"),
        busy_wait=busy_wait,
    )
    result = run(cfg, opts)
    assert result.ended_by == "completed" and result.stats.running_periods == periods
    n = result.stats.periods  # the cyclic periods and the few of the enable sequence before them
    assert len(result.lateness) == n and result.lateness.min >= 0.0
    assert result.late_periods == result.lateness.late <= n
    assert result.wall_time >= (n - 1) * cfg.robot.period


def test_recording_has_every_column_with_units_and_meta(tmp_path: Path) -> None:
    result = _run(tmp_path, "r")
    arrays, meta = load_recording(result.record)
    n = len(arrays["t"])
    assert n == result.stats.periods
    assert arrays["x_des"].shape == (n, 2) and arrays["q_enc"].shape == (n, 4)
    assert arrays["late"].dtype == np.bool_ and not arrays["late"].any()
    running = arrays["mode"] == 2
    assert running.sum() == PERIODS
    err = np.linalg.norm(arrays["x_true"][running] - arrays["x_des"][running], axis=1)
    assert err.max() == pytest.approx(result.stats.max_error, rel=1e-12)
    # the estimate is the controller's view: close to, but not equal to, the truth
    est_err = np.linalg.norm(arrays["x_est"][running] - arrays["x_true"][running], axis=1)
    assert 0 < est_err.max() < 2e-3
    assert meta["law"] == "decentralized" and meta["arithmetic"] == "fixed"
    assert meta["true_geometry"]["base_points"] != meta["robot"]["nominal"]["base_points"]
    assert json.dumps(meta)  # plain JSON


def test_can_log_reads_back_with_one_sync_four_tpdo1_four_rpdo1_per_period(tmp_path: Path) -> None:
    log = tmp_path / "run.log"
    result = _run(tmp_path, "c", can_log=log)
    ms = MessageSet.load()
    names = {f.frame_id: f.name for f in ms.frames}
    per_period: dict[float, Counter[str]] = {}
    for msg in can.LogReader(str(log)):
        sdo = 0x580 < msg.arbitration_id < 0x680  # the boot-up's SDO (not in the DBC: CiA 301 framing)
        kind = "SDO" if sdo else names[msg.arbitration_id].split("_DRIVE")[0]
        per_period.setdefault(round(msg.timestamp, 6), Counter())[kind] += 1
    assert len(per_period) == result.stats.periods
    assert all(c["SYNC"] == 1 for c in per_period.values())
    booting = [c for c in per_period.values() if c["SDO"]]
    assert len(booting) == result.boot_periods
    cyclic = [c for c in per_period.values() if c["RPDO1"] == 4]
    assert len(cyclic) == result.stats.periods - result.boot_periods
    assert all(c["TPDO1"] == 4 for c in cyclic)
    decoded = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", str(ms.path)],
        input=log.read_text(),
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert "RPDO1_DRIVE1(" in decoded and "target_torque:" in decoded and "N.m" in decoded


def test_unwritable_record_path_is_refused_before_running(tmp_path: Path) -> None:
    from redpar_hil.runners.recorder import RecorderError

    with pytest.raises(RecorderError, match="does not exist"):
        _run(tmp_path / "missing-dir", "x")
