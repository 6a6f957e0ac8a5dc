"""The examples run as shipped: every run file under examples/ through the command line, lockstep."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from redpar_hil.runners.recorder import load_recording, running_rows
from redpar_hil.runners.session import build_trajectory
from redpar_hil.settings import load_run_config

ROOT = Path(__file__).resolve().parents[1]
RUN_FILES = sorted((ROOT / "examples").glob("*.toml"))
PATHS = {"figure_eight.toml"}  # path files, not run files: run through large_robot.toml


def test_the_examples_are_there() -> None:
    names = {p.name for p in RUN_FILES}
    assert {"large_robot.toml", "figure_eight.toml", "pd_feedforward.toml"} <= names


@pytest.mark.parametrize("run_file", [p for p in RUN_FILES if p.name not in PATHS], ids=lambda p: p.name)
def test_an_example_runs_as_shipped(tmp_path: Path, run_file: Path) -> None:
    rec = tmp_path / "run.npz"
    proc = subprocess.run(
        [
            *(sys.executable, str(ROOT / "tools" / "hil_sim.py"), "--config", str(run_file)),
            *("--mode", "lockstep", "--no-dashboard", "--duration", "1.0", "--record", str(rec)),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "completed" in proc.stdout
    arrays, meta = load_recording(rec)
    assert meta["config_source"] == str(run_file)
    rows = running_rows(arrays)
    assert rows.sum() > 400
    err = np.hypot(*(arrays["x_true"][rows] - arrays["x_des"][rows]).T)
    assert err.max() < 2e-3  # m: tracking, not drifting off (the reference robot is below 1 mm)


def test_the_large_robot_is_what_its_file_says() -> None:
    """Its own geometry, branch and path reach the plant: not the reference robot's."""
    cfg = load_run_config(ROOT / "examples" / "large_robot.toml")
    ref = load_run_config()
    g = cfg.robot.nominal
    assert g.elbow == -1 and g.proximal_lengths == (0.4,) * 4 and cfg.robot.workspace_half_width == 0.1
    q = cfg.robot.nominal_mechanism().inverse(0.0, 0.0).q1
    q_ref = ref.robot.nominal_mechanism().inverse(0.0, 0.0).q1
    assert not np.allclose(np.cos(q), np.cos(q_ref), atol=1e-6)
    traj = build_trajectory(cfg)
    # two circles of radius 0.045 m through the origin: |y| peaks at 0.09 m, |x| at 0.045 m
    assert np.abs(traj.position[:, 1]).max() == pytest.approx(0.09, abs=1e-6)
    assert np.abs(traj.position[:, 0]).max() == pytest.approx(0.045, abs=1e-6)
    assert np.allclose(traj.position[0], 0.0) and np.allclose(traj.position[-1], 0.0, atol=1e-12)
