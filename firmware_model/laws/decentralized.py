"""Decentralized control (paper §2): one PSD per drive on its drive-angle error, with the projection
of the four S-channels (eq. 11) that removes their unproductive part.

Desired drive angles come from the nominal inverse kinematics of the desired tool point.  On the
true, inaccurate mechanism those four angles are not all reachable at once, so four independent
Sum channels integrate a lasting fictitious error and wind up against each other (Figure 3).  The
projection keeps only the part of the S-channel vector that A = R1ᵀ sees - the part that moves the
tool - and discards the rest every period.

Arithmetic: `fixed` runs the integer PSD datapath in drive units (increments in, ‰ out) and the
projection in float32; `float` runs the float64 reference of the same law in SI units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..fixed_point import OverflowCounter
from ..mechanism import Mechanism
from ..projection import as_float64, projector, to_float32
from ..psd import (
    PSDCoefficients,
    PSDGains,
    PSDState,
    PSDStateFloat,
    psd_step_fixed,
    psd_step_float,
)
from ..units import DriveScaling
from .base import LawInput, LawOutput, Reference


@dataclass(frozen=True)
class DecentralizedSettings:
    """The paper's three tuning parameters (shared by all four drives), arm side SI."""

    kp: float = 3000.0  # N·m/rad
    ki: float = 8000.0  # N·m/(rad·s)
    kd: float = 40.0  # N·m·s/rad
    derivative_filter: float = 0.001  # s, Tf of the D part
    projection: bool = True  # eq. (11) on the S-channels


class DecentralizedPSD:
    """Four PSD channels on drive-angle errors, S-channels projected with eq. (11)."""

    n_tuning_parameters = 3
    uses_estimate = False  # PSD on the encoder counts
    uses_pose_angles = False  # R1 of the pose only

    def __init__(
        self,
        mechanism: Mechanism,
        scaling: DriveScaling,
        settings: DecentralizedSettings,
        period: float,
        arithmetic: str = "fixed",
        counter: OverflowCounter | None = None,
    ):
        if arithmetic not in ("fixed", "float"):
            raise ValueError(f"arithmetic must be 'fixed' or 'float', got {arithmetic!r}")
        self.name = "decentralized" if settings.projection else "decentralized_no_projection"
        self.mechanism = mechanism
        self.scaling = scaling
        self.settings = settings
        self.fixed = arithmetic == "fixed"
        self.counter = counter if counter is not None else OverflowCounter()
        self.gains = PSDGains(
            settings.kp,
            settings.ki,
            settings.kd,
            settings.derivative_filter,
            period,
            scaling.arm_torque_limit,
            scaling.rad_per_increment,
            scaling.nm_per_permille,
        )
        self.coefficients = PSDCoefficients.from_gains(self.gains)
        self._rnd = to_float32 if self.fixed else as_float64
        self._project = projector(self._rnd)
        self.states: list[PSDState] = [PSDState() for _ in range(4)]
        self.states_float: list[PSDStateFloat] = [PSDStateFloat() for _ in range(4)]
        self._first = True  # the next step starts the law (bumpless: D sees no step from zero)

    def reset(self) -> None:
        for s in self.states:
            s.reset()
        for s in self.states_float:
            s.reset()
        self._first = True

    def s_channels(self) -> list[float]:
        """The four S-channel states in N·m at the arm side."""
        if self.fixed:
            return [self.coefficients.s_to_nm(s.s_channel) for s in self.states]
        return [s.s_channel for s in self.states_float]

    def step(self, inp: LawInput, reference: Reference) -> LawOutput:
        (xd, yd), _, _ = reference.sample(inp.k)
        q_des = self.mechanism.inverse(xd, yd, passive=False).q1
        scaling = self.scaling
        first = self._first
        self._first = False
        if self.fixed:
            torque = []
            for i in range(4):
                error = scaling.increments(q_des[i]) - inp.q_inc[i]  # count against count, as the encoder
                if first:  # bumpless start: no derivative kick from a zero previous error
                    self.states[i].prev_error = error
                out = psd_step_fixed(self.coefficients, self.states[i], error, self.counter)
                torque.append(out.u * self.scaling.nm_per_permille)
        else:
            torque = []
            for i in range(4):
                error_rad = q_des[i] - scaling.arm_angle(inp.q_inc[i])
                if first:
                    self.states_float[i].prev_error = error_rad
                torque.append(psd_step_float(self.gains, self.states_float[i], error_rad).u)
        # eq. (11) on the S-channels, A = R1ᵀ of the nominal model at the measured configuration
        s = self.s_channels()
        r1 = self.mechanism.r1(inp.pose)
        productive = self._project(r1, s)
        removed_sq = 0.0  # |s − productive|², summed in order (as the C firmware does)
        for a, b in zip(s, productive, strict=True):
            removed_sq += (a - b) * (a - b)
        if self.settings.projection:
            if self.fixed:
                for state, value in zip(self.states, productive, strict=True):
                    state.s_channel = self.coefficients.s_from_nm(value, self.counter)
            else:
                for state_f, value in zip(self.states_float, productive, strict=True):
                    state_f.s_channel = value
        return LawOutput(
            torque=tuple(torque),
            x_des=(xd, yd),
            s_channel=tuple(s),
            s_unproductive=math.sqrt(removed_sq),
        )
