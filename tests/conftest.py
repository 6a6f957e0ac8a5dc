"""Shared pytest fixtures: the project's message set, and a guard against leaked virtual CAN buses."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from can.interfaces import virtual

from firmware_model.codec import MessageSet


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
