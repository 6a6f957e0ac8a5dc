"""The property tests' draws are the same on every machine and every run (tests/conftest.py), unless a
developer asks for random ones (REDPAR_HIL_HYPOTHESIS=explore)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

EXPLORING = os.environ.get("REDPAR_HIL_HYPOTHESIS", "").strip() == "explore"


def _draws() -> list[tuple[float, int]]:
    """Every example one @given test is called with."""
    seen: list[tuple[float, int]] = []

    @settings(max_examples=30, deadline=None)
    @given(st.floats(-1.0, 1.0), st.integers(0, 2**31))
    def record(x: float, n: int) -> None:
        seen.append((x, n))

    record()
    return seen


@pytest.mark.skipif(EXPLORING, reason="REDPAR_HIL_HYPOTHESIS=explore: random draws asked for")
def test_the_suite_draws_the_same_examples_every_time() -> None:
    """Derandomized, no example database (a database would replay an earlier run's failures first):
    two runs of the same property test see the same examples."""
    assert settings.default.derandomize and settings.default.database is None
    first, second = _draws(), _draws()
    assert len(first) == 30 and first == second


def test_explore_draws_at_random_and_a_wrong_profile_is_one_line(tmp_path: Path) -> None:
    """REDPAR_HIL_HYPOTHESIS=explore loads random draws and the example database (which replays a
    failure first), also where a CI variable is set (Hypothesis then loads its own "ci" profile, which
    has no database); an unknown name is refused in one line."""
    probe = tmp_path / "test_probe.py"
    probe.write_text(
        "from hypothesis import settings\n"
        "def test_profile():\n"
        "    assert not settings.default.derandomize and settings.default.database is not None\n"
    )
    conftest = Path(__file__).with_name("conftest.py")
    (tmp_path / "conftest.py").write_text(conftest.read_text())

    def pytest_in(value: str) -> subprocess.CompletedProcess[str]:
        env = {**os.environ, "REDPAR_HIL_HYPOTHESIS": value, "CI": "true"}
        return subprocess.run(
            [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(probe)],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )

    ok = pytest_in("explore")
    assert ok.returncode == 0, ok.stdout + ok.stderr
    bad = pytest_in("random")
    assert bad.returncode != 0
    assert "REDPAR_HIL_HYPOTHESIS='random' is not a profile: use 'explore'" in bad.stderr
    assert "Traceback" not in bad.stderr
