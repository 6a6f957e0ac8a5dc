"""Redundancy handling with A = R1ᵀ: the projection of the S-channels (paper eq. 11) and the
redistribution of Cartesian forces to the drives (eq. 18).

Both solve the same 2×2 normal equations (R1ᵀR1)·f = b.  For the four-drive, two-DOF robot:

- projection  u_red = Aᵀ(AAᵀ)⁻¹A·u = R1·(R1ᵀR1)⁻¹·R1ᵀ·u  keeps the productive part of u (what moves
  the tool); u − u_red lies in the null space of A and is the *unproductive* part, which only
  strains the mechanism (the S-channel windup of Figure 3);
- redistribution  M = R1·(R1ᵀR1)⁻¹·F  is the minimum-norm drive torque vector with R1ᵀM = F
  (virtual work, eqs. 15–17).

`rnd` rounds every intermediate result: identity for the float64 reference, `to_float32` for the
firmware's fixed mode (matrix work on an MCU with a single-precision FPU).  Both have a fast path
with the same arithmetic and the same results: `as_float64` without the identity calls, and
`to_float32` for four drives rounding the independent results of a step together (one struct
pack/unpack of 2-8 values instead of one each: ≈ 2.4× faster, bit-identical - tests hold the
fast paths to the generic one).
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from . import jit

Rows = Sequence[tuple[float, float]]
Rounding = Callable[[float], float]

_F32 = struct.Struct("<f")
_pack, _unpack = _F32.pack, _F32.unpack  # bound once: the attribute lookups cost more than the work
_pack2, _unpack2 = struct.Struct("<2f").pack, struct.Struct("<2f").unpack
_pack3, _unpack3 = struct.Struct("<3f").pack, struct.Struct("<3f").unpack
_pack4, _unpack4 = struct.Struct("<4f").pack, struct.Struct("<4f").unpack
_pack8, _unpack8 = struct.Struct("<8f").pack, struct.Struct("<8f").unpack


def to_float32(value: float) -> float:
    """Round a float64 to the nearest float32 (round-to-nearest-even, as an FPU stores it).

    OverflowError beyond the float32 range, as struct raises it."""
    return _unpack(_pack(value))[0]


def as_float64(value: float) -> float:
    return value


def _normal_solve(r1: Rows, b1: float, b2: float, rnd: Rounding) -> tuple[float, float]:
    """(R1ᵀR1)⁻¹·(b1, b2) by Cramer's rule (R1ᵀR1 is 2×2 SPD away from singularities)."""
    a11 = a12 = a22 = 0.0
    if rnd is as_float64:
        for r0, r1_ in r1:
            a11 = a11 + r0 * r0
            a12 = a12 + r0 * r1_
            a22 = a22 + r1_ * r1_
        det = a11 * a22 - a12 * a12
        return (a22 * b1 - a12 * b2) / det, (a11 * b2 - a12 * b1) / det
    if rnd is to_float32:
        for r0, r1_ in r1:
            p11, p12, p22 = _unpack3(_pack3(r0 * r0, r0 * r1_, r1_ * r1_))
            a11, a12, a22 = _unpack3(_pack3(a11 + p11, a12 + p12, a22 + p22))
        d1, d2 = _unpack2(_pack2(a11 * a22, a12 * a12))
        det = _unpack(_pack(d1 - d2))[0]
        w, x, y, z = _unpack4(_pack4(a22 * b1, a12 * b2, a11 * b2, a12 * b1))
        e1, e2 = _unpack2(_pack2(w - x, y - z))
        return _unpack2(_pack2(e1 / det, e2 / det))
    return _generic(rnd)[2](r1, b1, b2)


def _combine(r1: Rows, f1: float, f2: float, rnd: Rounding) -> list[float]:
    """R1·(f1, f2), each product and sum rounded by `rnd`."""
    if rnd is as_float64:
        return [r[0] * f1 + r[1] * f2 for r in r1]
    if rnd is to_float32 and len(r1) == 4:
        (a0, a1), (b0, b1), (c0, c1), (d0, d1) = r1
        p = _unpack8(_pack8(a0 * f1, a1 * f2, b0 * f1, b1 * f2, c0 * f1, c1 * f2, d0 * f1, d1 * f2))
        return list(_unpack4(_pack4(p[0] + p[1], p[2] + p[3], p[4] + p[5], p[6] + p[7])))
    return _generic(rnd)[3](r1, f1, f2)


def redistribute(r1: Rows, force: Sequence[float], rnd: Rounding = as_float64) -> list[float]:
    """Eq. (18): drive torques M = R1(R1ᵀR1)⁻¹F for the Cartesian force F (N) - N·m, minimum norm."""
    f1, f2 = _normal_solve(r1, force[0], force[1], rnd)
    return _combine(r1, f1, f2, rnd)


def project(r1: Rows, u: Sequence[float], rnd: Rounding = as_float64) -> list[float]:
    """Eq. (11): the productive part Aᵀ(AAᵀ)⁻¹A·u of a drive vector u (same units as u)."""
    b1 = b2 = 0.0
    if rnd is as_float64:
        for r, v in zip(r1, u, strict=True):
            b1 = b1 + r[0] * v
            b2 = b2 + r[1] * v
    elif rnd is to_float32:
        for r, v in zip(r1, u, strict=True):
            p1, p2 = _unpack2(_pack2(r[0] * v, r[1] * v))
            b1, b2 = _unpack2(_pack2(b1 + p1, b2 + p2))
    else:
        _check_lengths(r1, u)
        return _generic(rnd)[0](r1, u)
    f1, f2 = _normal_solve(r1, b1, b2, rnd)
    return _combine(r1, f1, f2, rnd)


def projector(rnd: Rounding) -> Callable[[Rows, Sequence[float]], list[float]]:
    """``project`` with this rounding, as fast as it goes here: for to_float32 numba's compiled
    generic path where it is installed (the same bits: jit.py), taken once, at a law's start."""
    compiled = _compiled_generic() if rnd is to_float32 else None
    if compiled is None:
        return lambda r1, u: project(r1, u, rnd)
    project32 = compiled[0]

    def fast(r1: Rows, u: Sequence[float]) -> list[float]:
        _check_lengths(r1, u)
        return project32(tuple(r1), tuple(u))

    return fast


def redistributor(rnd: Rounding) -> Callable[[Rows, Sequence[float]], list[float]]:
    """``redistribute`` with this rounding, as `projector` makes ``project``."""
    compiled = _compiled_generic() if rnd is to_float32 else None
    if compiled is None:
        return lambda r1, force: redistribute(r1, force, rnd)
    redistribute32 = compiled[1]
    return lambda r1, force: redistribute32(tuple(r1), float(force[0]), float(force[1]))


def unproductive(r1: Rows, u: Sequence[float], rnd: Rounding = as_float64) -> list[float]:
    """u − project(u): the part in the null space of A = R1ᵀ; it moves nothing."""
    if rnd is as_float64:
        return [v - p for v, p in zip(u, project(r1, u), strict=True)]
    return [rnd(v - p) for v, p in zip(u, project(r1, u, rnd), strict=True)]


def _check_lengths(r1: Rows, u: Sequence[float]) -> None:
    if len(r1) != len(u):
        raise ValueError(f"R1 has {len(r1)} rows and u {len(u)} values: one per drive")


# ---------------------------------------------------------------------- the generic path
# Every intermediate result rounded by the global _rnd - the functions' copies with a given rounding
# (`_generic`) are the reference the fast paths are held to, and what numba compiles for to_float32
# (its _rnd: the float64 → float32 → float64 conversion, as struct's).
_rnd: Rounding = as_float64


def _project_generic(r1: Rows, u: Sequence[float]) -> list[float]:
    b1 = b2 = 0.0
    for i in range(len(r1)):
        b1 = _rnd(b1 + _rnd(r1[i][0] * u[i]))
        b2 = _rnd(b2 + _rnd(r1[i][1] * u[i]))
    f1, f2 = _normal_solve_generic(r1, b1, b2)
    return _combine_generic(r1, f1, f2)


def _redistribute_generic(r1: Rows, force1: float, force2: float) -> list[float]:
    f1, f2 = _normal_solve_generic(r1, force1, force2)
    return _combine_generic(r1, f1, f2)


def _normal_solve_generic(r1: Rows, b1: float, b2: float) -> tuple[float, float]:
    a11 = a12 = a22 = 0.0
    for i in range(len(r1)):
        r0, r1_ = r1[i]
        a11 = _rnd(a11 + _rnd(r0 * r0))
        a12 = _rnd(a12 + _rnd(r0 * r1_))
        a22 = _rnd(a22 + _rnd(r1_ * r1_))
    det = _rnd(_rnd(a11 * a22) - _rnd(a12 * a12))
    f1 = _rnd(_rnd(_rnd(a22 * b1) - _rnd(a12 * b2)) / det)
    f2 = _rnd(_rnd(_rnd(a11 * b2) - _rnd(a12 * b1)) / det)
    return f1, f2


def _combine_generic(r1: Rows, f1: float, f2: float) -> list[float]:
    out = []
    for i in range(len(r1)):
        out.append(_rnd(_rnd(r1[i][0] * f1) + _rnd(r1[i][1] * f2)))
    return out


_GENERIC: dict[Rounding, tuple[Callable[..., Any], ...]] = {}


def _generic(rnd: Rounding) -> tuple[Callable[..., Any], ...]:
    """(project, redistribute, normal_solve, combine) of the generic path rounding with ``rnd``."""
    if rnd not in _GENERIC:
        names: dict[str, Any] = {"_rnd": rnd}
        names["_normal_solve_generic"] = jit.rebound(_normal_solve_generic, names)
        names["_combine_generic"] = jit.rebound(_combine_generic, names)
        _GENERIC[rnd] = (
            jit.rebound(_project_generic, names),
            jit.rebound(_redistribute_generic, names),
            names["_normal_solve_generic"],
            names["_combine_generic"],
        )
    return _GENERIC[rnd]


def _compiled_generic() -> tuple[Callable[..., Any], Callable[..., Any]] | None:
    """(project, redistribute) rounding to float32, compiled (None without numba)."""
    if not jit.available():
        return None
    return jit.firmware_projection(_generic(to_float32), _round_float32)


def _round_float32(value: float) -> float:
    """to_float32 as numba compiles it (np.float32 and back; struct is not compiled)."""
    return float(np.float32(value))
