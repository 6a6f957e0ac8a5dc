"""Property tests of firmware_model.fixed_point against exact rational arithmetic."""

from __future__ import annotations

import math
from fractions import Fraction

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_model.fixed_point import (
    OverflowCounter,
    QFormat,
    add_sat,
    mul_q,
    saturate,
    shift_left_sat,
    shift_right_round,
    sub_sat,
)


def round_half_away(x: Fraction) -> int:
    """Reference rounding, written independently of the implementation."""
    n = math.floor(abs(x) + Fraction(1, 2))
    return n if x >= 0 else -n


def clamp_ref(v: int, fmt: QFormat) -> int:
    """Reference saturation from the format definition (two's complement or unsigned)."""
    if fmt.signed:
        lo, hi = -(2 ** (fmt.word_bits - 1)), 2 ** (fmt.word_bits - 1) - 1
    else:
        lo, hi = 0, 2**fmt.word_bits - 1
    return min(max(v, lo), hi)


@st.composite
def qformats(draw: st.DrawFn, max_word: int = 64) -> QFormat:
    signed = draw(st.booleans())
    word = draw(st.integers(2, max_word))
    frac = draw(st.integers(0, word + 8))
    return QFormat(word, frac, signed)


@st.composite
def fmt_and_raw(draw: st.DrawFn, span: int = 2) -> tuple[QFormat, int]:
    """A format and a raw integer that may lie up to ``span`` times outside its range."""
    fmt = draw(qformats())
    width = fmt.max_raw - fmt.min_raw + 1
    raw = draw(st.integers(fmt.min_raw - span * width, fmt.max_raw + span * width))
    return fmt, raw


# --------------------------------------------------------------------------------------------
# QFormat


def test_qformat_bounds_and_names() -> None:
    q = QFormat(32, 16)
    assert (q.min_raw, q.max_raw) == (-(2**31), 2**31 - 1)
    assert q.lsb == 2.0**-16
    assert str(q) == "Q15.16"
    assert str(QFormat(32, 31)) == "Q0.31"
    assert str(QFormat(16, 0)) == "Q15.0"
    assert str(QFormat(16, 16, signed=False)) == "UQ0.16"
    u = QFormat(8, 4, signed=False)
    assert (u.min_raw, u.max_raw) == (0, 255)


@pytest.mark.parametrize(("word", "frac", "signed"), [(1, 0, True), (0, 0, False), (16, -1, True)])
def test_qformat_rejects_bad_shapes(word: int, frac: int, signed: bool) -> None:
    with pytest.raises(ValueError):
        QFormat(word, frac, signed)


@settings(max_examples=200, deadline=None)
@given(fmt=qformats(), x=st.floats(allow_nan=False, allow_infinity=True, width=64))
def test_from_float_is_exact_round_half_away_then_saturate(fmt: QFormat, x: float) -> None:
    c = OverflowCounter()
    raw = fmt.from_float(x, c, "conv")
    if math.isinf(x):
        expected = fmt.max_raw if x > 0 else fmt.min_raw
        unsat = None
    else:
        unsat = round_half_away(Fraction(x) * 2**fmt.frac_bits)
        expected = clamp_ref(unsat, fmt)
    assert raw == expected
    assert fmt.min_raw <= raw <= fmt.max_raw
    changed = math.isinf(x) or unsat != expected
    assert c.total == (1 if changed else 0)
    assert c["conv"] == c.total


@settings(max_examples=200, deadline=None)
@given(fmt=qformats(max_word=53), data=st.data())
def test_from_float_to_float_round_trip_within_half_lsb(fmt: QFormat, data: st.DataObject) -> None:
    lo, hi = fmt.to_float(fmt.min_raw), fmt.to_float(fmt.max_raw)
    x = data.draw(st.floats(lo, hi, allow_nan=False))
    c = OverflowCounter()
    back = fmt.to_float(fmt.from_float(x, c))
    assert abs(Fraction(back) - Fraction(x)) <= Fraction(1, 2) * Fraction(2) ** -fmt.frac_bits
    assert c.total == 0


def test_from_float_ties_go_away_from_zero() -> None:
    q = QFormat(16, 1)
    assert [q.from_float(v) for v in (0.25, -0.25, 0.75, -0.75)] == [1, -1, 2, -2]
    # 0.5 - 2**-54 is just below a tie: naive floor(y + 0.5) would round it up.
    q0 = QFormat(16, 0)
    assert q0.from_float(0.49999999999999994) == 0
    assert q0.from_float(-0.49999999999999994) == 0


def test_from_float_rejects_nan() -> None:
    with pytest.raises(ValueError):
        QFormat(32, 16).from_float(float("nan"))


# --------------------------------------------------------------------------------------------
# saturate / add / sub / shifts


@settings(max_examples=200, deadline=None)
@given(fr=fmt_and_raw())
def test_saturate_clamps_and_counts_iff_changed(fr: tuple[QFormat, int]) -> None:
    fmt, raw = fr
    c = OverflowCounter()
    out = saturate(raw, fmt, c, "s")
    assert out == clamp_ref(raw, fmt)
    assert c.total == (0 if out == raw else 1)
    assert c.snapshot() == ({} if out == raw else {"s": 1})


def test_saturate_reaches_bounds_exactly() -> None:
    q = QFormat(16, 8)
    c = OverflowCounter()
    assert saturate(q.max_raw, q, c) == q.max_raw
    assert saturate(q.min_raw, q, c) == q.min_raw
    assert c.total == 0
    assert saturate(q.max_raw + 1, q, c) == q.max_raw
    assert saturate(q.min_raw - 1, q, c) == q.min_raw
    assert c.total == 2


@settings(max_examples=200, deadline=None)
@given(fmt=qformats(), data=st.data())
def test_add_sub_sat_match_exact_sum(fmt: QFormat, data: st.DataObject) -> None:
    a = data.draw(st.integers(fmt.min_raw, fmt.max_raw))
    b = data.draw(st.integers(fmt.min_raw, fmt.max_raw))
    for op, exact in ((add_sat, a + b), (sub_sat, a - b)):
        c = OverflowCounter()
        out = op(a, b, fmt, c, "op")
        assert out == clamp_ref(exact, fmt)
        assert c["op"] == (0 if out == exact else 1)


def test_sub_sat_of_min_raw_saturates() -> None:
    q = QFormat(32, 31)
    c = OverflowCounter()
    assert sub_sat(0, q.min_raw, q, c, "neg") == q.max_raw
    assert c["neg"] == 1


@settings(max_examples=200, deadline=None)
@given(value=st.integers(-(2**80), 2**80), n=st.integers(0, 70))
def test_shift_right_round_is_nearest_ties_away(value: int, n: int) -> None:
    exact = Fraction(value, 2**n)
    out = shift_right_round(value, n)
    assert abs(out - exact) <= Fraction(1, 2)
    if abs(out - exact) == Fraction(1, 2):  # a tie: must have gone away from zero
        assert abs(out) > abs(exact)
    assert out == round_half_away(exact)
    assert shift_right_round(-value, n) == -out  # odd symmetry


def test_shift_right_round_small_cases() -> None:
    assert [shift_right_round(v, 1) for v in (-3, -2, -1, 0, 1, 2, 3)] == [-2, -1, -1, 0, 1, 1, 2]
    assert shift_right_round(5, 0) == 5
    with pytest.raises(ValueError):
        shift_right_round(5, -1)


@settings(max_examples=200, deadline=None)
@given(fr=fmt_and_raw(span=0), n=st.integers(0, 40))
def test_shift_left_sat(fr: tuple[QFormat, int], n: int) -> None:
    fmt, raw = fr
    c = OverflowCounter()
    out = shift_left_sat(raw, n, fmt, c, "shl")
    exact = raw * 2**n
    assert out == clamp_ref(exact, fmt)
    assert c["shl"] == (0 if out == exact else 1)


def test_shift_left_sat_rejects_negative() -> None:
    with pytest.raises(ValueError):
        shift_left_sat(1, -1, QFormat(16, 0))


# --------------------------------------------------------------------------------------------
# mul_q


@settings(max_examples=200, deadline=None)
@given(fa=qformats(max_word=40), fb=qformats(max_word=40), fo=qformats(max_word=40), data=st.data())
def test_mul_q_is_rounded_exact_product_then_saturated(
    fa: QFormat, fb: QFormat, fo: QFormat, data: st.DataObject
) -> None:
    a = data.draw(st.integers(fa.min_raw, fa.max_raw))
    b = data.draw(st.integers(fb.min_raw, fb.max_raw))
    c = OverflowCounter()
    out = mul_q(a, fa, b, fb, fo, c, "mul")
    exact = Fraction(a, 2**fa.frac_bits) * Fraction(b, 2**fb.frac_bits)  # real value
    scaled = exact * 2**fo.frac_bits  # in units of out LSB
    unsat = round_half_away(scaled)
    assert out == clamp_ref(unsat, fo)
    assert fo.min_raw <= out <= fo.max_raw
    if out == unsat:
        assert abs(out - scaled) <= Fraction(1, 2)  # within half an output LSB
        if fo.frac_bits >= fa.frac_bits + fb.frac_bits:
            assert out == scaled  # no fraction bits dropped: exact
    assert c.total == (0 if out == unsat else 1)


def test_mul_q_q15_16_examples() -> None:
    q16 = QFormat(32, 16)
    q31 = QFormat(32, 31)
    half = q31.from_float(0.5)
    assert mul_q(q16.from_float(3.0), q16, half, q31, q16) == q16.from_float(1.5)
    c = OverflowCounter()
    big = q16.from_float(30000.0)
    assert mul_q(big, q16, big, q16, q16, c, "sq") == q16.max_raw
    assert mul_q(big, q16, -big, q16, q16, c, "sq") == q16.min_raw
    assert c["sq"] == 2


# --------------------------------------------------------------------------------------------
# OverflowCounter


def test_overflow_counter_per_site_and_reset() -> None:
    c = OverflowCounter()
    c.hit("psd.s_channel")
    c.hit("psd.s_channel")
    c.hit("psd.u")
    assert c.total == 3
    assert c["psd.s_channel"] == 2
    assert c["psd.u"] == 1
    assert c["never"] == 0
    snap = c.snapshot()
    c.reset()
    assert c.total == 0
    assert c.snapshot() == {}
    assert snap == {"psd.s_channel": 2, "psd.u": 1}  # the snapshot is a copy
