"""Exit codes of `redpar-hil` / `tools/hil_sim.py`, one per way a run can end, so that a script or CI
can tell them apart (documented in the README and `redpar-hil run --help`)."""

from __future__ import annotations

import signal

COMPLETED = 0  # the run did what it was asked: trajectory (and hold) done, or the requested periods
INTERNAL_ERROR = 1  # a bug: an exception the program did not expect (a traceback is printed)
USAGE = 2  # bad input: option, config file, path, bus name, fault spec (one line on stderr)
FIRMWARE_STOP = 3  # the firmware stopped the drives: drive fault/EMCY, missing TPDO1, encoder, workspace, ...
BUS_LOST = 4  # the CAN bus went away under the run (interface down, bus server gone)


def interrupted(signum: int = signal.SIGINT) -> int:
    """128 + signal number, as a shell reports a process ended by that signal (Ctrl-C 130, SIGTERM
    143, SIGHUP 129); the run was stopped cleanly, its recording written."""
    return 128 + int(signum)
