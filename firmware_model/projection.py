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
    for r in r1:
        a11 = rnd(a11 + rnd(r[0] * r[0]))
        a12 = rnd(a12 + rnd(r[0] * r[1]))
        a22 = rnd(a22 + rnd(r[1] * r[1]))
    det = rnd(rnd(a11 * a22) - rnd(a12 * a12))
    f1 = rnd(rnd(rnd(a22 * b1) - rnd(a12 * b2)) / det)
    f2 = rnd(rnd(rnd(a11 * b2) - rnd(a12 * b1)) / det)
    return f1, f2


def _combine(r1: Rows, f1: float, f2: float, rnd: Rounding) -> list[float]:
    """R1·(f1, f2), each product and sum rounded by `rnd`."""
    if rnd is as_float64:
        return [r[0] * f1 + r[1] * f2 for r in r1]
    if rnd is to_float32 and len(r1) == 4:
        (a0, a1), (b0, b1), (c0, c1), (d0, d1) = r1
        p = _unpack8(_pack8(a0 * f1, a1 * f2, b0 * f1, b1 * f2, c0 * f1, c1 * f2, d0 * f1, d1 * f2))
        return list(_unpack4(_pack4(p[0] + p[1], p[2] + p[3], p[4] + p[5], p[6] + p[7])))
    return [rnd(rnd(r[0] * f1) + rnd(r[1] * f2)) for r in r1]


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
        for r, v in zip(r1, u, strict=True):
            b1 = rnd(b1 + rnd(r[0] * v))
            b2 = rnd(b2 + rnd(r[1] * v))
    f1, f2 = _normal_solve(r1, b1, b2, rnd)
    return _combine(r1, f1, f2, rnd)


def unproductive(r1: Rows, u: Sequence[float], rnd: Rounding = as_float64) -> list[float]:
    """u − project(u): the part in the null space of A = R1ᵀ; it moves nothing."""
    if rnd is as_float64:
        return [v - p for v, p in zip(u, project(r1, u), strict=True)]
    return [rnd(v - p) for v, p in zip(u, project(r1, u, rnd), strict=True)]
