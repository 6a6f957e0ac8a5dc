"""A direct-drive robot ([robot.drive] gear_ratio = 1) with the shipped gains runs every law (issue 12.4).

Without the gear one encoder increment is 40× coarser and one ‰ of rated torque 40× smaller at the
arm, so the decentralized PSD's coefficients (kp 2301 ‰/inc, b 10 228 ‰/inc, Ki·Ts 12.3 ‰/inc per
period) do not fit their default Q formats: they are held with fewer fraction bits (psd.py). Before
that, building the law raised ValueError (a traceback, exit 1).
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from redpar_hil.runners.recorder import load_recording, running_rows
from redpar_hil.runners.run import RunOptions, run
from redpar_hil.settings import load_run_config
from redpar_hil.wire.bus import BusSettings

_channel = itertools.count()
LAWS = ("decentralized", "centralized", "gpc")


def _direct_drive_run(tmp_path: Path, law: str, extra: str = "", periods: int | None = None):
    path = tmp_path / f"dd-{law}.toml"
    path.write_text(f'[robot.drive]\ngear_ratio = 1.0\n[controller]\nlaw = "{law}"\n{extra}')
    cfg = load_run_config(path)
    assert cfg.robot.drive.gear_ratio == 1.0
    opts = RunOptions(
        mode="lockstep",
        periods=periods,
        record=tmp_path / f"dd-{law}.npz",
        bus=BusSettings("virtual", f"direct-drive-{next(_channel)}"),
    )
    result = run(cfg, opts)
    rec, _ = load_recording(result.record)
    rows = running_rows(rec)
    err = np.hypot(*(rec["x_des"][rows] - rec["x_true"][rows]).T)
    return result, err


@pytest.mark.slow
@pytest.mark.parametrize("law", LAWS)
def test_a_direct_drive_follows_a_trajectory_within_its_torque(tmp_path: Path, law: str) -> None:
    """At 0.5 m/s² (a quarter of the reference acceleration) the 1 N·m drives carry the tool: the run
    completes and the tool stays within 2 mm of the reference (geared: 0.9 mm; one increment is
    now 0.38 mrad, 0.12 mm at the tool)."""
    result, err = _direct_drive_run(
        tmp_path, law, "[trajectory]\npeak_acceleration = 0.5\npeak_speed = 0.1\n"
    )
    assert result.ended_by == "completed", result.stop_reason
    assert err.size > 3000 and err.max() < 2e-3


@pytest.mark.parametrize("law", LAWS)
def test_a_direct_drive_on_the_reference_trajectory_runs_until_the_following_error_stops_it(
    tmp_path: Path, law: str
) -> None:
    """At the reference's 2 m/s² the 1 N·m drives saturate (the geared robot has 40 N·m at the arm)
    and the tool falls behind: the run goes through start-up and the cyclic phase with the law's
    wider coefficient formats, and the following-error supervision stops it (a drive engineer's
    expectation), not an exception. Without the supervision it runs to the end, 18-21 mm behind."""
    result, err = _direct_drive_run(tmp_path, law, periods=600)
    assert result.ended_by.startswith("firmware stop: following error"), result.ended_by
    assert err.size > 50 and err.max() > 0.004  # 0.1 s into the path: the tool lags from the start
    result, err = _direct_drive_run(tmp_path, law, "[firmware]\nfollowing_error_window = 0.0\n", 600)
    assert result.ended_by == "completed", result.stop_reason
    assert err.max() > 0.005
