"""Command-line options that change what a command runs: each is taken, reaches what it sets, and a
bad value is one line with exit code 2 (`run --force`; bench `--periods`, `--horizons`,
`--realtime-seconds`, `--long-seconds`; tolerance `--tolerances`; tune `--top`; calibrate
`--tracker-seed`)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from redpar_hil.cli import main
from redpar_hil.reports import compare, tune

RUN = ["run", "--mode", "lockstep", "--no-dashboard", "--duration", "0.1"]


def test_run_refuses_a_bus_load_above_100_percent_unless_forced(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*RUN, "--bitrate", "200000"]) == 2  # the default message set needs 240 % at 200 kbit/s
    err = capsys.readouterr().err
    assert "exceeds 100 %" in err and "--force" in err and len(err.strip().splitlines()) == 1
    assert main([*RUN, "--bitrate", "200000", "--force"]) == 0
    out = capsys.readouterr().out
    assert "completed" in out


@pytest.mark.slow
def test_bench_sizes_reach_the_runs(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    args = ["bench", "--quick", "--no-dashboard", "--only", "lockstep,gpc,realtime,memory"]
    args += ["--controllers", "decentralized", "--periods", "60", "--horizons", "5"]
    args += ["--realtime-seconds", "0.05", "--long-seconds", "0.3", "--json", str(out)]
    assert main(args) == 0
    r = json.loads(out.read_text())
    boot = 60  # the boot-up and the enable sequence come before the cyclic periods (~40)
    assert all(60 < x["periods"] <= 60 + boot for x in r["lockstep"])  # --quick alone runs 100
    assert {x["horizon"] for x in r["gpc"]["in_loop"]} == {5}
    alone = {x["period"]: x["periods"] for x in r["realtime"] if x["controller"] == "pacer alone"}
    assert alone == {0.002: 25, 0.001: 50}  # 0.05 s of periods
    assert 0.3 <= r["memory"]["sim_time"] <= 0.3 + boot * 0.002


@pytest.mark.parametrize(
    "args",
    [
        ["bench", "--periods", "0"],
        ["bench", "--horizons", "10,x"],
        ["bench", "--realtime-seconds", "-1"],
        ["bench", "--long-seconds", "nan"],
        ["tolerance", "--tolerances", "0", "11"],
        ["tune", "--top", "0"],
        ["calibrate", "--run-poses", "--tracker-seed", "-3"],
    ],
)
def test_bad_values_are_one_line_and_exit_2(args: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(args) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert args[-2] in err or args[-3] in err  # names the option


def test_tolerances_are_the_cases_run(monkeypatch: pytest.MonkeyPatch) -> None:
    """`tolerance --tolerances 0 0.25` runs every law at 0 and 0.25 mm (in m) and nothing else."""
    seen = []

    def fake_run_cases(cases, **kwargs):
        seen.extend(cases)
        raise SystemExit(0)  # stop before any run: the cases are what is checked

    monkeypatch.setattr(compare, "run_cases", fake_run_cases)
    with pytest.raises(SystemExit):
        main(["tolerance", "--tolerances", "0", "0.25", "--workers", "1"])
    assert {c.tolerance for c in seen} == {0.0, 0.00025}
    assert len(seen) == 2 * len(compare.CONTROLLERS)


def test_top_shows_that_many_rows_and_the_shipped_one() -> None:
    law = "decentralized"
    shipped = tune.shipped_gains(law)
    rows = [(float(i), 1.0, 1.0, i * 1e-6, "completed") for i in range(1, 9)]
    rows.append((*shipped, 1.0, "completed"))  # the worst: shown beyond the top rows
    table = tune.tune_table(law, rows, 3)
    kp = table.columns[0]._cells
    assert kp == ["1", "2", "3", f"{shipped[0]:g}"]


def test_tracker_seed_draws_the_tracker_noise(tmp_path: Path) -> None:
    """The same seed gives the same calibration, another seed other tracker points."""
    rec = tmp_path / "run.npz"
    assert main([*RUN[:-1], "1", "--record", str(rec)]) == 0
    texts = []
    for name, seed in (("a", "5"), ("b", "6"), ("c", "5")):
        out = tmp_path / f"{name}.toml"
        args = ["calibrate", str(rec), "--samples", "40", "--external", "3", "--tracker-seed", seed]
        assert main([*args, "--out", str(out)]) == 0
        texts.append(out.read_text())
    assert texts[0] == texts[2] and texts[0] != texts[1]
