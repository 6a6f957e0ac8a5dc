"""The firmware's own elementary functions: sin, cos, atan2, acos in double and exp, log1p, tanh in
single precision, written as plain arithmetic so that the model (here) and the C firmware
(firmware/fw_math.c) compute them with the same operations in the same order, bit for bit.

Why own ones: the last bits of a C library's sin or atan2 differ between libraries - glibc on the
host, newlib on the Cortex-M4 - and numpy's float32 exp/tanh are SIMD code that differs between
CPUs.  +, -, ×, ÷ and sqrt are exactly rounded IEEE operations everywhere (the C is built with
``-ffp-contract=off``: no fused multiply-add the model does not do), so functions built from them
alone are the same on every machine.  The plant keeps the C library's functions (`LIBM`): only
the firmware (its `Mechanism`, friction model) uses these.

Accuracy (tests/test_firmware_c.py, against the C library's correctly rounded values): sin, cos and
atan2 within 1 ulp, acos within 2 ulp, on the arguments the firmware meets (angles of a few turns,
tool coordinates); exp and log1p within 2 ulp of float32 (x <= 0 and [0, 1]).

Methods.  sin/cos: k = nearest integer of x·2/π, r = x - k·π/2 with π/2 in three 33-bit parts
(Cody-Waite), Taylor polynomials on |r| <= π/4 to the r^17 / r^18 term (truncation < 1e-19).
atan2: quadrant and octant by comparisons, t = min/max in [0, 1], t reduced by the nearest of
c = 0, 1/8, …, 1 as atan(t) = atan(c) + atan((t - c)/(1 + t·c)) with atan(c) in two parts
(|u| <= 1/16: Taylor to u^17).  acos(x) = atan2(√((1 - x)(1 + x)), x).  expf: k = nearest integer
of x·log2(e), r = x - k·ln 2 in two parts, Taylor to r^7, times 2^k; 0 below -87 (no subnormals).
log1pf(u) = 2·atanh(s), s = u/(2 + u), series to s^15.  tanhf = sign·(1 - e)/(1 + e), e = expf(-2|x|).
The constants are hexadecimal literals, the same bits in both languages (each is checked against
its exact value in the tests).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

__all__ = [
    "FIRMWARE",
    "LIBM",
    "ElementaryFunctions",
    "acos",
    "atan2",
    "cos",
    "expf",
    "log1pf",
    "sin",
    "tanhf",
]

_h = float.fromhex

# π/2 in three 33-bit parts (k·PIO2_1 and k·PIO2_2 are exact for |k| < 2^20), 2/π
PIO2_1 = _h("0x1.921fb544p+0")
PIO2_2 = _h("0x1.0b4611a6p-34")
PIO2_3 = _h("0x1.3198a2e037073p-69")
INV_PIO2 = _h("0x1.45f306dc9c883p-1")
# π/2 and π as a double and its remainder
PIO2_HI, PIO2_LO = _h("0x1.921fb54442d18p+0"), _h("0x1.1a62633145c07p-54")
PI_HI, PI_LO = _h("0x1.921fb54442d18p+1"), _h("0x1.1a62633145c07p-53")
# Taylor coefficients: sin r = r + r·z·(S1 + z·S2 + …), cos r = 1 - z/2 + z²·(C2 + z·C3 + …), z = r²
SIN_COEF = tuple(
    _h(c)
    for c in (
        "-0x1.5555555555555p-3",
        "0x1.1111111111111p-7",
        "-0x1.a01a01a01a01ap-13",
        "0x1.71de3a556c734p-19",
        "-0x1.ae64567f544e4p-26",
        "0x1.6124613a86d09p-33",
        "-0x1.ae7f3e733b81fp-41",
        "0x1.952c77030ad4ap-49",
    )
)
COS_COEF = tuple(
    _h(c)
    for c in (
        "0x1.5555555555555p-5",
        "-0x1.6c16c16c16c17p-10",
        "0x1.a01a01a01a01ap-16",
        "-0x1.27e4fb7789f5cp-22",
        "0x1.1eed8eff8d898p-29",
        "-0x1.93974a8c07c9dp-37",
        "0x1.ae7f3e733b81fp-45",
        "-0x1.6827863b97d97p-53",
    )
)
# atan u = u + u·z·(A1 + z·A2 + …), z = u²: the Taylor coefficients (-1)^k/(2k+1)
ATAN_COEF = tuple(
    _h(c)
    for c in (
        "-0x1.5555555555555p-2",
        "0x1.999999999999ap-3",
        "-0x1.2492492492492p-3",
        "0x1.c71c71c71c71cp-4",
        "-0x1.745d1745d1746p-4",
        "0x1.3b13b13b13b14p-4",
        "-0x1.1111111111111p-4",
        "0x1.e1e1e1e1e1e1ep-5",
    )
)
# atan(j/8), j = 0 … 8, as hi + lo
ATAN_HI = tuple(
    _h(c)
    for c in (
        "0x0.0p+0",
        "0x1.fd5ba9aac2f6ep-4",
        "0x1.f5b75f92c80ddp-3",
        "0x1.6f61941e4def1p-2",
        "0x1.dac670561bb4fp-2",
        "0x1.1e00babdefeb4p-1",
        "0x1.4978fa3269ee1p-1",
        "0x1.700a7c5784634p-1",
        "0x1.921fb54442d18p-1",
    )
)
ATAN_LO = tuple(
    _h(c)
    for c in (
        "0x0.0p+0",
        "-0x1.cd37686760c17p-59",
        "0x1.8ab6e3cf7afbdp-57",
        "-0x1.c63aae6f6e918p-56",
        "0x1.a2b7f222f65e2p-56",
        "-0x1.928df287a668fp-58",
        "0x1.2419a87f2a458p-56",
        "-0x1.8c34d25aadef6p-56",
        "0x1.1a62633145c07p-55",
    )
)

_S1, _S2, _S3, _S4, _S5, _S6, _S7, _S8 = SIN_COEF
_C2, _C3, _C4, _C5, _C6, _C7, _C8, _C9 = COS_COEF
_A1, _A2, _A3, _A4, _A5, _A6, _A7, _A8 = ATAN_COEF
_INF = math.inf


def sincos(x: float) -> tuple[float, float]:
    """(sin x, cos x), x in rad; NaN for a non-finite x.  Written out in one function (the controller
    calls it a dozen times a period), in the order of operations of fw_math.c's fw_sincos."""
    if not -_INF < x < _INF:
        return math.nan, math.nan
    k = round(x * INV_PIO2)  # x = k·π/2 + r, |r| <= π/4 (about; the rounding of k picks the side)
    r = ((x - k * PIO2_1) - k * PIO2_2) - k * PIO2_3
    q = k & 3
    z = r * r  # sin r = r + r·z·S(z), cos r = 1 - z/2 + z²·C(z), the halves summed as fdlibm does
    s = r + r * z * (_S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * (_S6 + z * (_S7 + z * _S8)))))))
    hz = 0.5 * z
    w = 1.0 - hz
    c = w + (
        ((1.0 - w) - hz)
        + z * z * (_C2 + z * (_C3 + z * (_C4 + z * (_C5 + z * (_C6 + z * (_C7 + z * (_C8 + z * _C9)))))))
    )
    if q == 0:
        return s, c
    if q == 1:
        return c, -s
    if q == 2:
        return -s, -c
    return -c, s


def sin(x: float) -> float:
    """sin x (rad)."""
    return sincos(x)[0]


def cos(x: float) -> float:
    """cos x (rad)."""
    return sincos(x)[1]


def _atan01(t: float) -> float:
    """atan t for 0 <= t <= 1."""
    j = round(t * 8.0)
    c = j * 0.125
    u = (t - c) / (1.0 + t * c)
    z = u * u
    p = u * z * (_A1 + z * (_A2 + z * (_A3 + z * (_A4 + z * (_A5 + z * (_A6 + z * (_A7 + z * _A8)))))))
    return ATAN_HI[j] + ((u + p) + ATAN_LO[j])


def atan2(y: float, x: float) -> float:
    """The angle of (x, y) in (-π, π], as C99's atan2 (signed zeros and infinities included)."""
    ay, ax = abs(y), abs(x)
    if 0.0 < ay < _INF and 0.0 < ax < _INF:  # the common case first: the same operations as below
        a = _atan01(ay / ax) if ay <= ax else PIO2_HI - (_atan01(ax / ay) - PIO2_LO)
        if x < 0.0:
            a = PI_HI - (a - PI_LO)
        return -a if y < 0.0 else a
    if y != y or x != x:
        return math.nan
    ay, ax = abs(y), abs(x)
    neg_x = x < 0.0 or (x == 0.0 and math.copysign(1.0, x) < 0.0)
    if ay == 0.0:
        a = PI_HI if neg_x else 0.0
    elif ax == 0.0:
        a = PIO2_HI
    elif ax == _INF:
        a = (0.75 * PI_HI if ay == _INF else PI_HI) if neg_x else (0.25 * PI_HI if ay == _INF else 0.0)
    elif ay == _INF:
        a = PIO2_HI
    else:
        a = _atan01(ay / ax) if ay <= ax else PIO2_HI - (_atan01(ax / ay) - PIO2_LO)
        if neg_x:
            a = PI_HI - (a - PI_LO)
    return -a if y < 0.0 or (y == 0.0 and math.copysign(1.0, y) < 0.0) else a


def acos(x: float) -> float:
    """acos x in [0, π] for -1 <= x <= 1; NaN outside."""
    if not -1.0 <= x <= 1.0:
        return math.nan
    return atan2(math.sqrt((1.0 - x) * (1.0 + x)), x)


# ---------------------------------------------------------------------------- float32
_f32 = np.float32
LOG2E_F = _f32(_h("0x1.715476p+0"))
LN2_HI_F = _f32(_h("0x1.62e4p-1"))  # 16 bits: k·LN2_HI_F exact for |k| < 2^8
LN2_LO_F = _f32(_h("0x1.7f7d1cp-20"))
EXP_COEF_F = tuple(
    _f32(_h(c))
    for c in ("0x1p-1", "0x1.555556p-3", "0x1.555556p-5", "0x1.111112p-7", "0x1.6c16c2p-10", "0x1.a01a02p-13")
)
ATANH_COEF_F = tuple(
    _f32(_h(c))
    for c in (
        "0x1.555556p-2",
        "0x1.99999ap-3",
        "0x1.24924ap-3",
        "0x1.c71c72p-4",
        "0x1.745d18p-4",
        "0x1.3b13b2p-4",
        "0x1.111112p-4",
    )
)
_E2, _E3, _E4, _E5, _E6, _E7 = EXP_COEF_F
_T1, _T2, _T3, _T4, _T5, _T6, _T7 = ATANH_COEF_F
_ONE_F, _TWO_F, _ZERO_F, _MINUS_TWO_F = _f32(1.0), _f32(2.0), _f32(0.0), _f32(-2.0)
_EXP_MIN_F = _f32(-87.0)  # below: 0 (e^-87 = 1.6e-38, the smallest normal float32 is 1.2e-38)
_EXP_MAX_F = _f32(88.0)
_POW2_F = tuple(_f32(2.0**k) for k in range(-126, 128))  # 2^k for expf's k, -126 .. 127 (numpy's
# ldexp on a scalar costs as much as the rest of expf)


def expf(x: Any) -> Any:
    """exp x in float32 (x a numpy.float32); 0 below -87, inf above 88."""
    if x != x:  # NaN
        return x
    if x < _EXP_MIN_F:
        return _ZERO_F
    if x > _EXP_MAX_F:
        return _f32(_INF)
    k = np.rint(x * LOG2E_F)
    r = (x - k * LN2_HI_F) - k * LN2_LO_F
    p = _ONE_F + r * (_ONE_F + r * (_E2 + r * (_E3 + r * (_E4 + r * (_E5 + r * (_E6 + r * _E7))))))
    return p * _POW2_F[int(k) + 126]  # = ldexpf(p, k), exact (p·2^k is normal over this range)


def log1pf(u: Any) -> Any:
    """log(1 + u) in float32 for 0 <= u <= 1 (u a numpy.float32): 2·atanh(u / (2 + u))."""
    s = u / (_TWO_F + u)
    z = s * s
    p = s * z * (_T1 + z * (_T2 + z * (_T3 + z * (_T4 + z * (_T5 + z * (_T6 + z * _T7))))))
    return _TWO_F * (s + p)


def tanhf(x: Any) -> Any:
    """tanh x in float32 (x a numpy.float32)."""
    e = expf(_MINUS_TWO_F * abs(x))
    t = (_ONE_F - e) / (_ONE_F + e)
    return -t if x < _ZERO_F else t


class ElementaryFunctions(NamedTuple):
    """The transcendental functions a `Mechanism` computes with: the C library's (the plant) or the
    firmware's own (the controller)."""

    name: str
    sincos: Callable[[float], tuple[float, float]]
    atan2: Callable[[float, float], float]
    acos: Callable[[float], float]


def _libm_sincos(x: float) -> tuple[float, float]:
    return math.sin(x), math.cos(x)


LIBM = ElementaryFunctions("libm", _libm_sincos, math.atan2, math.acos)
FIRMWARE = ElementaryFunctions("firmware", sincos, atan2, acos)
