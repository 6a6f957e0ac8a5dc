"""The plant: energy balance, determinism, friction and saturation."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from redpar_hil.config import Friction, load_robot
from redpar_hil.rig.plant import Plant

ROBOT = load_robot()


def _torques(k: int) -> list[float]:
    t = k * ROBOT.period
    return [2 * math.sin(8 * t), -1 + 2 * math.cos(5 * t), 0.5, 1.5 * math.sin(20 * t)]


def test_drive_work_equals_kinetic_energy_change_without_friction() -> None:
    plant = Plant.from_config(replace(ROBOT, friction=Friction(0.0, 0.0, 1.0)))
    mech = plant.mechanism
    work = 0.0
    for k in range(250):
        tau = _torques(k)
        # work over the period by the trapezoidal rule on the power τ·q1' (torque held constant)
        p0 = sum(t * w for t, w in zip(tau, plant.drive_rates(), strict=True))
        plant.step(tau)
        p1 = sum(t * w for t, w in zip(tau, plant.drive_rates(), strict=True))
        work += 0.5 * (p0 + p1) * ROBOT.period
    s = plant.state
    energy = mech.kinetic_energy(s.x, s.y, s.vx, s.vy)
    assert energy > 1e-3
    assert abs(work - energy) / energy < 1e-3


def test_friction_dissipates_and_free_motion_conserves_energy() -> None:
    energies = []
    for friction in (Friction(0.0, 0.0, 1.0), ROBOT.friction):
        plant = Plant.from_config(replace(ROBOT, friction=friction))
        plant.state.vx = 0.2
        for _ in range(50):
            plant.step([0.0] * 4)
        s = plant.state
        energies.append(plant.mechanism.kinetic_energy(s.x, s.y, s.vx, s.vy))
    e0 = Plant.from_config(ROBOT).mechanism.kinetic_energy(0.0, 0.0, 0.2, 0.0)
    assert abs(energies[0] - e0) / e0 < 1e-6
    assert energies[1] < 0.9 * e0


def test_plant_is_deterministic_and_saturates_torque() -> None:
    a, b = Plant.from_config(ROBOT), Plant.from_config(ROBOT)
    for k in range(100):
        a.step(_torques(k))
        b.step(_torques(k))
    assert a.state == b.state
    a.step([1e3, -1e3, 0.0, 0.0])
    lim = ROBOT.drive.arm_torque_limit
    assert a.applied[:2] == [lim, -lim]


def test_one_substep_is_within_1e8_m_of_eight() -> None:
    final = []
    for sub in (1, 8):
        p = Plant.from_config(replace(ROBOT, plant_substeps=sub))
        for k in range(250):
            p.step(_torques(k))
        final.append((p.state.x, p.state.y))
    assert math.dist(*final) < 1e-8


def test_exposes_encoder_angles_internal_torque_and_constraint_forces() -> None:
    plant = Plant.from_config(ROBOT)
    plant.step([1.0, 1.0, 1.0, 1.0])
    assert plant.drive_angles() == pytest.approx(plant.mechanism.inverse(plant.state.x, plant.state.y).q1)
    assert plant.internal_torque_norm() > 0.0
    assert len(plant.constraint_forces()) == 8


def test_internal_torque_follows_every_step() -> None:
    """internal_torque() is computed once per state: it must still follow each new step."""
    from firmware_model.projection import unproductive

    plant = Plant.from_config(ROBOT)
    for k in range(5):
        plant.step(_torques(k))
        fresh = unproductive(plant.mechanism.r1(plant.pose), plant.applied)
        assert plant.internal_torque() == fresh
        assert plant.internal_torque() == fresh  # the cached value
        assert plant.internal_torque_norm() == pytest.approx(math.sqrt(sum(t * t for t in fresh)))
