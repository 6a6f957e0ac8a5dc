"""The split (controller, rig and monitor as three processes on one bus) against the in-process `all`
run, side by side in one run, interleaved (A B A B ...) so a slow spell of a shared machine hits both
alike; medians and ratios.

    .venv/bin/python benchmarks/bench_split.py                      # 3 repeats, 10 s of real time each
    .venv/bin/python benchmarks/bench_split.py --repeats 5 --seconds 30 --json split.json
    .venv/bin/python benchmarks/bench_split.py --bus remote         # over the loopback bus server
    .venv/bin/python benchmarks/bench_split.py --rt-priority 0      # the split without SCHED_FIFO

- lockstep: simulated s per wall s over the reference trajectory (decentralized, fixed point).  The
  split's figure is the controller's own (its periods only, from its last line); the start-up of the
  processes is shown apart (wall time of the whole command minus the controller's periods).
- real time, Ts = 2 ms: lateness p50 / p99 / max of the period starts, periods later than Ts/2, and
  periods whose four TPDO1 had not come 0.6 Ts after their SYNC (the controller's deadline; the
  `all` run's rig answers within the period by construction); the CPU time per period of the
  controller and of the rig.  The split runs with max_missing = 1000 and the drives' watchdogs at 50
  periods, so that a late bus costs held periods rather than ending the run at the first misses.
  The in-process run paces as the split's controller does: sleeping until 0.5 ms before each
  boundary, under the same SCHED_FIFO priority as the split's parties.

The split's bus is the one it picks (SocketCAN vcan0 if up, else interface-local udp_multicast) or
``--bus remote`` (the loopback bus server); its controller and rig run under SCHED_FIFO 10 where this
is permitted (``--rt-priority N``, 0: not).  Not a test: figures depend on the machine and its load
(docs/PERFORMANCE.md).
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
_CPU = re.compile(r"CPU ([\d.]+) ms per period")


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "redpar_hil.cli", "run", *args]


def _split_args(bus: str | None, priority: int | None) -> list[str]:
    out = ["--role", "split", "--no-dashboard"]
    if bus:
        out += ["--interface", bus]
    if priority is not None:
        out += ["--rt-priority", str(priority)]
    return out


def _cpu(text: str, role: str) -> float:
    line = next((ln for ln in text.splitlines() if ln.startswith(f"{role}:") and "CPU" in ln), "")
    m = _CPU.search(line)
    return float(m.group(1)) if m else float("nan")


def lockstep_all() -> dict[str, float]:
    from redpar_hil.runners.run import RunOptions, run
    from redpar_hil.settings import load_run_config

    result = run(load_run_config(None), RunOptions(mode="lockstep"))
    return {"speed": result.speed, "wall": result.wall_time}


def lockstep_split(bus: str | None, priority: int | None) -> dict[str, float]:
    t0 = time.perf_counter()
    res = subprocess.run(
        _cli(*_split_args(bus, priority), "--mode", "lockstep"),
        capture_output=True,
        text=True,
        timeout=900,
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
    return {
        "speed": speed,
        "wall": wall,
        "startup": wall - sim / speed,
        "controller_cpu_ms": _cpu(res.stdout, "controller"),
        "rig_cpu_ms": _cpu(res.stdout, "rig"),
    }


def realtime_all(seconds: float, priority: int | None) -> dict[str, Any]:
    from redpar_hil.runners.pacer import fifo_permitted, fifo_priority
    from redpar_hil.runners.run import RunOptions, run
    from redpar_hil.settings import load_run_config

    cfg = load_run_config(None)
    periods = round(seconds / cfg.robot.period)
    if priority is None:
        priority = 10 if fifo_permitted(10) else 0
    cpu0 = time.process_time()
    with fifo_priority(priority or None):
        result = run(cfg, RunOptions(mode="realtime", periods=periods, repeat=True, busy_wait=BUSY_WAIT))
    cpu = (time.process_time() - cpu0) / max(1, result.stats.periods)
    p = result.lateness.percentiles()
    return {
        "periods": len(result.lateness),
        "late": result.lateness.late,
        "missed": 0,
        "p50": p["p50"] * 1e6,
        "p99": p["p99"] * 1e6,
        "max": p["max"] * 1e6,
        "ended_by": result.ended_by,
        "controller_cpu_ms": cpu * 1e3,  # firmware and rig together, one process
        "rig_cpu_ms": float("nan"),
    }


def _on_a_terminal(cmd: list[str]) -> str:
    """Run ``cmd`` with a pseudo-terminal as its standard output (the monitor then draws its
    dashboard); what it wrote, escape sequences removed."""
    import pty
    import threading

    master, slave = pty.openpty()
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=slave, stderr=slave, cwd=ROOT)
    os.close(slave)
    chunks: list[bytes] = []

    def drain() -> None:
        while True:
            try:
                data = os.read(master, 65536)
            except OSError:
                return
            if not data:
                return
            chunks.append(data)

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    proc.wait(timeout=900)
    reader.join(5)
    os.close(master)
    text = b"".join(chunks).decode(errors="replace")
    return re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", text).replace("\r", "\n")


def realtime_split(
    seconds: float, work: Path, bus: str | None, priority: int | None, dashboard: bool = False
) -> dict[str, Any]:
    from redpar_hil.runners.recorder import load_recording

    config = work / "tolerant.toml"
    config.write_text(TOLERANT)
    record = work / "rt.npz"
    record.unlink(missing_ok=True)
    cmd = _cli(
        *_split_args(bus, priority),
        "--mode",
        "realtime",
        "--duration",
        repr(seconds),
        "--config",
        str(config),
        "--record",
        str(record),
    )
    if dashboard:
        stdout = _on_a_terminal([c for c in cmd if c != "--no-dashboard"])
    else:
        stdout = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=ROOT).stdout
    if not record.exists():
        raise RuntimeError(f"split real time wrote no recording: {stdout[-800:]}")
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
        "controller_cpu_ms": _cpu(stdout, "controller"),
        "rig_cpu_ms": _cpu(stdout, "rig"),
    }


def _med(runs: list[dict[str, Any]], key: str) -> float:
    return statistics.median(r[key] for r in runs)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10.0, help="real-time run length (s)")
    ap.add_argument(
        "--bus", choices=("udp_multicast", "remote"), help="the split's bus (default: its own pick)"
    )
    ap.add_argument(
        "--rt-priority", type=int, help="SCHED_FIFO of the parties (default: the split's, 10 if permitted)"
    )
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument("--only", choices=("lockstep", "realtime"))
    ap.add_argument(
        "--dashboard", action="store_true", help="also real time with the monitor's dashboard drawn"
    )
    args = ap.parse_args(argv)
    out: dict[str, Any] = {"cpus": os.cpu_count(), "load_before": os.getloadavg(), "bus": args.bus}
    split_name = f"split, 3 processes on {args.bus or 'its bus'}"
    if args.only in (None, "lockstep"):
        a, s = [], []
        for i in range(args.repeats):
            a.append(lockstep_all())
            s.append(lockstep_split(args.bus, args.rt_priority))
            print(f"lockstep {i + 1}/{args.repeats}: all {a[-1]['speed']:.2f}×, split {s[-1]['speed']:.2f}×")
        out["lockstep"] = {"all": a, "split": s}
        print(
            f"lockstep, reference trajectory (simulated s per wall s, median of {args.repeats}): "
            f"all {_med(a, 'speed'):.2f}×, split {_med(s, 'speed'):.2f}× "
            f"(ratio {_med(s, 'speed') / _med(a, 'speed'):.2f}); split start-up {_med(s, 'startup'):.1f} s; "
            f"CPU per period: controller {_med(s, 'controller_cpu_ms'):.2f} ms, "
            f"rig {_med(s, 'rig_cpu_ms'):.2f} ms"
        )
    if args.only in (None, "realtime"):
        a, s, d = [], [], []
        with tempfile.TemporaryDirectory() as tmp:
            for i in range(args.repeats):
                a.append(realtime_all(args.seconds, args.rt_priority))
                s.append(realtime_split(args.seconds, Path(tmp), args.bus, args.rt_priority))
                if args.dashboard:
                    d.append(realtime_split(args.seconds, Path(tmp), args.bus, args.rt_priority, True))
                print(f"real time {i + 1}/{args.repeats}: all {a[-1]}, split {s[-1]}, dashboard {d[-1:]}")
        out["realtime"] = {"all": a, "split": s, "split_dashboard": d}
        print(f"real time, Ts = 2 ms, {args.seconds:g} s, median of {args.repeats}:")
        print(
            "| run | lateness p50 / p99 / max (µs) | late (> Ts/2) | TPDO1 not in by 0.6 Ts "
            "| CPU/period ctrl, rig |"
        )
        print("| --- | ---: | ---: | ---: | ---: |")
        rows = [("in-process (`all`)", a), (split_name, s)]
        if d:
            rows.append((f"{split_name}, dashboard drawn", d))
        for name, runs in rows:
            n = _med(runs, "periods")
            print(
                f"| {name} | {_med(runs, 'p50'):.0f} / {_med(runs, 'p99'):.0f} / {_med(runs, 'max'):.0f} | "
                f"{_med(runs, 'late') / n * 100:.2f} % | {_med(runs, 'missed') / n * 100:.2f} % | "
                f"{_med(runs, 'controller_cpu_ms'):.2f}, {_med(runs, 'rig_cpu_ms'):.2f} ms |"
            )
    out["load_after"] = os.getloadavg()
    if args.json:
        args.json.write_text(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
