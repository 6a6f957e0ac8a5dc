"""Following-error supervision (issue 12.12, CiA 402 0x6065/0x6066 style): a law that does not track
is stopped with its own reason; the shipped runs are not."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from firmware_model.cycle import FirmwareSettings, Mode
from firmware_model.supervision import FOLLOWING_ERROR, FollowingErrorMonitor
from redpar_hil.config import ConfigError
from redpar_hil.runners.recorder import load_recording, running_rows
from redpar_hil.runners.run import RunOptions, run
from redpar_hil.settings import load_run_config
from redpar_hil.wire.bus import BusSettings

_channel = itertools.count()


def test_the_monitor_trips_only_after_the_time_out_beyond_the_window() -> None:
    mon = FollowingErrorMonitor(window=0.005, periods=3, period=0.002)
    far, near = (0.006, 0.0), (0.0049, 0.0)
    assert [mon.check((0.0, 0.0), far) for _ in range(3)] == [None] * 3  # 3 periods: tolerated
    assert mon.check((0.0, 0.0), near) is None and mon.over == 0  # back inside: the time restarts
    for _ in range(3):
        assert mon.check((0.0, 0.0), far) is None
    stop = mon.check((0.0, 0.0), far)  # the 4th consecutive period beyond the window
    assert stop is not None and not stop.code.fault  # the controller's own stop: QUICK_STOP
    reason = stop.reason
    assert reason.startswith(FOLLOWING_ERROR)
    assert "6.00 mm" in reason and "5.00 mm window" in reason and "4 periods" in reason
    assert mon.peak == pytest.approx(0.006, rel=1e-12)
    off = FollowingErrorMonitor(window=0.0, periods=0, period=0.002)
    assert all(off.check((0.0, 0.0), (0.05, 0.0)) is None for _ in range(100))


def test_supervision_is_on_by_default_and_configurable(tmp_path: Path) -> None:
    cfg = load_run_config()
    assert cfg.firmware.following_error_window == 0.005 == FirmwareSettings().following_error_window
    assert cfg.firmware.following_error_periods == 10  # 20 ms at Ts = 2 ms
    path = tmp_path / "fe.toml"
    path.write_text("[firmware]\nfollowing_error_window = 0.002\nfollowing_error_time = 0.1\n")
    fw = load_run_config(path).firmware
    assert (fw.following_error_window, fw.following_error_periods) == (0.002, 50)
    path.write_text("[firmware]\nfollowing_error_window = -1.0\n")
    with pytest.raises(ConfigError, match=r"firmware\.following_error_window"):
        load_run_config(path)


def _gpc_run(tmp_path: Path, extra: str, periods: int):
    path = tmp_path / "gpc.toml"
    path.write_text(f'[controller]\nlaw = "gpc"\n[controller.gpc]\npenalization = 1e3\n{extra}')
    opts = RunOptions(
        mode="lockstep",
        periods=periods,
        record=tmp_path / "gpc.npz",
        bus=BusSettings("virtual", f"following-{next(_channel)}"),
    )
    result = run(load_run_config(path), opts)
    rec, _ = load_recording(result.record)
    rows = running_rows(rec)
    return result, rec, np.hypot(*(rec["x_des"][rows] - rec["x_true"][rows]).T)


def test_a_law_that_does_not_track_is_quick_stopped_with_its_own_reason(tmp_path: Path) -> None:
    """GPC with λ = 1e3 barely acts: without supervision the tool falls 70 mm behind and the run
    'completes'; with the default window (5 mm, 20 ms) the firmware stops it early, with the
    following-error reason, and the drives end at zero torque."""
    result, rec, err = _gpc_run(tmp_path, "[firmware]\nfollowing_error_window = 0.0\n", 1900)
    assert result.ended_by == "completed" and err.max() > 0.05
    result, rec, err = _gpc_run(tmp_path, "", 1900)
    assert result.ended_by.startswith(f"firmware stop: {FOLLOWING_ERROR}"), result.ended_by
    assert result.stop_reason.startswith(FOLLOWING_ERROR) and "5.00 mm window" in result.stop_reason
    assert rec["mode"][-1] == int(Mode.QUICK_STOP)  # the controller's own supervision
    assert np.all(rec["torque_cmd"][-1] == 0)
    # stopped within the time out of leaving the window: the true error was still near 5 mm
    # (measured and true points differ by the ±0.5 mm robot's ≤ 0.71 mm start offset)
    assert 0.004 < err.max() < 0.012
