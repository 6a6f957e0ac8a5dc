"""The drive's raw units and their SI meaning at the arm side (DESIGN.md §2, §4).

The wire carries encoder increments at the motor shaft and torques in per-mille of the rated motor
torque; the firmware converts with the gear ratio and these constants, nothing else.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class DriveScaling:
    """Gear, encoder and torque constants shared by the firmware and the simulated drives."""

    gear_ratio: float  # motor turns per arm turn
    encoder_increments: int  # per motor turn
    rated_torque: float  # N·m at the motor; 1 ‰ of it is the target-torque LSB
    torque_limit: float  # N·m at the motor

    @property
    def rad_per_increment(self) -> float:
        """Arm angle of one encoder increment (rad)."""
        return 2.0 * math.pi / (self.encoder_increments * self.gear_ratio)

    @property
    def nm_per_permille(self) -> float:
        """Arm-side torque of one per-mille of rated motor torque (N·m)."""
        return self.rated_torque * 1e-3 * self.gear_ratio

    @property
    def limit_permille(self) -> int:
        """Torque limit in per-mille of rated torque (the int16 target torque's valid range)."""
        return round(self.torque_limit / self.rated_torque * 1000.0)

    @property
    def arm_torque_limit(self) -> float:
        """Torque limit at the arm side (N·m)."""
        return self.torque_limit * self.gear_ratio

    def increments(self, arm_angle: float) -> int:
        """Encoder count of an arm angle, truncated towards -inf as an incremental encoder counts."""
        return math.floor(arm_angle / self.rad_per_increment)

    def arm_angle(self, increments: int) -> float:
        """Arm angle a count stands for: a count n means an angle in [n, n+1) increments, so it is
        read at the middle of that increment (rad)."""
        return (increments + 0.5) * self.rad_per_increment
