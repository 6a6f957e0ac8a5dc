"""The drives' friction as the controller knows it: identified parameters, arm side.

The model is the plant's (redpar_hil/rig/plant.py) - viscous plus tanh-smoothed Coulomb friction per
drive, τ_f(q̇) = b·q̇ + τc·tanh(q̇/β) - with the values the firmware is given (`FrictionModel`, filled
from the robot configuration).  In the simulator the plant uses the same values: no friction mismatch
is simulated; whatever of it a real drive has is left to the estimator's acceleration-bias state.

What a discrete-time controller needs is not τ_f at an instant but its mean over a period, during which
the torque command is held: the Coulomb part flips sign within about one period when a drive reverses
(β = 0.01 rad/s, joint accelerations of several rad/s²), and the instantaneous value at either end of
that period is off by up to 2τc.  `FrictionModel.mean_torque` is the exact mean over a joint rate that
varies linearly between two given values:

    mean τ_f = b·(w0 + w1)/2 + τc·β·(L(w1/β) − L(w0/β))/(w1 − w0),   L(z) = ln cosh z,

with L(z) = |z| + log1p(exp(−2|z|)) − ln 2 (no overflow), tanh of the midpoint when w1 − w0 is within
0.05·β (error below 2e-4·τc), and plain ±τc when both rates are beyond 20·β on the same side (tanh is
1 to double precision there) - the common case, which needs no transcendental function.

Precision.  ``precision="float32"`` evaluates with ``numpy.float32`` scalars and the firmware's own
float32 exp/log1p/tanh (elementary.py: the C firmware computes them bit for bit alike), as a
single-precision FPU; the difference L(z1) − L(z0) loses about |z|·6e-8 absolute, i.e. below 1e-4·τc
for rates up to 10 rad/s.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import jit
from .elementary import expf, log1pf, tanhf

__all__ = ["FrictionModel"]

_SATURATED = 20.0  # |q̇|/β beyond which tanh is ±1 (1 − 8.5e-18 at 20)
_NARROW = 0.05  # |Δq̇|/β below which the mean is tanh of the midpoint


@dataclass(frozen=True)
class FrictionModel:
    """Per-drive friction at the arm side: ``viscous`` b (N·m·s/rad), ``coulomb`` τc (N·m),
    ``velocity_band`` β (rad/s, the tanh smoothing of sign(q̇)); the same for all four drives."""

    viscous: float
    coulomb: float
    velocity_band: float

    def __post_init__(self) -> None:
        for name in ("viscous", "coulomb"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"friction {name} must be a finite number >= 0, got {v!r}")
        b = self.velocity_band
        if not (isinstance(b, int | float) and math.isfinite(b) and b > 0):
            raise ValueError(f"friction velocity_band must be a finite number > 0 rad/s, got {b!r}")

    def torque(self, rate: float) -> float:
        """τ_f at the arm-side joint rate ``rate`` (rad/s), N·m (float64)."""
        return self.viscous * rate + self.coulomb * math.tanh(rate / self.velocity_band)

    def mean_torque(self, w0: float, w1: float) -> float:
        """Mean τ_f (N·m) over a period in which the joint rate goes linearly from w0 to w1 (float64)."""
        return _Evaluator(self, "float64").mean(float(w0), float(w1))

    def evaluator(self, precision: str = "float64") -> Callable[[Any, Any], Any]:
        """``mean(w0, w1)`` in the given precision ("float64" or "float32") - what the laws call; its
        arguments must already be that precision's scalars (``float`` or ``numpy.float32``)."""
        return _Evaluator(self, precision).mean

    def mean_torques(self, w0: Sequence[float], w1: Sequence[float]) -> list[float]:
        """`mean_torque` for each drive."""
        return [self.mean_torque(a, b) for a, b in zip(w0, w1, strict=True)]


class _Evaluator:
    """`FrictionModel.mean_torque` with the constants converted once to the precision's scalars."""

    def __init__(self, model: FrictionModel, precision: str):
        c = mean_constants(model, precision)
        if precision == "float64":
            self.mean: Callable[[Any, Any], Any] = lambda w0, w1: mean_torque(w0, w1, c)
            return
        compiled = jit.firmware_friction(_python_mean32) if jit.available() else None
        if compiled is None:
            self.mean = lambda w0, w1: _python_mean32(w0, w1, c)
        else:
            f32 = np.float32  # numba's float32 comes back as a Python float: the same value
            self.mean = lambda w0, w1: f32(compiled(w0, w1, c))


def mean_constants(model: FrictionModel, precision: str) -> tuple[Any, ...]:
    """`mean_torque`'s constants in the precision's scalars: (b/2, τc, 1/β, 0.5, 2, the narrow
    ramp's Δz, the saturated rate 20·β - compared with the rates in their precision)."""
    if precision not in ("float64", "float32"):
        raise ValueError(f"precision must be 'float64' or 'float32', got {precision!r}")
    s: Callable[[Any], Any] = float if precision == "float64" else np.float32
    band = model.velocity_band
    return (
        s(0.5 * model.viscous),
        s(model.coulomb),
        s(1.0 / band),
        s(0.5),
        s(2.0),
        s(_NARROW),
        s(_SATURATED * band),
    )


_tanh, _exp, _log1p = math.tanh, math.exp, math.log1p  # mean_torque's functions (float64)


def mean_torque(w0: Any, w1: Any, constants: tuple[Any, ...]) -> Any:
    """`FrictionModel.mean_torque`'s arithmetic in the precision of w0, w1 and ``constants`` (b/2,
    τc, 1/β, 0.5, 2, the narrow ramp's Δz, the saturated rate): float64 with the C library's
    functions here; float32 with the firmware's own in a copy (`_python_mean32`, numba's: jit.py)."""
    half_b, tc, inv_band, half, two, narrow, sat = constants
    viscous = half_b * (w0 + w1)
    if w0 >= sat and w1 >= sat:
        return viscous + tc
    if w0 <= -sat and w1 <= -sat:
        return viscous - tc
    z0, z1 = w0 * inv_band, w1 * inv_band
    dz = z1 - z0
    if abs(dz) < narrow:
        return viscous + tc * _tanh(half * (z0 + z1))
    a0, a1 = abs(z0), abs(z1)
    l0 = a0 + _log1p(_exp(-two * a0))
    l1 = a1 + _log1p(_exp(-two * a1))
    return viscous + tc * (l1 - l0) / dz


_python_mean32 = jit.rebound(mean_torque, {"_tanh": tanhf, "_exp": expf, "_log1p": log1pf})
