"""Median time per step of psd_step_fixed and psd_step_float (run: .venv/bin/python benchmarks/bench_psd.py).

Each sample times a batch of steps over a recorded-like error sequence with time.perf_counter_ns
and divides by the batch size; the median over many samples is robust against scheduler noise on a
shared machine. The error sequence keeps the channel unsaturated most of the time (the common case).
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

from firmware_model.fixed_point import OverflowCounter
from firmware_model.psd import (
    PSDCoefficients,
    PSDGains,
    PSDState,
    PSDStateFloat,
    psd_step_fixed,
    psd_step_float,
)

GAINS = PSDGains(
    kp=600.0, ki=8000.0, kd=9.0, tf=0.001, ts=0.002, torque_limit=40.0,
    rad_per_increment=2 * math.pi / 655360, nm_per_permille=0.02,
)  # fmt: skip


def error_sequence(n: int) -> list[int]:
    """Tracking-error-like sequence in increments: a few hundred inc with ripple."""
    return [round(300 * math.sin(2 * math.pi * k / 250) + 40 * math.sin(k * 0.9)) for k in range(n)]


def bench(batch: int, samples: int) -> tuple[float, float]:
    """Median µs per step for (fixed, float)."""
    coef = PSDCoefficients.from_gains(GAINS)
    errs = error_sequence(batch)
    errs_rad = [e * GAINS.rad_per_increment for e in errs]
    counter = OverflowCounter()
    fixed_t: list[float] = []
    float_t: list[float] = []
    for _ in range(samples):
        st = PSDState()
        t0 = time.perf_counter_ns()
        for e in errs:
            psd_step_fixed(coef, st, e, counter)
        t1 = time.perf_counter_ns()
        sf = PSDStateFloat()
        for e in errs_rad:
            psd_step_float(GAINS, sf, e)
        t2 = time.perf_counter_ns()
        fixed_t.append((t1 - t0) / batch / 1e3)
        float_t.append((t2 - t1) / batch / 1e3)
    return statistics.median(fixed_t), statistics.median(float_t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batch", type=int, default=1000, help="steps per timed sample")
    ap.add_argument("--samples", type=int, default=200, help="number of timed samples")
    args = ap.parse_args()
    fx, fl = bench(args.batch, args.samples)
    print(f"psd_step_fixed : {fx:6.3f} µs/step (median of {args.samples} × {args.batch} steps)")
    print(f"psd_step_float : {fl:6.3f} µs/step")
    print(f"fixed / float  : {fx / fl:6.2f}")
    print(f"4 drives fixed : {4 * fx:6.2f} µs per period = {4 * fx / (GAINS.ts * 1e6) * 100:.2f} % of Ts")


if __name__ == "__main__":
    main()
