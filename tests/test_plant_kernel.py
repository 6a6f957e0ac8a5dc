"""The compiled plant step (numba, optional) gives the pure-Python path's bits, and falls back to it."""

from __future__ import annotations

import math
import random
from dataclasses import replace

import pytest

from firmware_model.mechanism import WorkspaceError
from redpar_hil.config import load_robot
from redpar_hil.rig import plant_kernel
from redpar_hil.rig.plant import Plant

ROBOT = load_robot()
needs_numba = pytest.mark.skipif(
    plant_kernel.numba_module() is None, reason="numba is not installed (optional)"
)


def _python_plant(robot=ROBOT) -> Plant:
    plant = Plant.from_config(robot)
    plant.compiled = False
    return plant


def _random_states(n: int, seed: int) -> list[tuple[float, float, float, float, list[float]]]:
    rnd = random.Random(seed)
    return [
        (
            rnd.uniform(-0.08, 0.08),
            rnd.uniform(-0.08, 0.08),
            rnd.uniform(-0.5, 0.5),
            rnd.uniform(-0.5, 0.5),
            [rnd.uniform(-25.0, 25.0) for _ in range(4)],
        )
        for _ in range(n)
    ]


def _step_both(kernel_step, plant: Plant, state) -> tuple[tuple[float, ...], tuple[float, ...]]:
    x, y, vx, vy, tq = state
    s = plant.state
    s.x, s.y, s.vx, s.vy = x, y, vx, vy
    plant.step(tq)
    got = kernel_step(x, y, vx, vy, *plant.applied, plant.period / plant.substeps, plant.substeps)
    return got, (0, s.x, s.y, s.vx, s.vy)


@pytest.mark.parametrize("substeps", [1, 3])
def test_kernel_source_is_the_python_path_operation_for_operation(substeps: int) -> None:
    """The kernel's source run by CPython (no numba needed) equals Plant's own Python path, bit for bit."""
    plant = _python_plant(replace(ROBOT, plant_substeps=substeps))
    p = plant_kernel.params(plant.mechanism, plant.friction)

    def source(*args: float) -> tuple[float, ...]:
        return plant_kernel._rk4_py(*args, p)

    for state in _random_states(150, seed=substeps):
        got, want = _step_both(source, plant, state)
        assert got == want


@needs_numba
@pytest.mark.parametrize("substeps", [1, 8])
def test_compiled_step_gives_the_same_bits(substeps: int) -> None:
    plant = _python_plant(replace(ROBOT, plant_substeps=substeps))
    kernel = plant_kernel.PlantKernel(plant.mechanism, plant.friction)

    def compiled(x, y, vx, vy, t0, t1, t2, t3, h, n):
        return kernel.step(x, y, vx, vy, [t0, t1, t2, t3], h, n)

    for state in _random_states(2000, seed=10 + substeps):
        got, want = _step_both(compiled, plant, state)
        assert got == want


@needs_numba
def test_compiled_plant_follows_the_python_plant_over_a_run() -> None:
    a, b = Plant.from_config(ROBOT), _python_plant()
    a.compiled = True
    for k in range(300):
        t = k * ROBOT.period
        tq = [2 * math.sin(8 * t), -1 + 2 * math.cos(5 * t), 0.5, 1.5 * math.sin(20 * t)]
        a.step(tq)
        b.step(tq)
        assert a.state == b.state
        assert a.pose == b.pose


def test_a_step_the_kernel_refuses_raises_as_the_python_path_does() -> None:
    """Out of the workspace the kernel returns a status; Plant redoes the step in Python, which raises."""
    errors = []
    for compiled in (False, True):
        plant = Plant.from_config(ROBOT)
        plant.compiled = compiled and plant_kernel.available()
        plant.state.vx = 200.0  # 0.4 m in one period: far out of reach
        with pytest.raises(WorkspaceError) as err:
            plant.step([0.0] * 4)
        errors.append(str(err.value))
    assert errors[0] == errors[1]
