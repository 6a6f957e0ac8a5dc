"""Cost of the per-period trajectory queries (run: .venv/bin/python benchmarks/bench_trajectory.py).

Times ``sample``, ``sample_wrapped`` and ``preview`` (GPC horizon) over the whole reference
trajectory in batches with time.perf_counter_ns; reports the median ns per call over many batches
(robust against scheduler noise on a shared machine), plus the one-off build time.
"""

from __future__ import annotations

import argparse
import statistics
import time

from redpar_hil.trajectory import reference_trajectory


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=30, help="batches per query (default 30)")
    ap.add_argument("--horizon", type=int, default=20, help="preview horizon (default 20, GPC N)")
    args = ap.parse_args()

    t0 = time.perf_counter_ns()
    traj = reference_trajectory(0.002)
    build_ms = (time.perf_counter_ns() - t0) / 1e6
    n, h = traj.n_samples, args.horizon
    ks = list(range(n))
    queries = {
        "sample(k)": lambda k: traj.sample(k),
        "sample_wrapped(k)": lambda k: traj.sample_wrapped(k),
        f"preview(k, {h})": lambda k: traj.preview(k, h),
    }
    print(f"reference trajectory: {n} samples, built in {build_ms:.1f} ms")
    for name, fn in queries.items():
        times = []
        for _ in range(args.samples):
            t0 = time.perf_counter_ns()
            for k in ks:
                fn(k)
            times.append((time.perf_counter_ns() - t0) / n)
        print(f"{name:<20} median {statistics.median(times):7.0f} ns/call (incl. ~30 ns lambda overhead)")


if __name__ == "__main__":
    main()
