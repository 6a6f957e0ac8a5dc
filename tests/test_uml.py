"""The SocketCAN tests on a real kernel CAN stack where this kernel has none: one User-Mode Linux boot
with vcan0 (tests/uml_vcan.py) runs the tests marked ``socketcan`` or ``uml`` - and only those -
and each of them is a test here, ``test_in_uml[<file>::<test>]``, with the inner outcome: passed,
skipped with the inner reason, or failed with the inner report.

Skipped as a whole where UML is not installed (the reason says what to install), where vcan0 is up
on this kernel (the SocketCAN tests then run natively, in their own files) and inside UML itself.
The machine is killed after ``UML_TIMEOUT``; its console and the inner output are in the failure.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import uml_vcan

from redpar_hil.wire.bus import socketcan_available

ROOT = Path(__file__).resolve().parents[1]
TESTS = ROOT / "tests"
SELECT = "socketcan or uml"  # the markers of the tests that run inside
UML_TIMEOUT = 2400.0  # s, boot to halt: the whole inner run (measured: see docs/HARDWARE.md)
COLLECT_TIMEOUT = 120.0  # s for collecting the inner tests' IDs here
# inside, the tests' wall-clock bounds (subprocess timeouts, deadlines) are this many times longer: one
# CPU and system calls of 0.1-0.2 ms make a Python start there 3-4x slower than here (0.85 s for
# `python -c pass`, 6 s to import the command line, on the loaded 2-CPU VM)
TIMEOUT_SCALE = 4
_MARKED = re.compile(r"pytest\.mark\.(socketcan|uml)\b")


def _why_not() -> str | None:
    """Why the tests do not run inside UML here, or None."""
    if os.environ.get("REDPAR_UML_REPORT"):
        return "this is the run inside User-Mode Linux"
    native, _ = socketcan_available()
    if native:
        return "vcan0 is up on this kernel: the SocketCAN tests run natively"
    return uml_vcan.missing()


def _inner_files() -> list[str]:
    """The test files with tests marked for the run inside (read as text: nothing imported)."""
    return [
        str(p.relative_to(ROOT))
        for p in sorted(TESTS.glob("test_*.py"))
        if p.name != Path(__file__).name and _MARKED.search(p.read_text(encoding="utf-8"))
    ]


def _collect() -> list[str]:
    """The inner tests' node IDs, as pytest collects them with the markers selected."""
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "--collect-only",
            "-q",
            "-p",
            "no:cacheprovider",
            "-m",
            SELECT,
            *_inner_files(),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=COLLECT_TIMEOUT,
    )
    ids = [line for line in res.stdout.splitlines() if "::" in line and not line.startswith(" ")]
    if res.returncode != 0 or not ids:
        raise RuntimeError(
            f"collecting the tests for UML failed (exit {res.returncode}):\n{res.stdout}{res.stderr}"
        )
    return ids


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "inner" not in metafunc.fixturenames:
        return
    why = _why_not()
    ids = [] if why else _collect()
    metafunc.parametrize(
        "inner",
        ids or [pytest.param(None, marks=pytest.mark.skip(reason=f"SocketCAN tests not run in UML: {why}"))],
        ids=[i.removeprefix("tests/") for i in ids] or ["-"],
    )


@dataclass
class InnerRun:
    """The run inside: per inner node ID its outcome and text, and what to show on failure."""

    results: dict[str, tuple[str, str]]
    run: uml_vcan.UmlRun
    tests: int

    def diagnosis(self) -> str:
        out = self.run.output.read_text(errors="replace").splitlines()[-60:]
        console = self.run.console.read_text(errors="replace").splitlines()[-30:]
        how = (
            f"killed after {UML_TIMEOUT:g} s"
            if self.run.timed_out
            else f"inner pytest exit code {self.run.returncode}"
        )
        return (
            f"UML run {how}; last lines of its output ({self.run.output}):\n"
            + "\n".join(out)
            + f"\n--- the UML kernel's console ({self.run.console}):\n"
            + "\n".join(console)
        )


def _outcome(lines: list[dict[str, str]]) -> tuple[str, str]:
    """One test's outcome from its phase reports: failed > skipped > passed."""
    for outcome in ("failed", "skipped"):
        texts = [f"[{ln['when']}] {ln['text']}" for ln in lines if ln["outcome"] == outcome]
        if texts:
            return outcome, "\n".join(texts)
    return "passed", ""


@pytest.fixture(scope="module")
def inner_run(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[InnerRun]:
    """One UML boot for every selected `test_in_uml` param: the inner pytest on exactly those IDs."""
    wanted = [
        item.callspec.params["inner"]
        for item in request.session.items
        if item.module is request.module and item.callspec.params.get("inner")
    ]
    work = tmp_path_factory.mktemp("uml")
    report = work / "report.jsonl"
    env = dict(os.environ, REDPAR_UML_REPORT=str(report), REDPAR_TIMEOUT_SCALE=str(TIMEOUT_SCALE))
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(TESTS), env.get("PYTHONPATH")]))
    command = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "uml_inner"]
    command += ["--basetemp", str(work / "basetemp"), *wanted]
    run = uml_vcan.run(command, work / "machine", cwd=ROOT, timeout=UML_TIMEOUT, env=env)
    phases: dict[str, list[dict[str, str]]] = {}
    if report.exists():
        for line in report.read_text(encoding="utf-8").splitlines():
            entry = json.loads(line)
            phases.setdefault(entry["nodeid"], []).append(entry)
    results = {nodeid: _outcome(lines) for nodeid, lines in phases.items()}
    yield InnerRun(results, run, len(wanted))
    counts = {o: sum(r[0] == o for r in results.values()) for o in ("passed", "failed", "skipped")}
    plugins = request.config.pluginmanager
    tr, capture = plugins.get_plugin("terminalreporter"), plugins.get_plugin("capturemanager")
    if tr is not None and capture is not None:
        with capture.global_and_fixture_disabled():  # on the terminal, not in the captured teardown
            tr.write_line(
                f"\nUML: {len(wanted)} SocketCAN tests inside User-Mode Linux with vcan0, "
                f"{', '.join(f'{n} {o}' for o, n in counts.items() if n)}, in {run.seconds:.0f} s "
                "(boot to halt)"
            )


@pytest.mark.slow  # minutes: `pytest -m "not slow"` leaves it out
def test_in_uml(inner: str, inner_run: InnerRun) -> None:
    """The inner test's outcome inside UML (with vcan0) as this test's."""
    result = inner_run.results.get(inner)
    if result is None:
        pytest.fail(f"{inner} reported nothing from inside UML. {inner_run.diagnosis()}", pytrace=False)
    outcome, text = result
    if outcome == "skipped":
        pytest.skip(f"inside UML: {text}")
    if outcome == "failed":
        pytest.fail(f"inside UML (vcan0):\n{text}", pytrace=False)
