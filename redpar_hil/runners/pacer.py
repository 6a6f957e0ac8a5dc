"""Wall-clock pacing of the real-time runner: wait for each period boundary and say how late it came.

The pacer sleeps until `busy_wait` s before the boundary and spins from there.  Spinning costs a CPU,
but its timing does not depend on when the kernel wakes a sleeping process: on the 2-CPU VM these
figures were taken on, a sleep overshot by 0.3-1 ms in about 1 % of the periods, while a spinning
pacer alone met every 2 ms boundary within 0.6 ms (docs/PERFORMANCE.md, `redpar-hil bench --only realtime`).
"""

from __future__ import annotations

import contextlib
import gc
import math
import os
import time
from array import array
from collections.abc import Iterator


def freeze_start_up() -> None:
    """Before a real-time loop: the objects of the start-up (numba's and LLVM's ≈ 90 000 among them)
    out of the garbage collector's way.  A full collection walks every tracked object: ≈ 60 ms with
    numba loaded, 30 periods at 2 ms, whenever the collector's thresholds say so.  What is frozen
    stays alive (it would have anyway); what the loop makes is collected as before."""
    gc.collect()
    gc.freeze()


class Pacer:
    """Period boundaries t0 + n·Ts on ``time.perf_counter``; ``busy_wait=None`` spins the whole period."""

    def __init__(self, period: float, busy_wait: float | None = None, start_delay: float = 0.01) -> None:
        if not period > 0:
            raise ValueError(f"period must be > 0 s, got {period}")
        if busy_wait is not None and not busy_wait >= 0:
            raise ValueError(f"busy_wait must be >= 0 s or None (spin), got {busy_wait}")
        self.period = period
        self.busy_wait = busy_wait
        self.t0 = time.perf_counter() + start_delay

    def boundary(self, n: int) -> float:
        """Time of boundary n on ``time.perf_counter`` (s)."""
        return self.t0 + n * self.period

    def wait(self, n: int) -> float:
        """Return at boundary n (at once if it has passed) with its lateness in s.

        A late boundary does not move the grid: the periods after it follow as fast as they run
        until the loop is back on time, so simulated and wall time stay locked together."""
        clock = time.perf_counter
        due = self.boundary(n)
        if self.busy_wait is not None:
            remaining = due - clock()
            if remaining > self.busy_wait:
                time.sleep(remaining - self.busy_wait)
        while clock() < due:
            pass
        return clock() - due


class LatenessHistogram:
    """The lateness of every real-time period in 1 µs bins up to `span` s: memory stays ≈ 160 KiB
    however long the run (a list of floats grew by 8 B a period, 14 MB an hour at 2 ms).

    Exact: the count, the periods later than `late_threshold`, min and max.  Percentiles are read
    from the bins: the lower edge of the bin the exact percentile falls in (≤ it, by < 1 µs); one
    beyond `span` reports the exact max (an upper bound)."""

    PERCENTILES = (("p50", 0.5), ("p99", 0.99), ("p99.9", 0.999))

    def __init__(self, late_threshold: float, span: float = 0.02, resolution: float = 1e-6) -> None:
        if not (span > 0 and resolution > 0):
            raise ValueError(f"span and resolution must be > 0 s, got {span}, {resolution}")
        self.late_threshold = late_threshold
        self.resolution = resolution
        self._last = round(span / resolution)  # bins 0 .. last-1 cover [0, span); bin last: beyond
        self._bins = array("q", bytes(8 * (self._last + 1)))
        self.count = 0
        self.late = 0
        self.min = math.inf
        self.max = 0.0

    def add(self, lateness: float) -> None:
        """Count one period that started `lateness` s after its boundary (≥ 0)."""
        self.count += 1
        if lateness > self.late_threshold:
            self.late += 1
        if lateness < self.min:
            self.min = lateness
        if lateness > self.max:
            self.max = lateness
        i = int(lateness / self.resolution) if lateness > 0 else 0
        self._bins[i if i < self._last else self._last] += 1

    def __len__(self) -> int:
        return self.count

    def percentiles(self) -> dict[str, float]:
        """p50, p99, p99.9 (s, to the bin) and max (exact); empty for no periods."""
        if not self.count:
            return {}
        ranks = [(name, min(self.count - 1, int(q * self.count))) for name, q in self.PERCENTILES]
        out: dict[str, float] = {}
        seen = 0
        for i, c in enumerate(self._bins):
            seen += c
            while ranks and ranks[0][1] < seen:
                out[ranks.pop(0)[0]] = self.max if i == self._last else i * self.resolution
            if not ranks:
                break
        return out | {"max": self.max}


ROLE_BUSY_WAIT = 0.0005  # s a pacer spins before a boundary where it must not hold a CPU (it sleeps before)
SPLIT_RT_PRIORITY = 10  # SCHED_FIFO priority --role split gives its controller and rig where permitted


def fifo_permitted(priority: int) -> bool:
    """Whether this process may run under SCHED_FIFO ``priority`` (tried, then undone)."""
    try:
        with fifo_priority(priority):
            return True
    except PriorityError:
        return False


class PriorityError(RuntimeError):
    """SCHED_FIFO could not be set (one line: why, and what it needs)."""


@contextlib.contextmanager
def fifo_priority(priority: int | None) -> Iterator[None]:
    """This process under SCHED_FIFO at ``priority`` inside the block (None: unchanged): the
    periods of a real-time party then preempt every ordinary process of the machine.  Linux, root
    or CAP_SYS_NICE; the kernel keeps 5 % of each second for the others (sched_rt_runtime_us), so a
    pacer that spins the whole period is stopped for tens of ms a second - sleep before the
    boundary with it (--busy-wait)."""
    if priority is None:
        yield
        return
    if not hasattr(os, "sched_setscheduler"):
        raise PriorityError("SCHED_FIFO needs Linux (os.sched_setscheduler)")
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, ValueError) as exc:
        why = getattr(exc, "strerror", None) or str(exc)
        raise PriorityError(
            f"cannot run under SCHED_FIFO priority {priority}: {why} (needs root or CAP_SYS_NICE)"
        ) from None
    try:
        yield
    finally:
        os.sched_setscheduler(0, before[0], before[1])
