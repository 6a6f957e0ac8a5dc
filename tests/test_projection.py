"""Eq. (11) projection and eq. (18) redistribution, against numpy's independent linear algebra."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_model.projection import project, redistribute, to_float32, unproductive
from redpar_hil.config import load_robot

MECH = load_robot().nominal_mechanism()
POINTS = [(0.0, 0.0), (0.05, -0.03), (-0.08, 0.08), (0.07, 0.02)]


def _r1(point) -> tuple[tuple[float, float], ...]:
    return MECH.r1(MECH.inverse(*point))


@pytest.mark.parametrize("point", POINTS)
def test_projection_matrix_is_symmetric_idempotent_and_keeps_the_productive_part(point) -> None:
    r1 = _r1(point)
    a = np.array(r1).T
    p = np.column_stack([project(r1, e) for e in np.eye(4)])
    assert np.allclose(p, p.T, atol=1e-12)
    assert np.allclose(p @ p, p, atol=1e-12)
    assert np.allclose(p, a.T @ np.linalg.inv(a @ a.T) @ a, atol=1e-12)
    u = np.array([1.5, -2.0, 0.3, 4.0])
    u_red = np.array(project(r1, u))
    assert np.allclose(a @ u_red, a @ u, atol=1e-12)
    removed = np.array(unproductive(r1, u))
    assert np.allclose(a @ removed, 0.0, atol=1e-12)
    assert np.linalg.norm(removed) > 0.1
    assert np.linalg.norm(u_red) <= np.linalg.norm(u) + 1e-12  # |P| <= |I| (eq. 11's assumption)


@pytest.mark.parametrize("point", POINTS)
def test_redistribution_realises_the_force_with_minimum_norm(point) -> None:
    r1 = _r1(point)
    force = np.array([12.0, -7.5])
    m = np.array(redistribute(r1, force))
    assert np.allclose(np.array(r1).T @ m, force, atol=1e-10)
    lstsq = np.linalg.lstsq(np.array(r1).T, force, rcond=None)[0]  # minimum-norm solution
    assert np.allclose(m, lstsq, atol=1e-10)


def test_float32_mode_is_close_to_float64_but_really_rounds() -> None:
    r1 = _r1((0.05, -0.03))
    u = [1.5, -2.0, 0.3, 4.0]
    p64 = np.array(project(r1, u))
    p32 = np.array(project(r1, u, to_float32))
    assert np.all(p32 == p32.astype(np.float32))
    assert 0 < np.abs(p64 - p32).max() < 1e-5


@pytest.mark.parametrize("point", POINTS)
def test_float64_path_is_the_rounding_path_with_identity_rounding(point) -> None:
    """project/redistribute/unproductive skip the identity calls for as_float64: same bits."""
    r1 = _r1(point)
    identity = lambda v: v  # noqa: E731 - not as_float64, so the rounding path runs
    rng = np.random.default_rng(7)
    for _ in range(20):
        u = list(rng.uniform(-5, 5, 4))
        f = list(rng.uniform(-100, 100, 2))
        assert project(r1, u) == project(r1, u, identity)
        assert unproductive(r1, u) == unproductive(r1, u, identity)
        assert redistribute(r1, f) == redistribute(r1, f, identity)


def test_to_float32_rounds_like_numpy_and_refuses_overflow() -> None:
    rng = np.random.default_rng(3)
    values = rng.uniform(-1, 1, 2000) * 10.0 ** rng.integers(-30, 30, 2000)
    assert all(to_float32(float(v)) == float(np.float32(v)) for v in values)
    with pytest.raises(OverflowError):
        to_float32(1e39)


def test_float32_fast_path_is_the_generic_rounding_path() -> None:
    """For to_float32 the functions round independent results together: the same bits as rounding
    every operation on its own (the generic path, run here through a wrapper of to_float32)."""
    one_by_one = lambda v: to_float32(v)  # noqa: E731 - not to_float32 itself: the generic path runs
    rng = np.random.default_rng(11)
    for _ in range(300):
        r1 = _r1(tuple(rng.uniform(-0.08, 0.08, 2)))
        u = list(rng.uniform(-50, 50, 4) * 10.0 ** rng.integers(-3, 3))
        f = list(rng.uniform(-300, 300, 2))
        assert project(r1, u, to_float32) == project(r1, u, one_by_one)
        assert unproductive(r1, u, to_float32) == unproductive(r1, u, one_by_one)
        assert redistribute(r1, f, to_float32) == redistribute(r1, f, one_by_one)
