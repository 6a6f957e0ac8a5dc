"""Shared pytest set-up: the Hypothesis profile, the project's message set, and a guard against
leaked virtual CAN buses.

Property tests draw the same examples on every machine and every run: the ``derandomized`` profile
(``derandomize=True``, no example database) is loaded here, before any test module builds its
``@settings``.  ``REDPAR_HIL_HYPOTHESIS=explore`` (``make test HYPOTHESIS=explore``) loads the
``explore`` profile instead: random draws (``--hypothesis-seed=N`` picks them) and the example
database in ``.hypothesis/``, which replays a failure first on the next run.  What exploring finds is
fixed and pinned as an ``@example`` of its test (README, "Tests").
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest
from can.interfaces import virtual
from hypothesis import HealthCheck, settings

from firmware_model.codec import MessageSet

HYPOTHESIS_PROFILE_VARIABLE = "REDPAR_HIL_HYPOTHESIS"
# Both profiles start from Hypothesis's own defaults, not from whatever profile is loaded: Hypothesis
# loads its "ci" profile (no database) where a CI variable is set, and that must not change the suite.
# No deadline and no too_slow check: an outcome never hangs on the wall clock.
_NOT_TIMED = {"deadline": None, "suppress_health_check": [HealthCheck.too_slow], "print_blob": True}
_HYPOTHESIS_DEFAULTS = settings.get_profile("default")
settings.register_profile("derandomized", _HYPOTHESIS_DEFAULTS, derandomize=True, database=None, **_NOT_TIMED)
settings.register_profile("explore", _HYPOTHESIS_DEFAULTS, derandomize=False, **_NOT_TIMED)
_PROFILE = os.environ.get(HYPOTHESIS_PROFILE_VARIABLE, "").strip() or "derandomized"
_KNOWN = _PROFILE in ("derandomized", "explore")
if _KNOWN:
    settings.load_profile(_PROFILE)


def pytest_configure(config: pytest.Config) -> None:
    """Refuse an unknown REDPAR_HIL_HYPOTHESIS in one line, before anything is collected."""
    if not _KNOWN:
        raise pytest.UsageError(
            f"{HYPOTHESIS_PROFILE_VARIABLE}={_PROFILE!r} is not a profile: use 'explore' (random draws) "
            "or 'derandomized' (the default: the same draws on every machine)"
        )


def _open_virtual_handles() -> dict[object, int]:
    """Open python-can virtual bus handles per channel (each handle owns one queue in the channel)."""
    with virtual.channels_lock:
        return {channel: len(queues) for channel, queues in virtual.channels.items()}


@pytest.fixture(autouse=True)
def check_unclosed_virtual_channel() -> Iterator[None]:
    """Fail a test that leaves a python-can virtual bus open (as python-can's own test suite does).

    python-can's fixture asserts ``virtual.channels`` is empty after each test; this one compares with
    the state before the test, so a leak is reported once, by the test that caused it.
    """
    before = _open_virtual_handles()
    yield
    after = _open_virtual_handles()
    leaked = {ch: n - before.get(ch, 0) for ch, n in after.items() if n > before.get(ch, 0)}
    assert not leaked, f"virtual CAN bus handles left open (channel: count): {leaked}; call bus.shutdown()"


@pytest.fixture(scope="session")
def message_set() -> MessageSet:
    """The project's DBC, loaded and compiled once per test session."""
    return MessageSet.load()


@pytest.fixture
def shared_bus() -> tuple[str, str]:
    """(interface, channel) of the bus a split picks here: SocketCAN vcan0 where it is up, else an
    interface-local udp_multicast group of its own; skipped where neither can be opened."""
    from redpar_hil.wire.bus import BusOpenError, BusSettings, open_bus, socketcan_available
    from redpar_hil.wire.remote import shutdown_quietly
    from redpar_hil.wire.udp import interface_local_group

    if socketcan_available()[0]:
        return "socketcan", "vcan0"
    settings = BusSettings("udp_multicast", interface_local_group(), 1_000_000)
    try:
        shutdown_quietly(open_bus(settings))
    except BusOpenError as exc:
        pytest.skip(f"no bus between processes here: {exc}")
    return "udp_multicast", str(settings.channel)
