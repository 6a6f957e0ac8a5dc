"""`redpar-hil bench`: the command runs end to end at tiny sizes and writes its JSON; the timers'
bookkeeping; instrumentation does not change what a run computes.  No timing is asserted."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from redpar_hil.cli import main
from redpar_hil.reports import bench
from redpar_hil.reports.bench import PARTS, SECTIONS, PieceTimers


def test_bench_quick_writes_every_section(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    args = ["bench", "--quick", "--no-dashboard", "--controllers", "decentralized,gpc", "--json", str(out)]
    code = main(args)
    assert code == 0
    results = json.loads(out.read_text())
    assert set(SECTIONS) <= set(results)
    assert results["machine"]["nproc"] >= 1 and results["machine"]["python"]

    lock = results["lockstep"]
    assert {(r["controller"], r["arithmetic"]) for r in lock} == {
        (c, a) for c in ("decentralized", "gpc") for a in ("fixed", "float")
    }
    for r in lock:
        assert r["periods"] > 0 and r["speed_median"] > 0 and math.isfinite(r["period_us_median"])
        assert r["reference_ms_median"] > 0

    for b in results["breakdown"]:
        assert set(b["parts"]) == {key for key, _ in PARTS}
        assert b["parts"]["plant"]["calls_per_period"] == pytest.approx(1.0, abs=0.1)
        assert b["parts"]["law"]["calls_per_period"] > 0.5
        total = sum(p["us_per_period"] for p in b["parts"].values())
        assert total == pytest.approx(b["instrumented_us_per_period"], rel=1e-9)

    gpc = results["gpc"]["in_loop"]
    assert {(r["horizon"], r["constrained"]) for r in gpc} == {(10, False), (10, True)}

    rt = results["realtime"]
    assert [(r["period"], r["controller"], r["dashboard"], r["busy_wait"]) for r in rt] == [
        (ts, who, False, None) for ts in (0.002, 0.001) for who in ("pacer alone", "decentralized")
    ]
    for r in rt:
        assert r["periods"] > 0 and 0 <= r["late_periods"] <= r["periods"]
        assert set(r["lateness_us"]) == {"p50", "p99", "p99.9", "max"}

    mem = results["memory"]
    assert mem["ended_by"] == "completed" and len(mem["samples"]) >= 2
    assert mem["maxrss_end_kib"] >= mem["maxrss_start_kib"] > 0


def test_unknown_section_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "--only", "lockstep,nonsense"]) == 2
    assert "valid: lockstep" in capsys.readouterr().err


def test_busy_wait_list_is_parsed_and_checked(capsys: pytest.CaptureFixture[str]) -> None:
    assert bench._busy_waits("spin, 0.0003") == (None, 0.0003)
    assert main(["bench", "--only", "realtime", "--busy-wait", "spin,soon"]) == 2
    assert "expected spin or seconds, got 'soon'" in capsys.readouterr().err


def test_piece_timers_count_exclusive_time_of_nested_pieces(monkeypatch: pytest.MonkeyPatch) -> None:
    """With a fake clock: a parent's time excludes its timed children; the sums add up."""
    now = [0.0]
    monkeypatch.setattr(bench.time, "perf_counter", lambda: now[0])
    timers = PieceTimers()

    def child() -> None:
        now[0] += 2.0

    timed_child = timers.wrap("child", child)

    def parent() -> str:
        now[0] += 1.0
        timed_child()
        timed_child()
        now[0] += 3.0
        return "done"

    assert timers.wrap("parent", parent)() == "done"
    assert timers.seconds["child"] == 4.0 and timers.calls["child"] == 2
    assert timers.seconds["parent"] == 4.0 and timers.calls["parent"] == 1

    def boom() -> None:
        raise ValueError("kept")

    with pytest.raises(ValueError, match="kept"):
        timers.wrap("child", boom)()
    assert timers.calls["child"] == 3


def test_instrumented_run_computes_what_a_plain_run_computes() -> None:
    cfg = bench._cfg("decentralized", "fixed")
    plain = bench.lockstep_once("decentralized", "fixed", periods=40, cfg=cfg)
    timed = bench.breakdown_once(cfg, periods=40)
    assert (timed["max_error"], timed["rms_error"]) == (plain["max_error"], plain["rms_error"])
