"""The real-time pacer: boundaries on a fixed grid, lateness measured, bad settings refused."""

from __future__ import annotations

import random
import time

import pytest

from redpar_hil.runners import pacer as pacer_module
from redpar_hil.runners.pacer import LatenessHistogram, Pacer


def test_a_boundary_in_the_past_returns_at_once_with_its_lateness(monkeypatch: pytest.MonkeyPatch) -> None:
    """A passed boundary is not waited for: no sleep (it would fail here), and the lateness returned
    is the time since the boundary, measured (not how long the call took: that is the machine's)."""
    pacer = Pacer(0.002, busy_wait=0.0003, start_delay=-1.0)  # boundary 0 was a second ago

    def no_sleep(seconds: float) -> None:
        raise AssertionError(f"slept {seconds} s for a boundary that had passed")

    monkeypatch.setattr(pacer_module.time, "sleep", no_sleep)
    late = pacer.wait(0)
    assert 1.0 <= late <= time.perf_counter() - pacer.boundary(0)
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


def _exact(values: list[float]) -> dict[str, float]:
    data = sorted(values)
    pick = {k: data[min(len(data) - 1, int(q * len(data)))] for k, q in LatenessHistogram.PERCENTILES}
    return pick | {"max": data[-1]}


def test_histogram_percentiles_are_the_exact_ones_floored_to_the_bin() -> None:
    """Against sorting every value: p50/p99/p99.9 within one 1 µs bin below, max, min and the late
    count exact; a percentile beyond the binned span reports the exact max."""
    rng = random.Random(3)
    values = [rng.expovariate(1 / 40e-6) for _ in range(20_000)]  # a loop's usual µs of lateness
    values += [rng.uniform(2e-3, 9e-3) for _ in range(30)]  # and a few host pauses
    hist = LatenessHistogram(late_threshold=1e-3, span=0.02)
    for v in values:
        hist.add(v)
    exact = _exact(values)
    got = hist.percentiles()
    assert set(got) == set(exact) and got["max"] == exact["max"] == hist.max
    for name, _ in LatenessHistogram.PERCENTILES:
        assert exact[name] - 1e-6 < got[name] <= exact[name] + 1e-15, name  # (rounding of the bin edge)
    assert len(hist) == len(values) and hist.min == min(values)
    assert hist.late == sum(1 for v in values if v > 1e-3)

    short = LatenessHistogram(late_threshold=1e-3, span=1e-3)  # p99.9 lies beyond the span
    for v in values:
        short.add(v)
    assert short.percentiles()["p99.9"] == max(values)
    assert LatenessHistogram(1e-3).percentiles() == {}


def test_histogram_memory_does_not_grow_with_the_run() -> None:
    hist = LatenessHistogram(late_threshold=1e-3)
    size = hist._bins.buffer_info()[1]
    for n in range(100_000):
        hist.add((n % 997) * 1e-6)
    assert hist._bins.buffer_info()[1] == size and len(hist) == 100_000


def test_freeze_start_up_takes_what_exists_out_of_the_collectors_passes() -> None:
    """What exists before a real-time loop is frozen (a full collection would walk it: ≈ 60 ms with
    numba loaded); what is made after is collected as before."""
    import gc

    from redpar_hil.runners.pacer import freeze_start_up

    made_before = [[i] for i in range(20000)]
    try:
        freeze_start_up()
        assert gc.get_freeze_count() >= len(made_before)
    finally:
        gc.unfreeze()
