"""Following-error supervision of the tool point (CiA 402 0x6065 following error window, 0x6066
following error time out), as the controller firmware runs it in the cyclic phase.

The firmware compares the reference point of each period with the tool point it measures (the
nominal forward kinematics of the four encoders). When the distance stays beyond the window for
more than ``periods`` consecutive periods, the controller quick-stops all drives with its own stop
reason: the mechanism no longer follows (torque saturated, a stalled or blocked arm, a law that
does not track), and going on would only let the error grow. Periods without feedback (a missing
TPDO1) measure nothing and neither count nor reset the time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .stops import FOLLOWING_ERROR, Stop, StopCode

__all__ = ["FOLLOWING_ERROR", "FollowingErrorMonitor"]


@dataclass
class FollowingErrorMonitor:
    """Counts consecutive periods with |x_des − x_meas| > window; trips after more than ``periods``.

    window: m at the tool point (0 = supervision off); periods: the time out in control periods
    (0: trip in the first period beyond the window); period: Ts (s), for the message.
    """

    window: float
    periods: int
    period: float
    over: int = 0  # consecutive periods beyond the window
    error: float = 0.0  # m, this period's following error
    peak: float = 0.0  # m, the largest since the last reset

    def reset(self) -> None:
        """Start of the cyclic phase (boot or after a fault reset)."""
        self.over = 0
        self.error = 0.0
        self.peak = 0.0

    def check(self, desired: tuple[float, float], measured: tuple[float, float]) -> Stop | None:
        """This period's reference and measured tool point (m): the stop once the error has stayed
        beyond the window for more than ``periods`` periods, else None.  The distance is
        √(dx² + dy²) (not math.hypot, whose own algorithm the C firmware does not share)."""
        dx, dy = desired[0] - measured[0], desired[1] - measured[1]
        e = math.sqrt(dx * dx + dy * dy)
        self.error = e
        if e > self.peak:
            self.peak = e
        if not self.window or e <= self.window:
            self.over = 0
            return None
        self.over += 1
        if self.over <= self.periods:
            return None
        return Stop(
            StopCode.FOLLOWING_ERROR, ints=(self.over, self.periods), reals=(e, self.window, self.period)
        )
