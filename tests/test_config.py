"""Configuration: the reference robot loads, and bad input is refused with a message that helps."""

from __future__ import annotations

from pathlib import Path

import pytest

from redpar_hil.config import ConfigError, load_robot


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "robot.toml"
    p.write_text(text)
    return p


def test_reference_robot_values() -> None:
    r = load_robot()
    assert r.nominal.base_points[0] == (-0.3, -0.3)
    assert r.drive.limit_permille == 2000
    assert r.drive.nm_per_permille == pytest.approx(0.02)
    assert r.drive.rad_per_increment == pytest.approx(2 * 3.141592653589793 / 655360)
    assert r.period == 0.002


def test_random_inaccuracy_is_deterministic_and_within_tolerance() -> None:
    a, b = load_robot().true_geometry, load_robot().true_geometry
    assert a == b
    nominal = load_robot().nominal
    devs = [t - n for t, n in zip(a.proximal_lengths, nominal.proximal_lengths, strict=True)]
    assert all(0 < abs(d) <= 0.0005 for d in devs)


def test_unknown_key_names_the_valid_ones(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"unknown key\(s\) 'gear' in \[drive\]; valid keys: .*gear_ratio"):
        load_robot(_write(tmp_path, "[drive]\ngear = 3\n"))


def test_negative_length_names_key_and_range(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"geometry.proximal_length: -0.3 is outside the valid range"):
        load_robot(_write(tmp_path, "[geometry]\nproximal_length = -0.3\n"))


def test_wrong_type_and_syntax(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"drive.encoder_increments: expected an integer"):
        load_robot(_write(tmp_path, "[drive]\nencoder_increments = 'many'\n"))
    with pytest.raises(ConfigError, match="TOML syntax error"):
        load_robot(_write(tmp_path, "[drive\n"))
    with pytest.raises(ConfigError, match="no such configuration file"):
        load_robot(tmp_path / "missing.toml")


def test_unreachable_base_point_is_refused(tmp_path: Path) -> None:
    text = "[geometry]\nbase_points = [[-0.3, -0.3], [0.3, -0.3], [0.3, 0.3], [-0.9, 0.9]]\n"
    with pytest.raises(ConfigError, match=r"nominal geometry cannot serve the workspace.*arm 4"):
        load_robot(_write(tmp_path, text))


def test_explicit_and_ideal_inaccuracy(tmp_path: Path) -> None:
    text = '[inaccuracy]\nmode = "explicit"\nproximal_length_deviation = [0.001, 0, 0, 0]\n'
    r = load_robot(_write(tmp_path, text))
    assert r.true_geometry.proximal_lengths[0] == pytest.approx(0.301)
    assert load_robot().ideal().true_geometry == load_robot().nominal
    with pytest.raises(ConfigError, match="'sometimes' is not one of"):
        load_robot(_write(tmp_path, '[inaccuracy]\nmode = "sometimes"\n'))
