"""Cost of one GPC period (run: .venv/bin/python benchmarks/bench_gpc.py).

Inputs are replayed from a recorded closed loop (true plant, quantised encoders, estimator, GPC
N = 20, friction compensation on as shipped) on the reference path, so every configuration sees
realistic states, commands and previews.  For each horizon N, mode and precision it times `GPC.step`
(with the friction feedforward) with time.perf_counter_ns and prints the median (and 90th percentile)
µs per step over all periods; for the QP modes also how often DAQP was called, DAQP's own median
solve time and iterations.  Modes:

* unconstrained: eq. (25) in the closed form of firmware_model/laws/gpc.py (first row only);
* limit 40 N·m:  constrained, but the path never needs 40 N·m - the full horizon U is formed and
  checked, DAQP is not called (the unconstrained optimum is the QP's optimum);
* limit 1.5 N·m: constrained, binds on the accelerating stretches - DAQP runs there;
* anti-backlash: preload 1 N·m (σ_i·u_i ≥ 1 N·m on every step of the horizon) - DAQP every period.

Then what friction compensation costs per period: `GPC.step` (N = 20, unconstrained) and
`ToolStateEstimator.update` with and without the `FrictionModel`, timed interleaved on the same
records (alternating calls, so machine load hits both alike).  Then the references the design is
measured against: the part of a step spent in the shared
mechanism code (inverse kinematics + reduced dynamics + R1, identical in every mode), the textbook
way of evaluating (25) - build G = kron(T, B_c), Cholesky of the 4N×4N GᵀG + λI, two triangular
solves - and the anti-backlash QP handed to DAQP in u (DAQP factorises the dense Hessian itself)
instead of with the known factor of H⁻¹.  Timings are of Python on this machine; on a shared
machine look at the medians.
"""

from __future__ import annotations

import os

# The firmware is one control task: time it single-threaded.  (Multi-threaded BLAS makes the 4N×4N
# reference factorisations erratic - milliseconds - on a shared machine.)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import math
import statistics
import time
from collections.abc import Callable

import numpy as np
import scipy.linalg

from firmware_model.estimator import ToolStateEstimator
from firmware_model.friction import FrictionModel
from firmware_model.laws.gpc import GPC, GPCSettings
from firmware_model.qp import QPSolver
from redpar_hil.config import load_robot
from redpar_hil.rig.plant import Plant
from redpar_hil.trajectory import Trajectory, reference_trajectory

Record = tuple[tuple[float, float], tuple[float, float], list[float], int, tuple[float, float]]
# the estimator's input and state before its update: (x_meas, τ acted, (x, y, ẋ, ẏ), bias)
EstimatorRecord = tuple[tuple[float, float], list[float], tuple[float, ...], tuple[float, float]]


def robot_friction() -> FrictionModel:
    fr = load_robot().friction
    return FrictionModel(fr.viscous, fr.coulomb, fr.velocity_band)


def record_inputs(
    traj: Trajectory, n: int, estimator_records: list[EstimatorRecord] | None = None
) -> list[Record]:
    """(x_est, v_est, u_prev, k, accel_bias) of the first n periods of a closed loop on the plant
    (friction compensation on); the estimator's inputs are appended to ``estimator_records``."""
    robot = load_robot().ideal()
    mech = robot.nominal_mechanism()
    plant = Plant.from_config(robot)
    friction = robot_friction()
    est = ToolStateEstimator(mech, robot.period, friction=friction)
    gpc = GPC(mech, GPCSettings(), robot.period, friction=friction)
    lsb, per_mille = robot.drive.rad_per_increment, robot.drive.nm_per_permille
    in_flight, acted, guess = [0.0] * 4, [0.0] * 4, (0.0, 0.0)
    out: list[Record] = []
    for k in range(n):
        fk = mech.forward([math.floor(a / lsb) * lsb for a in plant.drive_angles()], guess=guess)
        guess = (fk.x, fk.y)
        if k == 0:
            est.reset(guess)
        else:
            if estimator_records is not None:
                estimator_records.append((guess, list(acted), est.state, est.accel_bias))
            est.update(guess, acted)
        out.append((est.position, est.velocity, list(in_flight), k, est.accel_bias))
        u = gpc.step(est.position, est.velocity, in_flight, traj.preview(k, 21), accel_bias=est.accel_bias)
        plant.step(in_flight)
        acted = list(plant.applied)
        in_flight = [round(t / per_mille) * per_mille for t in u]
    return out


def time_steps(fn: Callable[[Record], object], records: list[Record], repeat: int) -> list[float]:
    """µs per call of fn over all records, `repeat` passes (first pass discarded as warm-up)."""
    times: list[float] = []
    for rep in range(repeat + 1):
        for rec in records:
            t0 = time.perf_counter_ns()
            fn(rec)
            dt = (time.perf_counter_ns() - t0) / 1e3
            if rep:
                times.append(dt)
    return times


def interleaved(fns: dict[str, Callable[[int], None]], indices: range, repeat: int) -> dict[str, float]:
    """Median µs per call of each fn over `indices`, calls alternating between the fns (first pass
    discarded as warm-up)."""
    times: dict[str, list[float]] = {name: [] for name in fns}
    for rep in range(repeat + 1):
        for i in indices:
            for name, fn in fns.items():
                t0 = time.perf_counter_ns()
                fn(i)
                dt = (time.perf_counter_ns() - t0) / 1e3
                if rep:
                    times[name].append(dt)
    return {name: statistics.median(t) for name, t in times.items()}


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--periods", type=int, default=600, help="recorded periods replayed (default 600)")
    ap.add_argument("--repeat", type=int, default=2, help="timed passes over them (default 2)")
    ap.add_argument("--horizons", type=int, nargs="+", default=[10, 20, 40])
    args = ap.parse_args()

    robot = load_robot()
    mech, ts = robot.nominal_mechanism(), robot.period
    traj = reference_trajectory(ts)
    est_records: list[EstimatorRecord] = []
    records = record_inputs(traj, min(args.periods, traj.n_samples), est_records)
    friction = robot_friction()
    modes = {
        "unconstrained": {},
        "limit 40 N·m": {"constrained": True},
        "limit 1.5 N·m": {"constrained": True, "torque_limit": 1.5},
        "anti-backlash 1 N·m": {"anti_backlash_preload": 1.0},
    }
    print(f"GPC.step over {len(records)} recorded periods of the reference path, {args.repeat} passes\n")
    head = (
        f"{'N':>3}  {'mode':<20} {'precision':<9} {'median µs':>9} {'p90 µs':>8}   "
        f"{'QP calls':>8} {'DAQP solve µs':>13} {'iters':>5}"
    )
    print(head)
    print("-" * len(head))
    for n in args.horizons:
        previews = [traj.preview(k, n + 1) for k in range(len(records))]
        for mode, extra in modes.items():
            for precision in ("float64", "float32"):
                gpc = GPC(mech, GPCSettings(horizon=n, precision=precision, **extra), ts, friction=friction)
                qp_stats: list[tuple[float, int]] = []

                def step(
                    rec: Record,
                    gpc: GPC = gpc,
                    qp_stats: list[tuple[float, int]] = qp_stats,
                    previews: list[np.ndarray] = previews,
                ) -> None:
                    x, v, up, k, bias = rec
                    gpc.step(x, v, up, previews[k], accel_bias=bias)
                    if gpc.last_qp is not None:
                        qp_stats.append((gpc.last_qp.solve_time * 1e6, gpc.last_qp.iterations))

                times = time_steps(step, records, args.repeat)
                calls = len(qp_stats) / (args.repeat + 1) / len(records)
                solve = statistics.median([s for s, _ in qp_stats]) if qp_stats else float("nan")
                iters = statistics.median([i for _, i in qp_stats]) if qp_stats else float("nan")
                dash = f"{'-':>8} {'-':>13} {'-':>5}"
                qp_col = f"{calls:8.0%} {solve:13.1f} {iters:5.0f}" if extra else dash
                print(
                    f"{n:>3}  {mode:<20} {precision:<9} {statistics.median(times):9.1f} "
                    f"{pct(times, 90):8.1f}   {qp_col}"
                )
        print()

    # ---------------------------------------------------------------- friction compensation
    print("friction compensation, µs per period (interleaved; median over all periods):")
    print(
        f"  {'precision':<9} {'GPC.step off':>12} {'on':>7} {'update off':>11} {'on':>7}   "
        f"{'+ per period':>12}"
    )
    previews = [traj.preview(k, 21) for k in range(len(records))]
    for precision in ("float64", "float32"):
        fns: dict[str, Callable[[int], None]] = {}
        for label, fr in (("off", None), ("on", friction)):
            gpc = GPC(mech, GPCSettings(precision=precision), ts, friction=fr)
            est = ToolStateEstimator(mech, ts, precision=precision, friction=fr)

            def gpc_step(i: int, gpc: GPC = gpc) -> None:
                x, v, up, k, bias = records[i]
                gpc.step(x, v, up, previews[k], accel_bias=bias)

            def est_update(i: int, est: ToolStateEstimator = est) -> None:
                meas, acted, (x, y, vx, vy), bias = est_records[i - 1]
                s = est._s
                est.x, est.y, est.vx, est.vy, est.bias = s(x), s(y), s(vx), s(vy), (s(bias[0]), s(bias[1]))
                est.update(meas, acted)

            fns[f"gpc {label}"], fns[f"est {label}"] = gpc_step, est_update
        med = interleaved(fns, range(1, len(records)), args.repeat)
        extra_us = med["gpc on"] - med["gpc off"] + med["est on"] - med["est off"]
        print(
            f"  {precision:<9} {med['gpc off']:12.1f} {med['gpc on']:7.1f} {med['est off']:11.1f} "
            f"{med['est on']:7.1f}   {extra_us:+12.1f}"
        )
    print()

    # ---------------------------------------------------------------- references
    def mechanism_part(rec: Record) -> None:
        (x, y), (vx, vy) = rec[0], rec[1]
        pose = mech.inverse(x, y)
        mech.reduced_dynamics(pose, vx, vy)
        mech.r1(pose)

    print(
        f"shared mechanism code per step (inverse + reduced_dynamics + r1, in every row above): "
        f"{statistics.median(time_steps(mechanism_part, records, args.repeat)):.1f} µs"
    )
    print("\ntextbook (25) per step, float64: kron(T, B_c) -> G, Cholesky of GᵀG + λI, solve:")
    for n in args.horizons:
        gpc = GPC(mech, GPCSettings(horizon=n), ts)
        lam = gpc.settings.penalization
        previews = [traj.preview(k, n + 1) for k in range(len(records))]

        def dense(
            rec: Record, gpc: GPC = gpc, lam: float = lam, previews: list[np.ndarray] = previews
        ) -> None:
            x, v, up, k, bias = rec
            g, f = gpc.prediction_matrices(x, v, up, bias)
            h = g.T @ g
            h[np.diag_indices_from(h)] += lam
            c = scipy.linalg.cho_factor(h)
            scipy.linalg.cho_solve(c, g.T @ (previews[k][1:].ravel() - f))

        cost = statistics.median(time_steps(dense, records, args.repeat))
        print(f"  N = {n:>2} ({4 * n}×{4 * n}): {cost:8.1f} µs")

    print("\nanti-backlash QP alone, N = 20, float64 (QPSolver.solve wall time; the same QPs):")
    gpc = GPC(mech, GPCSettings(anti_backlash_preload=1.0), ts)
    previews = [traj.preview(k, 21) for k in range(len(records))]
    walls: dict[str, list[float]] = {"with the factor of H⁻¹ (as GPC)": [], "dense H (DAQP factorises)": []}
    plain = QPSolver()
    solve_with_factor = gpc._qp.solve

    def timed_solve(*a: object, **kw: object) -> object:
        t0 = time.perf_counter_ns()
        res = solve_with_factor(*a, **kw)
        walls["with the factor of H⁻¹ (as GPC)"].append((time.perf_counter_ns() - t0) / 1e3)
        return res

    gpc._qp.solve = timed_solve  # type: ignore[method-assign]

    def qp_in_u(rec: Record) -> None:
        x, v, up, k, bias = rec
        gpc.step(x, v, up, previews[k], accel_bias=bias)  # σ, u_pre, and the factor path's timing
        g, f = gpc.prediction_matrices(x, v, up, bias)
        lam = gpc.settings.penalization
        h = (g.T @ g) / lam + np.eye(80)
        lin = -g.T @ (previews[k][1:].ravel() - f) / lam - np.tile(gpc.last_preload_torque, 20)
        lower, upper = gpc._bounds(None)
        t0 = time.perf_counter_ns()
        plain.solve(h, lin, lower.ravel(), upper.ravel())
        walls["dense H (DAQP factorises)"].append((time.perf_counter_ns() - t0) / 1e3)

    time_steps(qp_in_u, records, 1)
    for name, w in walls.items():
        print(f"  {name:<34} median {statistics.median(w):7.1f} µs, p90 {pct(w, 90):7.1f} µs")


if __name__ == "__main__":
    main()
