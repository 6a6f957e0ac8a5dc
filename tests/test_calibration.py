"""Kinematic calibration (redpar_hil.calibration, `redpar-hil calibrate`): the derivatives against
finite differences, exact recovery from exact angles, the quantisation bound, the unseen directions,
the configuration round trip and the closed loop on the calibrated model."""

from __future__ import annotations

import math
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from firmware_model.mechanism import geometry_from_vector, geometry_vector
from redpar_hil.calibration import (
    CalibrationPlan,
    Measurements,
    _Problem,
    _similarity_matrix,
    calibrated_config_text,
    calibration_run,
    dump_toml,
    grid_path_toml,
    grid_points,
    identify,
    measurements_from_recording,
    tool_point_error,
)
from redpar_hil.cli import main
from redpar_hil.config import ConfigError, load_robot
from redpar_hil.settings import load_run_config

ROBOT = load_robot()
TRUE = ROBOT.true_mechanism()
LSB = ROBOT.drive.rad_per_increment
POINTS = np.array(grid_points(ROBOT.workspace_half_width, 7, 0.9))
X_TRUE = POINTS  # the true tool points of the synthetic poses


def synthetic(quantise: bool, external: int = 0, sigma: float = 0.0) -> Measurements:
    """Drive angles of the true robot at the grid, exact or latched as the drive does (floor)."""
    q = np.array([TRUE.inverse(x, y).q1 for x, y in POINTS])
    if quantise:
        q = np.floor(q / LSB) * LSB
    ext = np.array([0, 6, 42, 48][:external], dtype=np.int64)  # the four corners of the grid
    return Measurements(
        q1=q,
        nominal=ROBOT.nominal,
        lsb=LSB,
        ext_rows=ext,
        ext_xy=X_TRUE[ext],
        tracker_sigma=sigma,
        true=ROBOT.true_geometry,
        x_true=X_TRUE,
    )


def test_identification_jacobian_matches_finite_differences() -> None:
    m = synthetic(quantise=True, external=2, sigma=5e-6)
    prob = _Problem(m)
    # at the geometry that fits (loop closure down to the quantisation): the variable-projection
    # Jacobian drops the residual × curvature term, exact at zero residual
    p = geometry_vector(ROBOT.true_geometry)
    jac = prob.evaluate(p)["J"]
    h = 1e-7
    fd = np.empty_like(jac)
    for j in range(16):
        dp = np.zeros(16)
        dp[j] = h
        fd[:, j] = (prob.evaluate(p + dp, False)["r"] - prob.evaluate(p - dp, False)["r"]) / (2 * h)
    assert np.abs(jac - fd).max() <= 1e-5 * np.abs(jac).max()


def test_exact_angles_and_points_recover_the_true_geometry() -> None:
    ident = identify(synthetic(quantise=False, external=4))
    assert ident.null_rank == 0
    assert np.abs(ident.error).max() < 1e-9  # m
    assert ident.loop_rms_after < 1e-12 < 1e-6 < ident.loop_rms_before


def test_encoders_alone_cannot_see_placement_and_scale_and_say_so() -> None:
    ident = identify(synthetic(quantise=False))
    assert ident.null_rank == 3
    assert ident.unseen["x translation"] == pytest.approx(1.0, abs=1e-9)
    assert ident.unseen["y translation"] == pytest.approx(1.0, abs=1e-9)
    assert ident.unseen["scale"] == pytest.approx(1.0, abs=1e-9)
    assert ident.unseen["rotation"] < 1e-9  # absolute drive angles see a rotation
    # the estimate is the true geometry moved and scaled (the seen part exact) ...
    assert np.abs(ident.seen_error).max() < 1e-9
    assert np.abs(ident.error).max() > 1e-5
    # ... to where its placement and scale are the nominal geometry's (kept, not identified)
    p0 = geometry_vector(ROBOT.nominal)
    assert np.abs(_similarity_matrix(p0).T @ (geometry_vector(ident.estimate) - p0)).max() < 1e-12


@pytest.mark.parametrize(("external", "unseen"), [(1, {"scale"}), (2, set()), (3, set())])
def test_external_points_fix_the_unseen_directions(external: int, unseen: set[str]) -> None:
    ident = identify(synthetic(quantise=False, external=external))
    assert {n for n, share in ident.unseen.items() if share > 0.5} == unseen
    assert np.abs(ident.seen_error).max() < 1e-9


@pytest.mark.parametrize("external", [0, 4])
def test_quantised_encoders_recover_every_seen_parameter_within_the_stated_bound(external: int) -> None:
    """Noise-free otherwise: the error is the floor latch's half-LSB bias, propagated, plus at most
    4 σ of the uniform quantisation (σ = LSB/√12 per angle), propagated."""
    ident = identify(synthetic(quantise=True, external=external))
    assert ident.within_bound(4.0).all()
    # the bound is not vacuous: the nominal geometry's own error is outside it for many parameters
    # (encoders alone leave a weak direction - base points along the distal links with l2 - whose
    # σ is ~190 µm over this ±72 mm grid: docs/CALIBRATION.md)
    nominal_error = ident.remove_unseen(geometry_vector(ROBOT.nominal) - geometry_vector(ROBOT.true_geometry))
    outside = (np.abs(nominal_error - ident.predicted_bias) > 4.0 * ident.predicted_std).sum()
    assert outside >= (8 if external else 3)
    # and the quantisation leaves a calibrated model far better than the nominal one
    half = ROBOT.workspace_half_width
    if external:
        assert tool_point_error(ident.estimate, ROBOT.true_geometry, half)[0] < 3e-6
    assert ident.loop_rms_after < 1e-6 < 1e-4 < ident.loop_rms_before


def test_identification_is_deterministic() -> None:
    m = synthetic(quantise=True, external=4, sigma=5e-6)
    assert identify(m).estimate == identify(m).estimate


def test_calibrated_table_is_the_firmware_geometry_and_validated(tmp_path: Path, message_set) -> None:
    from redpar_hil.runners.session import build_firmware, build_reference

    est = geometry_from_vector(geometry_vector(ROBOT.true_geometry) + 2e-6)
    f = tmp_path / "cal.toml"
    f.write_text(
        dump_toml(
            {
                "robot": {
                    "calibrated": {
                        "base_points": [list(b) for b in est.base_points],
                        "proximal_lengths": list(est.proximal_lengths),
                        "distal_lengths": list(est.distal_lengths),
                    }
                }
            }
        )
    )
    cfg = load_run_config(f)
    assert cfg.robot.calibrated == est
    assert cfg.robot.true_geometry == ROBOT.true_geometry  # the plant keeps the truth
    _, ref = build_reference(cfg, None, False)
    assert build_firmware(cfg, message_set, ref).mechanism.geometry == est
    good = f.read_text()
    f.write_text(good + "distal_length = 0.3\n")  # [robot.calibrated] is the last table
    with pytest.raises(ConfigError, match=r"'distal_length' in \[calibrated\]; valid keys"):
        load_run_config(f)
    f.write_text(good.replace("distal_lengths = [", "distal_lengths = [-0.3, 0.3, 0.3, 0.3] #"))
    with pytest.raises(ConfigError, match="every length must be"):
        load_run_config(f)


def test_calibrated_file_keeps_the_run_file_and_its_relative_paths(tmp_path: Path) -> None:
    """The tables of the --config file the run was made with are kept; a relative trajectory path
    still names the same file when the calibrated file is written somewhere else."""
    from redpar_hil.calibration import calibrated_config

    src = tmp_path / "a"
    src.mkdir()
    path_file = src / "p.toml"
    path_file.write_text(grid_path_toml([(0.02, 0.0), (0.02, 0.02)]))
    base = src / "base.toml"
    base.write_text('[controller]\nlaw = "gpc"\n\n[trajectory]\npath = "p.toml"\n')
    ident = identify(synthetic(quantise=False, external=2))
    meta = {"config_source": str(base), "robot": json_robot(load_run_config(base).robot)}
    out = tmp_path / "b" / "calibrated.toml"
    out.parent.mkdir()
    out.write_text(dump_toml(calibrated_config(ident, meta)))
    cfg = load_run_config(out)
    assert cfg.law == "gpc"
    assert Path(cfg.trajectory.path) == path_file
    assert cfg.robot.calibrated == ident.estimate


def json_robot(robot) -> dict:
    """The robot as a recording's meta holds it (asdict through JSON)."""
    import json
    from dataclasses import asdict

    return json.loads(json.dumps(asdict(robot), default=str))


def test_dump_toml_round_trips() -> None:
    data = {
        "robot": {"inaccuracy": {"mode": "random", "seed": 3}, "calibrated": {"base_points": [[0.1, -2e-7]]}},
        "controller": {"law": "gpc", "gpc": {"constrained": True}},
        "fault": [{"kind": "drop", "target": "TPDO1", "p": 0.01}],
    }
    assert tomllib.loads(dump_toml(data)) == data


def test_calibration_run_over_the_wire_and_its_config(tmp_path: Path) -> None:
    """A small grid: the poses are the stops, the angles those the controller decoded from TPDO1;
    the written file runs as it is; the run is bit-reproducible."""
    cfg = load_run_config()
    plan = CalibrationPlan(grid=3, external=2)
    a = calibration_run(cfg, plan, tmp_path / "a.npz")
    b = calibration_run(cfg, plan, tmp_path / "b.npz")
    with np.load(a) as da, np.load(b) as db:
        for key in ("q_enc", "x_true", "cal_rows", "ext_rows", "ext_xy"):
            assert np.array_equal(da[key], db[key]), key
        rows = da["cal_rows"]
        assert len(rows) == 9
        assert np.allclose(da["x_des"][rows], grid_points(ROBOT.workspace_half_width, 3, 0.9), atol=1e-9)
        counts = da["q_enc"][rows] / LSB
        assert np.abs(counts - np.round(counts)).max() < 1e-6  # whole encoder increments
        # the decoded angles are the true robot's at the true tool point, latched (floor)
        for r in rows:
            exact = np.array(TRUE.inverse(*da["x_true"][r]).q1) / LSB
            assert np.all(
                (counts[list(rows).index(r)] <= exact + 1e-6) & (exact < counts[list(rows).index(r)] + 1)
            )
    m = measurements_from_recording(a)
    assert len(m.q1) == 9 and len(m.ext_rows) == 2
    ident = identify(m)
    text = calibrated_config_text(ident, m.meta)
    f = tmp_path / "calibrated.toml"
    f.write_text(text)
    run_cfg = load_run_config(f)
    assert run_cfg.robot.calibrated == ident.estimate
    assert run_cfg.robot.true_geometry == ROBOT.true_geometry


def test_calibration_run_along_the_path(tmp_path: Path) -> None:
    """--poses path: rows evenly along the configured trajectory (moving poses: the encoders are
    latched at the SYNC, the kinematics are static); no tracker: placement and scale unseen."""
    cfg = load_run_config()
    cfg = replace(cfg, trajectory=replace(cfg.trajectory, hold=0.0))
    run_file = calibration_run(cfg, CalibrationPlan(poses="path", samples=30, external=0), tmp_path / "p.npz")
    m = measurements_from_recording(run_file)
    assert len(m.q1) == 30 and len(m.ext_rows) == 0
    ident = identify(m)
    assert ident.null_rank == 3
    assert ident.loop_rms_after < 0.01 * ident.loop_rms_before


def test_cli_bad_input_is_one_line_and_exit_2(tmp_path: Path, capsys) -> None:
    assert main(["calibrate"]) == 2
    assert "--run-poses" in capsys.readouterr().err
    assert main(["calibrate", str(tmp_path / "missing.npz")]) == 2
    assert "no such recording" in capsys.readouterr().err
    junk = tmp_path / "junk.npz"
    junk.write_text("not a recording")
    assert main(["calibrate", str(junk)]) == 2
    err = capsys.readouterr().err
    assert "not a redpar-hil recording" in err and "Traceback" not in err
    assert main(["calibrate", str(junk), "--run-poses"]) == 2
    assert main(["calibrate", "--run-poses", "--grid", "1"]) == 2


def test_cli_identifies_from_a_plain_recording(tmp_path: Path, capsys) -> None:
    rec = tmp_path / "run.npz"
    assert main(["run", "--mode", "lockstep", "--no-dashboard", "--duration", "1", "--record", str(rec)]) == 0
    out = tmp_path / "cal.toml"
    assert main(["calibrate", str(rec), "--samples", "40", "--external", "3", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "identifiability by external points" in text
    cfg = load_run_config(out)
    assert cfg.robot.calibrated is not None


@pytest.mark.slow
def test_closed_loop_on_the_calibrated_model_meets_the_figures(tmp_path: Path) -> None:
    """The default calibration (7 × 7 stops, 6 tracker points, σ = 5 µm) on the ±0.5 mm robot: GPC
    within 10 µm, the PSDs within 1.5 × their ideal-robot error, and without projection the
    unproductive I part does not grow through the hold as it does on the nominal model."""
    from redpar_hil.reports.calibrate import hold_growth
    from redpar_hil.reports.compare import Case, run_case

    out = tmp_path / "calibrated.toml"
    assert main(["calibrate", "--run-poses", "--out", str(out)]) == 0
    geom = load_run_config(out).robot.calibrated
    tol = ROBOT.inaccuracy.tolerance
    gpc = run_case(Case("gpc", tol, calibrated=geom))
    assert gpc.max_error < 10e-6
    for law in ("decentralized", "centralized"):
        ideal = run_case(Case(law, 0.0))
        calibrated = run_case(Case(law, tol, calibrated=geom))
        assert calibrated.max_error < 1.5 * ideal.max_error
    hold = load_run_config().trajectory.hold
    nominal = run_case(Case("decentralized_no_projection", tol), keep_series=True)
    calibrated = run_case(Case("decentralized_no_projection", tol, calibrated=geom), keep_series=True)
    ideal = run_case(Case("decentralized_no_projection", 0.0), keep_series=True)
    assert hold_growth(nominal, hold) > 1.0  # N·m/s: the S-channels fight on the nominal model
    assert abs(hold_growth(calibrated, hold)) < max(0.05, 2 * abs(hold_growth(ideal, hold)))
    assert math.isfinite(gpc.rms_error)
