"""Gear backlash in the plant (redpar_hil.rig.backlash): energy in the play, the two paths' bits, the
rigid plant untouched at zero backlash, the per-drive draw; and the anti-backlash task in closed loop
(redpar_hil.reports.backlash, the table in docs/RESULTS.md)."""

from __future__ import annotations

import itertools
import math
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from redpar_hil.config import Friction, load_robot
from redpar_hil.reports.backlash import (
    BACKLASH,
    SECTION,
    BacklashCase,
    markdown_table,
    run_backlash_case,
    run_study,
    study_cases,
)
from redpar_hil.rig import plant_kernel
from redpar_hil.rig.plant import Plant
from redpar_hil.runners.run import RunOptions, run
from redpar_hil.settings import load_run_config
from redpar_hil.wire.bus import BusSettings

ROBOT = load_robot().ideal()
PLAY = BACKLASH  # 2 arcmin
FREE = Friction(0.0, 0.0, 0.01)  # no friction: only the contacts can take energy
ENERGY_TOL = 1e-9  # relative: what RK4 over 0.6-0.8 s of free flight leaves (measured ~1e-13)
needs_numba = pytest.mark.skipif(plant_kernel.numba_module() is None, reason="numba is not installed")
_channel = itertools.count()


def _plant(restitution: float = 0.0, play: float = PLAY, friction: Friction = FREE, compiled: bool = True):
    robot = replace(ROBOT, friction=friction, backlash=play, backlash_restitution=restitution)
    plant = Plant.from_config(robot)
    plant.compiled = compiled and plant_kernel.available()
    return plant


def _torques(k: int) -> list[float]:
    t = k * ROBOT.period
    return [2 * math.sin(8 * t), -1 + 2 * math.cos(5 * t), 0.5, 1.5 * math.sin(20 * t)]


def test_elastic_contacts_keep_the_kinetic_energy_through_every_recontact() -> None:
    """No torque, no friction, restitution 1: the tool moves, the motors - at rest in the middle of
    their play - are hit by their flanks and bounce between them; the kinetic energy of arms and
    motors together stays what it was."""
    plant = _plant(restitution=1.0)
    plant.state.vx, plant.state.vy = 0.1, 0.05
    e0 = plant.kinetic_energy()
    for _ in range(400):
        plant.step([0.0] * 4)
        assert abs(plant.kinetic_energy() - e0) <= ENERGY_TOL * e0
    assert plant.tally[0] > 100  # impacts (re-contacts)
    assert plant.tally[2] == pytest.approx(0.0, abs=ENERGY_TOL * e0)  # none dissipated


@pytest.mark.parametrize(("vx", "vy", "start"), [(0.1, 0.05, (0.0, 0.0)), (-0.15, 0.1, (0.05, -0.05))])
def test_separation_and_plastic_recontact_make_no_energy(vx: float, vy: float, start: tuple) -> None:
    """A torque burst puts the motors on their flanks; then no torque, no friction: the flanks let
    go where they would have to pull (separation) and the motors hit them again (plastic impacts,
    restitution 0). The energy the impacts took (each ½·μ·v², computed at the impact) plus the
    kinetic energy is constant across all of it, and no step adds energy."""
    robot = replace(ROBOT, friction=FREE, backlash=PLAY)
    plant = Plant(
        robot.true_mechanism(), FREE, robot.drive.arm_torque_limit, robot.period, 1, start, (PLAY,) * 4
    )
    plant.compiled = plant_kernel.available()
    plant.state.vx, plant.state.vy = vx, vy
    for _ in range(5):
        plant.step([3.0, -3.0, 3.0, -3.0])
    e0, tally0 = plant.kinetic_energy(), plant.tally.copy()
    energy = e0
    for _ in range(300):
        plant.step([0.0] * 4)
        e = plant.kinetic_energy()
        assert e <= energy * (1 + ENERGY_TOL)  # never more
        energy = e
    gained = plant.tally - tally0
    assert gained[0] >= 1 and gained[1] >= 1  # impacts and separations after the burst
    assert gained[2] > 0
    assert abs(energy + gained[2] - e0) <= ENERGY_TOL * e0


def test_restitution_between_keeps_less_than_elastic_and_more_than_plastic() -> None:
    left = []
    for e in (0.0, 0.5, 1.0):
        plant = _plant(restitution=e)
        plant.state.vx, plant.state.vy = 0.1, 0.05
        for _ in range(200):
            plant.step([0.0] * 4)
        left.append(plant.kinetic_energy())
    assert left[0] < left[1] < left[2]


def test_the_encoders_read_the_motors_inside_the_play() -> None:
    plant = _plant(friction=ROBOT.friction)
    for k in range(200):
        plant.step(_torques(k))
        d = np.array(plant.drive_angles()) - np.array(plant.pose.q1)
        assert np.all(np.abs(d) <= 0.5 * PLAY * (1 + 1e-9))
        engaged = plant.contact != 0
        assert np.allclose(d[engaged], plant.contact[engaged] * 0.5 * PLAY, rtol=0, atol=1e-15)
    assert plant.flank_changes.sum() > 0  # the motors crossed their play


def test_tiny_backlash_tends_to_the_rigid_plant() -> None:
    """The backlash model with 1e-9 rad of play and the rigid model (the rotors always on their
    arms) under the same torques: the tool within 1e-8 m over 0.4 s - an independent check of the
    engaged dynamics (rotor inertia, friction on the motor)."""
    rigid = Plant.from_config(ROBOT)
    tiny = _plant(play=1e-9, friction=ROBOT.friction)
    for k in range(200):
        rigid.step(_torques(k))
        tiny.step(_torques(k))
    assert math.dist((rigid.state.x, rigid.state.y), (tiny.state.x, tiny.state.y)) < 1e-8
    assert abs(rigid.state.vx - tiny.state.vx) < 1e-6


@needs_numba
def test_the_python_source_and_the_compiled_kernel_give_the_same_bits() -> None:
    a, b = _plant(friction=ROBOT.friction, compiled=False), _plant(friction=ROBOT.friction, compiled=True)
    assert not a.compiled and b.compiled
    for k in range(300):
        a.step(_torques(k))
        b.step(_torques(k))
        assert a.state == b.state
        assert a.drive_angles() == b.drive_angles() and a.drive_rates() == b.drive_rates()
        assert np.array_equal(a.contact, b.contact) and np.array_equal(a.tally, b.tally)
    assert b.tally[0] > 10 and b.flank_changes.sum() > 0  # with contact switches in it


def test_zero_backlash_is_the_rigid_plant_and_the_same_recording(tmp_path: Path) -> None:
    """`backlash = 0` (the default) runs the rigid plant as before: no backlash model is built, and
    a run says so explicitly gives the same recording bytes as one that does not name the key."""
    assert not Plant.from_config(ROBOT).has_backlash
    f = tmp_path / "zero.toml"
    f.write_text("[robot.drive]\nbacklash = 0.0\nbacklash_restitution = 0.0\n")
    outs = []
    for cfg in (load_run_config(), load_run_config(f)):
        rec = tmp_path / f"r{len(outs)}.npz"
        run(
            cfg,
            RunOptions(
                mode="lockstep", periods=300, record=rec, bus=BusSettings("virtual", f"bl-{next(_channel)}")
            ),
        )
        with np.load(rec) as data:
            outs.append({k: data[k].tobytes() for k in data.files if k != "meta"})
    assert outs[0] == outs[1]


def test_the_backlash_of_each_drive_is_drawn_by_the_seed(tmp_path: Path) -> None:
    f = tmp_path / "bl.toml"
    f.write_text("[drive]\nbacklash = 0.001\n[inaccuracy]\nbacklash_tolerance = 0.25\n")
    a, b = load_robot(f), load_robot(f)
    assert a.true_backlash == b.true_backlash  # seeded
    assert len(set(a.true_backlash)) == 4 and all(0.00075 <= v <= 0.00125 for v in a.true_backlash)
    assert a.true_geometry == load_robot().true_geometry  # the same geometry as without
    other = a.with_inaccuracy(a.inaccuracy.tolerance, a.inaccuracy.seed + 1)
    assert other.true_backlash != a.true_backlash
    assert Plant.from_config(a).backlash == a.true_backlash


@pytest.mark.parametrize("law", ["gpc", "decentralized"])
def test_the_preload_keeps_every_drive_on_one_flank_through_the_trajectory(law: str) -> None:
    preloaded = run_backlash_case(BacklashCase(law, 0.0, PLAY, 1.0))
    assert preloaded.ended_by == "completed"
    assert preloaded.flank_changes == (0, 0, 0, 0)
    assert preloaded.sign_changes == (0, 0, 0, 0)
    free = run_backlash_case(BacklashCase(law, 0.0, PLAY, 0.0))
    assert min(free.flank_changes) > 10 and free.max_error > 1.5 * preloaded.max_error


# ---------------------------------------------------------------------------- the table in docs/RESULTS.md
RESULTS_MD = Path(__file__).resolve().parents[1] / "docs" / "RESULTS.md"
_NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?")


@pytest.fixture(scope="module")
def study():
    return run_study(workers=2)


def _get(study, law: str, tolerance: float, play: float, preload: float, comp: bool = True):
    (r,) = [
        r
        for r in study
        if (r.case.law, r.case.tolerance, r.case.backlash, r.case.preload, r.case.flank_compensation)
        == (law, tolerance, play, preload, comp)
    ]
    return r


def test_the_study_meets_the_target_and_shows_the_degradation(study) -> None:
    """GPC with the preload (and the flank compensation) on 2 arcmin of play within 2× of its error
    without backlash; without the preload, worse, and its motors change flank throughout."""
    assert all(r.ended_by == "completed" for r in study)
    for tol in (0.0, 0.0005):
        rigid = _get(study, "gpc", tol, 0.0, 0.0)
        pre = _get(study, "gpc", tol, PLAY, 1.0)
        free = _get(study, "gpc", tol, PLAY, 0.0)
        assert pre.max_error <= 2 * rigid.max_error
        assert free.max_error > 1.05 * pre.max_error and min(free.flank_changes) > 100
    # on the ideal robot the play is what is left (on ±0.5 mm the nominal model's 0.8 mm dominates)
    assert _get(study, "gpc", 0.0, PLAY, 0.0).max_error > 10 * _get(study, "gpc", 0.0, PLAY, 1.0).max_error
    uncompensated = _get(study, "gpc", 0.0, PLAY, 1.0, comp=False)
    assert uncompensated.max_error > 3 * _get(study, "gpc", 0.0, PLAY, 1.0).max_error


def test_docs_table_is_what_the_command_prints(study) -> None:
    """docs/RESULTS.md's backlash section: the same rows, every number within one unit of its last
    printed digit (as tests/test_paper_results.py checks the comparison table)."""
    ordered = [
        _get(study, c.law, c.tolerance, c.backlash, c.preload, c.flank_compensation) for c in study_cases()
    ]
    fresh = markdown_table(ordered).strip().splitlines()
    text = RESULTS_MD.read_text()
    assert SECTION in text
    doc_lines = text.partition(SECTION)[2].splitlines()
    start = doc_lines.index(fresh[0])
    documented = doc_lines[start : start + len(fresh)]
    for doc_row, new_row in zip(documented, fresh, strict=True):
        assert _NUMBER.sub("#", doc_row) == _NUMBER.sub("#", new_row), (doc_row, new_row)
        for a, b in zip(_NUMBER.findall(doc_row), _NUMBER.findall(new_row), strict=True):
            unit = 10.0 ** -len(a.partition(".")[2]) if "." in a else 1.0
            assert abs(float(a) - float(b)) <= unit * 1.000001, (a, b, doc_row)


def test_the_flank_compensation_takes_the_side_the_gpc_holds() -> None:
    """The boot-up's home offsets use the sides the anti-backlash rule gives at the tool's start; the
    GPC's QP holds exactly those through the trajectory (so the compensation is on the right flank)."""
    from firmware_model.antibacklash import sides_at
    from redpar_hil.reports.backlash import case_config
    from redpar_hil.runners.session import home_offsets
    from redpar_hil.trajectory import TOOL_START

    cfg = case_config(BacklashCase("gpc", 0.0005, PLAY, 1.0))
    sides = sides_at(cfg.robot.controller_mechanism(), *TOOL_START)
    lsb = cfg.robot.drive.rad_per_increment
    assert home_offsets(cfg) == tuple(-s * round(0.5 * PLAY / lsb) for s in sides)
    held: set[tuple[int, ...]] = set()

    class Sides:
        def __call__(self, loop, n: int) -> None:
            sigma = loop.firmware.law.gpc.sigma
            if sigma is not None:
                held.add(sigma)

        def close(self) -> None:
            pass

    run(
        cfg,
        RunOptions(
            mode="lockstep", bus=BusSettings("virtual", f"bl-{next(_channel)}"), dashboard=lambda _: Sides()
        ),
    )
    assert held == {sides}
