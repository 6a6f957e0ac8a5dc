"""Kinematics and dynamics of the mechanism, checked against independent computations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_model.mechanism import Mechanism, WorkspaceError
from firmware_model.projection import unproductive
from redpar_hil.config import Inaccuracy, load_robot

ROBOT = load_robot()
NOMINAL = ROBOT.nominal_mechanism()
TRUE = ROBOT.true_mechanism()
GRID = [(x, y) for x in np.linspace(-0.08, 0.08, 5) for y in np.linspace(-0.08, 0.08, 5)]


def test_reference_branch_at_origin() -> None:
    pose = NOMINAL.inverse(0.0, 0.0)
    assert np.allclose(pose.q1, (math.pi / 2, math.pi, -math.pi / 2, 0.0), atol=1e-12)


@pytest.mark.parametrize("mech", [NOMINAL, TRUE], ids=["nominal", "true"])
@pytest.mark.parametrize("point", GRID)
def test_null_space_basis_and_r1_against_finite_differences(mech: Mechanism, point) -> None:
    x, y = point
    pose = mech.inverse(x, y)
    r = mech.null_space_basis(pose)
    assert np.abs(mech.constraint_jacobian(pose) @ r).max() < 1e-12
    assert np.array_equal(r[:2], np.eye(2))
    h = 1e-6
    fd = np.empty((4, 2))
    for j, (dx, dy) in enumerate(((h, 0.0), (0.0, h))):
        qp = np.array(mech.inverse(x + dx, y + dy).q1)
        qm = np.array(mech.inverse(x - dx, y - dy).q1)
        fd[:, j] = (qp - qm) / (2 * h)
    r1 = np.array(mech.r1(pose))
    assert np.abs(r1 - fd).max() / np.abs(r1).max() < 1e-6


@pytest.mark.parametrize("point", GRID)
def test_forward_inverts_inverse_on_nominal_geometry(point) -> None:
    pose = NOMINAL.inverse(*point)
    fwd = NOMINAL.forward(pose.q1, guess=(0.0, 0.0))
    assert math.hypot(fwd.x - point[0], fwd.y - point[1]) < 1e-9
    assert fwd.residual_norm < 1e-12


def test_forward_residual_shows_the_inaccuracy_and_grows_with_it() -> None:
    residuals = []
    for tol in (1e-4, 5e-4, 2e-3):
        true = ROBOT.with_inaccuracy(tol, seed=7).true_mechanism()
        q1 = true.inverse(0.03, -0.02).q1
        residuals.append(NOMINAL.forward(q1).residual_norm)
    assert residuals[0] > 1e-6
    assert residuals[0] < residuals[1] < residuals[2]


def test_r_dot_against_finite_differences_along_a_motion() -> None:
    x, y, vx, vy = 0.02, -0.01, 0.15, -0.1
    h = 1e-6
    pose = NOMINAL.inverse(x, y)
    rp = NOMINAL.null_space_basis(NOMINAL.inverse(x + h * vx, y + h * vy))
    rm = NOMINAL.null_space_basis(NOMINAL.inverse(x - h * vx, y - h * vy))
    rdot_v_fd = (rp - rm) / (2 * h) @ np.array([vx, vy])
    assert np.allclose(NOMINAL.r_dot_times_v(pose, vx, vy), rdot_v_fd, rtol=1e-5, atol=1e-9)


def test_unreachable_and_singular_points_raise_clear_errors() -> None:
    with pytest.raises(WorkspaceError, match=r"out of reach of arm \d.*reachable range"):
        NOMINAL.inverse(0.5, 0.5)
    with pytest.raises(WorkspaceError, match=r"singularity of arm \d.*margin"):
        NOMINAL.inverse(0.123, 0.123)
    assert NOMINAL.check_workspace(0.0, 0.0) == pytest.approx(1.0)


@pytest.mark.parametrize("seed", range(8))
def test_ode_and_dae_give_the_same_accelerations(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(-0.08, 0.08, 2)
    vx, vy = rng.uniform(-0.3, 0.3, 2)
    tau = rng.uniform(-20, 20, 4)
    ax, ay = TRUE.accel_ode(x, y, vx, vy, tau)
    sdd, lam = TRUE.accel_dae(x, y, vx, vy, tau)
    assert np.allclose(sdd[:2], (ax, ay), rtol=1e-9, atol=1e-9)
    pose = TRUE.inverse(x, y)
    expected = TRUE.null_space_basis(pose) @ np.array([ax, ay]) + TRUE.r_dot_times_v(pose, vx, vy)
    assert np.allclose(sdd, expected, rtol=1e-8, atol=1e-8)
    assert np.linalg.norm(lam) > 0


def test_null_space_torques_move_nothing_but_stress_the_structure() -> None:
    x, y = 0.03, 0.02
    pose = TRUE.inverse(x, y)
    r1 = np.array(TRUE.r1(pose))
    _, _, vt = np.linalg.svd(r1.T)
    tau = 10.0 * vt[2]  # a vector in the null space of A = R1ᵀ
    assert np.allclose(TRUE.accel_ode(x, y, 0.0, 0.0, tau), (0.0, 0.0), atol=1e-12)
    sdd, lam = TRUE.accel_dae(x, y, 0.0, 0.0, tau)
    assert np.abs(sdd).max() < 1e-10
    assert np.linalg.norm(lam) > 1.0
    assert np.allclose(unproductive(TRUE.r1(pose), tau), tau, atol=1e-12)


def test_internal_torque_is_the_orthogonal_null_space_part() -> None:
    pose = TRUE.inverse(-0.02, 0.05)
    r1 = np.array(TRUE.r1(pose))
    tau = np.array([3.0, -1.0, 2.0, 0.5])
    tint = np.array(unproductive(TRUE.r1(pose), tau))
    assert np.allclose(r1.T @ tint, 0.0, atol=1e-12)
    assert abs(tint @ (tau - tint)) < 1e-10


def test_mass_matrix_is_symmetric_positive_definite_and_reduced_form_matches() -> None:
    pose = TRUE.inverse(0.05, -0.06)
    m = TRUE.mass_matrix(pose)
    assert np.allclose(m, m.T)
    assert np.linalg.eigvalsh(m).min() > 0
    r = TRUE.null_space_basis(pose)
    (m11, m12, m22), _, _ = TRUE.reduced_dynamics(pose, 0.0, 0.0)
    assert np.allclose(r.T @ m @ r, [[m11, m12], [m12, m22]], rtol=1e-12)


def test_ideal_inaccuracy_reproduces_the_nominal_geometry() -> None:
    assert Inaccuracy("ideal").apply(ROBOT.nominal) == ROBOT.nominal
    assert ROBOT.true_geometry != ROBOT.nominal


@pytest.mark.parametrize("seed", range(8))
def test_fused_dynamics_terms_match_the_pose_path(seed: int) -> None:
    """dynamics_terms (rotation, no Pose) = reduced_dynamics + r1 of inverse(), to rounding."""
    rng = np.random.default_rng(100 + seed)
    for mech in (NOMINAL, TRUE):
        x, y = rng.uniform(-0.08, 0.08, 2)
        vx, vy = rng.uniform(-0.3, 0.3, 2)
        pose = mech.inverse(x, y)
        (m11, m12, m22), (n1, n2), q1d = mech.reduced_dynamics(pose, vx, vy)
        rows = mech.r1(pose)
        got = mech.dynamics_terms(x, y, vx, vy)
        m_scale, n_scale = abs(m11) + abs(m22), abs(n1) + abs(n2)
        assert np.allclose(got[0:3], (m11, m12, m22), rtol=0, atol=1e-13 * m_scale)
        assert np.allclose(got[3:5], (n1, n2), rtol=0, atol=1e-12 * n_scale)
        assert np.allclose(got[5], [r[0] for r in rows], rtol=1e-13, atol=0)
        assert np.allclose(got[6], [r[1] for r in rows], rtol=1e-13, atol=0)
        assert np.allclose(got[7], q1d, rtol=1e-12, atol=1e-15)


def test_fused_dynamics_terms_refuse_what_inverse_refuses() -> None:
    for point in ((0.5, 0.5), (0.123, 0.123)):
        with pytest.raises(WorkspaceError) as pose_error:
            NOMINAL.inverse(*point)
        with pytest.raises(WorkspaceError) as fused_error:
            NOMINAL.dynamics_terms(*point, 0.0, 0.0)
        assert str(fused_error.value) == str(pose_error.value)


def test_model_terms_equal_the_separate_calls_and_the_memo_follows_the_state() -> None:
    mech = ROBOT.nominal_mechanism()
    for state in [(0.01, -0.02, 0.1, 0.05), (0.01, -0.02, 0.1, 0.05), (0.03, 0.01, -0.2, 0.0)]:
        pose, mr, n, r1 = mech.model_terms(*state)
        expected_pose = mech.inverse(state[0], state[1])
        emr, en, _ = mech.reduced_dynamics(expected_pose, state[2], state[3])
        assert (pose, mr, n, r1) == (expected_pose, emr, en, mech.r1(expected_pose))
