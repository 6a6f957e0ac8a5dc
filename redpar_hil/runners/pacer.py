"""Wall-clock pacing of the real-time runner: wait for each period boundary and say how late it came.

The pacer sleeps until `busy_wait` s before the boundary and spins from there.  Spinning costs a CPU,
but its timing does not depend on when the kernel wakes a sleeping process: on the 2-CPU VM these
figures were taken on, a sleep overshot by 0.3-1 ms in about 1 % of the periods, while a spinning
pacer alone met every 2 ms boundary within 0.6 ms (docs/PERFORMANCE.md, `redpar-hil bench --only realtime`).
"""

from __future__ import annotations

import time
from collections.abc import Iterable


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


def lateness_percentiles(lateness: Iterable[float]) -> dict[str, float]:
    """p50, p99, p99.9 and max of per-period lateness (s); empty for no periods."""
    data = sorted(lateness)
    if not data:
        return {}
    n = len(data)
    pick = {name: data[min(n - 1, int(q * n))] for name, q in (("p50", 0.5), ("p99", 0.99), ("p99.9", 0.999))}
    return pick | {"max": data[-1]}
