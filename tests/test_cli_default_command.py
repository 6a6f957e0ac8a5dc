"""`redpar-hil` without a subcommand runs `run` (issue 12.7), as its help says."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from redpar_hil.cli import main

ROOT = Path(__file__).resolve().parents[1]
OPTIONS = ["--mode", "lockstep", "--no-dashboard", "--interface", "virtual", "--duration", "0.05"]


def test_run_options_without_a_subcommand_run(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(OPTIONS) == 0
    out = capsys.readouterr().out
    assert "completed" in out and "decentralized (fixed, lockstep)" in out


def test_the_console_script_entry_runs_run_by_default(tmp_path: Path) -> None:
    """`redpar-hil --mode lockstep ...`: the console script calls main() with no default command."""
    proc = subprocess.run(
        [sys.executable, "-c", "import sys; from redpar_hil.cli import main; sys.exit(main())", *OPTIONS],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    assert "invalid choice" not in proc.stderr and "completed" in proc.stdout


def test_top_level_help_lists_the_commands_and_names_the_default(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "busload" in text and "compare" in text  # the top-level help, not run's
    assert "Without a COMMAND, run is run" in text


def test_a_subcommand_is_still_taken_as_one(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["busload"]) == 0
    assert "SYNC" in capsys.readouterr().out


def test_an_unknown_word_is_refused_as_an_argument_of_run(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["lockstep"]) == 2
    err = capsys.readouterr().err
    assert "unrecognized arguments: lockstep" in err and "invalid choice" not in err
