"""The run engine's back-ends side by side, in one run: runs/s and per-run overhead; 10 000 runs on paper.

    .venv/bin/python benchmarks/bench_engine.py                      # 8 full runs per back-end, 3 repeats
    .venv/bin/python benchmarks/bench_engine.py --runs 12 --repeats 5 --json runs/bench_engine.json

Back-ends (redpar_hil.engine): **serial** (this process), the **local** process pool of 2, and a
**Dask** ``LocalCluster`` of 2 worker processes (loopback only, no dashboard) started here.  The
workload is what a sweep runs: full lockstep runs of the reference trajectory (``sweep.run_one``,
alternating GPC and decentralized on random ±0.5 mm robots).  Each repeat runs the back-ends one after
the other (serial, local, dask, serial, ...), so a slow spell of a shared machine hits all of them.

Figures, medians over the repeats:

- **runs/s**: runs / wall time of the batch, the pool or cluster already up (its start-up is reported
  on its own: process start, imports, the first run's numba cache load).
- **per-run overhead**: (workers × wall − Σ run time measured inside the workers) / runs: the worker
  time each run costs beyond its own computation (hand-out, pickling, result, idle slots at the end of
  the batch).  Plus the round trip of an empty task (``noop``), which is the engine's own floor.
- **10 000 runs on W workers**, on paper: start-up + 10 000 × (serial time per run + overhead) / W, the
  run time and overhead as measured here, each worker a core of this machine's speed.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from redpar_hil.engine import Engine, imap_unordered  # noqa: E402
from redpar_hil.reports.sweep import RunSpec, run_one  # noqa: E402


def noop(i: int) -> int:
    return i


def workload(n: int, batch: int) -> list[tuple[RunSpec]]:
    """n full runs, distinct seeds per batch (the engine must not see repeats)."""
    laws = ("gpc", "decentralized")
    return [(RunSpec(laws[i % 2], 0.0005, 1000 * batch + i, "fixed", None),) for i in range(n)]


def timed(engine: Engine, args: list[tuple], fn=run_one) -> tuple[float, float]:
    """(wall of the batch, Σ run time inside the workers)."""
    t0 = time.perf_counter()
    inside = 0.0
    for out in imap_unordered(fn, args, engine):
        if out.error is not None:
            raise out.error
        if isinstance(out.value, dict):
            inside += out.value["wall_time"]
    return time.perf_counter() - t0, inside


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=8, help="full runs per back-end and repeat")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--noops", type=int, default=200, help="empty tasks for the engine's floor")
    ap.add_argument("--json", type=Path, default=ROOT / "runs" / "bench_engine.json")
    a = ap.parse_args()

    from distributed import LocalCluster

    t0 = time.perf_counter()
    cluster = LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
        silence_logs=logging.ERROR,
    )
    cluster_up = time.perf_counter() - t0
    backends = {
        "serial": (Engine(workers=1), 1),
        "local pool (2)": (Engine(workers=2), 2),
        "Dask LocalCluster (2)": (Engine(scheduler=cluster.scheduler_address), 2),
    }
    startup: dict[str, float] = {}
    try:
        # start-up: the first batch of one run per worker in a fresh pool / on fresh workers
        for name, (engine, w) in backends.items():
            t = time.perf_counter()
            timed(engine, workload(w, batch=999))
            startup[name] = time.perf_counter() - t + (cluster_up if "Dask" in name else 0.0)
        results: dict[str, dict[str, list[float]]] = {
            n: {"wall": [], "inside": [], "noop": []} for n in backends
        }
        for rep in range(a.repeats):
            for name, (engine, _) in backends.items():
                wall, inside = timed(engine, workload(a.runs, batch=rep))
                results[name]["wall"].append(wall)
                results[name]["inside"].append(inside)
                t = time.perf_counter()
                timed(engine, [(i,) for i in range(a.noops)], fn=noop)
                results[name]["noop"].append((time.perf_counter() - t) / a.noops)
    finally:
        cluster.close()

    # the local pool is started afresh by each imap_unordered: its start-up is part of every batch
    report = {"runs": a.runs, "repeats": a.repeats, "cpus": os.cpu_count(), "backends": {}}
    serial_per_run = statistics.median(results["serial"]["wall"]) / a.runs
    print(f"{a.runs} full runs per batch, median of {a.repeats}; {os.cpu_count()} CPUs\n")
    print(
        f"{'back-end':24} {'runs/s':>8} {'per run [s]':>12} {'overhead/run [ms]':>18} "
        f"{'noop [ms]':>10} {'start-up [s]':>13}"
    )
    for name, (_, w) in backends.items():
        wall = statistics.median(results[name]["wall"])
        inside = statistics.median(results[name]["inside"])
        overhead = (w * wall - inside) / a.runs
        noop_ms = statistics.median(results[name]["noop"]) * 1e3
        report["backends"][name] = {
            "workers": w,
            "runs_per_s": a.runs / wall,
            "wall_per_run": wall / a.runs,
            "inside_per_run": inside / a.runs,
            "overhead_per_run": overhead,
            "noop_round_trip": noop_ms / 1e3,
            "startup": startup[name],
        }
        print(
            f"{name:24} {a.runs / wall:8.2f} {inside / a.runs:12.3f} {overhead * 1e3:18.1f} {noop_ms:10.2f} "
            f"{startup[name]:13.1f}"
        )
    print("\n10 000 runs on W workers (on paper: start-up + 10 000 × (run + overhead) / W):")
    run_s = serial_per_run
    paper = {}
    for name in ("local pool (2)", "Dask LocalCluster (2)"):
        b = report["backends"][name]
        row = {}
        for w in (1, 8, 64):
            total = b["startup"] + 10_000 * (run_s + max(0.0, b["overhead_per_run"])) / w
            row[w] = total
        paper[name] = row
        print(f"  {name:24} " + "  ".join(f"W={w}: {t / 60:6.1f} min" for w, t in row.items()))
    print(f"  (serial: {10_000 * run_s / 60:.1f} min; one run {run_s:.3f} s here)")
    report["paper_10000"] = paper
    report["serial_per_run"] = run_s
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(report, indent=2))
    print(f"\nwrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
