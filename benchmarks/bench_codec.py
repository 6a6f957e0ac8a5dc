"""Codec micro-benchmark: cantools (strict / non-strict / decode) against the compiled struct fast path.

Plain script: ``.venv/bin/python benchmarks/bench_codec.py [--batches N] [--calls N]``. Each figure is
the median over batches of the per-call time of one batch (time.perf_counter_ns).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

from firmware_model.codec import MessageSet

CASES = {
    "TPDO1_DRIVE1": {"statusword": 0x0637, "position_actual": -123_456},
    "RPDO1_DRIVE1": {"controlword": 0x000F, "target_torque": -1000},
}


def median_ns(fn: Callable[[], object], batches: int, calls: int) -> float:
    """Median per-call time in ns of ``fn`` over ``batches`` batches of ``calls`` calls."""
    loop = range(calls)
    for _ in loop:  # warm-up
        fn()
    samples = []
    for _ in range(batches):
        t0 = time.perf_counter_ns()
        for _ in loop:
            fn()
        samples.append((time.perf_counter_ns() - t0) / calls)
    return statistics.median(samples)


def main() -> None:
    """Run the benchmark and print one table per frame."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, default=200)
    parser.add_argument("--calls", type=int, default=500)
    args = parser.parse_args()

    ms = MessageSet.load()
    for name, raw_values in CASES.items():
        frame = ms.frame(name)
        msg = ms.database.get_message_by_name(name)
        raw = tuple(raw_values[n] for n in frame.signal_names)
        data = frame.encode_raw(*raw)
        assert msg.encode(raw_values, scaling=False, strict=True) == data
        phys = frame.decode(data)

        ops: dict[str, Callable[[], object]] = {
            "cantools encode strict (raw)": lambda m=msg, v=raw_values: m.encode(
                v, scaling=False, strict=True
            ),
            "cantools encode non-strict (raw)": lambda m=msg, v=raw_values: m.encode(
                v, scaling=False, strict=False
            ),
            "cantools decode (raw)": lambda m=msg, d=data: m.decode(d, scaling=False, decode_choices=False),
            "fast encode_raw": lambda f=frame, r=raw: f.encode_raw(*r),
            "fast decode_raw": lambda f=frame, d=data: f.decode_raw(d),
            "codec encode (physical, checked)": lambda f=frame, p=phys: f.encode(p),
            "codec decode (physical)": lambda f=frame, d=data: f.decode(d),
        }
        times = {label: median_ns(fn, args.batches, args.calls) for label, fn in ops.items()}
        fast_enc, fast_dec = times["fast encode_raw"], times["fast decode_raw"]
        print(f"\n{name} ({frame.length} bytes, struct '{frame.struct_format}'), median per call")
        print(f"{'operation':36} {'ns':>9} {'x fast':>8}")
        for label, ns in times.items():
            ref = fast_dec if "decode" in label else fast_enc
            print(f"{label:36} {ns:9.0f} {ns / ref:8.1f}")


if __name__ == "__main__":
    main()
