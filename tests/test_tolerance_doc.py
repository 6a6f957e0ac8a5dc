"""docs/TOLERANCE.md is what `redpar-hil sweep` answers from its committed results, and those results
are runs of this code (issue 16).

The Monte Carlo behind the page (1203 full runs) is far too long for the suite, so its rows are kept in
docs/data/tolerance_runs.parquet: the page's tables must be exactly what the answers compute from them
(pure arithmetic on stored numbers), and a few of the rows, run again here, must give the stored figures
to the digit the page prints (0.1 µm): another CPU or numpy build rounds the float paths differently in
the last bits, as in tests/test_paper_results.py, so they are not compared bit for bit."""

from __future__ import annotations

from pathlib import Path

import pytest

pq = pytest.importorskip("pyarrow.parquet")

from redpar_hil.engine import Engine, map_ordered  # noqa: E402
from redpar_hil.reports.compare import _markdown  # noqa: E402
from redpar_hil.reports.sweep import RunSpec, SweepDefinition, run_one  # noqa: E402
from redpar_hil.reports.sweep_answers import distribution_table, needed_table  # noqa: E402

DOCS = Path(__file__).resolve().parents[1] / "docs"
RESULTS = DOCS / "data" / "tolerance_runs.parquet"
PAGE = DOCS / "TOLERANCE.md"
PRINTED_DIGIT = 0.1e-6  # m: the page prints errors in µm with one decimal


@pytest.fixture(scope="module")
def rows() -> list[dict]:
    return pq.read_table(RESULTS).to_pylist()


def _definition(rows: list[dict]) -> SweepDefinition:
    laws = tuple(dict.fromkeys(r["law"] for r in rows))
    tolerances = tuple(sorted({r["tolerance"] for r in rows}))
    return SweepDefinition(laws=laws, tolerances=tolerances)


def test_the_monte_carlo_has_at_least_100_seeds_per_law_and_tolerance(rows) -> None:
    counts: dict[tuple[str, float], int] = {}
    for r in rows:
        counts[r["law"], r["tolerance"]] = counts.get((r["law"], r["tolerance"]), 0) + 1
    assert {law for law, _ in counts} == {"decentralized", "centralized", "gpc"}
    assert len({tol for _, tol in counts}) >= 4
    for (law, tol), n in counts.items():
        assert n == 1 if tol == 0 else n >= 100, (law, tol, n)
    assert all(r["ended_by"] == "completed" and r["requested_periods"] is None for r in rows)


def test_the_page_is_what_the_answers_compute_from_the_results(rows) -> None:
    defn = _definition(rows)
    text = PAGE.read_text()
    for table in (distribution_table(rows, defn), needed_table(rows, defn)):
        assert _markdown(*table) in text
    assert "100 µm at 95 %" in text and "500 µm at 95 %" in text
    assert "(figures/tolerance_mc.png)" in text and (DOCS / "figures" / "tolerance_mc.png").exists()


@pytest.mark.slow
def test_stored_rows_are_runs_of_this_code(rows) -> None:
    """Two stored runs again (one row of GPC, one of decentralized, at ±0.5 and ±2 mm)."""
    picks = [
        next(r for r in rows if r["law"] == "gpc" and r["tolerance"] == 0.0005 and r["seed"] == 7),
        next(r for r in rows if r["law"] == "decentralized" and r["tolerance"] == 0.002 and r["seed"] == 42),
    ]
    specs = [
        RunSpec(r["law"], r["tolerance"], r["seed"], r["arithmetic"], r["requested_periods"]) for r in picks
    ]
    assert [s.run_id for s in specs] == [r["run_id"] for r in picks]  # the row's key is the run
    fresh = map_ordered(run_one, [(s,) for s in specs], Engine(workers=2))
    for old, new in zip(picks, fresh, strict=True):
        assert new["ended_by"] == old["ended_by"] and new["periods"] == old["periods"]
        for key in ("max_error", "rms_error"):
            assert abs(new[key] - old[key]) <= PRINTED_DIGIT, (key, old[key], new[key])
        assert abs(new["peak_internal"] - old["peak_internal"]) <= 0.01  # N·m, printed with 2 decimals
