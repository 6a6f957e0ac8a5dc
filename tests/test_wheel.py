"""The package runs outside its checkout (issue 12.14): a wheel built from the tree carries the DBC
(firmware_model/resources.py, setup.py), installs into a fresh virtual environment and runs a
short lockstep run from another directory. No network: the wheel is built without build isolation
and installed with --no-deps --no-index; the running environment's site-packages are made visible
to the new one through a .pth file, for the dependencies only."""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

from firmware_model.codec import DBC_ENV_VAR
from firmware_model.resources import DATA_DIRS
from redpar_hil.rig.plant_kernel import ENV as PLANT_KERNEL_ENV

ROOT = Path(__file__).resolve().parents[1]


def _clean_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", DBC_ENV_VAR, "PYTHONHOME")}
    env[PLANT_KERNEL_ENV] = "0"  # the pure-Python plant: no numba compile in a fresh site-packages
    env.update(extra)
    return env


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh venv with the wheel installed; returns its python."""
    tmp = tmp_path_factory.mktemp("wheel")
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
         "-q", "-w", str(tmp / "dist"), str(ROOT)],
        capture_output=True, text=True, timeout=300, env=_clean_env(),
    )  # fmt: skip
    assert build.returncode == 0, build.stderr
    (wheel,) = (tmp / "dist").glob("redpar_hil-*.whl")
    env_dir = tmp / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    python = env_dir / "bin" / "python"
    site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    # the dependencies (numpy, cantools, ...) from the running environment, after the venv's own
    (Path(site) / "_running_env_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    install = subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "--no-index",
         "-q", str(wheel)],
        capture_output=True, text=True, timeout=300, env=_clean_env(),
    )  # fmt: skip
    assert install.returncode == 0, install.stderr
    return python


@pytest.mark.slow
def test_the_installed_wheel_carries_its_data_and_runs_from_another_directory(
    installed: Path, tmp_path: Path
) -> None:
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    probe = subprocess.run(
        [str(installed), "-c",
         "import firmware_model, redpar_hil; from firmware_model.codec import default_dbc_path; "
         "print(firmware_model.__file__); print(redpar_hil.__file__); print(default_dbc_path())"],
        capture_output=True, text=True, cwd=elsewhere, env=_clean_env(), check=True,
    ).stdout.split()  # fmt: skip
    venv_dir = installed.parent.parent
    for path in probe:  # the installed code and its DBC, not the checkout's
        assert Path(path).is_relative_to(venv_dir) and not Path(path).is_relative_to(ROOT), probe
    for name in DATA_DIRS:
        assert (Path(probe[0]).parent / "_data" / name).is_dir()
    assert Path(probe[2]).read_bytes() == (ROOT / "dbc" / "redpar_hil.dbc").read_bytes()

    script = installed.parent / "redpar-hil"
    args = ["run", "--mode", "lockstep", "--no-dashboard", "--duration", "0.5", "--interface", "virtual"]
    result = subprocess.run(
        [str(script), *args, "--record", "r.npz"],
        capture_output=True, text=True, cwd=elsewhere, env=_clean_env(), timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "completed" in result.stdout and (elsewhere / "r.npz").is_file()

    # REDPAR_HIL_DBC still overrides the packaged file
    missing = tmp_path / "no-such.dbc"
    code = "from firmware_model.codec import default_dbc_path; print(default_dbc_path())"
    override = subprocess.run(
        [str(installed), "-c", code],
        capture_output=True, text=True, cwd=elsewhere, env=_clean_env(**{DBC_ENV_VAR: str(missing)}),
        check=True,
    )  # fmt: skip
    assert override.stdout.strip() == str(missing)
