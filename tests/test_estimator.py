"""The model-based tool state estimate against the true plant (ideal geometry, quantised encoders)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_model.estimator import ToolStateEstimator, kalman_gains
from redpar_hil.config import load_robot
from redpar_hil.rig.plant import Plant
from redpar_hil.trajectory import reference_trajectory

ROBOT = load_robot().ideal()
TS = ROBOT.period
MECH = ROBOT.nominal_mechanism()
LSB = ROBOT.drive.rad_per_increment  # 2π/655 360 rad at the arm
TRAJ = reference_trajectory(TS)


def _drive(plant: Plant, k: int) -> list[float]:
    """Test-only motion source: computed torque + PD on the *true* state along the reference path,
    so the motion is smooth and has nothing to do with the estimator."""
    s = plant.state
    pd, vd, ad = TRAJ.sample(k)
    ax = ad[0] + 900.0 * (pd[0] - s.x) + 60.0 * (vd[0] - s.vx)
    ay = ad[1] + 900.0 * (pd[1] - s.y) + 60.0 * (vd[1] - s.vy)
    pose = MECH.inverse(s.x, s.y)
    (m11, m12, m22), (n1, n2), _ = MECH.reduced_dynamics(pose, s.vx, s.vy)
    force = np.array([m11 * ax + m12 * ay + n1, m12 * ax + m22 * ay + n2])
    r1 = np.array(MECH.r1(pose))
    return list(r1 @ np.linalg.solve(r1.T @ r1, force))


def _run(n: int, precision: str = "float64") -> dict[str, np.ndarray]:
    """Drive the plant, feed the estimator the forward kinematics of floor-quantised encoder angles
    and the torque that acted during the period just ended; collect errors against the truth."""
    plant = Plant.from_config(ROBOT)
    est = ToolStateEstimator(MECH, TS, precision=precision)
    prev_meas: tuple[float, float] | None = None
    acted = [0.0] * 4
    out: dict[str, list[float]] = {"v_est": [], "v_bd": [], "p_est": [], "p_meas": []}
    for k in range(n):
        q = [math.floor(a / LSB) * LSB for a in plant.drive_angles()]
        fk = MECH.forward(q, guess=prev_meas or (0.0, 0.0))
        meas = (fk.x, fk.y)
        if k == 0:
            est.reset(meas)
        else:
            x, y, vx, vy = est.update(meas, acted)
            s = plant.state
            if k > 50:  # after the start-up transient
                out["v_est"].append(math.hypot(vx - s.vx, vy - s.vy))
                out["v_bd"].append(math.hypot((meas[0] - prev_meas[0]) / TS - s.vx,
                                              (meas[1] - prev_meas[1]) / TS - s.vy))
                out["p_est"].append(math.hypot(x - s.x, y - s.y))
                out["p_meas"].append(math.hypot(meas[0] - s.x, meas[1] - s.y))
        prev_meas = meas
        plant.step(_drive(plant, k))
        acted = list(plant.applied)
    return {key: np.array(v) for key, v in out.items()}


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(a * a)))


@pytest.fixture(scope="module")
def run64() -> dict[str, np.ndarray]:
    return _run(700)


def test_velocity_error_far_below_backward_difference(run64: dict[str, np.ndarray]) -> None:
    # measured: estimate 0.40 mm/s RMS (1.03 max), backward difference 1.36 mm/s RMS (3.37 max)
    rms_est, rms_bd = _rms(run64["v_est"]), _rms(run64["v_bd"])
    assert rms_bd > 0.8e-3  # the quantisation really is there
    assert rms_est < 0.35 * rms_bd
    assert run64["v_est"].max() < 0.4 * run64["v_bd"].max()


def test_position_estimate_no_worse_than_the_measurement(run64: dict[str, np.ndarray]) -> None:
    # the plant has unmodelled Coulomb/viscous friction: the bias state absorbs it, no offset remains
    assert _rms(run64["p_est"]) < _rms(run64["p_meas"])
    assert run64["p_est"].max() < 5e-6


def test_float32_mode_rounds_and_agrees() -> None:
    est = ToolStateEstimator(MECH, TS, precision="float32")
    est.reset((0.01, -0.02))
    est.update((0.01 + 1e-6, -0.02), [1.0, -0.5, 0.25, 2.0])
    assert isinstance(est.x, np.float32) and isinstance(est.vx, np.float32)
    run32 = _run(300, "float32")
    run_64 = _run(300, "float64")
    # single precision changes the velocity estimate by far less than its own error
    assert abs(_rms(run32["v_est"]) - _rms(run_64["v_est"])) < 0.05 * _rms(run_64["v_est"])
    assert _rms(run32["v_est"]) < 0.35 * _rms(run32["v_bd"])


def test_prediction_is_the_zoh_step_of_the_nominal_model() -> None:
    """Without a residual (measurement = prediction) the update is the model step exactly."""
    est = ToolStateEstimator(MECH, TS)
    est.reset((0.02, 0.01), (0.1, -0.05))
    tau = [1.0, -2.0, 0.5, 1.5]
    ax, ay = MECH.accel_ode(0.02, 0.01, 0.1, -0.05, tau)
    px, py = 0.02 + TS * 0.1 + 0.5 * TS * TS * ax, 0.01 - TS * 0.05 + 0.5 * TS * TS * ay
    x, y, vx, vy = est.update((px, py), tau)
    assert (x, y) == pytest.approx((px, py), abs=1e-15)
    assert (vx, vy) == pytest.approx((0.1 + TS * ax, -0.05 + TS * ay), abs=1e-13)
    assert est.residual == pytest.approx((0.0, 0.0), abs=1e-15)


def test_bias_converges_to_a_constant_model_error() -> None:
    """A constant unmodelled acceleration (here: the model is told the wrong torque) is learnt."""
    est = ToolStateEstimator(MECH, TS)
    est.reset((0.0, 0.0))
    x, y, vx, vy = 0.0, 0.0, 0.0, 0.0
    tau_true = [0.1, 0.1, -0.05, 0.05]
    for _ in range(400):
        ax, ay = MECH.accel_ode(x, y, vx, vy, tau_true)
        x, y = x + TS * vx + 0.5 * TS * TS * ax, y + TS * vy + 0.5 * TS * TS * ay
        vx, vy = vx + TS * ax, vy + TS * ay
        est.update((x, y), [0.0, 0.0, 0.0, 0.0])  # the estimator believes nothing acts
    ax, ay = MECH.accel_ode(x, y, vx, vy, tau_true)
    a0x, a0y = MECH.accel_ode(x, y, vx, vy, [0.0] * 4)
    assert math.hypot(ax - a0x, ay - a0y) > 0.02  # a real bias to learn
    assert est.accel_bias == pytest.approx((ax - a0x, ay - a0y), rel=0.01, abs=1e-4)
    assert est.velocity == pytest.approx((vx, vy), abs=1e-6)


def test_gains_without_bias_are_kalatas_alpha_beta() -> None:
    """The Riccati iteration reproduces the closed-form α-β filter (Kalata 1984)."""
    sigma_v, sigma_a = 1e-6, 0.5
    lam = sigma_a * TS * TS / sigma_v  # tracking index
    r = (4.0 + lam - math.sqrt(8.0 * lam + lam * lam)) / 4.0
    alpha = 1.0 - r * r
    beta = 2.0 * (2.0 - alpha) - 4.0 * math.sqrt(1.0 - alpha)
    kx, kv, kb = kalman_gains(TS, sigma_v, sigma_a, None)
    assert (kx, kv * TS, kb) == pytest.approx((alpha, beta, 0.0), rel=1e-9)


def test_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="precision"):
        ToolStateEstimator(MECH, TS, precision="float16")
    with pytest.raises(ValueError, match="period"):
        ToolStateEstimator(MECH, 0.0)
    with pytest.raises(ValueError, match="noise"):
        kalman_gains(TS, 0.0, 0.1, None)
