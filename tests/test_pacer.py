"""The real-time pacer: boundaries on a fixed grid, lateness measured, bad settings refused."""

from __future__ import annotations

import time

import pytest

from redpar_hil.runners.pacer import Pacer, lateness_percentiles


def test_a_boundary_in_the_past_returns_at_once_with_its_lateness() -> None:
    pacer = Pacer(0.002, busy_wait=0.0003, start_delay=-1.0)  # boundary 0 was a second ago
    t0 = time.perf_counter()
    late = pacer.wait(0)
    assert late >= 1.0 and time.perf_counter() - t0 < 0.5
    assert pacer.wait(500) >= 0.0  # boundary 500 is at t0 + 1 s - 1 s: also due


@pytest.mark.parametrize("busy_wait", [None, 0.0, 0.0005])
def test_wait_never_returns_before_the_boundary(busy_wait: float | None) -> None:
    pacer = Pacer(0.001, busy_wait=busy_wait, start_delay=0.0)
    for n in range(1, 6):
        late = pacer.wait(n)
        assert late >= 0.0 and time.perf_counter() >= pacer.t0 + n * 0.001


@pytest.mark.parametrize(("period", "busy_wait"), [(0.0, None), (-0.002, None), (0.002, -1e-4)])
def test_bad_settings_are_refused(period: float, busy_wait: float | None) -> None:
    with pytest.raises(ValueError, match="must be"):
        Pacer(period, busy_wait)


def test_lateness_percentiles_pick_from_the_sorted_values() -> None:
    values = [i * 1e-6 for i in range(1000, 0, -1)]  # 1 … 1000 µs, reversed
    pct = lateness_percentiles(values)
    assert pct == {"p50": 501 * 1e-6, "p99": 991 * 1e-6, "p99.9": 1000 * 1e-6, "max": 1000 * 1e-6}
    assert lateness_percentiles([]) == {}
