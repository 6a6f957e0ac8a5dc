"""What gear backlash costs the plant: µs per Plant.step, rigid against backlash, compiled and pure Python,
the cases interleaved in one process (medians of the repeats; docs/BACKLASH.md).

    .venv/bin/python benchmarks/bench_backlash.py [--periods 300] [--repeats 5]

The torque sequence is tests/test_plant.py's (all drives reverse: contact switches in it), from the
tool at rest at the origin; each repeat builds a fresh plant, so every repeat sees the same steps.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from dataclasses import replace

from redpar_hil.config import load_robot
from redpar_hil.reports.backlash import BACKLASH
from redpar_hil.rig import plant_kernel
from redpar_hil.rig.plant import Plant


def _torques(k: int, period: float) -> list[float]:
    t = k * period
    return [2 * math.sin(8 * t), -1 + 2 * math.cos(5 * t), 0.5, 1.5 * math.sin(20 * t)]


def step_time(play: float, compiled: bool, periods: int) -> tuple[float, float]:
    """(µs per Plant.step, flank impacts per period) over `periods` periods."""
    robot = replace(load_robot().ideal(), backlash=play)
    plant = Plant.from_config(robot)
    plant.compiled = compiled
    plant.step([0.0] * 4)  # compile / load outside the timing
    torques = [_torques(k, robot.period) for k in range(periods)]
    t0 = time.perf_counter()
    for tq in torques:
        plant.step(tq)
    dt = (time.perf_counter() - t0) / periods * 1e6
    return dt, (float(plant.tally[0]) / periods if plant.has_backlash else 0.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--periods", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    cases = [(play, compiled) for compiled in (True, False) for play in (0.0, BACKLASH)]
    if not plant_kernel.available():
        cases = [c for c in cases if not c[1]]
    times: dict[tuple[float, bool], list[float]] = {c: [] for c in cases}
    impacts: dict[tuple[float, bool], float] = {}
    for _ in range(args.repeats):
        for case in cases:
            dt, per = step_time(case[0], case[1], args.periods)
            times[case].append(dt)
            impacts[case] = per
    print(f"{'plant':>12} {'path':>9} {'µs/step (median)':>17} {'impacts/period':>15}")
    for (play, compiled), v in times.items():
        name = "2 arcmin" if play else "rigid"
        path = "compiled" if compiled else "Python"
        print(f"{name:>12} {path:>9} {statistics.median(v):17.1f} {impacts[play, compiled]:15.2f}")


if __name__ == "__main__":
    main()
