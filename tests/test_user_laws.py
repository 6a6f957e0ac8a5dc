"""A control engineer's own law, without forking: named by file, module or entry point, built from
its own TOML table, validated, run through the full loop, recorded, on the wire and in `compare`."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from firmware_model.cycle import LAW_IDS, OTHER_LAW_ID
from redpar_hil.cli import main
from redpar_hil.reports.compare import Case, comparison_cases, configured_extra, run_case, table_rows
from redpar_hil.runners.recorder import load_recording, running_rows
from redpar_hil.runners.run import RunOptions, run
from redpar_hil.settings import load_run_config
from redpar_hil.ui.monitor import MonitorModel
from redpar_hil.wire.bus import BusSettings

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "pd_feedforward.toml"
DBC = ROOT / "dbc" / "redpar_hil.dbc"
_channel = itertools.count()


def _run(cfg, tmp_path: Path, periods: int, name: str = "run", **kw):
    opts = RunOptions(
        mode="lockstep",
        periods=periods,
        record=tmp_path / f"{name}.npz",
        bus=BusSettings("virtual", f"userlaw-{next(_channel)}"),
        **kw,
    )
    return run(cfg, opts)


def test_the_example_law_is_built_from_its_own_table() -> None:
    cfg = load_run_config(EXAMPLE)
    assert cfg.law == cfg.law_name == "pd_feedforward"
    assert cfg.custom_law is not None
    assert cfg.custom_law.settings.kp == 3000.0 and cfg.custom_law.n_tuning_parameters == 2


def test_the_example_runs_through_the_command_recorded_and_decodable(tmp_path: Path) -> None:
    rec, log = tmp_path / "run.npz", tmp_path / "run.asc"
    proc = subprocess.run(
        [
            *(sys.executable, str(ROOT / "tools" / "hil_sim.py"), "--config", str(EXAMPLE)),
            *("--mode", "lockstep", "--no-dashboard", "--duration", "0.8"),
            *("--record", str(rec), "--can-log", str(log)),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "pd_feedforward" in proc.stdout
    arrays, meta = load_recording(rec)
    assert meta["law"] == "pd_feedforward"
    assert meta["law_spec"] == "laws/pd_feedforward.py:PDFeedforward"
    assert meta["law_settings"]["kd"] == 40.0
    rows = running_rows(arrays)
    assert rows.sum() > 300 and np.all(np.isfinite(arrays["torque_cmd"][rows]))
    # CTRL_STATUS carries the id the DBC names "other" (not a shipped law's), and decodes
    db = cantools.database.load_file(DBC)
    status = db.get_message_by_name("CTRL_STATUS")
    laws = set()
    with can.LogReader(log) as reader:
        for msg in reader:
            if msg.arbitration_id == status.frame_id:
                laws.add(str(status.decode(msg.data)["law"]))
    assert laws == {"other"}
    assert OTHER_LAW_ID not in LAW_IDS.values()


def test_feedforward_does_what_the_model_promises(tmp_path: Path) -> None:
    """On the ideal robot the computed torque carries the motion: the PD alone lags much further."""
    cfg = load_run_config(EXAMPLE)
    cfg = replace(cfg, robot=cfg.robot.ideal())
    with_ff = _run(cfg, tmp_path, 700, "ff")
    plain = replace(cfg.custom_law, settings=replace(cfg.custom_law.settings, feedforward=False))
    without = _run(replace(cfg, custom_law=plain), tmp_path, 700, "pd")
    assert with_ff.stats.max_error < 0.5 * without.stats.max_error


def test_the_dashboard_names_the_users_law(tmp_path: Path, message_set) -> None:
    cfg = load_run_config(EXAMPLE)
    log = tmp_path / "run.log"
    _run(cfg, tmp_path, 120, can_log=log)
    named = MonitorModel(message_set, cfg.robot.period, law_name="pd_feedforward")
    bare = MonitorModel(message_set, cfg.robot.period)
    with can.LogReader(log) as reader:
        for msg in reader:
            for m in (named, bare):
                m.feed(msg.timestamp, msg.arbitration_id, bytes(msg.data))
    assert named.snapshot().law == "pd_feedforward"
    assert bare.snapshot().law == "other"


def test_compare_takes_the_users_law(tmp_path: Path) -> None:
    extra = configured_extra(EXAMPLE)
    assert extra == ("pd_feedforward",)
    cases = comparison_cases(0.0005, ("fixed",), config=str(EXAMPLE), extra=extra)
    assert {c.controller for c in cases} >= {"gpc", "pd_feedforward"}
    result = run_case(Case("pd_feedforward", 0.0, "fixed", periods=200, config=str(EXAMPLE)))
    assert result.tuning_parameters == 2 and result.ended_by == "completed"
    (row,) = table_rows([result])
    assert row[0] == "pd_feedforward" and row[-1] == "2"


def _write_package(root: Path) -> Path:
    """An engineer's law in a package of its own, with an entry point, installed into a folder."""
    src = root / "src"
    (src / "acme_laws").mkdir(parents=True)
    (src / "acme_laws" / "__init__.py").write_text(
        textwrap.dedent(
            '''
            """Zero torque: the simplest law there is (the test only needs it to be found and run)."""
            from dataclasses import dataclass

            from firmware_model.laws.base import LawOutput


            @dataclass(frozen=True)
            class Settings:
                gain: float = 0.0  # N·m


            class Zero:
                name = "acme_zero"
                Settings = Settings
                n_tuning_parameters = 1
                uses_estimate = False

                def __init__(self, context, settings):
                    self.settings = settings

                def reset(self):
                    pass

                def step(self, inp, reference):
                    (xd, yd), _, _ = reference.sample(inp.k)
                    return LawOutput(torque=(self.settings.gain,) * 4, x_des=(xd, yd))
            '''
        )
    )
    (src / "pyproject.toml").write_text(
        textwrap.dedent(
            """
            [build-system]
            requires = ["setuptools>=68"]
            build-backend = "setuptools.build_meta"

            [project]
            name = "acme-laws"
            version = "0.1"

            [project.entry-points."redpar_hil.laws"]
            acme = "acme_laws:Zero"
            """
        )
    )
    target = root / "site"
    subprocess.run(
        [
            *(sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation"),
            *("--no-index", "--target", str(target), str(src)),
        ],
        check=True,
        timeout=180,
    )
    return target


@pytest.mark.slow
def test_a_law_in_a_separate_package_is_found_by_entry_point_and_by_module(tmp_path: Path) -> None:
    site = _write_package(tmp_path)
    env = {**os.environ, "PYTHONPATH": str(site)}
    for spec in ("acme", "acme_laws:Zero"):
        run_file = tmp_path / f"{spec.replace(':', '_')}.toml"
        # a constant torque does not track: the following-error supervision is switched off here
        run_file.write_text(
            f'[controller]\nlaw = "{spec}"\n[controller.acme_zero]\ngain = 0.5\n'
            "[firmware]\nfollowing_error_window = 0.0\n"
        )
        rec = tmp_path / f"{spec.replace(':', '_')}.npz"
        proc = subprocess.run(
            [
                *(sys.executable, "-m", "redpar_hil.cli", "run", "--config", str(run_file)),
                *("--mode", "lockstep", "--no-dashboard", "--duration", "0.6", "--record", str(rec)),
            ],
            capture_output=True,
            text=True,
            env=env,
            timeout=120,
        )
        assert proc.returncode == 0, proc.stderr
        arrays, meta = load_recording(rec)
        assert meta["law"] == "acme_zero" and meta["law_spec"] == spec
        cmd = arrays["torque_cmd"][running_rows(arrays)]
        assert np.allclose(cmd, 0.5, atol=0.02)  # 0.5 N·m, quantised to the wire's 0.02 N·m


@pytest.mark.parametrize(
    ("law", "table", "expected"),
    [
        ("decentralised", "", "did you mean 'decentralized'?"),
        ("laws/pd_feedforward.py:PDFeedforward", "kpp = 1.0", "unknown key(s) 'kpp'"),
        ("laws/pd_feedforward.py:PDFeedforward", 'kp = "high"', "kp: expected a number"),
        ("laws/pd_feedforward.py:PDFeedforward", "kp = -1.0", "kp must be > 0"),
        ("laws/pd_feedforward.py:Missing", "", "has no 'Missing'"),
        ("laws/nope.py:X", "", "no such file"),
        ("no_such_module_xyz:X", "", "cannot import module"),
        ("laws/pd_feedforward.py:PDFeedforwardSettings", "", "lacks name"),
    ],
)
def test_a_bad_law_is_one_line_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], law: str, table: str, expected: str
) -> None:
    (tmp_path / "laws").mkdir()
    example = (ROOT / "examples" / "laws" / "pd_feedforward.py").read_text()
    (tmp_path / "laws" / "pd_feedforward.py").write_text(example)
    run_file = tmp_path / "run.toml"
    run_file.write_text(f'[controller]\nlaw = "{law}"\n[controller.pd_feedforward]\n{table}\n')
    code = main(["run", "--config", str(run_file), "--mode", "lockstep", "--no-dashboard"])
    err = capsys.readouterr().err
    assert code == 2
    assert expected in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
