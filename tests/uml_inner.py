"""pytest plugin for the run inside User-Mode Linux (tests/test_uml.py loads it with ``-p uml_inner``):
each test's outcome, phase by phase, as one JSON line in the file ``$REDPAR_UML_REPORT``."""

from __future__ import annotations

import json
import os

import pytest


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    """A test's call, and any setup or teardown that did not pass (a skip is a setup outcome)."""
    if report.when != "call" and report.passed:
        return
    if report.skipped and isinstance(report.longrepr, tuple):
        text = str(report.longrepr[2])  # (path, line, "Skipped: reason")
    else:
        text = report.longreprtext
    line = {"nodeid": report.nodeid, "when": report.when, "outcome": report.outcome, "text": text}
    line["seconds"] = round(report.duration, 3)
    with open(os.environ["REDPAR_UML_REPORT"], "a", encoding="utf-8") as out:
        out.write(json.dumps(line) + "\n")
