"""What every control law receives and returns each period, and the reference it follows.

The firmware cycle (cycle.py) decodes the frames, estimates the tool state and hands a
`LawInput` to the law; the law returns arm-side torques in N·m and the internals the dashboard and
the recorder show (I/S-channels and their unproductive part).  The cycle quantises the torques
to the wire's per-mille.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..fixed_point import OverflowCounter
from ..friction import FrictionModel
from ..mechanism import Mechanism, Pose
from ..units import DriveScaling


class Reference(Protocol):
    """The desired tool trajectory held by the firmware (the path planner's output)."""

    def sample(self, k: int) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float]]:
        """(x, ẋ, ẍ) desired at period k (m, m/s, m/s²)."""
        ...

    def preview(self, k: int, horizon: int) -> np.ndarray:
        """Desired positions of periods k+1 .. k+horizon, shape (horizon, 2)."""
        ...

    # optional, for the C firmware (native.py), which reads a table: ``table() -> (positions (N, 2),
    # end)``, sample k being position ``min(k, end - 1) mod N`` (end 0: ``k mod N``, lapped forever)


@dataclass(frozen=True, slots=True)
class LawInput:
    """One period's measurements, decoded and converted by the cycle."""

    k: int  # reference index: periods since the cyclic phase began
    q_inc: tuple[int, ...]  # the four encoder counts (increments, 655 360 per arm turn)
    x_meas: tuple[float, float]  # tool point from the nominal forward kinematics (m)
    pose: Pose  # nominal configuration at x_meas (R1 for the projection/redistribution)
    # model-based estimate (x, y, ẋ, ẏ); for a law with uses_estimate False, x_meas and its backward
    # difference (the cycle does not run the estimator for a law that ignores it)
    x_est: tuple[float, float, float, float]
    u_prev: tuple[float, ...]  # u_{k-1} (N·m): the command sent last period, acting during this one
    accel_bias: tuple[float, float] = (0.0, 0.0)  # m/s² the estimator sees the model miss (friction, ...)


@dataclass(frozen=True, slots=True)
class LawOutput:
    """The law's command and the internals worth showing."""

    torque: tuple[float, ...]  # arm-side N·m per drive (quantised by the cycle)
    x_des: tuple[float, float]  # desired tool point this period (m)
    s_channel: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)  # S-channel per drive, N·m arm side
    s_unproductive: float = 0.0  # norm of the S-channel part in the null space of A = R1ᵀ (N·m)


class ControlLaw(Protocol):
    """A control law: explicit state, `reset()` apart, one `step` per period."""

    name: str
    n_tuning_parameters: int
    uses_estimate: bool  # whether the cycle must run its state estimator for this law
    # optional, True if absent: whether the law reads the angles of LawInput.pose (q1, q2); the
    # shipped laws need only its sines and cosines (R1) and spare the cycle the atan2/acos
    uses_pose_angles: bool

    def reset(self) -> None: ...

    def step(self, inp: LawInput, reference: Reference) -> LawOutput: ...


@dataclass(frozen=True)
class LawContext:
    """What the firmware hands a law when it builds it: the robot as the controller knows it.

    A user law (`docs/LAWS.md`) is constructed as ``Law(context, settings)``; the shipped laws take
    the same values as separate arguments."""

    mechanism: Mechanism  # the nominal mechanism: kinematics, R1, Mr and n (ODE (2))
    scaling: DriveScaling  # gear, encoder and torque constants: increments ↔ rad, ‰ ↔ N·m
    period: float  # s, the control period Ts (one `step` per period)
    arithmetic: str  # "fixed" (the target's datapath) or "float" (float64 reference)
    counter: OverflowCounter  # where saturating fixed-point operations count their overflows
    friction: FrictionModel  # the drives' nominal friction (arm side), for a feedforward
