"""Before/after in one run: the same measurements on two source trees, interleaved, medians and ratios.

    .venv/bin/python benchmarks/bench_ab.py --base HEAD~3            # HEAD~3 against the working tree
    .venv/bin/python benchmarks/bench_ab.py --base REV --head REV2 --repeats 7 --cases plant lockstep:gpc

Each tree is a git revision (extracted with ``git archive`` into a temporary folder; the
repository is not touched), the working tree (``--head`` default, ``.``) or a folder holding a
tree.  ``--path-a`` / ``--path-b`` add a sys.path entry to one side (e.g. a folder where numba is
installed).  Every measurement runs in a fresh process with that tree first on ``sys.path``; runs
alternate between the trees (A B A B ...), so a slow spell of a shared machine hits both alike.
Only APIs that both trees have are used (``run``, ``RunOptions``, ``Plant``, ``Mechanism``,
``projection``), so old revisions can be measured.

Cases: ``lockstep:LAW[:ARITH]`` (simulated s per wall s of the reference trajectory, and per CPU
second), ``plant`` (µs per Plant.step on a torque sequence), ``inverse``, ``reduced_dynamics``,
``project32``, ``project64`` (µs per call), ``bus`` (µs per frame sent and received over python-can's
virtual bus the way the loop does it).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
from io import BytesIO
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, math, statistics, sys, time
case = sys.argv[1]
out = {}

def per_call(fn, n, repeat=7):
    best = []
    for _ in range(repeat):
        t0 = time.process_time()
        for _ in range(n):
            fn()
        best.append((time.process_time() - t0) / n)
    return statistics.median(best) * 1e6

if case.startswith("lockstep"):
    from dataclasses import replace
    from redpar_hil.settings import load_run_config
    from redpar_hil.runners.run import RunOptions, run
    from redpar_hil.wire.bus import BusSettings
    parts = case.split(":")
    law = parts[1]
    arith = parts[2] if len(parts) > 2 else "fixed"
    cfg = replace(load_run_config().with_law(law), arithmetic=arith)
    cpu = []

    class Hook:
        def __call__(self, loop, n):
            pass

        def close(self):
            cpu.append(time.process_time())

    def factory(loop):
        cpu.append(time.process_time())
        return Hook()

    r = run(cfg, RunOptions(mode="lockstep", bus=BusSettings("virtual", "ab"), dashboard=factory))
    if len(cpu) == 1:  # older runners do not close observers
        cpu.append(time.process_time())
    out = {"speed": r.speed, "cpu_speed": r.sim_time / (cpu[1] - cpu[0]), "ended_by": r.ended_by}
elif case == "plant":
    from redpar_hil.config import load_robot
    from redpar_hil.rig.plant import Plant
    robot = load_robot()
    plant = Plant.from_config(robot)
    tq = [[2 * math.sin(8 * k * 0.002), -1 + 2 * math.cos(5 * k * 0.002), 0.5,
           1.5 * math.sin(20 * k * 0.002)] for k in range(200)]
    times = []
    for _rep in range(10):
        plant = Plant.from_config(robot)
        plant.step([0.0] * 4)  # warm-up (a JIT's first call), not timed
        for t in tq:
            t0 = time.process_time()
            plant.step(t)
            times.append(time.process_time() - t0)
    # process_time has a coarse tick on some kernels: total over count, not the median of ticks
    out = {"us": sum(times) / len(times) * 1e6}
elif case in ("inverse", "reduced_dynamics"):
    from redpar_hil.config import load_robot
    mech = load_robot().true_mechanism()
    pose = mech.inverse(0.013, -0.021)
    fn = (lambda: mech.inverse(0.013, -0.021)) if case == "inverse" else (
        lambda: mech.reduced_dynamics(pose, 0.11, -0.07))
    out = {"us": per_call(fn, 20000)}
elif case in ("project32", "project64"):
    from redpar_hil.config import load_robot
    from firmware_model.projection import as_float64, project, to_float32
    mech = load_robot().nominal_mechanism()
    r1 = mech.r1(mech.inverse(0.013, -0.021))
    rnd = to_float32 if case == "project32" else as_float64
    u = [1.25, -2.5, 0.75, 3.0]
    out = {"us": per_call(lambda: project(r1, u, rnd), 20000)}
elif case == "bus":
    import can
    from redpar_hil.wire.bus import BusSettings, open_bus
    a = open_bus(BusSettings("virtual", "ab-bus"))
    b = open_bus(BusSettings("virtual", "ab-bus"))
    data = bytes(8)

    def one():
        a.send(can.Message(arbitration_id=0x181, data=data, is_extended_id=False))
        m = b.recv(0.0)
        bytes(m.data)

    out = {"us": per_call(one, 20000)}
    a.shutdown()
    b.shutdown()
else:
    raise SystemExit(f"unknown case {case!r}")
print("RESULT " + json.dumps(out))
"""


def extract(rev: str, into: Path) -> Path:
    """``git archive`` of ``rev`` into a folder (the repository itself is not modified)."""
    blob = subprocess.run(["git", "-C", str(ROOT), "archive", rev], check=True, capture_output=True).stdout
    with tarfile.open(fileobj=BytesIO(blob)) as tar:
        tar.extractall(into, filter="data")
    return into


def measure(tree: Path, case: str, extra_path: str | None = None) -> dict[str, float]:
    """One measurement of ``case`` in a fresh process on ``tree`` (``extra_path`` after it)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (str(tree), extra_path) if p))
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, case], cwd=tree, env=env, capture_output=True, text=True, check=False
    )
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise RuntimeError(f"{case} on {tree} failed:\n{proc.stderr[-2000:]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="HEAD", help="git revision A (default HEAD)")
    ap.add_argument(
        "--head", default=".", help="git revision B, . for the working tree (default), or a folder"
    )
    ap.add_argument("--path-a", help="extra sys.path entry for A (e.g. a folder with numba)")
    ap.add_argument("--path-b", help="extra sys.path entry for B")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument(
        "--cases",
        nargs="+",
        default=["lockstep:decentralized", "lockstep:centralized", "lockstep:gpc", "plant"],
    )
    ap.add_argument("--json", type=Path, help="write the raw runs and medians here")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        trees = {}
        for label, rev in (("A", args.base), ("B", args.head)):
            if rev == ".":
                trees[label] = ROOT
            elif Path(rev).is_dir():
                trees[label] = Path(rev).resolve()
            else:
                trees[label] = extract(rev, Path(tmp) / label)
        extra = {"A": args.path_a, "B": args.path_b}
        runs: dict[str, dict[str, list[dict[str, float]]]] = {c: {"A": [], "B": []} for c in args.cases}
        for r in range(args.repeats):
            for case in args.cases:
                for label in ("A", "B") if r % 2 == 0 else ("B", "A"):
                    runs[case][label].append(measure(trees[label], case, extra[label]))
                    print(f"\r{case} run {r + 1}/{args.repeats}", end="", file=sys.stderr, flush=True)
        print(file=sys.stderr)

    print(f"A = {args.base}, B = {args.head}; {args.repeats} interleaved runs each")
    print(
        "medians; best: the fastest run of each (a shared machine that runs some of them slowly -"
        " whole spells at 2/3 speed seen here - slows no run down to faster than it is); paired: the"
        " median of B/A over the runs made next to each other\n"
    )
    print(
        f"{'case':24} {'figure':10} {'A':>9} {'B':>9} {'B/A':>6}"
        f" {'best A':>9} {'best B':>9} {'B/A':>6} {'paired':>7}"
    )
    summary = {}
    for case, by in runs.items():
        for key in by["A"][0]:
            if not isinstance(by["A"][0][key], (int, float)):
                continue
            xa, xb = [x[key] for x in by["A"]], [x[key] for x in by["B"]]
            a, b = statistics.median(xa), statistics.median(xb)
            best = min if key == "us" else max  # µs: lower is faster; speeds: higher
            ba, bb = best(xa), best(xb)
            paired = statistics.median(vb / va for va, vb in zip(xa, xb, strict=True) if va)
            summary[f"{case} {key}"] = {
                "A": a,
                "B": b,
                "ratio": b / a if a else float("nan"),
                "best A": ba,
                "best B": bb,
                "best ratio": bb / ba if ba else float("nan"),
                "paired ratio": paired,
            }
            print(
                f"{case:24} {key:10} {a:9.3f} {b:9.3f} {b / a if a else float('nan'):6.2f}"
                f" {ba:9.3f} {bb:9.3f} {bb / ba if ba else float('nan'):6.2f} {paired:7.2f}"
            )
    if args.json:
        args.json.write_text(
            json.dumps({"base": args.base, "head": args.head, "runs": runs, "summary": summary}, indent=2)
        )


if __name__ == "__main__":
    main()
