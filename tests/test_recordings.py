"""The outputs of a real run as documented formats: the recording (docs/RECORDING.md), `plot` on it,
`replay` of its CAN log, the .asc header and directions, file permissions, .gitignore."""

from __future__ import annotations

import datetime as dt
import math
import os
import re
import shutil
import stat
import subprocess
from pathlib import Path

import can
import numpy as np
import pytest

from firmware_model.codec import MessageSet
from redpar_hil.cli import main
from redpar_hil.reports.recordings import replay_log
from redpar_hil.runners.recorder import COLUMNS, load_recording, running_rows
from redpar_hil.runners.run import RunOptions, run
from redpar_hil.settings import load_run_config
from redpar_hil.ui.monitor import MonitorModel
from redpar_hil.wire.bus import BusSettings

ROOT = Path(__file__).resolve().parents[1]
PERIODS = 300  # cyclic periods asked for; the recording also has the enabling periods before them


@pytest.fixture(scope="module")
def outputs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One lockstep run with a recording and two CAN logs (.asc and .log)."""
    out = tmp_path_factory.mktemp("run")
    files = {"npz": out / "run.npz", "asc": out / "run.asc", "log": out / "run.log"}
    cfg = load_run_config()
    before = dt.datetime.now()
    for kind in ("asc", "log"):
        run(
            cfg,
            RunOptions(
                mode="lockstep",
                periods=PERIODS,
                record=files["npz"],
                can_log=files[kind],
                bus=BusSettings("virtual", f"recordings-{kind}"),
            ),
        )
    files["started"] = before  # type: ignore[assignment]
    return files


def test_the_recording_gets_the_permissions_of_the_other_outputs(outputs: dict[str, Path]) -> None:
    mode = stat.S_IMODE(os.stat(outputs["npz"]).st_mode)
    assert mode == stat.S_IMODE(os.stat(outputs["asc"]).st_mode)
    umask = os.umask(0)
    os.umask(umask)
    assert mode == 0o666 & ~umask


def test_recording_md_documents_every_column_and_meta_key(outputs: dict[str, Path]) -> None:
    text = (ROOT / "docs" / "RECORDING.md").read_text()
    arrays, meta = load_recording(outputs["npz"])
    assert set(arrays) == set(COLUMNS)
    documented = set(re.findall(r"`([a-z_]+)`", text))
    assert set(COLUMNS) <= documented, set(COLUMNS) - documented
    assert set(meta) <= documented, set(meta) - documented


def test_rows_before_the_law_runs_are_nan_and_the_mode_says_so(outputs: dict[str, Path]) -> None:
    arrays, _ = load_recording(outputs["npz"])
    rows = running_rows(arrays)
    first = int(np.flatnonzero(rows)[0])
    assert first > 0 and len(arrays["t"]) == first + PERIODS
    # INIT (0) while the drives are booted and configured over SDO, then ENABLING (1)
    assert np.all(np.isnan(arrays["x_des"][:first])) and np.all(np.isin(arrays["mode"][:first], (0, 1)))
    assert np.all(arrays["torque_cmd"][:first] == 0)
    assert np.all(np.isfinite(arrays["x_des"][rows]))
    assert np.allclose(np.diff(arrays["t"]), 0.002)


def test_plot_draws_the_figures_of_a_recording(outputs: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "figs"
    assert main(["plot", str(outputs["npz"]), "--out", str(out)]) == 0
    pngs = sorted(out.glob("*.png"))
    assert [p.name for p in pngs] == ["path.png", "s_channels.png", "torques.png", "tracking_error.png"]
    for p in pngs:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000


@pytest.mark.parametrize("bad", ["missing.npz", "text.npz"])
def test_plot_refuses_what_is_not_a_recording(tmp_path: Path, capsys, bad: str) -> None:
    (tmp_path / "text.npz").write_text("not a recording")
    assert main(["plot", str(tmp_path / bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "recording" in err and "Traceback" not in err


def test_replay_feeds_every_frame_and_shows_the_runs_last_command(
    outputs: dict[str, Path], message_set: MessageSet
) -> None:
    cfg = load_run_config()
    arrays, _ = load_recording(outputs["npz"])
    with can.LogReader(str(outputs["log"])) as reader:
        n_frames = sum(1 for _ in reader)
    model = MonitorModel(message_set, cfg.robot.period, scaling=cfg.robot.drive)
    snap, frames = replay_log(outputs["log"], model, speed=math.inf)
    assert frames == n_frames
    assert [d.torque_nm for d in snap.drives] == pytest.approx(list(arrays["torque_cmd"][-1]), abs=1e-9)
    assert snap.syncs == len(arrays["t"])  # one SYNC per recorded period


def test_replay_paces_by_the_logs_timestamps(outputs: dict[str, Path], message_set: MessageSet) -> None:
    """At speed 10 the replay takes a tenth of the log's span (a simulated clock: no wall time)."""
    now = [100.0]
    draws: list[float] = []

    def sleep(s: float) -> None:
        now[0] += s

    model = MonitorModel(message_set, 0.002)
    replay_log(
        outputs["asc"],
        model,
        speed=10.0,
        clock=lambda: now[0],
        sleep=sleep,
        draw=lambda s: draws.append(now[0]),
    )
    span = (len(load_recording(outputs["npz"])[0]["t"]) - 1) * 0.002
    assert now[0] - 100.0 == pytest.approx(span / 10.0, rel=1e-9)
    assert len(draws) >= 2  # drawn while pacing (8 per second of wall time) and at the end


def test_replay_command_reads_any_format(outputs: dict[str, Path], capsys) -> None:
    for kind in ("asc", "log"):
        assert main(["replay", str(outputs[kind]), "--speed", "0", "--no-dashboard"]) == 0
        out = capsys.readouterr().out
        assert re.search(r"replayed \d+ frames", out) and "τ cmd" in out
    assert main(["replay", "nope.log", "--speed", "0"]) == 2
    assert main(["replay", str(outputs["log"]), "--speed", "-1"]) == 2


def test_asc_header_is_dated_and_directions_say_who_sent(outputs: dict[str, Path]) -> None:
    text = outputs["asc"].read_text()
    m = re.search(r"^Begin Triggerblock (.+)$", text, flags=re.M)
    assert m
    date = dt.datetime.strptime(m.group(1).strip(), "%a %b %d %H:%M:%S.%f %Y")
    started: dt.datetime = outputs["started"]  # type: ignore[assignment]
    assert abs((date - started).total_seconds()) < 600
    controller_ids = {0x000, 0x080, 0x201, 0x202, 0x203, 0x204, 0x710, 0x190, 0x290, 0x390}
    controller_ids |= {0x601, 0x602, 0x603, 0x604}  # the boot-up's SDO requests
    with can.LogReader(str(outputs["asc"])) as reader:
        msgs = list(reader)
    n_rows = len(load_recording(outputs["npz"])[0]["t"])
    assert msgs[0].timestamp == 0.0 and msgs[-1].timestamp == pytest.approx((n_rows - 1) * 0.002, abs=1e-6)
    for msg in msgs:
        assert msg.is_rx == (msg.arbitration_id not in controller_ids), hex(msg.arbitration_id)
    assert {m.is_rx for m in msgs} == {True, False}


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_gitignore_covers_what_the_readme_examples_write() -> None:
    readme = (ROOT / "README.md").read_text()
    written = set(re.findall(r"--(?:record|can-log|plot|out) ([^\s`]+)", readme))
    assert {"run.npz", "run.log", "figs/"} <= written
    proc = subprocess.run(
        ["git", "check-ignore", "--no-index", *sorted(written)], cwd=ROOT, capture_output=True, text=True
    )
    ignored = {line.strip() for line in proc.stdout.splitlines()}
    assert ignored == written


def test_a_recording_from_before_the_s_channel_rename_loads_under_todays_names(tmp_path: Path) -> None:
    path = tmp_path / "old.npz"
    np.savez(
        path, meta=np.array("{}"), i_channel=np.ones((3, 4)), i_unproductive=np.zeros(3), t=np.arange(3.0)
    )
    arrays, _ = load_recording(path)
    assert sorted(arrays) == ["s_channel", "s_unproductive", "t"]
    assert np.array_equal(arrays["s_channel"], np.ones((3, 4)))
