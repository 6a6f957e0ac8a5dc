"""Tables and messages that read well: compare/tolerance at 100 columns, tune's shipped row, the
"did you mean" of a misspelled option or key, every busload option documented, figure labels."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from rich.console import Console

from redpar_hil.cli import build_parser, main
from redpar_hil.reports.compare import (
    CONTROLLERS,
    TERMINAL_TOLERANCE_HEADERS,
    Case,
    CaseResult,
    _rich,
    rich_table,
    terminal_name,
    tolerance_rows,
    write_figures,
)
from redpar_hil.reports.plots import _geometry, _torque_limit
from redpar_hil.reports.tune import GRIDS, shipped_gains, tune_table
from redpar_hil.runners.run import RunOptions, run
from redpar_hil.settings import load_run_config
from redpar_hil.wire.bus import BusSettings


def _results(with_series: bool = False) -> list[CaseResult]:
    out = []
    series = {}
    if with_series:
        t = tuple(i * 0.002 for i in range(50))
        series = {"t": t, "torque": tuple((1.0, -2.0, 3.0, -4.0) for _ in t)}
        series |= {"s_channel_1": tuple(0.1 for _ in t), "s_unproductive": tuple(0.01 for _ in t)}
    for c in (*CONTROLLERS, "my_own_longer_law_name"):
        for tol in (0.0, 0.0005):
            for a in ("fixed", "float"):
                out.append(
                    CaseResult(
                        Case(c, tol, a), 1234.5e-6, 567.8e-6, (16.2, 14.5, 18.5, 36.6), (4.2, 4.3, 4.0, 14.1),
                        38.9, 10.0, 39.0, 12.34, 11.2, "completed", 2000, 0.002, tuning_parameters=12,
                        **series,
                    )
                )  # fmt: skip
    return out


def _render(renderable, width: int = 100) -> str:
    console = Console(width=width, record=True, color_system=None)
    console.print(renderable)
    return console.export_text()


def test_the_comparison_reads_at_100_columns() -> None:
    text = _render(rich_table(_results(), "controller comparison"))
    assert "…" not in text
    assert max(len(line) for line in text.splitlines()) <= 100
    for name in ("decentralized", "no projection", "centralized", "gpc", "my_own_longer_la"):
        assert name in text  # a name longer than the column folds onto the next line, whole
    assert "w_name" in text
    assert "16.2/14.5" in text and "18.5/36.6" in text  # drives 1/2 on one line, 3/4 on the next
    header = text.split("─")[0]
    for unit in ("[µm]", "[N·m]", "[count]"):
        assert unit in header
    assert "params: how many tuning parameters" in text


def test_the_tolerance_table_reads_at_100_columns() -> None:
    rows = [(terminal_name(r[0]), *r[1:]) for r in tolerance_rows(_results())]
    text = _render(_rich("tolerance", TERMINAL_TOLERANCE_HEADERS, rows, left=("controller",)))
    assert "…" not in text and "no projection" in text and "my_own_longer_la" in text and "w_name" in text
    assert max(len(line) for line in text.splitlines()) <= 100
    assert text.split("─")[0].count("[") == len(TERMINAL_TOLERANCE_HEADERS) - 1  # a unit for each number


@pytest.mark.parametrize("law", list(GRIDS))
def test_tune_marks_the_shipped_row_even_below_the_top(law: str) -> None:
    shipped = shipped_gains(law)
    grid = GRIDS[law]
    assert shipped[0] in grid["kp"] and shipped[1] in grid["ki"] and shipped[2] in grid["kd"]
    rows = [(kp, 1.0, 1.0, 1e-4 * i, "completed") for i, kp in enumerate((1.0, 2.0, 3.0))]
    rows.append((*shipped, 9e-4, "completed"))
    text = _render(tune_table(law, rows, top=2))
    marked = [line for line in text.splitlines() if "◀ shipped" in line and "◀ shipped:" not in line]
    assert len(marked) == 1 and f"{shipped[0]:g}" in marked[0] and "900.0" in marked[0]
    assert "3 " not in text.split("─")[-1].split("◀")[0]  # row 3 of 4 is not in a top-2 table


def test_tune_help_says_what_the_shipped_row_is(capsys) -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["tune", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "reproduces the shipped defaults" not in out and "shipped row is shown" in out


def test_every_busload_option_is_documented() -> None:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    busload = sub.choices["busload"]
    options = [a for a in busload._actions if a.option_strings and a.dest != "help"]
    assert {a.dest for a in options} == {"config", "bitrate"}
    assert all(a.help for a in options)


@pytest.mark.parametrize(
    ("argv", "hint"),
    [
        (["run", "--duraton", "3"], "did you mean --duration?"),
        (["run", "--controller", "gpcc"], "did you mean 'gpc'?"),
        (["compare", "--tolerence", "0.001"], "did you mean --tolerance?"),
    ],
)
def test_a_misspelled_option_gets_a_did_you_mean(capsys, argv: list[str], hint: str) -> None:
    assert main(argv) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert hint in err


def test_a_misspelled_config_key_gets_a_did_you_mean(tmp_path: Path, capsys) -> None:
    f = tmp_path / "run.toml"
    f.write_text("[controller.gpc]\nhorizn = 3\n")
    assert main(["run", "--config", str(f), "--no-dashboard"]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "did you mean 'horizon'?" in err and "valid keys:" in err


def test_the_figures_name_their_geometry_and_limits(tmp_path: Path) -> None:
    cfg = load_run_config()
    result = run(
        cfg,
        RunOptions(mode="lockstep", periods=20, record=tmp_path / "r.npz", bus=BusSettings("virtual", "fmt")),
    )
    from redpar_hil.runners.recorder import load_recording

    _, meta = load_recording(result.record)
    assert _geometry(meta) == "±0.5 mm inaccurate geometry (seed 2002)"
    assert _torque_limit(meta) == pytest.approx(cfg.robot.drive.arm_torque_limit)
    ideal = {**meta, "robot": {**meta["robot"], "inaccuracy": {"mode": "ideal"}}}
    assert _geometry(ideal) == "ideal geometry"
    files = write_figures(_results(with_series=True), tmp_path / "figs")
    assert {f.name for f in files} >= {"fig6_trajectory.png", "fig8_torques.png"}
    assert all(re.fullmatch(r"fig\d_\w+\.png", f.name) for f in files)
