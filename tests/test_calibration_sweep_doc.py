"""docs/CALIBRATION.md's sweep over 100 robots with encoder zero offsets (issue 23) is what
`redpar-hil calibrate --sweep-rows` reports from the committed rows, and those rows are runs of this
code: each robot calibrated by its own calibration run, then the GPC on its calibrated model.

The sweep (100 × a calibration run and a GPC run) is far too long for the suite, so its rows are kept
in docs/data/calibration_runs.parquet (`redpar-hil sweep docs/data/calibration_sweep.toml`): the
page's table must be exactly what the report computes from them, and one row, run again here, must
give the stored figures to the digit the page prints (as tests/test_tolerance_doc.py does)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pq = pytest.importorskip("pyarrow.parquet")

from redpar_hil.reports.calibrate import SWEEP_HEADERS, sweep_rows  # noqa: E402
from redpar_hil.reports.compare import _markdown  # noqa: E402
from redpar_hil.reports.sweep import expand, load_definition, run_one  # noqa: E402

DOCS = Path(__file__).resolve().parents[1] / "docs"
SWEEP = DOCS / "data" / "calibration_sweep.toml"
RESULTS = DOCS / "data" / "calibration_runs.parquet"
PAGE = DOCS / "CALIBRATION.md"
TARGET = 5e-6  # m
PRINTED_DIGIT = 0.01e-6  # m: the page prints the quantiles in µm with two decimals


@pytest.fixture(scope="module")
def rows() -> list[dict]:
    return pq.read_table(RESULTS).to_pylist()


def test_the_sweep_is_100_calibrated_robots_with_encoder_offsets(rows) -> None:
    assert sorted(r["seed"] for r in rows) == list(range(100))
    assert all(r["law"] == "gpc" and r["tolerance"] == 0.0005 for r in rows)
    assert all(r["ended_by"] == "completed" for r in rows)
    spec = json.loads(expand(load_definition(SWEEP))[0].calibration)
    assert (spec["grid"], spec["external"], spec["law"]) == (11, 121, "decentralized")
    assert all(r["cal_offset_error"] < 0.2e-3 for r in rows)  # rad: the ±2 mrad offsets identified
    assert max(r["cal_model_error"] for r in rows) < 10e-6  # m (the nominal model: ≈ 0.7 mm)


def test_the_page_is_what_the_report_computes_from_the_rows(rows) -> None:
    text = PAGE.read_text()
    assert _markdown(SWEEP_HEADERS, sweep_rows(rows, TARGET, 0.95)) in text
    assert "(figures/calibration_sweep.png)" in text and (DOCS / "figures" / "calibration_sweep.png").exists()


@pytest.mark.slow
def test_a_stored_row_is_a_run_of_this_code(rows) -> None:
    """One robot again: its calibration run, identification and GPC run (about a minute)."""
    specs = {s.run_id: s for s in expand(load_definition(SWEEP))}
    old = next(r for r in rows if r["seed"] == 7)
    new = run_one(specs[old["run_id"]])  # the row's key is the run
    assert new["ended_by"] == old["ended_by"] and new["periods"] == old["periods"]
    for key in ("max_error", "cal_model_error"):
        assert abs(new[key] - old[key]) <= PRINTED_DIGIT, (key, old[key], new[key])
