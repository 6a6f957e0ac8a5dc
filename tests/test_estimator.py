"""The model-based tool state estimate against the true plant (ideal geometry, quantised encoders),
and the drives' friction model it (and the GPC) can be given, against the plant's friction."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.integrate

from firmware_model.estimator import (
    NOISE_WITH_FRICTION_MODEL,
    NOISE_WITHOUT_FRICTION_MODEL,
    ToolStateEstimator,
    kalman_gains,
)
from firmware_model.friction import FrictionModel
from redpar_hil.config import load_robot
from redpar_hil.rig.plant import Plant
from redpar_hil.trajectory import reference_trajectory

ROBOT = load_robot().ideal()
TS = ROBOT.period
MECH = ROBOT.nominal_mechanism()
LSB = ROBOT.drive.rad_per_increment  # 2π/655 360 rad at the arm
TRAJ = reference_trajectory(TS)
PLANT_FRICTION = ROBOT.friction  # what the plant uses (redpar_hil.config.Friction)
FRICTION = FrictionModel(PLANT_FRICTION.viscous, PLANT_FRICTION.coulomb, PLANT_FRICTION.velocity_band)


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


def _run(n: int, precision: str = "float64", friction: FrictionModel | None = None) -> dict[str, np.ndarray]:
    """Drive the plant, feed the estimator the forward kinematics of floor-quantised encoder angles
    and the torque that acted during the period just ended; collect errors against the truth."""
    plant = Plant.from_config(ROBOT)
    est = ToolStateEstimator(MECH, TS, precision=precision, friction=friction)
    prev_meas: tuple[float, float] | None = None
    acted = [0.0] * 4
    out: dict[str, list[float]] = {"v_est": [], "v_bd": [], "p_est": [], "p_meas": [], "bias": []}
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
                out["v_bd"].append(
                    math.hypot((meas[0] - prev_meas[0]) / TS - s.vx, (meas[1] - prev_meas[1]) / TS - s.vy)
                )
                out["p_est"].append(math.hypot(x - s.x, y - s.y))
                out["p_meas"].append(math.hypot(meas[0] - s.x, meas[1] - s.y))
                out["bias"].append(math.hypot(*est.accel_bias))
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


# ---------------------------------------------------------------------------- the friction model


def _plant_friction(w: float) -> float:
    """The plant's formula (redpar_hil/rig/plant.py), with the plant's own parameters."""
    fr = PLANT_FRICTION
    return fr.viscous * w + fr.coulomb * math.tanh(w / fr.velocity_band)


def test_friction_mean_is_the_plants_friction_averaged_over_a_linear_rate() -> None:
    rng = np.random.default_rng(17)
    band = PLANT_FRICTION.velocity_band
    ev32 = FRICTION.evaluator("float32")
    cases = [
        (0.5, 0.52),
        (-0.3, -0.29),
        (0.0, 0.0),
        (0.02, -0.03),
        (-band, band),
        (1e-4, 1e-4 + 1e-9),
        (0.001, 0.0012),
        (5.0, 5.0),
        (-0.195, -0.21),
    ]  # saturated, reversing, narrow, at rest
    for _ in range(300):
        c = rng.normal(0.0, 3 * band)
        d = rng.normal(0.0, 2 * band) * rng.choice([1.0, 1e-2, 1e-5])
        cases.append((c - d, c + d))
    worst64 = worst32 = 0.0
    for w0, w1 in cases:
        ref = scipy.integrate.quad(
            lambda s, w0=w0, w1=w1: _plant_friction(w0 + (w1 - w0) * s), 0.0, 1.0, epsabs=1e-12, limit=200
        )[0]
        worst64 = max(worst64, abs(FRICTION.mean_torque(w0, w1) - ref))
        worst32 = max(worst32, abs(float(ev32(np.float32(w0), np.float32(w1))) - ref))
    # measured: 2.4e-5 N·m (the midpoint-tanh branch for |Δq̇| < 0.05 β), float32 the same
    assert worst64 < 1e-4 * PLANT_FRICTION.coulomb * 3
    assert worst32 < 1e-4 * PLANT_FRICTION.coulomb * 3
    assert FRICTION.torque(0.4) == pytest.approx(_plant_friction(0.4), abs=1e-15)
    assert FRICTION.mean_torques([0.5, -0.5], [0.5, -0.5]) == pytest.approx(
        [_plant_friction(0.5), _plant_friction(-0.5)], abs=1e-15
    )


def test_friction_model_rejects_bad_parameters() -> None:
    for kw in ({"viscous": -0.1}, {"coulomb": math.nan}, {"velocity_band": 0.0}, {"velocity_band": -1.0}):
        args = {"viscous": 0.05, "coulomb": 0.3, "velocity_band": 0.01} | kw
        with pytest.raises(ValueError, match=next(iter(kw))):
            FrictionModel(**args)
    with pytest.raises(ValueError, match="precision"):
        FRICTION.evaluator("float16")


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_friction_compensated_prediction_against_the_plant(precision: str) -> None:
    """One period at a time along the reference path: the estimator, put on the plant's true state,
    predicts where the plant (its own RK4 code and friction formula) will be after the period."""
    plant = Plant.from_config(ROBOT)
    with_model = ToolStateEstimator(MECH, TS, precision=precision, friction=FRICTION)
    without = ToolStateEstimator(MECH, TS, precision=precision)
    err: dict[str, list[float]] = {"with": [], "without": [], "with_rev": [], "without_rev": []}
    for k in range(TRAJ.n_samples - 300):  # the path (and a little of the hold)
        s = plant.state
        tau = _drive(plant, k)
        rates0 = plant.drive_rates()
        for est in (with_model, without):
            est.x, est.y, est.vx, est.vy = (est._s(v) for v in (s.x, s.y, s.vx, s.vy))
        pred = {"with": with_model.predict(tau), "without": without.predict(tau)}
        plant.step(tau)
        s = plant.state
        reversing = any(a * b <= 0 for a, b in zip(rates0, plant.drive_rates(), strict=True))
        for key, p in pred.items():
            e = math.hypot(p[0] - s.x, p[1] - s.y)
            err[key].append(e)
            if reversing:
                err[key + "_rev"].append(e)
    e = {key: np.array(v) for key, v in err.items()}
    assert len(e["with_rev"]) >= 8  # the path does reverse drives (21 such periods)
    # measured: RMS 1.1e-8 vs 1.0e-6 m, max 1.1e-7 vs 1.3e-6 m (the max at a reversal, where the
    # friction's own damping bends the joint rate away from the linear ramp the model averages over)
    assert _rms(e["with"]) < 0.03 * _rms(e["without"])
    assert e["with"].max() < 0.15 * e["without"].max()
    assert e["with_rev"].max() < 0.15 * e["without_rev"].max()
    assert e["with"].max() < 2e-7


def test_bias_stays_near_zero_when_friction_is_compensated() -> None:
    """With the drives' friction in the prediction the bias state has next to nothing left to learn
    (ideal geometry, no friction mismatch), and the slower default filter it permits more than
    halves the velocity error."""
    run = _run(TRAJ.n_samples, friction=FRICTION)
    plain = _run(TRAJ.n_samples)
    # measured: bias RMS 0.0064 vs 0.48 m/s², max 0.018 vs 0.79; velocity error RMS 0.15 vs 0.40 mm/s
    assert _rms(run["bias"]) < 0.05 * _rms(plain["bias"])
    assert run["bias"].max() < 0.05
    assert _rms(run["v_est"]) < 0.5 * _rms(plain["v_est"])
    assert _rms(run["p_est"]) < _rms(run["p_meas"]) and run["p_est"].max() < 5e-6


def test_default_noise_follows_the_friction_model() -> None:
    plain = ToolStateEstimator(MECH, TS)
    modelled = ToolStateEstimator(MECH, TS, friction=FRICTION)
    assert (plain.accel_noise, plain.bias_noise) == NOISE_WITHOUT_FRICTION_MODEL == (0.2, 0.2)
    assert plain.gains == kalman_gains(TS, 1e-6, 0.2, 0.2)  # as before friction models existed
    assert (modelled.accel_noise, modelled.bias_noise) == NOISE_WITH_FRICTION_MODEL
    assert modelled.gains == kalman_gains(TS, 1e-6, *NOISE_WITH_FRICTION_MODEL)
    assert modelled.gains[2] < 0.2 * plain.gains[2]  # a much slower bias
    explicit = ToolStateEstimator(MECH, TS, friction=FRICTION, accel_noise=0.2, bias_noise=0.2)
    assert explicit.gains == plain.gains
    no_bias = ToolStateEstimator(MECH, TS, bias=False)
    assert no_bias.bias_noise is None and no_bias.gains == kalman_gains(TS, 1e-6, 0.2, None)
    # without a friction model the prediction is the nominal one exactly (no friction terms at all)
    plain.reset((0.02, 0.01), (0.1, -0.05))
    modelled.reset((0.02, 0.01), (0.1, -0.05))
    tau = [1.0, -2.0, 0.5, 1.5]
    ax, ay = MECH.accel_ode(0.02, 0.01, 0.1, -0.05, tau)
    assert plain.predict(tau)[2:] == pytest.approx((0.1 + TS * ax, -0.05 + TS * ay), abs=1e-13)
    assert modelled.predict(tau)[2] != pytest.approx(0.1 + TS * ax, abs=1e-6)  # friction acts
