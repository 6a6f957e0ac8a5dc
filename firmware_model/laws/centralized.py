"""Centralized PSD (paper §3.1): PSD control of the Cartesian tool point, the fictitious forces F
redistributed to the four drives by the principle of virtual work, eq. (18): M = R1(R1ᵀR1)⁻¹F.

The tool point is always reachable, so the two Cartesian S-channels have no unproductive part:
the drive-level view of the S-channel, R1(R1ᵀR1)⁻¹F_S, lies in the range of R1 by construction.

Arithmetic: `fixed` runs the same integer PSD datapath as the drives' PSD (psd.py), in Cartesian
units: the position error counted in POSITION_LSB (0.1 µm) steps, the force in FORCE_LSB (0.02 N)
steps; the redistribution runs in float32.  `float` is the float64 reference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..fixed_point import OverflowCounter
from ..mechanism import Mechanism
from ..projection import as_float64, redistributor, to_float32, unproductive
from ..psd import PSDCoefficients, PSDGains, PSDState, PSDStateFloat, psd_step_fixed, psd_step_float
from .base import LawInput, LawOutput, Reference

POSITION_LSB = 1e-7  # m per count of the Cartesian error
FORCE_LSB = 0.02  # N per count of the fictitious force


@dataclass(frozen=True)
class AxisGains:
    kp: float  # N/m
    ki: float  # N/(m·s)
    kd: float  # N·s/m


@dataclass(frozen=True)
class CentralizedSettings:
    """Gains of the x and y channels (the paper counts 12 once velocity loops are split out;
    here 6 independent values), the derivative filter and the fictitious force limit."""

    x: AxisGains = AxisGains(50000.0, 4.0e5, 1000.0)
    y: AxisGains = AxisGains(50000.0, 4.0e5, 1000.0)
    derivative_filter: float = 0.001  # s
    force_limit: float = 320.0  # N, per axis


class CentralizedPSD:
    """Cartesian PSD + redistribution (eq. 18)."""

    name = "centralized"
    n_tuning_parameters = 6
    uses_estimate = False  # PSD on the measured tool point
    uses_pose_angles = False  # R1 of the pose only

    def __init__(
        self,
        mechanism: Mechanism,
        settings: CentralizedSettings,
        period: float,
        arithmetic: str = "fixed",
        counter: OverflowCounter | None = None,
    ):
        if arithmetic not in ("fixed", "float"):
            raise ValueError(f"arithmetic must be 'fixed' or 'float', got {arithmetic!r}")
        self.mechanism = mechanism
        self.settings = settings
        self.fixed = arithmetic == "fixed"
        self.counter = counter if counter is not None else OverflowCounter()
        self.gains = tuple(
            PSDGains(
                a.kp,
                a.ki,
                a.kd,
                settings.derivative_filter,
                period,
                settings.force_limit,
                POSITION_LSB,
                FORCE_LSB,
            )
            for a in (settings.x, settings.y)
        )
        self.coefficients = tuple(PSDCoefficients.from_gains(g) for g in self.gains)
        self._rnd = to_float32 if self.fixed else as_float64
        self._redistribute = redistributor(self._rnd)
        self.states = [PSDState(), PSDState()]
        self.states_float = [PSDStateFloat(), PSDStateFloat()]
        self._first = True  # the next step starts the law (bumpless: D sees no step from zero)

    def reset(self) -> None:
        for s in (*self.states, *self.states_float):
            s.reset()
        self._first = True

    def step(self, inp: LawInput, reference: Reference) -> LawOutput:
        (xd, yd), _, _ = reference.sample(inp.k)
        errors = (xd - inp.x_meas[0], yd - inp.x_meas[1])
        first = self._first
        self._first = False
        if self.fixed:
            force, force_s = [], []
            for j in range(2):
                counts = round(errors[j] / POSITION_LSB)
                if first:  # bumpless start: no derivative kick from a zero previous error
                    self.states[j].prev_error = counts
                out = psd_step_fixed(self.coefficients[j], self.states[j], counts, self.counter)
                force.append(out.u * FORCE_LSB)
                force_s.append(self.coefficients[j].s_to_nm(self.states[j].s_channel))
        else:
            if first:
                for state_f, e in zip(self.states_float, errors, strict=True):
                    state_f.prev_error = e
            outs = [psd_step_float(self.gains[j], self.states_float[j], errors[j]) for j in range(2)]
            force = [o.u for o in outs]
            force_s = [s.s_channel for s in self.states_float]
        r1 = self.mechanism.r1(inp.pose)
        torque = self._redistribute(r1, force)
        s_channel = self._redistribute(r1, force_s)
        removed_sq = 0.0  # |unproductive part|², summed in order (as the C firmware does)
        for v in unproductive(r1, s_channel):
            removed_sq += v * v
        return LawOutput(
            torque=tuple(torque),
            x_des=(xd, yd),
            s_channel=tuple(s_channel),
            s_unproductive=math.sqrt(removed_sq),
        )
