"""Kinematic calibration (redpar_hil.calibration, `redpar-hil calibrate`): the derivatives against
finite differences, exact recovery from exact angles, the quantisation bound, the unseen directions,
the encoder zero offsets recovered, the configuration round trip and the closed loop on the
calibrated model."""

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
    model_error,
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
OFFSETS = np.array([1.3e-3, -0.4e-3, 1.9e-3, -1.1e-3])  # rad at the arm: encoder zero offsets


def synthetic(
    quantise: bool, external: int = 0, sigma: float = 0.0, offsets: np.ndarray = OFFSETS
) -> Measurements:
    """The encoder readings of the true robot at the grid (its drive angles plus the encoders' zero
    offsets): latched as the drive does (floor), or exact (as the count a perfect latch would give:
    the firmware reads a count at the middle of its increment)."""
    q = np.array([TRUE.inverse(x, y).q1 for x, y in POINTS]) + offsets
    q = np.floor(q / LSB) * LSB if quantise else q - 0.5 * LSB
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
        true_offsets=np.asarray(offsets, dtype=float),
    )


def test_identification_jacobian_matches_finite_differences() -> None:
    m = synthetic(quantise=True, external=2, sigma=5e-6)
    prob = _Problem(m, offsets=True)
    # at the parameters that fit (loop closure down to the quantisation): the variable-projection
    # Jacobian drops the residual × curvature term, exact at zero residual
    p = np.concatenate([geometry_vector(ROBOT.true_geometry), OFFSETS])
    jac = prob.evaluate(p)["J"]
    assert jac.shape[1] == 20
    h = 1e-7
    fd = np.empty_like(jac)
    for j in range(20):
        dp = np.zeros(20)
        dp[j] = h
        fd[:, j] = (prob.evaluate(p + dp, False)["r"] - prob.evaluate(p - dp, False)["r"]) / (2 * h)
    assert np.abs(jac - fd).max() <= 1e-5 * np.abs(jac).max()


def test_exact_angles_and_points_recover_the_true_geometry_and_offsets() -> None:
    ident = identify(synthetic(quantise=False, external=4))
    assert ident.null_rank == 0
    assert np.abs(ident.error).max() < 1e-9  # m and rad
    assert np.abs(ident.offsets - OFFSETS).max() < 1e-9
    assert ident.loop_rms_after < 1e-12 < 1e-6 < ident.loop_rms_before


def test_encoders_alone_cannot_see_placement_scale_and_rotation_and_say_so() -> None:
    """With the offsets identified a rotation of the whole mechanism is unseen too (it turns every
    angle by the same amount, which the offsets absorb); without them the encoders see it."""
    ident = identify(synthetic(quantise=False))
    assert ident.null_rank == 4
    for name in ("x translation", "y translation", "scale", "rotation"):
        assert ident.unseen[name] == pytest.approx(1.0, abs=1e-9), name
    # the estimate is the truth moved, scaled and turned (the seen part exact to second order in
    # the turn, which is curved: δ²·|B|/2 ≈ 2e-8 m for the 0.3 mrad it takes here) ...
    assert np.abs(ident.seen_error).max() < 1e-7
    assert np.abs(ident.error).max() > 1e-5
    # ... to where its placement, scale and turn are the nominal's (kept, not identified)
    p0 = np.concatenate([geometry_vector(ROBOT.nominal), np.zeros(4)])
    kept = _similarity_matrix(p0, rotation=True).T @ (ident.theta - p0)
    assert np.abs(kept).max() < 1e-12
    plain = identify(synthetic(quantise=False, offsets=np.zeros(4)), offsets=False)
    assert plain.null_rank == 3 and plain.unseen["rotation"] < 1e-9
    assert np.abs(plain.seen_error).max() < 1e-9


@pytest.mark.parametrize(("external", "unseen"), [(1, {"scale", "rotation"}), (2, set()), (3, set())])
def test_external_points_fix_the_unseen_directions(external: int, unseen: set[str]) -> None:
    ident = identify(synthetic(quantise=False, external=external))
    assert {n for n, share in ident.unseen.items() if share > 0.5} == unseen
    curved = "rotation" in unseen  # the unseen turn is second-order curved (see above)
    assert np.abs(ident.seen_error).max() < (1e-7 if curved else 1e-9)


@pytest.mark.parametrize("external", [0, 4])
def test_quantised_encoders_recover_every_seen_parameter_within_the_stated_bound(external: int) -> None:
    """Noise-free otherwise: read at the middle of each increment (no mean bias), the error is at
    most 4 σ of the uniform quantisation (σ = LSB/√12 per angle), propagated - for the 16 geometric
    parameters and the 4 encoder offsets alike."""
    ident = identify(synthetic(quantise=True, external=external))
    assert ident.within_bound(4.0).all()
    # the bound is not vacuous: the nominal model's own error is outside it for many parameters
    # (encoders alone leave a weak direction - base points along the distal links with l2 - whose
    # σ is ~190 µm over this ±72 mm grid: docs/CALIBRATION.md)
    true = np.concatenate([geometry_vector(ROBOT.true_geometry), OFFSETS])
    nominal_error = ident.remove_unseen(np.concatenate([geometry_vector(ROBOT.nominal), np.zeros(4)]) - true)
    outside = (np.abs(nominal_error) > 4.0 * ident.predicted_std).sum()
    assert outside >= (8 if external else 3)
    # and the quantisation leaves a calibrated model far better than the nominal one
    half = ROBOT.workspace_half_width
    if external:
        assert model_error(ident, half)[0] < 3e-6
    assert ident.loop_rms_after < 1e-6 < 1e-4 < ident.loop_rms_before


OFFSET_BOUND = 250e-6  # rad: |identified - true| encoder offset, 7 × 7 grid, 4 tracker points of σ 5 µm
# (4 σ of the propagated tracker and quantisation noise, σ ≈ 58 µrad: an offset trades against its
# base point moving across its proximal link, which the tool point barely sees; docs/CALIBRATION.md)


def test_calibration_recovers_seeded_encoder_offsets_within_the_stated_bound() -> None:
    """Encoders (quantised) and 4 noisy tracker points (σ = 5 µm): every offset within OFFSET_BOUND,
    a bound the propagated noise explains (4 σ below it), for robots whose offsets were drawn by
    their seed ([robot.inaccuracy] encoder_offset = 2 mrad)."""
    from redpar_hil.calibration import tracker_measurements

    for seed in (1, 2, 3):
        robot = replace(
            ROBOT.with_inaccuracy(0.0005, seed),
            inaccuracy=replace(
                ROBOT.with_inaccuracy(0.0005, seed).inaccuracy, encoder_offset_tolerance=0.002
            ),
        )
        offsets = np.array(robot.true_encoder_offsets)
        assert np.abs(offsets).max() > 5e-4  # drawn, not zero
        true = robot.true_mechanism()
        q = np.floor((np.array([true.inverse(x, y).q1 for x, y in POINTS]) + offsets) / LSB) * LSB
        ext, xy = tracker_measurements(POINTS, 4, 5e-6, seed)
        m = Measurements(
            q, ROBOT.nominal, LSB, ext, xy, 5e-6, robot.true_geometry, POINTS, true_offsets=offsets
        )
        ident = identify(m)
        assert ident.null_rank == 0
        assert np.abs(ident.offsets - offsets).max() < OFFSET_BOUND < 0.25 * np.abs(offsets).max()
        assert 4.0 * ident.predicted_std[16:].max() < OFFSET_BOUND
        assert ident.within_bound(4.0).all()
        half = ROBOT.workspace_half_width
        nominal = tool_point_error(ROBOT.nominal, robot.true_geometry, half, angle_error=tuple(offsets))[0]
        assert model_error(ident, half)[0] < 0.03 * nominal  # the model: ~700 µm -> within 21 µm


def test_identification_is_deterministic() -> None:
    m = synthetic(quantise=True, external=4, sigma=5e-6)
    assert identify(m).estimate == identify(m).estimate


def test_calibrated_offsets_become_the_drives_home_offsets(tmp_path: Path) -> None:
    """[robot.calibrated] encoder_offsets: the boot-up writes minus them, in whole increments, as
    each drive's home offset (0x607C), and the drives report the corrected counts."""
    from redpar_hil.runners.session import home_offsets

    f = tmp_path / "cal.toml"
    est = ROBOT.nominal
    f.write_text(
        dump_toml(
            {
                "robot": {
                    "calibrated": {
                        "base_points": [list(b) for b in est.base_points],
                        "proximal_lengths": list(est.proximal_lengths),
                        "distal_lengths": list(est.distal_lengths),
                        "encoder_offsets": list(OFFSETS),
                    }
                }
            }
        )
    )
    cfg = load_run_config(f)
    assert cfg.robot.calibrated_encoder_offsets == tuple(OFFSETS)
    assert home_offsets(cfg) == tuple(-round(e / LSB) for e in OFFSETS)
    assert home_offsets(load_run_config()) is None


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
    assert ident.null_rank == 4  # translation, scale and (with the offsets) rotation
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
    robot = load_run_config(out).robot
    model = {"calibrated": robot.calibrated, "calibrated_offsets": robot.calibrated_encoder_offsets}
    tol = ROBOT.inaccuracy.tolerance
    gpc = run_case(Case("gpc", tol, **model))
    assert gpc.max_error < 10e-6
    for law in ("decentralized", "centralized"):
        ideal = run_case(Case(law, 0.0))
        calibrated = run_case(Case(law, tol, **model))
        assert calibrated.max_error < 1.5 * ideal.max_error
    hold = load_run_config().trajectory.hold
    nominal = run_case(Case("decentralized_no_projection", tol), keep_series=True)
    calibrated = run_case(Case("decentralized_no_projection", tol, **model), keep_series=True)
    ideal = run_case(Case("decentralized_no_projection", 0.0), keep_series=True)
    assert hold_growth(nominal, hold) > 1.0  # N·m/s: the S-channels fight on the nominal model
    assert abs(hold_growth(calibrated, hold)) < max(0.05, 2 * abs(hold_growth(ideal, hold)))
    assert math.isfinite(gpc.rms_error)
