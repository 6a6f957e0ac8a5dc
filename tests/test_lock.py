"""The committed lock is what `make` installs, and it covers what pyproject.toml asks for."""

from __future__ import annotations

import re
import sys
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.markers import Marker
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements" / "lock.txt"
MAKE_STAMP = Path(sys.prefix) / ".installed"  # written by the Makefile after installing the lock


def locked_pins() -> dict[str, str]:
    """name → version of every lock entry whose environment marker holds on this interpreter."""
    pins = {}
    for m in re.finditer(
        r"^([A-Za-z0-9._-]+)==([^\s;\\]+)\s*(?:;\s*([^\\\n]+?))?\s*\\?$", LOCK.read_text(), re.M
    ):
        name, version, marker = m.groups()
        if marker is None or Marker(marker).evaluate():
            pins[canonicalize_name(name)] = version
    return pins


def test_the_lock_pins_every_dependency_and_extra_of_pyproject() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    wanted = list(project["dependencies"])
    for extra in project.get("optional-dependencies", {}).values():
        wanted += extra
    pins = locked_pins()
    for spec in map(Requirement, wanted):
        if spec.marker is not None and not spec.marker.evaluate():
            continue
        if canonicalize_name(spec.name) == canonicalize_name(project["name"]):
            assert set(spec.extras) <= set(project["optional-dependencies"]), spec
            continue  # an extra naming others of this project (checked here themselves)
        name = canonicalize_name(spec.name)
        assert name in pins, f"{spec.name} is in pyproject.toml but not in {LOCK.name}: run `make lock`"
        assert spec.specifier.contains(pins[name], prereleases=True), (spec, pins[name])


@pytest.mark.skipif(not MAKE_STAMP.exists(), reason="not the environment `make` installs from the lock")
def test_this_environment_is_the_lock() -> None:
    for name, version in locked_pins().items():
        if name in {"numba", "llvmlite"} and not _installed(name):
            continue  # the pure-Python fallback of the Makefile (requirements/lock-pure.txt)
        assert _installed(name) == version, f"{name}: installed {_installed(name)}, locked {version}"


def _installed(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None
