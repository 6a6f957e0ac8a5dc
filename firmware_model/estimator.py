"""Model-based estimate of the tool state (x, ẋ) from the four encoders (DESIGN.md §7).

A backward-difference velocity from quantised encoders is too noisy and one period late for the GPC
(the feasibility study saw it go unstable within 0.05 s).  This estimator is a fixed-gain,
steady-state Kalman filter per Cartesian axis:

* **predict** over the period that just ended with the nominal dynamics ẍ = Mr⁻¹(R1ᵀτ − n) + b,
  evaluated at the previous estimate, with τ the torque that actually acted during that period
  (the command sent one period earlier - DESIGN.md §4), held constant (zero-order hold, the same
  discretisation as the GPC's model):  x⁻ = x + Ts·ẋ + ½Ts²·a,  ẋ⁻ = ẋ + Ts·a;
* **correct** with the tool point measured through the nominal forward kinematics of the four
  encoder angles:  r = x_meas − x⁻,  x = x⁻ + k_x·r,  ẋ = ẋ⁻ + k_v·r,  b = b + k_b·r.

b is an acceleration bias (m/s²): what the nominal model misses - Coulomb and viscous friction of
the drives (about 0.5 m/s² at the tool for 0.3 N·m per drive) unless it is modelled, payload and
geometry errors.  It is modelled as a random walk, so the filter tracks it without lag and the
position/velocity estimate has no steady offset under a constant disturbance (a plain α-β filter
would lag by b·Ts²/β).  The GPC can use it as part of its velocity bias (offset-free tracking).
``bias=False`` turns it off (the classic α-β filter).

Friction (``friction=FrictionModel(...)``, the drives' identified friction, firmware_model/friction.py).
The prediction then uses the torque net of it, τ − τ̄_f, with τ̄_f the mean friction per drive over
the period at the estimated joint rates: q̇0 = R1·ẋ at the start, q̇1 = R1·ẋ⁻ at the end (R1 of the
start pose; ẋ⁻ from a predictor with last period's friction force, since it depends on τ̄_f itself),
averaged over the linear ramp between them.  The torque the estimator is handed stays what acted -
the command, feedforward included: a law that adds a friction feedforward (the GPC) must not also
subtract it here, and an estimator without the model would learn the friction into the bias and
hand it to the GPC a second time.  One period against the plant along the reference path, from its
true state: RMS prediction error 1.1e-8 m instead of 1.0e-6 m, 1.1e-7 m at worst (a reversal, where
the friction's steep tanh damps the rate away from a linear ramp) instead of 1.3e-6 m.  The bias is
left with a few hundredths of m/s² (tests/test_estimator.py).

Gains.  They are the steady-state Kalman gains of the per-axis model
    [x, ẋ, b](k+1) = F·[x, ẋ, b](k) + [½Ts², Ts, 0]ᵀ·w_a + [0, 0, 1]ᵀ·w_b,   y = x + v,
computed once at construction by iterating the Riccati equation (no SciPy on the target):
``measurement_noise`` σ_v (m) is the forward-kinematics error of the quantised encoders - one
increment (2π/655 360 rad) moves the tool 2-3 µm, four encoders averaged and uniformly distributed
give about 1 µm; ``accel_noise`` σ_a (m/s² per period) is how much the true acceleration differs
from the model's from one period to the next (friction steps, model error); ``bias_noise`` σ_b
(m/s² per period) how fast the bias may drift.  The defaults depend on whether the friction is
modelled (`default_noise`):

* without a friction model (1e-6 m, 0.2 m/s², 0.2 m/s²): k_x ≈ 0.86, k_v·Ts ≈ 0.78, k_b·Ts² ≈ 0.30,
  a fast filter, because the Coulomb friction of a drive reverses within milliseconds when its arm
  turns back, and a slow bias lets that step through as a tracking error.  Chosen in closed loop
  with the GPC (true plant with friction, quantised encoders, the reference path and four circles,
  float64 and float32; σ_a 0.1-1 m/s², σ_b 0.02-0.5 m/s² tried): against σ_b = 0.1 the mean peak
  tracking error drops from 11.7 to 9.2 µm for +2 % RMS error (2.45 µm) and +20 % velocity noise.
  The velocity error stays about 3.4× below a backward difference's (0.40 vs 1.36 mm/s RMS).
* with one (1e-6 m, 0.1 m/s², 0.01 m/s²): k_x ≈ 0.63, k_v·Ts ≈ 0.30, k_b·Ts² ≈ 0.025.  With the
  friction steps in the model, what is left between periods is mostly encoder quantisation, and a
  slower filter averages more of it.  Through the full loop with the GPC (reference path, ideal
  geometry, fixed and float; σ_a 0.02-0.5, σ_b 0.002-0.2 tried) the peak error falls from 5.9 / 5.6
  µm at the fast defaults to 3.0 / 2.9 µm (RMS 2.05 → 1.03 µm, command change per period 1.0 →
  0.27 N·m RMS); over eight variants of the path's speed and acceleration 2.8 µm on average, 3.15
  at worst.  The choice weighs that against a friction model that is off (not simulated by
  default): with the plant's friction 30 % off the peak is 6.2-7.0 µm, 50 % off 8.8-10.4 µm, the
  end-effector mass 20 % off 7.0-7.4 µm.  Slower filters are at best a little better on the
  nominal plant and worse off it - σ_a 0.03-0.05 at the same σ_b: 2.65-2.9 µm on average, 10-11 µm
  at 50 %; σ_b 0.002: about 2 µm, but 10.5 µm at 30 % - and their fixed and float peaks differed
  more (over the eight variants 3-7 within 10 % of each other, against 8 of 8 here).  The velocity
  error is 0.15 mm/s RMS (tests/test_estimator.py).

Explicit ``accel_noise``/``bias_noise`` or ``gains=(k_x, k_v, k_b)`` override them.  With the bias off
and the same σ they are the Kalata α-β gains.

Precision.  ``precision="float32"`` rounds every arithmetic operation of the estimator's own work
(the 2×4 and 2×2 products, the 2×2 solve, prediction and correction) to IEEE single precision, as
an MCU with a single-precision FPU computes: values are ``numpy.float32`` scalars, whose operations
round exactly like the FPU.  The model quantities from the shared mechanism code (Mr, n, R1 from
``Mechanism``, in float64) and the measurement are rounded to float32 on entry; the kinematics itself
stays float64 (it is shared with the plant and not part of this module).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from . import friction as _friction
from . import jit
from .friction import FrictionModel, mean_constants, mean_torque
from .mechanism import Mechanism

__all__ = ["PRECISIONS", "ToolStateEstimator", "default_noise", "kalman_gains", "scalar_type"]

PRECISIONS = ("float64", "float32")

# (σ_a, σ_b) in m/s² per period, without / with a model of the drives' friction (module docstring)
NOISE_WITHOUT_FRICTION_MODEL = (0.2, 0.2)
NOISE_WITH_FRICTION_MODEL = (0.1, 0.01)


def default_noise(friction_modelled: bool) -> tuple[float, float]:
    """The default (accel_noise, bias_noise): a fast filter when the drives' friction is left to the
    bias state (it must follow each Coulomb reversal), a slow one when the prediction models it."""
    return NOISE_WITH_FRICTION_MODEL if friction_modelled else NOISE_WITHOUT_FRICTION_MODEL


def scalar_type(precision: str) -> Callable[[Any], Any]:
    """The scalar constructor for a precision mode: ``float`` or ``numpy.float32``."""
    if precision == "float64":
        return float
    if precision == "float32":
        return np.float32
    raise ValueError(f"precision must be one of {', '.join(map(repr, PRECISIONS))}, got {precision!r}")


def kalman_gains(
    period: float,
    measurement_noise: float,
    accel_noise: float,
    bias_noise: float | None,
    iterations: int = 20000,
    tol: float = 1e-15,
) -> tuple[float, float, float]:
    """Steady-state Kalman gains (k_x, k_v, k_b) of the per-axis model described in the module
    docstring (k_b = 0 without the bias state), by fixed-point iteration of the Riccati equation."""
    if measurement_noise <= 0 or accel_noise < 0 or (bias_noise is not None and bias_noise < 0):
        raise ValueError("noise levels must be positive (measurement) and non-negative (process)")
    ts = period
    if bias_noise is None:
        F = np.array([[1.0, ts], [0.0, 1.0]])
        g = np.array([[0.5 * ts * ts], [ts]])
        Q = (g @ g.T) * accel_noise**2
    else:
        F = np.array([[1.0, ts, 0.5 * ts * ts], [0.0, 1.0, ts], [0.0, 0.0, 1.0]])
        g = np.array([[0.5 * ts * ts], [ts], [0.0]])
        Q = (g @ g.T) * accel_noise**2
        Q[2, 2] += bias_noise**2
    n = F.shape[0]
    h = np.zeros((1, n))
    h[0, 0] = 1.0
    r = measurement_noise**2
    P = np.eye(n) * 1e-6
    K = np.zeros((n, 1))
    for _ in range(iterations):
        Pp = F @ P @ F.T + Q  # a-priori covariance
        K_new = Pp @ h.T / (h @ Pp @ h.T + r)
        P = (np.eye(n) - K_new @ h) @ Pp
        if np.max(np.abs(K_new - K)) < tol * max(1.0, float(np.max(np.abs(K_new)))):
            K = K_new
            break
        K = K_new
    k = K[:, 0]
    return float(k[0]), float(k[1]), float(k[2]) if bias_noise is not None else 0.0


class ToolStateEstimator:
    """Fixed-gain model-based observer of the tool point and its velocity (see module docstring).

    State (readable, plain attributes): ``x``, ``y`` (m), ``vx``, ``vy`` (m/s), ``bias`` (m/s², the
    acceleration the model misses), ``residual`` (m, the last innovation x_meas − x⁻), ``k`` (updates
    since reset).  Call :meth:`reset` at the start, then :meth:`update` once per period."""

    def __init__(
        self,
        mechanism: Mechanism,
        period: float,
        *,
        measurement_noise: float = 1e-6,
        accel_noise: float | None = None,
        bias_noise: float | None = None,
        bias: bool = True,
        gains: tuple[float, float, float] | None = None,
        precision: str = "float64",
        friction: FrictionModel | None = None,
    ):
        if mechanism.masses is None:
            raise ValueError("the estimator's prediction needs the mechanism's MassModel")
        if not period > 0:
            raise ValueError(f"period must be > 0 s, got {period!r}")
        self.mechanism = mechanism
        self.period = period
        self.precision = precision
        self._s = scalar_type(precision)
        default_a, default_b = default_noise(friction is not None)
        self.accel_noise = default_a if accel_noise is None else accel_noise
        self.bias_noise = (default_b if bias_noise is None else bias_noise) if bias else None
        if gains is None:
            gains = kalman_gains(period, measurement_noise, self.accel_noise, self.bias_noise)
        self.gains = tuple(float(g) for g in gains)
        s = self._s
        self._kx, self._kv, self._kb = (s(g) for g in self.gains)
        self._ts = s(period)
        self._half_ts2 = s(0.5 * period * period)
        self.friction = friction
        self._friction_mean = friction.evaluator(precision) if friction is not None else None
        self._friction_constants = mean_constants(friction, precision) if friction is not None else ()
        self._kernels = _kernels(precision, friction is not None)
        self._compiled = self._kernels[1] is not _python_kernels(precision)[1]
        self.reset((0.0, 0.0))

    def reset(self, x0: tuple[float, float], v0: tuple[float, float] = (0.0, 0.0)) -> None:
        """Start at rest (or at v0) on x0, with no bias."""
        s = self._s
        self.x, self.y = s(x0[0]), s(x0[1])
        self.vx, self.vy = s(v0[0]), s(v0[1])
        self.bias = (s(0.0), s(0.0))
        self.residual = (s(0.0), s(0.0))
        self.last_friction: tuple[Any, ...] = (s(0.0),) * 4
        self._friction_force = (s(0.0), s(0.0))  # R1ᵀ·last_friction
        self.k = 0

    def _model_forces(
        self, tau: Sequence[float]
    ) -> tuple[Any, Any, Any, Any, Any, Any, list[tuple[Any, Any]]]:
        """The nominal model at the current estimate in the estimator's precision: (R1ᵀτ − n) as
        (f1, f2), Mr as (a, b, c) with det = ac − b², and the rows of R1 (`model_forces`)."""
        _, (m11, m12, m22), (n1, n2), r1_rows = self.mechanism.model_terms(
            float(self.x), float(self.y), float(self.vx), float(self.vy), angles=False
        )
        return self._kernels[0](m11, m12, m22, n1, n2, r1_rows, tuple(tau))

    def model_acceleration(self, tau: Sequence[float]) -> tuple[Any, Any]:
        """Nominal ẍ = Mr⁻¹(R1ᵀτ − n) at the current estimate (without the bias), m/s²."""
        f1, f2, a, b, c, det, _ = self._model_forces(tau)
        return (c * f1 - b * f2) / det, (a * f2 - b * f1) / det

    def predict(self, tau_applied: Sequence[float]) -> tuple[Any, Any, Any, Any]:
        """The a-priori state (x⁻, y⁻, ẋ⁻, ẏ⁻) one period on, under τ held over the period (less the
        modelled friction when the estimator has a `FrictionModel`)."""
        if self._friction_mean is not None:
            return self._predict_with_friction(tau_applied)
        ax, ay = self.model_acceleration(tau_applied)
        ax += self.bias[0]
        ay += self.bias[1]
        ts, h2 = self._ts, self._half_ts2
        return (
            self.x + ts * self.vx + h2 * ax,
            self.y + ts * self.vy + h2 * ay,
            self.vx + ts * ax,
            self.vy + ts * ay,
        )

    def _predict_with_friction(self, tau_applied: Sequence[float]) -> tuple[Any, Any, Any, Any]:
        """`predict` with the drives' friction subtracted from the torque that acted
        (`predict_with_friction`; R1 and Mr are those of the start pose)."""
        _, (m11, m12, m22), (n1, n2), r1_rows = self.mechanism.model_terms(
            float(self.x), float(self.y), float(self.vx), float(self.vy), angles=False
        )
        tau = tuple([float(t) for t in tau_applied])  # one type for the compiled function
        (bx, by), (g1, g2) = self.bias, self._friction_force
        x, y, vx, vy, friction, g1, g2 = self._kernels[1](
            self.x, self.y, self.vx, self.vy, bx, by, g1, g2, m11, m12, m22, n1, n2, r1_rows, tau,
            self._ts, self._half_ts2, self._friction_constants,
        )  # fmt: skip
        if self._compiled:  # numba gives float32 back as Python floats: the same values
            f32 = np.float32
            x, y, vx, vy, g1, g2 = f32(x), f32(y), f32(vx), f32(vy), f32(g1), f32(g2)
            friction = [f32(t) for t in friction]
        self.last_friction = tuple(friction)
        self._friction_force = (g1, g2)
        return x, y, vx, vy

    def update(
        self, x_meas: tuple[float, float], tau_applied: Sequence[float]
    ) -> tuple[float, float, float, float]:
        """One period: predict with ``tau_applied`` - the arm-side torques (N·m) that acted during the
        period ending at this measurement, i.e. the command sent two SYNCs ago - then correct with
        the tool point ``x_meas`` from the encoders latched at this SYNC.  Returns (x, y, ẋ, ẏ)."""
        s = self._s
        px, py, pvx, pvy = self.predict(tau_applied)
        rx, ry = s(x_meas[0]) - px, s(x_meas[1]) - py
        kx, kv, kb = self._kx, self._kv, self._kb
        self.x, self.y = px + kx * rx, py + kx * ry
        self.vx, self.vy = pvx + kv * rx, pvy + kv * ry
        if kb:
            self.bias = (self.bias[0] + kb * rx, self.bias[1] + kb * ry)
        self.residual = (rx, ry)
        self.k += 1
        return self.state

    def propagate(self, tau_applied: Sequence[float]) -> tuple[float, float, float, float]:
        """A period without a measurement: the estimate moves on with the model alone (the a-priori
        state of `predict`).  Returns (x, y, ẋ, ẏ)."""
        self.x, self.y, self.vx, self.vy = self.predict(tau_applied)
        return self.state

    @property
    def state(self) -> tuple[float, float, float, float]:
        """(x, y, ẋ, ẏ) as Python floats."""
        return float(self.x), float(self.y), float(self.vx), float(self.vy)

    @property
    def position(self) -> tuple[float, float]:
        return float(self.x), float(self.y)

    @property
    def velocity(self) -> tuple[float, float]:
        return float(self.vx), float(self.vy)

    @property
    def accel_bias(self) -> tuple[float, float]:
        """The estimated acceleration the nominal model misses (m/s²)."""
        return float(self.bias[0]), float(self.bias[1])


# ---------------------------------------------------------------------- the prediction's arithmetic
# In functions numba compiles too (jit.py); the precision is their globals': _s, the scalar type
# (float or numpy.float32), and _mean, the friction's mean torque in it.  `_kernels` gives the
# estimator its copies.
_s: Callable[[Any], Any] = float
_mean = mean_torque


def model_forces(
    m11: float,
    m12: float,
    m22: float,
    n1: float,
    n2: float,
    r1_rows: tuple[tuple[float, float], ...],
    tau: tuple[float, ...],
) -> tuple[Any, Any, Any, Any, Any, Any, list[tuple[Any, Any]]]:
    """Mr, n and R1 (float64, `Mechanism.model_terms`) under τ in the precision _s: (R1ᵀτ − n) as
    (f1, f2), Mr as (a, b, c), det = ac − b², R1's rows."""
    f1, f2 = -_s(n1), -_s(n2)
    r1 = []
    for i in range(len(r1_rows)):
        ra, rb, st = _s(r1_rows[i][0]), _s(r1_rows[i][1]), _s(tau[i])
        f1 += ra * st
        f2 += rb * st
        r1.append((ra, rb))
    a, b, c = _s(m11), _s(m12), _s(m22)
    return f1, f2, a, b, c, a * c - b * b, r1


def predict_with_friction(
    x: Any,
    y: Any,
    vx: Any,
    vy: Any,
    bx: Any,
    by: Any,
    g1: Any,
    g2: Any,
    m11: float,
    m12: float,
    m22: float,
    n1: float,
    n2: float,
    r1_rows: tuple[tuple[float, float], ...],
    tau: tuple[float, ...],
    ts: Any,
    h2: Any,
    friction: tuple[Any, ...],
) -> tuple[Any, Any, Any, Any, list[Any], Any, Any]:
    """The a-priori state one period on with the drives' friction subtracted from the torque that
    acted: τ − τ̄_f, τ̄_f the mean friction over the period at the estimated joint rates, which go
    (linearly) from q̇0 = R1·ẋ at the start to q̇1 = R1·ẋ⁻ at the end.  ẋ⁻ itself depends on τ̄_f: a
    predictor with last period's friction force (g1, g2) = R1ᵀτ̄_f gives q̇1 (friction changes ẋ by
    ~1 mm/s per period, a few ‰ rad/s at the joints).  Returns (x⁻, y⁻, ẋ⁻, ẏ⁻, τ̄_f, R1ᵀτ̄_f);
    (bx, by) is the bias, ``friction`` the mean torque's constants (`mean_constants`)."""
    f1, f2, a, b, c, det, r1 = model_forces(m11, m12, m22, n1, n2, r1_rows, tau)
    ia, ib, ic = c / det, -b / det, a / det  # Mr⁻¹
    h1, h2_ = f1 - g1, f2 - g2
    v1x = vx + ts * (ia * h1 + ib * h2_ + bx)  # predictor
    v1y = vy + ts * (ib * h1 + ic * h2_ + by)
    torques = []
    g1 = g2 = _s(0.0)
    for ra, rb in r1:
        tf = _mean(ra * vx + rb * vy, ra * v1x + rb * v1y, friction)
        g1 += ra * tf
        g2 += rb * tf
        torques.append(tf)
    h1, h2_ = f1 - g1, f2 - g2
    ax = ia * h1 + ib * h2_ + bx
    ay = ib * h1 + ic * h2_ + by
    return x + ts * vx + h2 * ax, y + ts * vy + h2 * ay, vx + ts * ax, vy + ts * ay, torques, g1, g2


def _python_kernels(precision: str) -> tuple[Any, Any]:
    """(model_forces, predict_with_friction) in ``precision``, run by CPython."""
    return _PYTHON[precision]


def _kernels(precision: str, friction: bool) -> tuple[Any, Any]:
    """`_python_kernels`, or for float32 with a friction model numba's (the same bits) where it is
    installed: model_forces from CPython (the prediction without friction model is not timed)."""
    python = _python_kernels(precision)
    if precision == "float32" and friction and jit.available():
        compiled = jit.firmware_estimator(python[1], python[0], _friction._python_mean32)
        if compiled is not None:
            return python[0], compiled
    return python


_forces32 = jit.rebound(model_forces, {"_s": np.float32})
_PYTHON = {
    "float64": (model_forces, predict_with_friction),
    "float32": (
        _forces32,
        jit.rebound(
            predict_with_friction,
            {"_s": np.float32, "_mean": _friction._python_mean32, "model_forces": _forces32},
        ),
    ),
}
