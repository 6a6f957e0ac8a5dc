"""GPC (paper §3.2) with the one-period command delay: the law against independent solutions of its
criterion, its predictions against a simulation of the discrete model, constraints against a
bounded least-squares solver, preview, the friction feedforward against the plant's friction along
the reference, and closed loop on the true plant with the estimator (with and without friction
compensation; without it, bit for bit what the law did before compensation existed)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize
from hypothesis import example, given, settings
from hypothesis import strategies as st

from firmware_model.codec import MessageSet
from firmware_model.estimator import ToolStateEstimator, kalman_gains
from firmware_model.fixed_point import OverflowCounter
from firmware_model.friction import FrictionModel
from firmware_model.laws.gpc import GPC, GPCSettings
from firmware_model.qp import QPInfeasibleError, QPSolver, solve_qp
from redpar_hil.config import ConfigError, deep_merge, load_robot, packaged_toml
from redpar_hil.rig.plant import Plant
from redpar_hil.runners.session import build_firmware, build_law
from redpar_hil.settings import load_run_config, run_config_from_dict
from redpar_hil.trajectory import ArcSegment, MotionLimits, ToolPath, Trajectory, reference_trajectory

ROBOT = load_robot().ideal()
TS = ROBOT.period
MECH = ROBOT.nominal_mechanism()
N = 20
LAM = 1e-11
PLANT_FRICTION = ROBOT.friction  # what the plant uses; the controller is given the same values
FRICTION = FrictionModel(PLANT_FRICTION.viscous, PLANT_FRICTION.coulomb, PLANT_FRICTION.velocity_band)


# ---------------------------------------------------------------------------- independent references


def _continuous_model(x: Sequence[float], v: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """B_c = Mr⁻¹R1ᵀ and d = −Mr⁻¹n straight from the mechanism (numpy solve, not the law's code)."""
    pose = MECH.inverse(x[0], x[1])
    (m11, m12, m22), (n1, n2), _ = MECH.reduced_dynamics(pose, v[0], v[1])
    mr = np.array([[m11, m12], [m12, m22]])
    r1 = np.array(MECH.r1(pose))
    return np.linalg.solve(mr, r1.T), -np.linalg.solve(mr, np.array([n1, n2]))


def _discrete_model(bc: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Zero-order hold by the matrix exponential of the augmented continuous system."""
    m = np.zeros((9, 9))
    m[0:2, 2:4] = np.eye(2)
    m[2:4, 4:8] = bc
    m[2:4, 8] = d
    phi = scipy.linalg.expm(m * TS)
    return phi[0:4, 0:4], phi[0:4, 4:8], phi[0:4, 8]


def _simulate(
    x: Sequence[float],
    v: Sequence[float],
    u_prev: Sequence[float],
    inputs: np.ndarray,
    model: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Positions x(k+2) … x(k+N+1) of the discrete model under u_{k−1} (in flight), then `inputs`."""
    a, b, e = _discrete_model(*_continuous_model(x, v)) if model is None else model
    state = a @ np.array([*x, *v]) + b @ np.asarray(u_prev) + e  # X(k+1)
    out = []
    for u in inputs:
        state = a @ state + b @ u + e
        out.append(state[:2].copy())
    return np.array(out)


def _simulated_prediction(
    x: Sequence[float], v: Sequence[float], u_prev: Sequence[float]
) -> tuple[np.ndarray, np.ndarray]:
    """G and f of x̂ = G·u + f by brute-force simulation: f with zero inputs, column c of G as the
    response to the input sequence with a single 1 at entry c (all 4N+1 runs stepped side by side)."""
    a, b, e = _discrete_model(*_continuous_model(x, v))
    runs = np.hstack((np.zeros((4 * N, 1)), np.eye(4 * N)))  # run 0: zero inputs; run c+1: unit c
    state = (a @ np.array([*x, *v]) + b @ np.asarray(u_prev) + e)[:, None] * np.ones((1, 4 * N + 1))
    out = np.zeros((2 * N, 4 * N + 1))
    for r in range(N):
        state = a @ state + b @ runs[4 * r : 4 * r + 4] + e[:, None]
        out[2 * r : 2 * r + 2] = state[:2]
    f = out[:, 0]
    return out[:, 1:] - f[:, None], f


def _lstsq(g: np.ndarray, f: np.ndarray, w: np.ndarray, lam: float = LAM) -> np.ndarray:
    """Criterion (23) by least squares on the stacked [G; √λI]·u ≈ [w − f; 0]."""
    a = np.vstack((g, math.sqrt(lam) * np.eye(g.shape[1])))
    b = np.concatenate((w - f, np.zeros(g.shape[1])))
    return np.linalg.lstsq(a, b, rcond=None)[0]


def _bounded_lstsq(
    g: np.ndarray,
    f: np.ndarray,
    w: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    center: np.ndarray | None = None,
) -> np.ndarray:
    """min |G·u + f − w|² + λ|u − center|² within bounds, by SciPy's bounded-variable least squares
    (an active-set method unrelated to DAQP), scaled by 1/√λ for conditioning."""
    n = g.shape[1]
    c = np.zeros(n) if center is None else center
    a = np.vstack((g, math.sqrt(LAM) * np.eye(n))) / math.sqrt(LAM)
    b = np.concatenate((w - f, math.sqrt(LAM) * c)) / math.sqrt(LAM)
    res = scipy.optimize.lsq_linear(a, b, bounds=(lo, hi), method="bvls", tol=1e-14, max_iter=5000)
    return res.x


# ---------------------------------------------------------------------------- random cases

_coord = st.floats(-0.06, 0.06)
_speed = st.floats(-0.2, 0.2)
_torque = st.floats(-5.0, 5.0)


def _reference(
    rng: np.random.Generator,
    x: Sequence[float],
    v: Sequence[float],
    rows: int = N + 1,
    wiggle: float = 5e-6,
) -> np.ndarray:
    """Desired positions near a constant-velocity continuation of the state, with some wiggle (m)."""
    t = TS * np.arange(1, rows + 1)[:, None]
    return np.array(x) + t * np.array(v) + rng.normal(0.0, wiggle, (rows, 2))


# ---------------------------------------------------------------------------- the unconstrained law


@settings(max_examples=12, deadline=None)
@given(_coord, _coord, _speed, _speed, st.lists(_torque, min_size=4, max_size=4), st.integers(0, 2**31))
def test_unconstrained_law_is_the_least_squares_solution_of_23(
    x: float, y: float, vx: float, vy: float, u_prev: list[float], seed: int
) -> None:
    gpc = GPC(MECH, GPCSettings(horizon=N, penalization=LAM), TS)
    ref = _reference(np.random.default_rng(seed), (x, y), (vx, vy))
    u = gpc.step((x, y), (vx, vy), u_prev, ref)
    g, f = _simulated_prediction((x, y), (vx, vy), u_prev)
    sol = _lstsq(g, f, ref[1:].ravel())
    scale = max(1.0, float(np.abs(sol).max()))
    assert np.allclose(u, sol[:4], rtol=0, atol=1e-9 * scale)
    assert np.allclose(gpc.last_solution.ravel(), sol, rtol=0, atol=1e-9 * scale)
    # the criterion value it reports is that of (23) at the solution
    j = float(np.sum((g @ sol + f - ref[1:].ravel()) ** 2) + LAM * np.sum(sol**2))
    assert gpc.last_cost == pytest.approx(j, rel=1e-6, abs=1e-20)
    # (25) has no internal-torque part for λ > 0: every u_l is in the range of R1
    r1 = np.array(MECH.r1(MECH.inverse(x, y)))
    proj = r1 @ np.linalg.solve(r1.T @ r1, r1.T)
    assert np.allclose(gpc.last_solution @ proj.T, gpc.last_solution, atol=1e-9 * scale)


@settings(max_examples=10, deadline=None)
@given(_coord, _coord, _speed, _speed, st.lists(_torque, min_size=4, max_size=4), st.integers(0, 2**31))
def test_G_and_f_equal_a_simulation_of_the_discrete_model(
    x: float, y: float, vx: float, vy: float, u_prev: list[float], seed: int
) -> None:
    gpc = GPC(MECH, GPCSettings(horizon=N), TS)
    rng = np.random.default_rng(seed)
    inputs = rng.uniform(-10.0, 10.0, (N, 4))
    g, f = gpc.prediction_matrices((x, y), (vx, vy), u_prev)
    simulated = _simulate((x, y), (vx, vy), u_prev, inputs)
    assert np.allclose(g @ inputs.ravel() + f, simulated.ravel(), rtol=0, atol=1e-13)
    # and the prediction the law reports after a step is the simulation under its own solution
    gpc.step((x, y), (vx, vy), u_prev, _reference(rng, (x, y), (vx, vy)))
    assert np.allclose(
        gpc.last_prediction, _simulate((x, y), (vx, vy), u_prev, gpc.last_solution), rtol=0, atol=1e-13
    )
    # X(k+1): the period already decided by the command in flight
    a, b, e = gpc.discrete_model((x, y), (vx, vy))
    x_next = a @ np.array([x, y, vx, vy]) + b @ np.array(u_prev) + e
    assert np.allclose(gpc.last_state_next, x_next, rtol=0, atol=1e-15)


def test_reference_indexing_and_validation() -> None:
    """Row j of the reference is w(k+1+j); row 0 cannot be influenced and is ignored, so is a row N+1."""
    gpc = GPC(MECH, GPCSettings(horizon=N), TS)
    rng = np.random.default_rng(3)
    x, v, up = (0.01, 0.02), (0.05, -0.02), [0.5, -0.5, 1.0, 0.0]
    ref = _reference(rng, x, v, N + 2)
    u_a = gpc.step(x, v, up, ref[: N + 1])
    changed = ref.copy()
    changed[0] += 1e-3  # w(k+1)
    changed[N + 1] += 1e-3  # w(k+N+2)
    u_b = gpc.step(x, v, up, changed)
    assert u_a == pytest.approx(u_b, abs=1e-12)
    changed[N] += 1e-6  # w(k+N+1), the last one that counts
    assert gpc.step(x, v, up, changed) != pytest.approx(u_a, abs=1e-9)
    for bad in (ref[:N], ref[: N - 1], np.zeros((N + 3, 2)), np.zeros((N + 1, 3))):
        with pytest.raises(ValueError, match="reference must have shape"):
            gpc.step(x, v, up, bad)
    with pytest.raises(ValueError, match="u_prev"):
        gpc.step(x, v, [0.0] * 3, ref[: N + 1])


def test_settings_validation() -> None:
    with pytest.raises(ValueError, match="horizon"):
        GPCSettings(horizon=0)
    with pytest.raises(ValueError, match="penalization"):
        GPCSettings(penalization=0.0)
    with pytest.raises(ValueError, match="anti_backlash_preload"):
        GPCSettings(anti_backlash_preload=50.0)
    with pytest.raises(ValueError, match="precision"):
        GPCSettings(precision="float16")


def test_float32_mode_is_single_precision_and_close() -> None:
    rng = np.random.default_rng(5)
    x, v, up = (0.03, -0.04), (0.1, 0.15), [2.0, -1.0, 0.5, 1.0]
    ref = _reference(rng, x, v)
    u64 = GPC(MECH, GPCSettings(), TS).step(x, v, up, ref)
    g32 = GPC(MECH, GPCSettings(precision="float32"), TS)
    u32 = g32.step(x, v, up, ref)
    assert g32._pt.dtype == np.float32  # the stored factors really are single precision
    assert u32 != u64  # …and rounding happened
    assert np.allclose(u32, u64, rtol=0, atol=2e-4 * max(1.0, max(map(abs, u64))))


# ---------------------------------------------------------------------------- preview


@dataclass
class _LinearMechanism:
    """A mechanism whose model is exactly LTI: constant Mr and R1, no velocity terms.  With it the
    GPC's model is the plant's (the 'perfect linear model')."""

    mr: tuple[float, float, float]
    r1_rows: tuple[tuple[float, float], ...]
    masses: object = True

    def inverse(self, x: float, y: float) -> None:
        return None

    def r1(self, pose: object) -> tuple[tuple[float, float], ...]:
        return self.r1_rows

    def reduced_dynamics(
        self, pose: object, vx: float, vy: float
    ) -> tuple[tuple[float, float, float], tuple[float, float], list[float]]:
        return self.mr, (0.0, 0.0), [0.0] * 4

    def model_terms(
        self, x: float, y: float, vx: float, vy: float, angles: bool = True
    ) -> tuple[None, tuple[float, float, float], tuple[float, float], tuple[tuple[float, float], ...]]:
        return None, self.mr, (0.0, 0.0), self.r1_rows


def _track_step(preview: bool) -> float:
    pose = MECH.inverse(0.0, 0.0)
    (m11, m12, m22), _, _ = MECH.reduced_dynamics(pose, 0.0, 0.0)
    mech = _LinearMechanism((m11, m12, m22), MECH.r1(pose))
    gpc = GPC(mech, GPCSettings(horizon=N), TS)  # type: ignore[arg-type]
    bc, _ = _continuous_model((0.0, 0.0), (0.0, 0.0))
    a, b, _ = _discrete_model(bc, np.zeros(2))
    k0, steps = 40, 120

    def w(k: int) -> np.ndarray:
        return np.array([1e-3, -0.5e-3]) if k >= k0 else np.zeros(2)

    state = np.zeros(4)
    u_prev = np.zeros(4)
    sse = 0.0
    for k in range(steps):
        sse += float(np.sum((state[:2] - w(k)) ** 2))
        ref = np.array([w(k + 1 + j) for j in range(N + 1)]) if preview else np.tile(w(k), (N + 1, 1))
        u = gpc.step(tuple(state[:2]), tuple(state[2:]), list(u_prev), ref)
        state = a @ state + b @ u_prev  # u_{k−1} acts during [t_k, t_{k+1}]
        u_prev = np.array(u)
    assert np.allclose(state[:2], w(steps), atol=1e-9)  # both settle exactly on the target
    return sse


def test_preview_tracks_a_step_better_than_no_preview() -> None:
    with_preview, without = _track_step(True), _track_step(False)
    # measured: the previewed step costs about 8 % of the summed squared error of the unpreviewed one
    assert with_preview < 0.2 * without


# ---------------------------------------------------------------------------- constraints


def _saturating_case(
    rng: np.random.Generator,
) -> tuple[tuple[float, float], tuple[float, float], list[float], np.ndarray]:
    x = tuple(rng.uniform(-0.05, 0.05, 2))
    v = tuple(rng.uniform(-0.1, 0.1, 2))
    up = list(rng.uniform(-5.0, 5.0, 4))
    jump = rng.uniform(-1.0, 1.0, 2)
    jump *= rng.uniform(0.5e-3, 3e-3) / np.linalg.norm(jump)  # a sudden 0.5-3 mm jump of the target
    ref = np.array(x) + TS * np.arange(1, N + 2)[:, None] * np.array(v) + jump
    return x, v, up, ref  # type: ignore[return-value]


@pytest.mark.parametrize("seed", range(8))
def test_constrained_solution_respects_limits_and_is_optimal(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    x, v, up, ref = _saturating_case(rng)
    limit = 40.0
    free = GPC(MECH, GPCSettings(horizon=N), TS)
    free.step(x, v, up, ref)
    assert np.abs(free.last_solution).max() > 1.5 * limit  # the case really saturates
    gpc = GPC(MECH, GPCSettings(horizon=N, constrained=True, torque_limit=limit), TS)
    u = gpc.step(x, v, up, ref)
    sol = gpc.last_solution
    assert gpc.last_qp is not None
    assert np.abs(sol).max() <= limit + 1e-7
    assert u == pytest.approx(list(sol[0]), abs=0)
    g, f = _simulated_prediction(x, v, up)
    ref_sol = _bounded_lstsq(g, f, ref[1:].ravel(), np.full(4 * N, -limit), np.full(4 * N, limit))
    assert np.allclose(sol.ravel(), ref_sol, rtol=0, atol=1e-5)


def test_constrained_equals_unconstrained_when_no_limit_is_active() -> None:
    rng = np.random.default_rng(7)
    for _ in range(5):
        x = tuple(rng.uniform(-0.05, 0.05, 2))
        v = tuple(rng.uniform(-0.1, 0.1, 2))
        up = list(rng.uniform(-2.0, 2.0, 4))
        ref = _reference(rng, x, v)
        free = GPC(MECH, GPCSettings(horizon=N), TS)
        u_free = free.step(x, v, up, ref)
        bounded = GPC(MECH, GPCSettings(horizon=N, constrained=True), TS)
        assert bounded.step(x, v, up, ref) == pytest.approx(u_free, abs=1e-12)
        assert bounded.last_qp is None  # the unconstrained optimum was feasible: no QP needed
        # and the QP itself, with the same data and bounds that do not bind, gives it too
        g, f = _simulated_prediction(x, v, up)
        h = g.T @ g + LAM * np.eye(4 * N)
        res = solve_qp(h / LAM, -g.T @ (ref[1:].ravel() - f) / LAM, -40.0, 40.0)
        assert np.allclose(res.u, free.last_solution.ravel(), rtol=0, atol=1e-6)


@pytest.mark.parametrize("seed", range(4))
def test_anti_backlash_keeps_every_drive_on_its_side(seed: int) -> None:
    rng = np.random.default_rng(200 + seed)
    x = tuple(rng.uniform(-0.05, 0.05, 2))
    v = tuple(rng.uniform(-0.1, 0.1, 2))
    up = list(rng.uniform(-3.0, 3.0, 4))
    ref = _reference(rng, x, v, wiggle=0.5e-6)
    preload = 2.0
    gpc = GPC(MECH, GPCSettings(horizon=N, anti_backlash_preload=preload), TS)
    gpc.step(x, v, up, ref)
    sigma = np.array(gpc.sigma, dtype=float)
    sol = gpc.last_solution
    assert np.all(sol * sigma >= preload - 1e-7)
    assert np.abs(sol).max() <= 40.0 + 1e-7
    # σ is realisable by internal torque alone: a null-space vector of R1ᵀ with all σ_i·z_i > 0
    r1 = np.array(MECH.r1(MECH.inverse(*x)))
    z = scipy.linalg.null_space(r1.T)
    lp = scipy.optimize.linprog(
        np.zeros(2), A_ub=-(sigma[:, None] * z), b_ub=-np.ones(4), bounds=(None, None)
    )
    assert lp.status == 0
    # the penalty centre u_pre is pure internal torque meeting the preload
    u_pre = gpc.last_preload_torque
    assert np.allclose(r1.T @ u_pre, 0.0, atol=1e-9) and np.all(sigma * u_pre >= preload - 1e-9)
    # optimal for the bounded criterion |x̂ − w|² + λ|u − u_pre|² (independent bounded least squares)
    g, f = _simulated_prediction(x, v, up)
    lo = np.tile(np.where(sigma > 0, preload, -40.0), N)
    hi = np.tile(np.where(sigma > 0, 40.0, -preload), N)
    expected = _bounded_lstsq(g, f, ref[1:].ravel(), lo, hi, np.tile(u_pre, N))
    assert np.allclose(sol.ravel(), expected, rtol=0, atol=1e-5)
    # when the motion needs less torque than the preload margin (u_prev = 0, a smooth reference), the
    # preload is pure internal torque: the same predicted motion as without it.  (Only torque on a
    # drive's wrong side beyond u_pre makes the QP trade a little tracking - ~1 µm in the cases above
    # - for the extra internal torque that λ prices; the closed-loop test below measures the effect.)
    smooth = _reference(rng, x, v, wiggle=0.0)
    free = GPC(MECH, GPCSettings(horizon=N), TS)
    free.step(x, v, [0.0] * 4, smooth)
    gpc.step(x, v, [0.0] * 4, smooth)
    assert np.all(gpc.last_solution * sigma >= preload - 1e-7)
    assert np.abs(gpc.last_prediction - free.last_prediction).max() < 1e-8  # m


# ---------------------------------------------------------------------------- the QP wrapper


def test_qp_wrapper_paths_agree_and_infeasibility_is_reported() -> None:
    rng = np.random.default_rng(11)
    n = 12
    m = rng.normal(size=(n, n))
    h = m @ m.T + 0.1 * np.eye(n)
    f = rng.normal(size=n) * 10.0
    a = rng.normal(size=(3, n))
    plain = solve_qp(h, f, -1.0, 1.0, a, -0.5, 0.5)
    ev, vec = np.linalg.eigh(h)
    factor = vec / np.sqrt(ev)  # H⁻¹ = L·Lᵀ
    assert np.allclose(factor @ factor.T, np.linalg.inv(h))
    via_factor = solve_qp(None, f, -1.0, 1.0, a, -0.5, 0.5, hessian_inverse_factor=factor)
    assert np.allclose(plain.u, via_factor.u, atol=1e-9)
    assert plain.objective == pytest.approx(0.5 * plain.u @ h @ plain.u + f @ plain.u)
    assert np.all(np.abs(plain.u) <= 1 + 1e-9) and np.all(np.abs(a @ plain.u) <= 0.5 + 1e-9)
    assert plain.active.any()
    # unconstrained optimum when nothing binds
    loose = solve_qp(h, f, -1e6, 1e6)
    assert np.allclose(loose.u, -np.linalg.solve(h, f), atol=1e-9)
    # a workspace reused over a sequence gives the same answers as one-shot solves
    ws, ws_h, ws_a = QPSolver(), QPSolver(), QPSolver()
    for _ in range(5):
        f2 = f + rng.normal(size=n)
        h2 = h + np.diag(rng.uniform(0.0, 1.0, n))
        one_shot = solve_qp(h, f2, -1.0, 1.0).u
        via_ws = ws.solve(None, f2, -1.0, 1.0, hessian_inverse_factor=factor).u
        assert np.allclose(via_ws, one_shot, atol=1e-9)
        assert np.allclose(ws_h.solve(h2, f2, -1.0, 1.0).u, solve_qp(h2, f2, -1.0, 1.0).u, atol=1e-9)
        assert np.allclose(
            ws_a.solve(h2, f2, -1.0, 1.0, a, -0.5, 0.5).u,
            solve_qp(h2, f2, -1.0, 1.0, a, -0.5, 0.5).u,
            atol=1e-9,
        )
    with pytest.raises(QPInfeasibleError, match="lower bound"):
        solve_qp(h, f, np.full(n, 1.0), np.full(n, 0.5))
    with pytest.raises(QPInfeasibleError, match="infeasible"):  # x0 ≥ 0.8 and x0 + … contradict
        row = np.zeros((2, n))
        row[0, 0] = 1.0
        row[1, 0] = -1.0
        solve_qp(h, f, -1.0, 1.0, row, [0.8, 0.0], [1.0, -0.9])
    with pytest.raises(QPInfeasibleError):
        ws.solve(h, f, -1.0, 1.0, row, [0.8, 0.0], [1.0, -0.9])


# ---------------------------------------------------------------------------- closed loop on the plant


def _circle(speed: float = 0.1, radius: float = 0.02) -> Trajectory:
    arc = ArcSegment.from_start((0.0, 0.0), (radius, 0.0), 2.0 * math.pi)
    return Trajectory.from_path(ToolPath((arc,)), MotionLimits(peak_speed=speed, hold=0.1), TS)


def _closed_loop(
    gpc_settings: GPCSettings, traj: Trajectory, friction: FrictionModel | None = None
) -> dict[str, np.ndarray]:
    """True plant (ideal geometry, with the drives' friction), encoders floored to 2π/655 360 rad,
    nominal forward kinematics, the estimator, the GPC, per-mille torque quantisation, and the
    one-period delay: u_k computed at SYNC k acts during [t_{k+1}, t_{k+2}].  ``friction``: the
    model the estimator and the GPC are given (friction compensation), None without."""
    plant = Plant.from_config(ROBOT)
    est = ToolStateEstimator(MECH, TS, precision=gpc_settings.precision, friction=friction)
    gpc = GPC(MECH, gpc_settings, TS, friction=friction)
    lsb, per_mille = ROBOT.drive.rad_per_increment, ROBOT.drive.nm_per_permille
    limit = ROBOT.drive.limit_permille
    n = gpc_settings.horizon
    in_flight = [0.0] * 4  # u_{k−1}: acts during this period
    acted = [0.0] * 4  # what acted during the period that just ended
    guess = (0.0, 0.0)
    err, cmd, sig = [], [], []
    for k in range(traj.n_samples):
        q = [math.floor(a / lsb) * lsb for a in plant.drive_angles()]
        fk = MECH.forward(q, guess=guess)
        guess = (fk.x, fk.y)
        if k == 0:
            est.reset(guess)
        else:
            est.update(guess, acted)
        u = gpc.step(est.position, est.velocity, in_flight, traj.preview(k, n + 1), accel_bias=est.accel_bias)
        cmd.append(u)
        sig.append(gpc.sigma or (0, 0, 0, 0))
        desired = traj.sample(k)[0]
        err.append(math.hypot(plant.state.x - desired[0], plant.state.y - desired[1]))
        assert err[-1] < 1e-3, f"unstable at k = {k}"
        plant.step(in_flight)
        acted = list(plant.applied)
        in_flight = [max(-limit, min(limit, round(t / per_mille))) * per_mille for t in u]
    return {"error": np.array(err), "torque": np.array(cmd), "sigma": np.array(sig)}


@pytest.fixture(scope="module")
def circle_free() -> dict[str, np.ndarray]:
    return _closed_loop(GPCSettings(), _circle())


def test_closed_loop_tracks_a_circle_within_micrometres(circle_free: dict[str, np.ndarray]) -> None:
    # measured (r = 20 mm, 0.1 m/s): max 7.3 µm - at a Coulomb-friction reversal of a drive, which the
    # controller does not model - RMS 2.5 µm; without friction the max is 6.0 µm (quantisation)
    e = circle_free["error"]
    assert e.max() < 15e-6
    assert float(np.sqrt(np.mean(e**2))) < 4e-6
    assert e[-20:].max() < 5e-6  # settled on the end point


def test_closed_loop_float32_firmware_mode() -> None:
    e = _closed_loop(GPCSettings(precision="float32"), _circle())["error"]
    assert e.max() < 15e-6 and float(np.sqrt(np.mean(e**2))) < 4e-6


# Recorded with the law and estimator as they were before friction compensation existed (commit
# 594ea23), on one machine: max error [m], RMS error [m] and Σ|u| [N·m] of the closed loop below on the
# reference path. Another CPU or numpy/BLAS build rounds the float path differently in the last bits, and
# through the encoder floor and the per-mille rounding such a difference can flip a quantisation step now
# and then (1 ‰ = 0.02 N·m; one increment ≈ 3 µm at the tool). The loop is stable, so flips do not
# accumulate: the figures stay within GOLDEN_TOLERANCE, far below what a change of the law shows (the
# friction compensation below moves them by tens of per cent). Bit-identity is a property of one machine
# and install: the test after this one checks it by running twice.  The float32 figures were recorded
# again when the law's two N-sized products got a defined order (sums over the inner index in sequence,
# the C firmware's loops, instead of BLAS; issue 22): max error unchanged, RMS +0.2 %, Σ|u| −1.3 %
# (5172.07 before) - the float32 law's internal-torque dither of about 1 ‰ on drives 1 and 3, which
# moves nothing; the float64 figures did not move.
_BEFORE_FRICTION_COMPENSATION = {
    "float64": (8.90461270533012e-06, 2.3182392845282672e-06, 5059.822955183681),
    "float32": (8.824844225097646e-06, 2.342296511071184e-06, 5107.358707355568),
}
# (max error, RMS error, Σ|u|): one encoder increment at the tool; 2 % of RMS; 100 flipped ‰ steps of
# Σ|u| ≈ 5000 N·m over 2851 periods × 4 drives.
GOLDEN_TOLERANCE = (3e-6, 0.02 * 2.3e-6, 100 * 0.02)


@pytest.fixture(scope="module")
def reference_runs() -> dict[tuple[str, bool], dict[str, np.ndarray]]:
    traj = reference_trajectory(TS)
    return {
        (p, fr): _closed_loop(GPCSettings(precision=p), traj, FRICTION if fr else None)
        for p in ("float64", "float32")
        for fr in (False, True)
    }


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_closed_loop_reference_path_without_friction_compensation_is_unchanged(
    reference_runs: dict[tuple[str, bool], dict[str, np.ndarray]], precision: str
) -> None:
    """The project's reference path (rounded rectangle, 0.2 m/s, 2 m/s²) with its 1 s hold."""
    run = reference_runs[precision, False]
    e = run["error"]
    assert e.max() < 20e-6 and float(np.sqrt(np.mean(e**2))) < 4e-6
    figures = (float(e.max()), float(np.sqrt(np.mean(e**2))), float(np.abs(run["torque"]).sum()))
    for got, want, tol in zip(
        figures, _BEFORE_FRICTION_COMPENSATION[precision], GOLDEN_TOLERANCE, strict=True
    ):
        assert abs(got - want) <= tol, (figures, _BEFORE_FRICTION_COMPENSATION[precision])


def test_closed_loop_is_bit_identical_when_run_twice(
    reference_runs: dict[tuple[str, bool], dict[str, np.ndarray]],
) -> None:
    """Same machine, same install: the float32 loop (the one most sensitive to vector paths) repeats
    to the last bit."""
    again = _closed_loop(GPCSettings(precision="float32"), reference_trajectory(TS), None)
    first = reference_runs["float32", False]
    for key in ("error", "torque", "sigma"):
        assert np.array_equal(first[key], again[key]), key


def _torque_noise(torque: np.ndarray) -> float:
    """RMS of the command's change from one period to the next (N·m)."""
    return float(np.sqrt(np.mean(np.diff(torque, axis=0) ** 2)))


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_closed_loop_friction_compensation_on_the_reference_path(
    reference_runs: dict[tuple[str, bool], dict[str, np.ndarray]], precision: str
) -> None:
    """The drives' friction in the estimator's prediction and as the law's feedforward: the peaks a
    few ms after each drive reversal are gone, and the slower estimator it permits filters the
    encoder quantisation better - with smoother, smaller torques."""
    before, after = reference_runs[precision, False], reference_runs[precision, True]
    e, e0 = after["error"], before["error"]
    # measured: max 3.0 µm, RMS 1.05 µm (float32 2.7 / 1.06) against 8.9 / 2.3 µm; command change per
    # period 0.27 vs 0.99 N·m RMS, peak command 2.2 vs 3.5 N·m
    assert e.max() < 5e-6 and e.max() < 0.5 * e0.max()
    assert float(np.sqrt(np.mean(e**2))) < 0.6 * float(np.sqrt(np.mean(e0**2)))
    assert _torque_noise(after["torque"]) < 0.5 * _torque_noise(before["torque"])
    assert np.abs(after["torque"]).max() <= np.abs(before["torque"]).max()
    assert e[-20:].max() < 3e-6  # settled on the end point


def test_closed_loop_friction_compensation_on_a_circle(circle_free: dict[str, np.ndarray]) -> None:
    run = _closed_loop(GPCSettings(), _circle(), FRICTION)
    e, e0 = run["error"], circle_free["error"]
    # measured: max 3.0 µm, RMS 1.0 µm against 7.3 / 2.5 µm
    assert e.max() < 5e-6 and e.max() < 0.5 * e0.max()
    assert _torque_noise(run["torque"]) < 0.5 * _torque_noise(circle_free["torque"])


def test_closed_loop_friction_compensation_with_limits_and_preload() -> None:
    """The limits and the backlash side are on the command (net torque + feedforward)."""
    limited = _closed_loop(GPCSettings(constrained=True, torque_limit=1.5), _circle(), FRICTION)
    assert np.abs(limited["torque"]).max() <= 1.5 + 1e-7
    preload = 1.0
    run = _closed_loop(GPCSettings(anti_backlash_preload=preload), _circle(), FRICTION)
    sigma = run["sigma"].astype(float)
    assert np.all(sigma == sigma[0]) and np.all(run["torque"] * sigma >= preload - 1e-7)
    # measured: max 2.7 µm (without friction compensation 8.6 µm)
    assert run["error"].max() < 5e-6


def test_closed_loop_anti_backlash(circle_free: dict[str, np.ndarray]) -> None:
    preload = 1.0
    run = _closed_loop(GPCSettings(anti_backlash_preload=preload), _circle())
    sigma = run["sigma"].astype(float)
    assert np.all(sigma == sigma[0]) and np.all(sigma[0] != 0)  # one pattern along the whole path
    assert np.all(run["torque"] * sigma >= preload - 1e-7)  # every drive, every period
    e, e_free = run["error"], circle_free["error"]
    # measured: max 8.6 vs 7.3 µm, RMS 2.39 vs 2.46 µm (3 N·m preload: 7.7 µm, 2.44 µm)
    assert e.max() < 2.0 * e_free.max()
    assert np.sqrt(np.mean(e**2)) < 1.5 * np.sqrt(np.mean(e_free**2))


# ---------------------------------------------------------------------------- friction compensation


def _plant_friction(w: np.ndarray) -> np.ndarray:
    """The plant's formula (redpar_hil/rig/plant.py) with the plant's parameters, elementwise."""
    fr = PLANT_FRICTION
    return fr.viscous * w + fr.coulomb * np.tanh(w / fr.velocity_band)


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_friction_feedforward_is_the_plants_friction_along_the_reference(precision: str) -> None:
    """The feedforward of u_k is the mean friction over [t_{k+1}, t_{k+2}], the period u_k acts in.
    Independent reference: the trajectory's own velocities at t_{k+1}, t_{k+2} (not differences of
    previewed positions), the exact joint rates at the reference's poses (not R1 at the estimate),
    and the plant's tanh formula integrated numerically over the linear rate between them."""
    gpc = GPC(MECH, GPCSettings(precision=precision), TS, friction=FRICTION)
    traj = reference_trajectory(TS)
    s = np.linspace(0.0, 1.0, 801)
    errors = []
    for k in range(traj.n_samples - N - 2):
        p, v, _ = traj.sample(k)
        gpc.step(p, v, [0.0] * 4, traj.preview(k, N + 1))
        ends = [
            np.array(MECH.joint_rates(MECH.inverse(*traj.sample(j)[0]), *traj.sample(j)[1])[0])
            for j in (k + 1, k + 2)
        ]
        rates = ends[0][None, :] + (ends[1] - ends[0])[None, :] * s[:, None]
        expected = np.trapezoid(_plant_friction(rates), s, axis=0)
        errors.append(np.abs(np.array(gpc.last_friction_torque) - expected).max())
    errors = np.array(errors)
    # measured: max 0.041 N·m, at the slow reversals (the joint rate lingers in the Coulomb band for
    # ~20 periods there, and R1 of the pose at t_k misjudges the rate at t_{k+1.5} by ~1e-3 rad/s);
    # median 7e-5 N·m.  Uncompensated, the error would be the whole friction: 0.3 N·m and more.
    assert errors.max() < 0.05
    assert np.median(errors) < 1e-3
    assert np.mean(errors) < 0.01


@settings(max_examples=8, deadline=None)
@given(_coord, _coord, _speed, _speed, st.lists(_torque, min_size=4, max_size=4), st.integers(0, 2**31))
# slow previewed motion, whose rows' wiggle makes the mean velocity over [t_{k+1}, t_{k+2}] -1.3 mm/s
# in x and over the next period +17 mm/s: the test once took the next period's (rows 2 - 1) and failed
@example(x=0.0, y=0.0, vx=0.0078125, vy=0.0, u_prev=[0.0] * 4, seed=195)
def test_friction_compensation_is_a_feedforward_on_the_net_torque(
    x: float, y: float, vx: float, vy: float, u_prev: list[float], seed: int
) -> None:
    """With a FrictionModel the law is the law without one, fed the in-flight command net of the
    feedforward it carried (the delay bookkeeping: u_{k−1} acts during [t_k, t_{k+1}], minus the
    friction expected then), with this period's feedforward added to its result; and each drive's
    feedforward has the sign of its joint rate over [t_{k+1}, t_{k+2}], the period u_k acts in."""
    rng = np.random.default_rng(seed)
    ref0, ref1 = _reference(rng, (x, y), (vx, vy)), _reference(rng, (x, y), (vx, vy))
    comp = GPC(MECH, GPCSettings(), TS, friction=FRICTION)
    plain = GPC(MECH, GPCSettings(), TS)
    first = comp.step((x, y), (vx, vy), [0.0] * 4, ref0)  # after reset: nothing in flight
    ff0 = np.array(comp.last_friction_torque)
    assert np.allclose(first, np.array(plain.step((x, y), (vx, vy), [0.0] * 4, ref0)) + ff0, atol=1e-12)
    u = comp.step((x, y), (vx, vy), u_prev, ref1)
    ff1 = np.array(comp.last_friction_torque)
    u_net = plain.step((x, y), (vx, vy), list(np.array(u_prev) - ff0), ref1)
    assert np.allclose(u, np.array(u_net) + ff1, rtol=0, atol=1e-12)
    assert np.allclose(comp.last_solution, plain.last_solution + ff1, atol=1e-12)
    assert np.allclose(comp.last_prediction, plain.last_prediction, atol=1e-15)
    assert comp.last_cost == pytest.approx(plain.last_cost, rel=1e-9, abs=1e-20)
    # The feedforward is the mean friction over a joint rate ramping linearly from w0 to w1; friction
    # is odd and increasing in the rate, so that mean (F(w1) − F(w0))/(w1 − w0), F even, has the sign
    # of w0 + w1: of the mean joint rate over the period u_k acts in, R1·(w(k+2) − w(k+1))/Ts = R1 ·
    # (ref[1] − ref[0])/Ts.  Exact, whatever the ramp's slope; 1e-6 rad/s is far above the rounding
    # of the law's log-cosh difference (~1e-14 of the rate band).
    rates = np.array(MECH.r1(MECH.inverse(x, y))) @ ((ref1[1] - ref1[0]) / TS)
    moving = np.abs(rates) > 1e-6
    assert np.all(np.sign(ff1[moving]) == np.sign(rates[moving]))
    comp.reset()
    assert comp.last_friction_torque is None
    assert comp.step((x, y), (vx, vy), [0.0] * 4, ref0) == pytest.approx(first, abs=0)


@pytest.mark.parametrize("seed", range(3))
def test_constrained_friction_compensation_is_optimal_for_the_shifted_bounds(seed: int) -> None:
    """Torque limits bind on the command: the net torques the QP chooses are the bounded least-squares
    optimum within [−limit − ff, limit − ff] (an independent BVLS solve)."""
    rng = np.random.default_rng(100 + seed)
    x, v, up, ref = _saturating_case(rng)
    limit = 40.0
    gpc = GPC(MECH, GPCSettings(horizon=N, constrained=True, torque_limit=limit), TS, friction=FRICTION)
    u = gpc.step(x, v, up, ref)  # nothing in flight carries a feedforward after reset: up is net
    ff = np.array(gpc.last_friction_torque)
    assert gpc.last_qp is not None and np.abs(gpc.last_solution).max() <= limit + 1e-7
    assert u == pytest.approx(list(gpc.last_solution[0]), abs=1e-12)
    g, f = _simulated_prediction(x, v, up)
    lo, hi = np.tile(-limit - ff, N), np.tile(limit - ff, N)
    expected = _bounded_lstsq(g, f, ref[1:].ravel(), lo, hi)
    assert np.allclose((gpc.last_solution - ff).ravel(), expected, rtol=0, atol=1e-5)


# ---------------------------------------------------------------------------- configuration


def _gpc_config(**gpc: object) -> object:
    data = deep_merge(packaged_toml("controllers.toml"), {"controller": {"law": "gpc", "gpc": gpc}})
    return run_config_from_dict(data, "test.toml")


def test_friction_compensation_setting_wires_law_and_estimator() -> None:
    on = load_run_config().with_law("gpc")
    off = _gpc_config(friction_compensation=False)
    assert on.gpc.friction_compensation and not off.gpc.friction_compensation  # shipped: on
    messages = MessageSet.load()
    traj = reference_trajectory(TS)
    fw_on, fw_off = build_firmware(on, messages, traj), build_firmware(off, messages, traj)
    # on: law and estimator get the robot's [drive] friction (the values the plant uses)
    assert fw_on.law.gpc.friction == FRICTION and fw_on.estimator.friction == FRICTION
    # off: neither has a friction model, and the estimator's gains are the ones it always had
    assert fw_off.law.gpc.friction is None and fw_off.estimator.friction is None
    assert fw_off.estimator.gains == kalman_gains(TS, 1e-6, 0.2, 0.2)
    # the other laws never get it, whatever the setting
    assert build_law(on.with_law("decentralized"), OverflowCounter()).name == "decentralized"
    assert build_firmware(on.with_law("centralized"), messages, traj).estimator.friction is None
    with pytest.raises(ConfigError, match="friction_compensation"):
        _gpc_config(friction_compensation="yes")
    with pytest.raises(ConfigError, match="friction_compensation"):
        _gpc_config(friction_compensation=1)


def test_full_loop_friction_compensation_on_and_off() -> None:
    """Through the whole wire (lockstep, fixed-point firmware on the virtual CAN bus, ideal geometry):
    the shipped setting against friction_compensation = false."""
    from redpar_hil.runners.run import RunOptions, run
    from redpar_hil.wire.bus import BusSettings

    results = {}
    for on in (True, False):
        cfg = _gpc_config(friction_compensation=on)
        cfg = replace(cfg, robot=cfg.robot.ideal(), arithmetic="fixed")
        res = run(cfg, RunOptions(mode="lockstep", bus=BusSettings("virtual", f"test-gpc-friction-{on}")))
        assert res.ended_by == "completed"
        results[on] = res.stats
    # measured: max 3.0 vs 10.4 µm, RMS 1.0 vs 2.3 µm, peak torque 2.1 vs 3.5 N·m
    assert results[True].max_error < 5e-6
    assert results[True].max_error < 0.5 * results[False].max_error
    assert max(results[True].peak_torque) <= max(results[False].peak_torque)
