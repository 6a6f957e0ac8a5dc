"""Regenerate tests/data/psd_golden.json: PSD golden vectors from the float64 reference.

Run: .venv/bin/python tools/make_psd_golden.py

For a few gain sets and error sequences (steps, ramps, sinusoids, a seeded random walk, and
saturating / windup cases) it runs ``psd_step_float`` from a zero state and stores the inputs
(error in encoder increments, ints) and the reference outputs p, s, d, u [N·m, arm side] and the
saturated flag per step. The fixed-point path is *not* used here; tests/test_psd.py runs it on the
same inputs and compares. Floats are stored with 10 significant digits (relative 5e-11: below 1e-7 N·m for
every stored value, far below the fixed-point resolution of 1.5e-5 ‰ = 3e-7 N·m) to keep the
file small.
"""

from __future__ import annotations

import json
import math
import random
from pathlib import Path

from firmware_model.psd import PSDGains, PSDStateFloat, psd_step_float

OUT = Path(__file__).resolve().parents[1] / "tests" / "data" / "psd_golden.json"

RAD_PER_INC = 2 * math.pi / 655360  # DESIGN.md §2: 16384 inc/motor turn × gear 40
NM_PER_PERMILLE = 0.02  # 1 ‰ of 0.5 N·m rated motor torque × gear 40

GAIN_SETS: dict[str, dict[str, float]] = {
    # DESIGN.md §7 feasibility gains
    "reference": {"kp": 600.0, "ki": 8000.0, "kd": 9.0, "tf": 0.001, "ts": 0.002, "torque_limit": 40.0},
    # top of the required ranges
    "stiff": {"kp": 5000.0, "ki": 50000.0, "kd": 50.0, "tf": 0.0005, "ts": 0.002, "torque_limit": 40.0},
    # bottom of the range, P only
    "soft_p": {"kp": 50.0, "ki": 0.0, "kd": 0.0, "tf": 0.0, "ts": 0.002, "torque_limit": 40.0},
    # slow derivative filter (a = 0.96), DESIGN.md §7 windup Ki
    "slow_filter": {"kp": 300.0, "ki": 2000.0, "kd": 20.0, "tf": 0.05, "ts": 0.002, "torque_limit": 40.0},
    # 1 ms period, unfiltered D, rated-torque limit
    "fast_1ms": {"kp": 1500.0, "ki": 20000.0, "kd": 3.0, "tf": 0.0, "ts": 0.001, "torque_limit": 20.0},
}


def sequences() -> dict[str, list[int]]:
    """Error sequences in encoder increments."""
    rng = random.Random(20240611)
    walk, e = [], 0
    for _ in range(200):
        e += rng.randint(-60, 60)
        walk.append(e)
    return {
        "step_1inc": [1] * 100,
        "step_100inc": [0] * 5 + [100] * 145,
        "ramp": [k // 3 for k in range(150)] + [50 - k // 3 for k in range(150)],
        "sine_slow": [round(400 * math.sin(2 * math.pi * k / 100)) for k in range(200)],
        "sine_fast": [round(60 * math.sin(2 * math.pi * k / 8 + 0.3)) for k in range(64)],
        "random_walk": walk,
        # the output saturates (P and D kicks), then reversal and recovery; P and D stay within
        # the ±32768 ‰ headroom of the Q15.16 component format for every gain set
        "sat_steps": [3000] * 30 + [0] * 50 + [-3000] * 30 + [200] * 50,
        # a kick beyond the Q15.16 headroom: the fixed D component is clipped (and counted)
        "huge_step": [30000] * 20 + [0] * 60,
        # long constant error: the Sum grows until the output saturates (conditional integration
        # then holds it), then the error reverses and the Sum must unwind at once
        "windup": [2000] * 500 + [0] * 5 + [-2000] * 80 + [0] * 20,
    }


def run(gains: PSDGains, errors: list[int]) -> dict[str, list[float] | list[int]]:
    """Run the float reference from a zero state."""
    st = PSDStateFloat()
    cols: dict[str, list] = {"p": [], "s": [], "d": [], "u": [], "saturated": []}
    for e in errors:
        out = psd_step_float(gains, st, e * gains.rad_per_increment)
        for name in ("p", "s", "d", "u"):
            cols[name].append(float(f"{getattr(out, name):.10g}"))
        cols["saturated"].append(int(out.saturated))
    return cols


def main() -> None:
    cases = []
    for gname, g in GAIN_SETS.items():
        gains = PSDGains(**g, rad_per_increment=RAD_PER_INC, nm_per_permille=NM_PER_PERMILLE)
        for sname, errs in sequences().items():
            cases.append({"gains_name": gname, "sequence": sname, "error_inc": errs, **run(gains, errs)})
    doc = {
        "generator": "tools/make_psd_golden.py (float64 reference psd_step_float)",
        "units": {"error_inc": "encoder increments", "p,s,d,u": "N·m arm side", "saturated": "0/1"},
        "rad_per_increment": RAD_PER_INC,
        "nm_per_permille": NM_PER_PERMILLE,
        "gain_sets": GAIN_SETS,
        "cases": cases,
    }
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(doc, separators=(",", ":")) + "\n", encoding="utf-8")
    n = sum(len(c["error_inc"]) for c in cases)
    print(f"wrote {OUT} ({len(cases)} cases, {n} steps, {OUT.stat().st_size / 1e3:.0f} kB)")


if __name__ == "__main__":
    main()
