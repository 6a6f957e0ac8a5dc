"""The PSD laws on their own: the projection leaves no unproductive S-channel part, the
redistribution realises the Cartesian force, fixed and float datapaths agree."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_model.laws.base import LawInput
from firmware_model.laws.centralized import FORCE_LSB, CentralizedPSD, CentralizedSettings
from firmware_model.laws.decentralized import DecentralizedPSD, DecentralizedSettings
from firmware_model.projection import unproductive
from firmware_model.psd import PSDStateFloat, psd_step_float
from redpar_hil.config import load_robot
from redpar_hil.trajectory import reference_trajectory

ROBOT = load_robot()
MECH = ROBOT.nominal_mechanism()
TRAJ = reference_trajectory(ROBOT.period)


def _input(k: int, offsets_inc: tuple[int, ...]) -> LawInput:
    """Measured counts = desired counts + offsets: an inconsistent set, as the inaccurate robot gives."""
    (xd, yd), _, _ = TRAJ.sample(k)
    pose = MECH.inverse(xd, yd)
    rpi = ROBOT.drive.rad_per_increment
    q_inc = tuple(int(np.floor(q / rpi)) + o for q, o in zip(pose.q1, offsets_inc, strict=True))
    return LawInput(k, q_inc, (xd, yd), pose, (xd, yd, 0.0, 0.0), (0.0,) * 4)


@pytest.mark.parametrize("arith", ["fixed", "float"])
def test_projection_removes_the_unproductive_part_and_without_it_it_grows(arith: str) -> None:
    offsets = (40, -25, 30, -35)  # encoder counts that no tool point explains
    laws = {
        p: DecentralizedPSD(MECH, ROBOT.drive, DecentralizedSettings(projection=p), ROBOT.period, arith)
        for p in (True, False)
    }
    removed = {True: [], False: []}
    inp = _input(0, offsets)  # the robot held still at the start point
    for _ in range(200):
        for p, law in laws.items():
            out = law.step(inp, TRAJ)
            removed[p].append(out.s_unproductive)
    r1 = MECH.r1(_input(0, offsets).pose)
    s_proj = laws[True].s_channels()
    assert np.linalg.norm(unproductive(r1, s_proj)) < 1e-4  # written back: only the productive part
    assert removed[False][-1] > 100 * max(removed[True])  # without projection it accumulates
    assert removed[False][-1] > 1.5 * removed[False][100]


def test_fixed_and_float_decentralized_agree_within_the_input_quantisation() -> None:
    fixed = DecentralizedPSD(MECH, ROBOT.drive, DecentralizedSettings(), ROBOT.period, "fixed")
    flt = DecentralizedPSD(MECH, ROBOT.drive, DecentralizedSettings(), ROBOT.period, "float")
    worst = 0.0
    for k in range(0, 400, 4):
        inp = _input(k, (3, -2, 1, 0))
        a, b = fixed.step(inp, TRAJ).torque, flt.step(inp, TRAJ).torque
        worst = max(worst, max(abs(x - y) for x, y in zip(a, b, strict=True)))
    # The fixed path counts the desired angle in whole increments (< 1 inc off the float's exact
    # angle): P and D see that, plus 1 ‰ output rounding and 1 ‰ from the float32 projection.
    g = DecentralizedSettings()
    one_inc = ROBOT.drive.rad_per_increment
    bound = (g.kp + g.kd / (g.derivative_filter + ROBOT.period)) * one_inc + 2 * ROBOT.drive.nm_per_permille
    assert worst <= bound
    assert worst > 0  # the two datapaths are really different


@pytest.mark.parametrize("arith", ["fixed", "float"])
def test_centralized_torques_realise_the_cartesian_force_with_no_internal_part(arith: str) -> None:
    law = CentralizedPSD(MECH, CentralizedSettings(), ROBOT.period, arith)
    (xd, yd), _, _ = TRAJ.sample(600)
    pose = MECH.inverse(xd, yd)
    err = (1e-4, -5e-5)
    out = law.step(LawInput(600, (0,) * 4, (xd - err[0], yd - err[1]), pose, (0.0,) * 4, (0.0,) * 4), TRAJ)
    # the force an independent float PSD gives for the same error, per axis (a bumpless first step:
    # the previous error is the current one, so the D part does not kick)
    expected = [
        psd_step_float(g, PSDStateFloat(prev_error=e), e).u for g, e in zip(law.gains, err, strict=True)
    ]
    force = np.array(MECH.r1(pose)).T @ np.array(out.torque)
    tol = 1e-9 if arith == "float" else 2 * FORCE_LSB + 1e-3 * np.abs(expected).max()
    assert np.allclose(force, expected, atol=tol)
    assert np.linalg.norm(unproductive(MECH.r1(pose), out.torque)) < 1e-4 * np.linalg.norm(out.torque)
    assert out.s_unproductive < 1e-6


@pytest.mark.parametrize("soft_start", [0.0, 0.1])
def test_gpc_soft_start_removes_the_start_step_on_the_inaccurate_robot(soft_start: float) -> None:
    from dataclasses import replace

    from redpar_hil.runners.run import RunOptions, run
    from redpar_hil.settings import load_run_config
    from redpar_hil.wire.bus import BusSettings

    cfg = load_run_config().with_law("gpc")
    cfg = replace(cfg, gpc=replace(cfg.gpc, soft_start=soft_start))
    result = run(cfg, RunOptions(mode="lockstep", periods=100, bus=BusSettings("virtual", "soft-start")))
    peak = max(result.stats.peak_torque)
    if soft_start == 0:
        assert peak > 20.0  # the ~0.4 mm step between the nominal estimate and the reference's start
    else:
        assert peak < 5.0
