"""The plant's RK4 step compiled with numba - optional, bit-identical to the pure-Python path.

`Plant.step` spends its time in four evaluations of the acceleration (inverse kinematics, reduced
dynamics, friction, a 2×2 solve; ≈ 60-90 µs per control period in CPython).  This module is the same
arithmetic, operation for operation and in the same order, compiled by numba without fast-math
(IEEE semantics, no reassociation, no contraction to FMA), so it returns the same bits
(tests/test_plant_kernel.py checks that on random states).  The math functions (sqrt, tanh) are the
C library's, as CPython's are.

It is used only when numba is installed (``pip install numba``, or the project's ``fast`` extra) and
``REDPAR_HIL_JIT`` is not ``0``; without it the plant runs the pure-Python path and nothing else
changes.  Any state the kernel cannot handle (a tool point out of reach, a singularity, a division
by zero) makes it return a status, and the caller repeats the step in Python, which raises the
error exactly as before.  The first use compiles (≈ 2-3 s) and caches the machine code next to this
file (numba's ``cache=True``); later processes load it in a fraction of a second.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np

ENV = "REDPAR_HIL_JIT"

# params layout: [elbow, min_sin_elbow, end_effector_mass, viscous, coulomb, velocity_band] then, per
# arm, (bx, by, l1, l2, l1², l2², 2·l1, a, b, c)
_HEAD = 6
_PER_ARM = 10


_compiled: tuple[Any, Any] | None = None  # (accel, rk4) once compiled


def numba_module() -> Any | None:
    """numba if it is installed (imported on first need: the import alone takes ≈ 0.4 s)."""
    try:
        import numba
    except ImportError:
        return None
    return numba


def available() -> bool:
    """Whether the compiled step can be used here (not switched off by the environment, numba there)."""
    return os.environ.get(ENV, "1") != "0" and numba_module() is not None


def _kernel() -> Any:
    """The compiled RK4 function (compiled, or loaded from the cache, on the first call)."""
    global _compiled, _accel
    if _compiled is None:
        numba = numba_module()
        if numba is None:
            raise RuntimeError("numba is not installed")
        jit = numba.njit(cache=True, fastmath=False, error_model="numpy")
        _accel = jit(_accel_py)  # the name _rk4_py calls: compiled code calls compiled code
        _compiled = (_accel, jit(_rk4_py))
    return _compiled[1]


def _rk4_py(
    x: float,
    y: float,
    vx: float,
    vy: float,
    t0: float,
    t1: float,
    t2: float,
    t3: float,
    h: float,
    substeps: int,
    p: Any,
) -> tuple[int, float, float, float, float]:
    """RK4 over one control period: (status, x, y, ẋ, ẏ); status 0 = done, else the caller redoes it."""
    for _ in range(substeps):
        st, a1x, a1y = _accel(x, y, vx, vy, t0, t1, t2, t3, p)
        if st:
            return st, x, y, vx, vy
        v2x, v2y = vx + 0.5 * h * a1x, vy + 0.5 * h * a1y
        st, a2x, a2y = _accel(x + 0.5 * h * vx, y + 0.5 * h * vy, v2x, v2y, t0, t1, t2, t3, p)
        if st:
            return st, x, y, vx, vy
        v3x, v3y = vx + 0.5 * h * a2x, vy + 0.5 * h * a2y
        st, a3x, a3y = _accel(x + 0.5 * h * v2x, y + 0.5 * h * v2y, v3x, v3y, t0, t1, t2, t3, p)
        if st:
            return st, x, y, vx, vy
        v4x, v4y = vx + h * a3x, vy + h * a3y
        st, a4x, a4y = _accel(x + h * v3x, y + h * v3y, v4x, v4y, t0, t1, t2, t3, p)
        if st:
            return st, x, y, vx, vy
        x += h / 6.0 * (vx + 2 * v2x + 2 * v3x + v4x)
        y += h / 6.0 * (vy + 2 * v2y + 2 * v3y + v4y)
        vx += h / 6.0 * (a1x + 2 * a2x + 2 * a3x + a4x)
        vy += h / 6.0 * (a1y + 2 * a2y + 2 * a3y + a4y)
    return 0, x, y, vx, vy


def _accel_py(
    x: float, y: float, vx: float, vy: float, t0: float, t1: float, t2: float, t3: float, p: Any
) -> tuple[int, float, float]:
    """Plant's acceleration with Mechanism.dynamics_terms inlined, the same operations in the same
    order: (status, ẍ, ÿ)."""
    elbow, min_se, me = p[0], p[1], p[2]
    visc, coul, band = p[3], p[4], p[5]
    m11, m12, m22, n1, n2 = me, 0.0, me, 0.0, 0.0
    rows = np.empty(12)  # R1[:, 0], R1[:, 1], q1' per drive
    for i in range(4):
        k = _HEAD + _PER_ARM * i
        bx, by, l1, l2 = p[k], p[k + 1], p[k + 2], p[k + 3]
        l1sq, l2sq, l1x2 = p[k + 4], p[k + 5], p[k + 6]
        a, b, c = p[k + 7], p[k + 8], p[k + 9]
        dx, dy = x - bx, y - by
        r2 = dx * dx + dy * dy
        r = math.sqrt(r2)
        if not r > 0:
            return 1, 0.0, 0.0
        ca = (r2 + l1sq - l2sq) / (r * l1x2)
        if not -1.0 < ca < 1.0:
            return 1, 0.0, 0.0
        sa = elbow * math.sqrt(1.0 - ca * ca)
        ux, uy = dx / r, dy / r
        c1, s1 = ux * ca - uy * sa, uy * ca + ux * sa
        ex, ey = dx - l1 * c1, dy - l1 * s1
        d = math.sqrt(ex * ex + ey * ey)
        if d == 0.0:
            return 3, 0.0, 0.0
        c2, s2 = ex / d, ey / d
        se = s2 * c1 - c2 * s1
        if abs(se) < min_se or se == 0.0:
            return 2, 0.0, 0.0
        k1, k2 = l1 * se, l2 * se
        r11, r12 = c2 / k1, s2 / k1
        r21, r22 = -c1 / k2, -s1 / k2
        q1d = r11 * vx + r12 * vy
        q2d = r21 * vx + r22 * vy
        bc = b * (c1 * c2 + s1 * s2)
        bs = b * (s1 * c2 - c1 * s2)
        mr11, mr12 = a * r11 + bc * r21, a * r12 + bc * r22
        mr21, mr22 = bc * r11 + c * r21, bc * r12 + c * r22
        m11 += r11 * mr11 + r21 * mr21
        m12 += r11 * mr12 + r21 * mr22
        m22 += r12 * mr12 + r22 * mr22
        wx = l1 * c1 * q1d * q1d + l2 * c2 * q2d * q2d
        wy = l1 * s1 * q1d * q1d + l2 * s2 * q2d * q2d
        cq1 = r11 * wx + r12 * wy
        cq2 = r21 * wx + r22 * wy
        f1 = a * cq1 + bc * cq2 + bs * q2d * q2d
        f2 = bc * cq1 + c * cq2 - bs * q1d * q1d
        n1 += r11 * f1 + r21 * f2
        n2 += r12 * f1 + r22 * f2
        rows[i], rows[4 + i], rows[8 + i] = r11, r12, q1d
    if band == 0.0:
        return 3, 0.0, 0.0
    f1, f2 = -n1, -n2
    for i in range(4):
        w = rows[8 + i]
        t = t0 if i == 0 else t1 if i == 1 else t2 if i == 2 else t3
        tau = t - visc * w - coul * math.tanh(w / band)
        f1 += rows[i] * tau
        f2 += rows[4 + i] * tau
    det = m11 * m22 - m12 * m12
    if det == 0.0:
        return 3, 0.0, 0.0
    return 0, (m22 * f1 - m12 * f2) / det, (m11 * f2 - m12 * f1) / det


_accel = _accel_py  # what _rk4_py calls: the Python source until the kernel is compiled


def params(mechanism: Any, friction: Any) -> Any:
    """The constants of one mechanism and friction model, packed for the kernel."""
    if mechanism._dyn is None or mechanism.masses is None:
        raise ValueError("the plant kernel needs the mechanism's MassModel")
    head = [
        float(mechanism.geometry.elbow),
        mechanism.min_sin_elbow,
        mechanism.masses.end_effector_mass,
        friction.viscous,
        friction.coulomb,
        friction.velocity_band,
    ]
    arms = [v for kin, dyn in zip(mechanism._kin, mechanism._dyn, strict=True) for v in (*kin, *dyn[2:])]
    return np.array([float(v) for v in head + arms])


class PlantKernel:
    """One compiled RK4 period for a mechanism and friction model (see the module docstring)."""

    def __init__(self, mechanism: Any, friction: Any) -> None:
        self.mechanism = mechanism
        self.friction = friction
        self._params = params(mechanism, friction)
        self._rk4 = _kernel()

    def warm_up(self, start: tuple[float, float], h: float, substeps: int) -> None:
        """Compile (or load from numba's cache) before the first period; the result is discarded."""
        self.step(start[0], start[1], 0.0, 0.0, [0.0, 0.0, 0.0, 0.0], h, substeps)

    def step(
        self, x: float, y: float, vx: float, vy: float, applied: list[float], h: float, substeps: int
    ) -> tuple[int, float, float, float, float]:
        """(status, x, y, ẋ, ẏ) after one period holding ``applied`` (arm side, saturated)."""
        t0, t1, t2, t3 = applied
        return self._rk4(x, y, vx, vy, t0, t1, t2, t3, h, substeps, self._params)
