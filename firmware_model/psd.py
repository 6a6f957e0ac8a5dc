"""One discrete PSD channel (the paper's "PSD": a discrete PID whose I part is a Sum channel).

The law (per period k, error e_k = target − actual position of one drive):

    p_k = Kp·e_k
    d_k = a·d_{k−1} + b·(e_k − e_{k−1}),   a = Tf/(Tf+Ts),  b = Kd/(Tf+Ts)
          (backward-Euler discretisation of Kd·s/(Tf·s + 1); Tf = 0 gives the plain
          difference Kd·(e_k − e_{k−1})/Ts)
    s'  = s_{k−1} + Ki·Ts·e_k                       (candidate Sum update)
    v   = p_k + s' + d_k
    s_k = clamp(s_{k−1}, −U, U)    if |v| > U and e_k·v > 0   (conditional integration:
                                                                 the output would be saturated
                                                                 and this error pushes it further)
        = clamp(s', −U, U)         otherwise                    (the Sum is always kept within ±U)
    u_k = clamp(p_k + s_k + d_k, −U, U),   saturated = |p_k + s_k + d_k| > U

with U the torque limit. The Sum state s is explicit, readable and writable data
(:class:`PSDState`), because the decentralized law projects the four drives' Sum states
(paper eq. 11) between steps.

Two implementations of the same law:

* :func:`psd_step_fixed` — the firmware datapath: integers only, drive units. Input error in
  encoder increments (int32), output target torque in per-mille of rated motor torque (int16).
* :func:`psd_step_float` — the float64 reference in SI units at the arm side (rad, N·m), for
  golden vectors and comparison.

Word lengths and Q formats (as on a 32-bit MCU with a 32×32→64 multiplier, SSAT/QADD):

=================  ===========  ==================================================================
quantity           format       meaning / range
=================  ===========  ==================================================================
e, e − e_prev      Q31.0        int32 encoder increments (saturated on entry)
Kp                 Q7.24 (*)    ‰ per increment, < 128 (Kp ≤ ~2.7e5 N·m/rad with the reference robot)
Ki·Ts              Q0.31 (*)    ‰ per increment per period, < 1
a                  Q0.31        derivative-filter pole, 0 ≤ a < 1
b                  Q7.24 (*)    ‰ per increment of error change, < 128
p, s, d states     Q15.16       ‰, ±32768 ‰ (≥ 16× the 2000 ‰ reference limit); 1 LSB = 1.5e-5 ‰
u                  Q15.0        int16 ‰, clamped to ±U (U ≤ 16383 so that the Q15.16 Sum
                                state holds ±2U)
products           64-bit       Q7.24·Q31.0 → Q39.24; Q0.31·Q31.0 → Q31.31; Q0.31·Q15.16 → Q15.47
=================  ===========  ==================================================================

(*) The default format of the coefficient. A coefficient too large for it (a direct drive: one
increment is 40× coarser than behind the reference gear, so Kp = 3000 N·m/rad is 2301 ‰/inc) is
held with fewer fraction bits instead — the most with which it fits an int32, Q7.24 → Q8.23 → … →
Q15.16 — and its product is shifted by that many bits less (:func:`coefficient_format`). Q15.16 is
the limit: a coefficient of 32768 ‰ per increment or more would make a single increment of error
(or of error change) fill the whole Q15.16 state range on its own. :func:`coefficient_limits`
gives that limit in SI units, and the configuration refuses gains beyond it at load time. A
coefficient moved to Qm.n is at least 2^(m−1) (it did not fit Q(m−1).(n+1)), so its relative
quantisation is at most 2^-(n+1) / 2^(m−1) = 2^-31; default formats and results are unchanged.

With the reference robot (1 inc = 2π/655360 rad, 1 ‰ = 0.02 N·m, so 1 N·m/rad = 4.79e-4 ‰/inc)
the relative quantisation of the coefficients (≤ 0.5 LSB each) is below 1.3e-6 for Kp ≥ 50 N·m/rad,
below 0.1 % for Kd/(Tf+Ts) ≥ 0.063 N·m/rad (e.g. Kd ≥ 2.5e-4 N·m·s/rad at Tf+Ts = 4 ms), and
below 0.1 % for Ki ≥ 0.25 N·m/(rad·s) at Ts = 2 ms. Below that the absolute error is what counts:
Ki·Ts has a resolution of 2^-31 ‰/inc per period, i.e. Ki is exact to ±2.4e-4 N·m/(rad·s) at
Ts = 2 ms; Ki = 0 is exact. a = Tf/(Tf+Ts) is exact to ±2^-32.
A 1-increment error at Ki = 2000 N·m/(rad·s), Ts = 2 ms adds 1.9e-3 ‰ = 126 LSB to the Sum.

Rounding: every right shift rounds to nearest, ties away from zero
(:func:`~firmware_model.fixed_point.shift_right_round`), so the fixed law is odd-symmetric in
e while no format saturation occurs. Each rounding costs ≤ 0.5 LSB of Q15.16 (7.6e-6 ‰); the
only coarse rounding is the final one to integer ‰ (≤ 0.5 ‰). See :func:`psd_step_fixed`.

Consequences worth knowing (all tested in tests/test_psd.py):

* Agreement with the float reference: the Q15.16 sum is within ε of the exact one, ε < 0.01 ‰
  on the test vectors (ε grows with the number of integrated steps and 1/(1−a)); the command is
  therefore within 0.5 + ε ‰ of the float value, i.e. ≤ 1 ‰, saturated or not. The anti-windup
  hold and the saturated flag can only differ at a boundary tie (float value within ε of U).
* Headroom: the P and D components saturate at ±32768 ‰ (16·U). A larger kick (e.g. a
  30000-increment error step with Kd = 9 N·m·s/rad, Tf = 1 ms) is clipped and counted at
  ``psd.d``; the D filter then decays from the clipped value, so the fixed law departs from the
  float reference for a few periods after such a kick (the output is saturated during the
  kick in both).
* D deadband: round-to-nearest of a·d returns d once |d| < 0.5/(1−a) raw LSB, so after a
  transient the D state rests at up to 0.5/(1−a) LSB (e.g. 13 LSB = 2e-4 ‰ for a = 0.96)
  instead of decaying to 0 — far below the 1 ‰ output LSB.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any, TypeVar

from firmware_model.fixed_point import OverflowCounter, QFormat, saturate

__all__ = [
    "ERROR_Q",
    "KD_A_Q",
    "KD_B_Q",
    "KI_Q",
    "KP_Q",
    "OUTPUT_Q",
    "SITES",
    "STATE_Q",
    "CoefficientRange",
    "PSDCoefficients",
    "PSDGains",
    "PSDOutput",
    "PSDOutputFloat",
    "PSDState",
    "PSDStateFloat",
    "coefficient_format",
    "coefficient_limits",
    "psd_step_fixed",
    "psd_step_float",
]

ERROR_Q = QFormat(32, 0)  # int32 increments
KP_Q = QFormat(32, 24)  # Q7.24  ‰/inc
KI_Q = QFormat(32, 31)  # Q0.31  ‰/inc per period
KD_A_Q = QFormat(32, 31)  # Q0.31  filter pole
KD_B_Q = QFormat(32, 24)  # Q7.24  ‰/inc
STATE_Q = QFormat(32, 16)  # Q15.16 ‰ (P, S, D)
OUTPUT_Q = QFormat(16, 0)  # int16  ‰

#: Overflow-counter site names used by :func:`psd_step_fixed` (and their meaning).
SITES: dict[str, str] = {
    "psd.error": "input error outside int32",
    "psd.delta_error": "e_k − e_{k−1} outside int32",
    "psd.p": "P component outside Q15.16",
    "psd.d": "D component (b·Δe or a·d + b·Δe) outside Q15.16",
    "psd.s_increment": "Ki·Ts·e outside Q15.16",
    "psd.s_channel": "Sum state clamped to ±U",
    "psd.u": "output clamped to ±U",
}

# Shifts that bring each 64-bit product to Q15.16 (fraction bits of the product − 16).
# (kp, ki_ts and kd_b in their default formats: 8, 15, 8; a coefficient held in a format with
# fewer fraction bits carries its own shift, PSDCoefficients.sh_p/sh_i/sh_b)
_SH_A = KD_A_Q.frac_bits  # 31 (Q0.31 · Q15.16 → Q15.47 → Q15.16)
_SH_U = STATE_Q.frac_bits  # 16 (Q15.16 → integer ‰)
_H_A, _H_U = (1 << (n - 1) for n in (_SH_A, _SH_U))
_I32_MIN, _I32_MAX = ERROR_Q.min_raw, ERROR_Q.max_raw
_Q_MIN, _Q_MAX = STATE_Q.min_raw, STATE_Q.max_raw
_OUT_MAX = OUTPUT_Q.max_raw
_MAX_LIMIT_PERMILLE = (STATE_Q.max_raw >> STATE_Q.frac_bits) // 2  # 16383: Sum holds ±2U
#: A coefficient is held with at least the state's fraction bits (its product then needs no left
#: shift): at most Q15.16, i.e. below 32768 ‰ per increment.
_MIN_COEF_FRAC = STATE_Q.frac_bits
_DEFAULT_Q = {"kp": KP_Q, "ki_ts": KI_Q, "kd_b": KD_B_Q}


def _half(shift: int) -> int:
    """The rounding offset of a right shift by ``shift`` (0 for no shift)."""
    return 1 << (shift - 1) if shift > 0 else 0


def coefficient_format(value: float, default: QFormat) -> QFormat | None:
    """The Q format a coefficient of real ``value`` (≥ 0, drive units) is held in.

    Scaling and overflow: ``default`` if ``value`` rounds into it; otherwise the 32-bit format with
    the most fraction bits (between ``default.frac_bits`` and 16) that holds ``round(value · 2^n)``,
    so the relative quantisation stays ≤ 2^-31. ``None`` when not even Q15.16 holds it (value ≥
    32768 − 2^-17): then one increment of error alone would exceed the Q15.16 state range.
    """
    for frac in range(default.frac_bits, _MIN_COEF_FRAC - 1, -1):
        fmt = default if frac == default.frac_bits else QFormat(default.word_bits, frac)
        c = OverflowCounter()
        fmt.from_float(value, c)
        if not c.total:
            return fmt
    return None


@dataclass(frozen=True, slots=True)
class CoefficientRange:
    """How large one gain may be for the fixed-point datapath: ``limit`` in the gain's SI unit
    (exclusive), the coefficient it becomes (``coefficient``, drive units) and its format."""

    gain: str  # "kp", "ki" or "kd"
    value: float  # the gain, SI
    coefficient: str  # "kp", "ki_ts" or "kd_b"
    coefficient_value: float  # drive units: ‰/inc (kp, kd_b) or ‰/inc per period (ki_ts)
    limit: float  # the gain at which the coefficient reaches 32768 (SI)
    fmt: QFormat | None  # the format it is held in; None: it does not fit

    @property
    def fits(self) -> bool:
        return self.fmt is not None


def coefficient_limits(gains: PSDGains) -> list[CoefficientRange]:
    """For kp, ki and kd: the coefficient each becomes, its Q format and the largest gain the
    datapath holds (coefficient < 32768 in Q15.16), so a configuration can refuse a gain naming
    the limit. kd_a = Tf/(Tf+Ts) < 1 always fits Q0.31 and is not listed."""
    real = PSDCoefficients.real_values(gains)
    c = gains.rad_per_increment / gains.nm_per_permille  # (‰/inc) per (N·m/rad)
    top = STATE_Q.to_float(STATE_Q.max_raw) + 0.5 * STATE_Q.lsb  # rounds to 2^31 raw: does not fit
    per_gain = {  # drive-unit coefficient per unit of the SI gain
        "kp": ("kp", c),
        "ki": ("ki_ts", c * gains.ts),
        "kd": ("kd_b", c / (gains.tf + gains.ts)),
    }
    out = []
    for gain, (name, factor) in per_gain.items():
        out.append(
            CoefficientRange(
                gain,
                getattr(gains, gain),
                name,
                real[name],
                top / factor,
                coefficient_format(real[name], _DEFAULT_Q[name]),
            )
        )
    return out


@dataclass(frozen=True, slots=True)
class PSDGains:
    """PSD gains and unit constants, SI at the arm side.

    kp [N·m/rad], ki [N·m/(rad·s)], kd [N·m·s/rad], tf derivative filter time constant [s]
    (0 = unfiltered difference), ts period [s], torque_limit [N·m], rad_per_increment
    [rad/inc] and nm_per_permille [N·m/‰] — the drive's unit conversions, passed in so the
    channel knows nothing about a particular robot.
    """

    kp: float
    ki: float
    kd: float
    tf: float
    ts: float
    torque_limit: float
    rad_per_increment: float
    nm_per_permille: float

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "kd", "tf", "ts", "torque_limit", "rad_per_increment", "nm_per_permille"):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise ValueError(f"PSDGains.{name} must be finite, got {v!r}")
            strictly = name in ("ts", "torque_limit", "rad_per_increment", "nm_per_permille")
            if v < 0 or (strictly and v == 0):
                raise ValueError(f"PSDGains.{name} must be {'> 0' if strictly else '>= 0'}, got {v!r}")


@dataclass(frozen=True, slots=True)
class PSDCoefficients:
    """Integer coefficients of one channel, derived once from :class:`PSDGains` (CMSIS style).

    kp: Q7.24 ‰/inc; ki_ts: Q0.31 ‰/inc per period; kd_a: Q0.31 (a = Tf/(Tf+Ts));
    kd_b: Q7.24 ‰/inc (b = Kd/(Tf+Ts)); limit: U in integer ‰; limit_raw: U in Q15.16.
    kp_q, ki_q, kd_b_q: the formats kp, ki_ts and kd_b are actually held in — the defaults above,
    or fewer fraction bits for a coefficient too large for them (:func:`coefficient_format`).
    nm_per_permille is kept only for the S-state conversion helpers (not used by the step).
    """

    kp: int
    ki_ts: int
    kd_a: int
    kd_b: int
    limit: int
    limit_raw: int
    nm_per_permille: float
    kp_q: QFormat = KP_Q  # the formats kp, ki_ts and kd_b are held in (coefficient_format)
    ki_q: QFormat = KI_Q
    kd_b_q: QFormat = KD_B_Q
    # the right shifts that bring each product to Q15.16, and their rounding offsets
    sh_p: int = field(init=False, repr=False, compare=False)
    sh_i: int = field(init=False, repr=False, compare=False)
    sh_b: int = field(init=False, repr=False, compare=False)
    h_p: int = field(init=False, repr=False, compare=False)
    h_i: int = field(init=False, repr=False, compare=False)
    h_b: int = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name, fmt in (("sh_p", self.kp_q), ("sh_i", self.ki_q), ("sh_b", self.kd_b_q)):
            shift = fmt.frac_bits + ERROR_Q.frac_bits - STATE_Q.frac_bits
            if shift < 0:
                raise ValueError(f"coefficient format {fmt} has fewer fraction bits than {STATE_Q}")
            object.__setattr__(self, name, shift)
            object.__setattr__(self, "h" + name[2:], _half(shift))

    @staticmethod
    def real_values(gains: PSDGains) -> dict[str, float]:
        """The exact (unquantised) coefficient values in drive units, before rounding."""
        c = gains.rad_per_increment / gains.nm_per_permille  # (‰/inc) per (N·m/rad)
        den = gains.tf + gains.ts
        return {
            "kp": gains.kp * c,
            "ki_ts": gains.ki * gains.ts * c,
            "kd_a": gains.tf / den,
            "kd_b": gains.kd / den * c,
        }

    @classmethod
    def from_gains(cls, gains: PSDGains) -> PSDCoefficients:
        """Quantise the gains (round half away from zero) into their Q formats.

        Raises ``ValueError`` naming the gain if a coefficient does not fit its format, or if the
        torque limit is not between 1 ‰ and 16383 ‰. A limit that is not a whole number of ‰ is
        rounded down (the firmware never commands more than the limit); a float quotient within
        1e-9 of an integer counts as that integer (40 N·m / 0.02 N·m = 2000 ‰).
        """
        real = cls.real_values(gains)
        fmts: dict[str, QFormat] = {"kd_a": KD_A_Q}
        for r in coefficient_limits(gains):
            if r.fmt is None:
                raise ValueError(
                    f"PSD gain {r.gain} = {r.value:.6g} gives {r.coefficient} = {r.coefficient_value:.6g}, "
                    f"which does not fit Q15.16 (below 32768; {r.gain} < {r.limit:.6g}); "
                    f"check the gains {gains}"
                )
            fmts[r.coefficient] = r.fmt
        raw = {name: fmt.from_float(real[name]) for name, fmt in fmts.items()}  # all fit
        q = gains.torque_limit / gains.nm_per_permille
        limit = round(q) if abs(q - round(q)) <= 1e-9 * max(1.0, q) else math.floor(q)
        if not 1 <= limit <= _MAX_LIMIT_PERMILLE:
            raise ValueError(
                f"torque limit {gains.torque_limit} N·m = {q:.6g} ‰ must be within 1..{_MAX_LIMIT_PERMILLE} ‰"
            )
        return cls(
            kp=raw["kp"],
            ki_ts=raw["ki_ts"],
            kd_a=raw["kd_a"],
            kd_b=raw["kd_b"],
            limit=limit,
            limit_raw=limit << STATE_Q.frac_bits,
            nm_per_permille=gains.nm_per_permille,
            kp_q=fmts["kp"],
            ki_q=fmts["ki_ts"],
            kd_b_q=fmts["kd_b"],
        )

    def relative_quantisation(self, gains: PSDGains) -> dict[str, float]:
        """|quantised − exact| / exact for kp, ki_ts and kd_b (|quantised| where exact is 0).

        For the filter pole kd_a the *absolute* error is reported (≤ 2^-32): a pole near 0
        (Tf ≪ Ts) has a meaningless relative error but no effect on the dynamics.
        """
        real = self.real_values(gains)
        fmts = {"kp": self.kp_q, "ki_ts": self.ki_q, "kd_a": KD_A_Q, "kd_b": self.kd_b_q}
        out: dict[str, float] = {}
        for name, fmt in fmts.items():
            err = abs(fmt.to_float(getattr(self, name)) - real[name])
            out[name] = err / real[name] if real[name] and name != "kd_a" else err
        return out

    def s_to_nm(self, s_raw: int) -> float:
        """Sum state (Q15.16 ‰) → N·m at the arm side."""
        return STATE_Q.to_float(s_raw) * self.nm_per_permille

    def s_from_nm(self, nm: float, counter: OverflowCounter | None = None) -> int:
        """N·m at the arm side → Sum state (Q15.16 ‰), rounded half away from zero.

        Saturates to the Q15.16 range (counted at ``"psd.s_from_nm"``); it does not clamp to ±U,
        so a projection that writes states back sees exactly what it wrote (within 0.5 LSB).
        """
        return STATE_Q.from_float(nm / self.nm_per_permille, counter, "psd.s_from_nm")


@dataclass(slots=True)
class PSDState:
    """State of the fixed-point channel (explicit data; the projection reads and writes s_channel).

    s_channel: Sum state, Q15.16 ‰; prev_error: e_{k−1}, int32 increments; d_state: filtered
    D component d_{k−1}, Q15.16 ‰.
    """

    s_channel: int = 0
    prev_error: int = 0
    d_state: int = 0

    def reset(self) -> None:
        """Zero the state (start-up, or after a drive fault)."""
        self.s_channel = 0
        self.prev_error = 0
        self.d_state = 0


@dataclass(frozen=True, slots=True)
class PSDOutput:
    """Result of one fixed step, all in integer ‰ of rated motor torque.

    p, s, d: the components (each rounded from Q15.16 and limited to int16; s is the Sum state
    after this step);
    u: the command sent to the drive: ±U if the Q15.16 sum p + s + d exceeds U, else that sum
    rounded once (so it may differ from the sum of the rounded components by at most 1 ‰);
    saturated: the clamp to ±U was active this step.
    """

    p: int
    s: int
    d: int
    u: int
    saturated: bool


@dataclass(slots=True)
class PSDStateFloat:
    """State of the float reference, SI: s_channel [N·m], prev_error [rad], d_state [N·m]."""

    s_channel: float = 0.0
    prev_error: float = 0.0
    d_state: float = 0.0

    def reset(self) -> None:
        """Zero the state."""
        self.s_channel = 0.0
        self.prev_error = 0.0
        self.d_state = 0.0


@dataclass(frozen=True, slots=True)
class PSDOutputFloat:
    """Result of one float step in N·m at the arm side (u is clamped to ±torque_limit)."""

    p: float
    s: float
    d: float
    u: float
    saturated: bool


_Out = TypeVar("_Out")


def _fast_constructor(cls: type[_Out]) -> Callable[[Any, Any, Any, Any, bool], _Out]:
    """A positional constructor for a frozen, slotted 5-field output class.

    A frozen dataclass's generated ``__init__`` goes through ``object.__setattr__`` per field and
    costs ~1.7 µs in CPython 3.11 — more than the whole integer datapath. Writing the slots
    through their member descriptors builds the identical object in ~0.7 µs; the tests check it
    equals the normal constructor's result.
    """
    new = object.__new__
    sp, ss, sd, su, sq = (cls.__dict__[f.name].__set__ for f in fields(cls))  # type: ignore[attr-defined]

    def make(p: Any, s: Any, d: Any, u: Any, saturated: bool) -> _Out:
        o = new(cls)
        sp(o, p)
        ss(o, s)
        sd(o, d)
        su(o, u)
        sq(o, saturated)
        return o

    return make


_make_output = _fast_constructor(PSDOutput)
_make_output_float = _fast_constructor(PSDOutputFloat)


def psd_step_fixed(
    coef: PSDCoefficients, state: PSDState, error_inc: int, counter: OverflowCounter | None = None
) -> PSDOutput:
    """One period of the integer PSD law (see the module docstring); updates ``state`` in place.

    Scaling and overflow: e is saturated to int32 (site ``psd.error``) and so is e − e_{k−1}
    (``psd.delta_error``). The three products are exact 64-bit values (Q39.24, Q31.31, Q15.47,
    Q39.24 with the default coefficient formats; a coefficient held in Qm.n, n ≥ 16, gives
    Q(m+31).n and is shifted by n − 16: int32 · int32 always fits 64 bits), each rounded half away
    from zero to Q15.16 (≤ 0.5 LSB = 7.6e-6 ‰ each) and
    saturated to Q15.16 (``psd.p``, ``psd.s_increment``, ``psd.d``; the D sum a·d + b·Δe is
    saturated again at ``psd.d``). a·d cannot overflow because a < 1. The candidate Sum and
    p + s + d are formed in a 64-bit accumulator (three Q15.16 terms cannot overflow it). The
    Sum is held (conditional integration) or integrated, and then clamped to ±U
    (``psd.s_channel``; |s| ≤ U holds after every step even if s was written beyond it); the output
    saturates to ±U (``psd.u``) when the Q15.16 sum exceeds U — decided before rounding, so
    ``saturated`` means the exact sum was beyond U — otherwise it is rounded once to integer ‰
    (≤ 0.5 ‰). Component outputs p, s, d are rounded to ‰ for display only; the state keeps
    Q15.16. The anti-windup decision uses the sign of e (exact) and the Q15.16 value of v.

    The arithmetic is inlined (this runs for every drive every period); it is bit-identical to
    composing :func:`~firmware_model.fixed_point.mul_q` and friends, which the tests check.
    """
    e = error_inc
    if e > _I32_MAX or e < _I32_MIN:
        e = saturate(e, ERROR_Q, counter, "psd.error")
    de = e - state.prev_error
    if de > _I32_MAX or de < _I32_MIN:
        de = saturate(de, ERROR_Q, counter, "psd.delta_error")

    # P: Q7.24 · Q31.0 → Q39.24 → Q15.16 (or kp's own format, shifted by coef.sh_p)
    sh, h = coef.sh_p, coef.h_p
    x = coef.kp * e
    p = (x + h) >> sh if x >= 0 else -((h - x) >> sh)
    if p > _Q_MAX or p < _Q_MIN:
        p = saturate(p, STATE_Q, counter, "psd.p")

    # D: a·d (Q0.31 · Q15.16 → Q15.47 → Q15.16) + b·Δe (Q7.24 · Q31.0 → Q39.24 → Q15.16)
    x = coef.kd_a * state.d_state
    d = (x + _H_A) >> _SH_A if x >= 0 else -((_H_A - x) >> _SH_A)
    sh, h = coef.sh_b, coef.h_b
    x = coef.kd_b * de
    db = (x + h) >> sh if x >= 0 else -((h - x) >> sh)
    if db > _Q_MAX or db < _Q_MIN:
        db = saturate(db, STATE_Q, counter, "psd.d")
    d += db
    if d > _Q_MAX or d < _Q_MIN:
        d = saturate(d, STATE_Q, counter, "psd.d")

    # S: Q0.31 · Q31.0 → Q31.31 → Q15.16, conditional integration, clamp to ±U
    sh, h = coef.sh_i, coef.h_i
    x = coef.ki_ts * e
    inc = (x + h) >> sh if x >= 0 else -((h - x) >> sh)
    if inc > _Q_MAX or inc < _Q_MIN:
        inc = saturate(inc, STATE_Q, counter, "psd.s_increment")
    lim = coef.limit_raw
    s = state.s_channel
    s_cand = s + inc
    v = p + s_cand + d
    if not ((v > lim and e > 0) or (v < -lim and e < 0)):
        s = s_cand
    if s > lim:  # also catches a held Sum written beyond ±U from outside (projection)
        s = lim
        if counter is not None:
            counter.hit("psd.s_channel")
    elif s < -lim:
        s = -lim
        if counter is not None:
            counter.hit("psd.s_channel")

    # u: Q15.16 sum → clamp to ±U or round to integer ‰
    acc = p + s + d
    if acc > lim:
        u, sat = coef.limit, True
        if counter is not None:
            counter.hit("psd.u")
    elif acc < -lim:
        u, sat = -coef.limit, True
        if counter is not None:
            counter.hit("psd.u")
    else:
        u = (acc + _H_U) >> _SH_U if acc >= 0 else -((_H_U - acc) >> _SH_U)
        sat = False

    state.s_channel = s
    state.d_state = d
    state.prev_error = e
    # display components in int16 ‰ (Q15.16 values ≥ 32767.5 ‰ would round to 32768; |s| ≤ U)
    pc = (p + _H_U) >> _SH_U if p >= 0 else -((_H_U - p) >> _SH_U)
    if pc > _OUT_MAX:
        pc = _OUT_MAX
    dc = (d + _H_U) >> _SH_U if d >= 0 else -((_H_U - d) >> _SH_U)
    if dc > _OUT_MAX:
        dc = _OUT_MAX
    return _make_output(pc, (s + _H_U) >> _SH_U if s >= 0 else -((_H_U - s) >> _SH_U), dc, u, sat)


def psd_step_float(gains: PSDGains, state_f: PSDStateFloat, error_rad: float) -> PSDOutputFloat:
    """One period of the same law in float64, SI units (error in rad, torques in N·m, arm side).

    Same structure, order and anti-windup rule as :func:`psd_step_fixed`, with exact gains and
    no quantisation; updates ``state_f`` in place. It is the reference the golden vectors come from.
    """
    g = gains
    e = error_rad
    den = g.tf + g.ts
    p = g.kp * e
    d = (g.tf / den) * state_f.d_state + (g.kd / den) * (e - state_f.prev_error)
    lim = g.torque_limit
    s = state_f.s_channel
    s_cand = s + g.ki * g.ts * e
    v = p + s_cand + d
    if not ((v > lim and e > 0) or (v < -lim and e < 0)):
        s = s_cand
    s = min(max(s, -lim), lim)
    acc = p + s + d
    sat = acc > lim or acc < -lim
    u = min(max(acc, -lim), lim)
    state_f.s_channel = s
    state_f.d_state = d
    state_f.prev_error = e
    return _make_output_float(p, s, d, u, sat)
