"""Ending a run on a signal the way Ctrl-C does: SIGINT, SIGTERM (``timeout``, ``kill``, systemd, CI
cancelling a job) and SIGHUP (the terminal closed) each become a request to stop that the run loop
takes at its next period boundary, so the period in progress completes and every count (periods,
recording rows, CAN-log SYNCs, lateness samples) agrees; the recording and the CAN log are then
written as on a normal end and the exit code is 128 + the signal (redpar_hil.exit_codes).

    with stop_on_signals() as stop:
        while not stop():
            one_period()
    return stop.exit_code          # None: no signal came

A run that does not reach a period boundary within ``grace`` seconds of the first signal (a hung
bus) is aborted by the next one with KeyboardInterrupt, as a plain Ctrl-C always did; inside
``stop.shield()`` (writing the outputs) signals are only remembered.  ``defer=False`` raises
KeyboardInterrupt on every signal at once, for loops that already end on KeyboardInterrupt.
Signals can be handled in the main thread only; elsewhere the context installs nothing and the
request stays unset.  Nested use shares the outer request; the previous handlers come back on exit.
"""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from collections.abc import Iterator
from types import FrameType

from .. import exit_codes

STOP_SIGNALS: tuple[signal.Signals, ...] = tuple(
    s for s in (getattr(signal, n, None) for n in ("SIGINT", "SIGTERM", "SIGHUP")) if s is not None
)


class StopRequest:
    """The first stop signal received (``signum``); calling it says whether one came (a
    ``should_stop`` for the runners)."""

    def __init__(self, defer: bool = True, grace: float = 2.0) -> None:
        self.defer = defer
        self.grace = grace  # s after the first signal during which further ones are only counted
        self.signum: int | None = None
        self.count = 0
        self._first_at = 0.0
        self._shielded = 0

    def __call__(self) -> bool:
        return self.signum is not None

    @property
    def name(self) -> str | None:
        """The signal's name (SIGTERM), or None."""
        return signal.Signals(self.signum).name if self.signum is not None else None

    @property
    def exit_code(self) -> int | None:
        """128 + the signal, or None if no signal came."""
        return exit_codes.interrupted(self.signum) if self.signum is not None else None

    def note(self, signum: int) -> None:
        """Remember ``signum`` if it is the first (a KeyboardInterrupt caught elsewhere is SIGINT)."""
        self.count += 1
        if self.signum is None:
            self.signum = int(signum)
            self._first_at = time.monotonic()

    def handle(self, signum: int, frame: FrameType | None = None) -> None:
        """The signal handler: remember, and raise KeyboardInterrupt where a stop cannot wait."""
        first = self.signum is None
        self.note(signum)
        if self._shielded:
            return
        if not self.defer or (not first and time.monotonic() - self._first_at > self.grace):
            raise KeyboardInterrupt

    @contextlib.contextmanager
    def shield(self) -> Iterator[None]:
        """Inside: signals are remembered only, never raised (while the outputs are written)."""
        self._shielded += 1
        try:
            yield
        finally:
            self._shielded -= 1


_active: StopRequest | None = None


@contextlib.contextmanager
def stop_on_signals(
    signals: tuple[int, ...] = STOP_SIGNALS, *, defer: bool = True, grace: float = 2.0
) -> Iterator[StopRequest]:
    """SIGINT / SIGTERM / SIGHUP as a stop request inside the block (see the module doc)."""
    global _active
    if _active is not None:  # nested (a runner inside the CLI's block): one request for both
        yield _active
        return
    request = StopRequest(defer=defer, grace=grace)
    if threading.current_thread() is not threading.main_thread():
        yield request
        return
    previous = {s: signal.signal(s, request.handle) for s in signals}
    _active = request
    try:
        yield request
    finally:
        _active = None
        for s, handler in previous.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)
