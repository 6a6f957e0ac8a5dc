"""The split (controller, rig and monitor as three processes on the loopback bus server) against the
in-process `all` run, side by side in one run, interleaved (A B A B ...) so a slow spell of a shared
machine hits both alike; medians and ratios.

    .venv/bin/python benchmarks/bench_split.py                    # 3 repeats, 10 s of real time each
    .venv/bin/python benchmarks/bench_split.py --repeats 5 --seconds 30 --json split.json

- lockstep: simulated s per wall s over the reference trajectory (decentralized, fixed point).  The
  split's figure is the controller's own (its periods only, from its last line); the start-up of the
  four processes is shown apart (wall time of the whole command minus the controller's periods).
- real time, Ts = 2 ms, the pacer sleeping until 0.5 ms before each boundary: lateness p50 / p99 /
  max of the period starts, periods later than Ts/2, and periods whose four TPDO1 had not come
  0.6 Ts after the boundary (the controller's deadline; the `all` run's rig answers within the
  period by construction).  The split runs with max_missing = 1000 and the drives' watchdogs at 50
  periods, so that a late bus costs held periods rather than ending the run at the first misses.

Not a test: figures depend on the machine and its load (docs/PERFORMANCE.md).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TOLERANT = """[firmware]
max_missing = 1000

[rig]
rpdo_timeout = 50
sync_timeout = 50
"""
BUSY_WAIT = 0.0005


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "redpar_hil.cli", "run", *args]


def lockstep_all() -> dict[str, float]:
    from redpar_hil.runners.run import RunOptions, run
    from redpar_hil.settings import load_run_config

    result = run(load_run_config(None), RunOptions(mode="lockstep"))
    return {"speed": result.speed, "wall": result.wall_time}


def lockstep_split() -> dict[str, float]:
    t0 = time.perf_counter()
    res = subprocess.run(
        _cli("--role", "split", "--mode", "lockstep", "--no-dashboard"),
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    wall = time.perf_counter() - t0
    line = next((ln for ln in res.stdout.splitlines() if ln.startswith("controller:")), "")
    m = re.search(r"(\d+) periods, .*?, ([\d.]+)× real time", line)
    if res.returncode != 0 or m is None:
        raise RuntimeError(
            f"split lockstep failed ({res.returncode}): {res.stdout[-500:]} {res.stderr[-500:]}"
        )
    periods, speed = int(m.group(1)), float(m.group(2))
    sim = periods * 0.002
    return {"speed": speed, "wall": wall, "startup": wall - sim / speed}


def realtime_all(seconds: float) -> dict[str, Any]:
    from redpar_hil.runners.run import RunOptions, run
    from redpar_hil.settings import load_run_config

    cfg = load_run_config(None)
    periods = round(seconds / cfg.robot.period)
    result = run(cfg, RunOptions(mode="realtime", periods=periods, repeat=True, busy_wait=BUSY_WAIT))
    p = result.lateness.percentiles()
    return {
        "periods": len(result.lateness),
        "late": result.lateness.late,
        "missed": 0,
        "p50": p["p50"] * 1e6,
        "p99": p["p99"] * 1e6,
        "max": p["max"] * 1e6,
        "ended_by": result.ended_by,
    }


def realtime_split(seconds: float, work: Path) -> dict[str, Any]:
    from redpar_hil.runners.recorder import load_recording

    config = work / "tolerant.toml"
    config.write_text(TOLERANT)
    record = work / "rt.npz"
    res = subprocess.run(
        _cli(
            "--role",
            "split",
            "--mode",
            "realtime",
            "--no-dashboard",
            "--duration",
            repr(seconds),
            "--busy-wait",
            repr(BUSY_WAIT),
            "--config",
            str(config),
            "--record",
            str(record),
        ),
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    if not record.exists():
        raise RuntimeError(f"split real time wrote no recording ({res.returncode}): {res.stdout[-800:]}")
    _, meta = load_recording(record)
    lat = meta.get("lateness") or {}
    return {
        "periods": meta["periods"],
        "late": meta["late_periods"],
        "missed": meta["controller_feedback_timeouts"],
        "p50": lat.get("p50", float("nan")) * 1e6,
        "p99": lat.get("p99", float("nan")) * 1e6,
        "max": lat.get("max", float("nan")) * 1e6,
        "ended_by": meta["ended_by"],
    }


def _med(runs: list[dict[str, Any]], key: str) -> float:
    return statistics.median(r[key] for r in runs)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10.0, help="real-time run length (s)")
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument("--only", choices=("lockstep", "realtime"))
    args = ap.parse_args(argv)
    out: dict[str, Any] = {"cpus": os.cpu_count(), "load_before": os.getloadavg()}
    if args.only in (None, "lockstep"):
        a, s = [], []
        for i in range(args.repeats):
            a.append(lockstep_all())
            s.append(lockstep_split())
            print(f"lockstep {i + 1}/{args.repeats}: all {a[-1]['speed']:.2f}×, split {s[-1]['speed']:.2f}×")
        out["lockstep"] = {"all": a, "split": s}
        print(
            f"lockstep, reference trajectory (simulated s per wall s, median of {args.repeats}): "
            f"all {_med(a, 'speed'):.2f}×, split {_med(s, 'speed'):.2f}× "
            f"(ratio {_med(s, 'speed') / _med(a, 'speed'):.2f}); split start-up {_med(s, 'startup'):.1f} s"
        )
    if args.only in (None, "realtime"):
        a, s = [], []
        with tempfile.TemporaryDirectory() as tmp:
            for i in range(args.repeats):
                a.append(realtime_all(args.seconds))
                s.append(realtime_split(args.seconds, Path(tmp)))
                print(f"real time {i + 1}/{args.repeats}: all {a[-1]}, split {s[-1]}")
        out["realtime"] = {"all": a, "split": s}
        print(f"real time, Ts = 2 ms, {args.seconds:g} s, median of {args.repeats}:")
        print("| run | lateness p50 / p99 / max (µs) | late (> Ts/2) | TPDO1 not in by 0.6 Ts |")
        print("| --- | ---: | ---: | ---: |")
        for name, runs in (("in-process (`all`)", a), ("split, 3 processes + bus server", s)):
            n = _med(runs, "periods")
            print(
                f"| {name} | {_med(runs, 'p50'):.0f} / {_med(runs, 'p99'):.0f} / {_med(runs, 'max'):.0f} | "
                f"{_med(runs, 'late') / n * 100:.2f} % | {_med(runs, 'missed') / n * 100:.2f} % |"
            )
    out["load_after"] = os.getloadavg()
    if args.json:
        args.json.write_text(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
