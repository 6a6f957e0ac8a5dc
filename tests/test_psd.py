"""Tests of the PSD channel: fixed datapath vs float64 reference (golden vectors and properties).

Agreement bound (derived from the rounding analysis in firmware_model/psd.py, all in ‰):

* Each Q15.16 rounding costs ≤ 2^-17 ‰; each coefficient is off by ≤ half its LSB
  (Kp, b: 2^-25 ‰/inc; Ki·Ts, a: 2^-32). Per step the P component is off by
  ε_p = 2^-17 + 2^-25·|e|; the Sum accumulates ε_s += 2^-17 + 2^-32·|e| (clamping and holding
  do not increase it); the D state follows ε_d = (a + 2^-32)·ε_d + 2^-32·|d| + 2·2^-17 + 2^-25·|Δe|.
* The Q15.16 sum p + s + d is therefore within ε = ε_p + ε_s + ε_d of the exact one, and the
  command, rounded once to integer ‰ (≤ 0.5) — or clamped, which does not increase a
  difference — is within **0.5 + ε ‰** of the float reference. On every golden vector and
  property example ε < 0.01 ‰ (checked below), so the command is the float value rounded to
  nearest, or — within 0.01 ‰ of a rounding tie — its other neighbour: **≤ 1 ‰ LSB**, saturated
  or not.
* The only discontinuous decisions are the anti-windup hold (|v| > U) and the saturated flag
  (|p + s + d| > U). They can differ only if the float value lies within ε of U ("boundary tie");
  the harness checks that every disagreement is such a tie (none occurs in the golden vectors).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import random
import sys
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_model.fixed_point import (
    OverflowCounter,
    add_sat,
    mul_q,
    saturate,
    shift_right_round,
)
from firmware_model.psd import (
    ERROR_Q,
    KD_A_Q,
    KD_B_Q,
    KI_Q,
    KP_Q,
    OUTPUT_Q,
    STATE_Q,
    PSDCoefficients,
    PSDGains,
    PSDOutput,
    PSDState,
    PSDStateFloat,
    coefficient_format,
    coefficient_limits,
    psd_step_fixed,
    psd_step_float,
)

GOLDEN = json.loads((Path(__file__).parent / "data" / "psd_golden.json").read_text(encoding="utf-8"))
RPI = 2 * math.pi / 655360
NPM = 0.02
HALF_ACC = 2.0**-17  # ‰, half an LSB of Q15.16
D_KP = D_B = 2.0**-25  # ‰/inc, half an LSB of Q7.24
D_KI = D_A = 2.0**-32  # half an LSB of Q0.31
STORE_REL = 5e-11  # golden floats carry 10 significant digits
ULPS = 4 * sys.float_info.epsilon  # identities of constants, computed in a different order
EPS_CLAIM = 0.01  # ‰: the internal budget stays below this on all tested sequences


def make_gains(**kw: float) -> PSDGains:
    base = {"kp": 600.0, "ki": 8000.0, "kd": 9.0, "tf": 0.001, "ts": 0.002, "torque_limit": 40.0}
    base.update(kw)
    return PSDGains(**base, rad_per_increment=RPI, nm_per_permille=NPM)


def round_half_away(x: Fraction) -> int:
    n = math.floor(abs(x) + Fraction(1, 2))
    return n if x >= 0 else -n


# --------------------------------------------------------------------------------------------
# Comparison harness


@dataclass
class Agreement:
    steps: int = 0
    max_u_dev: float = 0.0  # max |u_fixed − u_float| [‰]
    max_budget: float = 0.0  # max internal budget ε [‰]
    max_state_dev: float = 0.0  # max |s| or |d| state deviation [‰]
    saturated_steps: int = 0
    hold_steps: int = 0  # float reference held the Sum while Ki·e ≠ 0
    ties: int = 0
    format_saturated_at: int | None = None  # first step with a Q-format saturation (comparison stops)


def compare(
    gains: PSDGains,
    errors: list[int],
    ref: list[tuple[float, float, float, float, bool]] | None = None,
    store_rel: float = 0.0,
) -> Agreement:
    """Run the fixed path on ``errors`` and check it against the float reference step by step.

    ``ref`` holds stored reference outputs (p, s, d, u [N·m], saturated); without it the float
    reference is run alongside. Asserts the bounds stated in the module docstring.
    """
    coef = PSDCoefficients.from_gains(gains)
    a = gains.tf / (gains.tf + gains.ts)
    u_lim = coef.limit  # ‰; the test gains use whole-‰ limits
    assert math.isclose(u_lim * NPM, gains.torque_limit, rel_tol=ULPS)  # whole ‰ × 0.02: a few ulps
    st_fx, st_fl = PSDState(), PSDStateFloat()
    counter = OverflowCounter()
    res = Agreement()
    eps_s = eps_d = 0.0
    s_prev_f = d_prev_f = 0.0  # ‰
    e_prev = 0
    for k, e in enumerate(errors):
        out = psd_step_fixed(coef, st_fx, e, counter)
        if set(counter.snapshot()) - {"psd.u", "psd.s_channel"}:
            # a component left the Q15.16 headroom (±32768 ‰): the fixed law clips it by design,
            # the float law does not, so the paths part here (see test_format_saturation_*)
            res.format_saturated_at = k
            break
        if ref is None:
            of = psd_step_float(gains, st_fl, e * gains.rad_per_increment)
            p_f, s_f, d_f, u_f, sat_f = of.p, of.s, of.d, of.u, of.saturated
        else:
            p_f, s_f, d_f, u_f, sat_f = ref[k]
        p_f, s_f, d_f, u_f = (x / NPM for x in (p_f, s_f, d_f, u_f))
        store = store_rel * (abs(p_f) + abs(s_prev_f) + abs(s_f) + abs(d_f) + abs(u_f)) + 1e-9

        # budgets for this step (before any re-synchronisation)
        eps_p = HALF_ACC + D_KP * abs(e)
        eps_d = (a + D_A) * eps_d + D_A * abs(d_prev_f) + 2 * HALF_ACC + D_B * abs(e - e_prev)
        eps_s_cand = eps_s + HALF_ACC + D_KI * abs(e)
        eps_v = eps_p + eps_s_cand + eps_d + store
        ki_inc_f = gains.ki * gains.ts * e * gains.rad_per_increment / NPM
        v_f = p_f + s_prev_f + ki_inc_f + d_f
        held_f = (v_f > u_lim and e > 0) or (v_f < -u_lim and e < 0)
        res.hold_steps += held_f and ki_inc_f != 0
        hold_tie = abs(abs(v_f) - u_lim) <= eps_v

        s_dev = abs(STATE_Q.to_float(st_fx.s_channel) - s_f)
        if s_dev > eps_s_cand + store:
            # the fixed path took the other anti-windup branch: allowed only at a boundary tie
            assert hold_tie, f"step {k}: Sum off by {s_dev:.3g} ‰ without a tie (|v|={abs(v_f):.6f} ‰)"
            res.ties += 1
            st_fx.s_channel = coef.s_from_nm(s_f * NPM)
            st_fx.d_state = STATE_Q.from_float(d_f)
            eps_s, eps_d = HALF_ACC, HALF_ACC
            s_prev_f, d_prev_f, e_prev = s_f, d_f, e
            continue
        eps_s = eps_s_cand
        d_dev = abs(STATE_Q.to_float(st_fx.d_state) - d_f)
        assert d_dev <= eps_d + store, f"step {k}: D state off by {d_dev:.3g} ‰ > {eps_d:.3g}"
        eps = eps_p + eps_s + eps_d
        assert abs(out.p - p_f) <= 0.5 + eps_p + store
        u_dev = abs(out.u - u_f)
        assert u_dev <= 0.5 + eps + store, f"step {k}: u={out.u} ‰ vs {u_f:.6f} ‰ (bound {0.5 + eps:.6f})"
        assert abs(out.u) <= u_lim
        if out.saturated != sat_f:
            acc_f = p_f + s_f + d_f
            assert abs(abs(acc_f) - u_lim) <= eps + store, f"step {k}: saturated flags differ off a tie"
            res.ties += 1
        if out.saturated:
            assert abs(out.u) == u_lim
        res.steps += 1
        res.saturated_steps += sat_f
        res.max_u_dev = max(res.max_u_dev, u_dev)
        res.max_budget = max(res.max_budget, eps)
        res.max_state_dev = max(res.max_state_dev, s_dev, d_dev)
        s_prev_f, d_prev_f, e_prev = s_f, d_f, e
    return res


# --------------------------------------------------------------------------------------------
# Golden vectors


def golden_cases() -> list[dict]:
    return GOLDEN["cases"]


def golden_gains(case: dict) -> PSDGains:
    g = GOLDEN["gain_sets"][case["gains_name"]]
    return PSDGains(
        **g, rad_per_increment=GOLDEN["rad_per_increment"], nm_per_permille=GOLDEN["nm_per_permille"]
    )


def golden_ref(case: dict) -> list[tuple[float, float, float, float, bool]]:
    return list(zip(case["p"], case["s"], case["d"], case["u"], map(bool, case["saturated"]), strict=True))


def kick_exceeds_headroom(gains: PSDGains, errors: list[int]) -> bool:
    """Whether Kp·e or the first-step D kick b·Δe (from rest) ever exceeds the ±32768 ‰ headroom."""
    c = gains.rad_per_increment / gains.nm_per_permille
    b = gains.kd / (gains.tf + gains.ts) * c
    prev = [0, *errors[:-1]]
    return any(
        max(gains.kp * c * abs(e), b * abs(e - ep)) > 32768 for e, ep in zip(errors, prev, strict=True)
    )


def test_golden_file_matches_the_robot_constants() -> None:
    assert GOLDEN["rad_per_increment"] == RPI
    assert GOLDEN["nm_per_permille"] == NPM
    assert len(GOLDEN["cases"]) >= 30


@pytest.mark.parametrize("case", golden_cases(), ids=lambda c: f"{c['gains_name']}-{c['sequence']}")
def test_golden_fixed_agrees_with_float_reference(case: dict) -> None:
    res = compare(golden_gains(case), case["error_inc"], golden_ref(case), STORE_REL)
    if kick_exceeds_headroom(golden_gains(case), case["error_inc"]):
        assert case["sequence"] == "huge_step"  # the other vectors are designed to stay inside
        assert res.format_saturated_at is not None
    else:
        assert res.format_saturated_at is None
        assert res.steps + res.ties == len(case["error_inc"])
    assert res.max_budget < EPS_CLAIM
    assert res.max_u_dev <= 0.5 + EPS_CLAIM


def test_golden_vectors_exercise_saturation_and_anti_windup() -> None:
    """The comparison above is only meaningful if the vectors reach the nonlinear parts."""
    sat = {(c["gains_name"], c["sequence"]): sum(c["saturated"]) for c in golden_cases()}
    assert sat[("reference", "sat_steps")] > 0
    assert sat[("stiff", "windup")] > 0
    case = next(c for c in golden_cases() if (c["gains_name"], c["sequence"]) == ("reference", "windup"))
    res = compare(golden_gains(case), case["error_inc"])
    assert res.hold_steps > 100  # conditional integration active for most of the long constant error


@pytest.mark.parametrize("case", golden_cases()[::7], ids=lambda c: f"{c['gains_name']}-{c['sequence']}")
def test_float_reference_reproduces_golden(case: dict) -> None:
    """Regression guard on the float reference itself (values stored to 10 digits)."""
    gains = golden_gains(case)
    st_f = PSDStateFloat()
    for k, e in enumerate(case["error_inc"]):
        out = psd_step_float(gains, st_f, e * gains.rad_per_increment)
        for name in ("p", "s", "d", "u"):
            assert math.isclose(getattr(out, name), case[name][k], rel_tol=1e-9, abs_tol=1e-12), (k, name)
        assert out.saturated == bool(case["saturated"][k])


# --------------------------------------------------------------------------------------------
# Property: fixed vs float for random gains and sequences


@settings(max_examples=150, deadline=None)
@given(
    kp=st.floats(50.0, 5000.0),
    ki=st.one_of(st.just(0.0), st.floats(0.0, 50000.0)),
    kd=st.one_of(st.just(0.0), st.floats(0.0, 50.0)),
    tf=st.one_of(st.just(0.0), st.floats(0.0, 0.05)),
    ts=st.sampled_from([0.0005, 0.001, 0.002, 0.005]),
    errors=st.lists(st.integers(-3000, 3000), min_size=1, max_size=60),
)
def test_property_fixed_matches_float(
    kp: float, ki: float, kd: float, tf: float, ts: float, errors: list[int]
) -> None:
    gains = make_gains(kp=kp, ki=ki, kd=kd, tf=tf, ts=ts)
    res = compare(gains, errors)
    assert res.max_budget < EPS_CLAIM
    assert res.max_u_dev <= 0.5 + EPS_CLAIM


# --------------------------------------------------------------------------------------------
# Bit-exactness of the inlined datapath against the fixed_point primitives


def step_by_primitives(
    coef: PSDCoefficients, state: PSDState, e: int, c: OverflowCounter
) -> tuple[int, int, int, int, bool]:
    """The documented datapath written with fixed_point helpers (independent of the fast path)."""
    e = saturate(e, ERROR_Q, c, "psd.error")
    de = saturate(e - state.prev_error, ERROR_Q, c, "psd.delta_error")
    p = mul_q(coef.kp, coef.kp_q, e, ERROR_Q, STATE_Q, c, "psd.p")
    d = mul_q(coef.kd_a, KD_A_Q, state.d_state, STATE_Q, STATE_Q, c, "psd.d")
    d = add_sat(d, mul_q(coef.kd_b, coef.kd_b_q, de, ERROR_Q, STATE_Q, c, "psd.d"), STATE_Q, c, "psd.d")
    inc = mul_q(coef.ki_ts, coef.ki_q, e, ERROR_Q, STATE_Q, c, "psd.s_increment")
    lim = coef.limit_raw
    s = state.s_channel
    v = p + s + inc + d
    held = (v > lim and e > 0) or (v < -lim and e < 0)
    if not held:
        s += inc
    if abs(s) > lim:
        c.hit("psd.s_channel")
        s = lim if s > 0 else -lim
    acc = p + s + d
    sat = abs(acc) > lim
    if sat:
        c.hit("psd.u")
        u = coef.limit if acc > 0 else -coef.limit
    else:
        u = shift_right_round(acc, 16)
    state.s_channel, state.d_state, state.prev_error = s, d, e

    def show(x: int) -> int:
        return saturate(shift_right_round(x, 16), OUTPUT_Q)

    return show(p), show(s), show(d), u, sat


i32 = st.integers(-(2**31), 2**31 - 1)


@settings(max_examples=300, deadline=None)
@given(
    kp=st.integers(0, KP_Q.max_raw),
    ki=st.integers(0, KI_Q.max_raw),
    ka=st.integers(0, KD_A_Q.max_raw),
    kb=st.integers(0, KD_B_Q.max_raw),
    limit=st.integers(1, 16383),
    s0=i32,
    d0=i32,
    e0=st.one_of(i32, st.integers(-(2**40), 2**40)),
    errors=st.lists(
        st.one_of(st.integers(-5000, 5000), i32, st.integers(-(2**40), 2**40)), min_size=1, max_size=8
    ),
)
def test_fast_path_is_bit_exact_with_primitives(
    kp: int, ki: int, ka: int, kb: int, limit: int, s0: int, d0: int, e0: int, errors: list[int]
) -> None:
    coef = PSDCoefficients(kp, ki, ka, kb, limit, limit << 16, NPM)
    e0 = saturate(e0, ERROR_Q)
    fast, slow = PSDState(s0, e0, d0), PSDState(s0, e0, d0)
    cf, cs = OverflowCounter(), OverflowCounter()
    for e in errors:
        out = psd_step_fixed(coef, fast, e, cf)
        assert (out.p, out.s, out.d, out.u, out.saturated) == step_by_primitives(coef, slow, e, cs)
        assert fast == slow
        assert abs(fast.s_channel) <= coef.limit_raw  # invariant, even after an external write
    assert cf.snapshot() == cs.snapshot()


# --------------------------------------------------------------------------------------------
# Saturation, clamping, counting


def unit_coef(
    kp: float = 0.0, ki_ts: float = 0.0, a: float = 0.0, b: float = 0.0, limit: int = 2000
) -> PSDCoefficients:
    """Coefficients given directly in drive units (‰/inc), for exact boundary tests."""
    return PSDCoefficients(
        KP_Q.from_float(kp), KI_Q.from_float(ki_ts), KD_A_Q.from_float(a), KD_B_Q.from_float(b),
        limit, limit << 16, NPM,
    )  # fmt: skip


@pytest.mark.parametrize("sign", [1, -1])
def test_output_saturates_exactly_at_limit(sign: int) -> None:
    coef = unit_coef(kp=1.0)  # 1 ‰ per increment, exact in Q7.24
    c = OverflowCounter()
    out = psd_step_fixed(coef, PSDState(), sign * 2000, c)
    assert (out.u, out.saturated, c.total) == (sign * 2000, False, 0)  # exactly at U: not saturated
    out = psd_step_fixed(coef, PSDState(), sign * 2001, c)
    assert (out.u, out.saturated, c["psd.u"]) == (sign * 2000, True, 1)
    out = psd_step_fixed(coef, PSDState(), sign * 10**6, c)
    assert (out.u, out.saturated, c["psd.u"]) == (sign * 2000, True, 2)
    assert c["psd.p"] == 1  # 1e6 ‰ is beyond the ±32768 ‰ Q15.16 headroom of the component
    assert out.p == (32767 if sign > 0 else -32768)  # the display component is int16


def test_float_output_saturates_at_limit() -> None:
    g = make_gains(kp=600.0, ki=0.0, kd=0.0)
    out = psd_step_float(g, PSDStateFloat(), 1.0)  # 600 N·m demanded
    assert (out.u, out.saturated) == (40.0, True)
    out = psd_step_float(g, PSDStateFloat(), -1.0)
    assert (out.u, out.saturated) == (-40.0, True)


@pytest.mark.parametrize("sign", [1, -1])
def test_sum_channel_is_clamped_to_limit(sign: int) -> None:
    # Sum at 1999 ‰, error still pushing (+10 inc · 1 ‰/inc per period) but falling (D = −100 ‰),
    # so the output stays unsaturated: the Sum integrates to 2009 ‰ and must be clamped at U.
    coef = unit_coef(ki_ts=1.0 - 2**-31, b=1.0)
    st_ = PSDState(s_channel=sign * (1999 << 16), prev_error=sign * 110)
    c = OverflowCounter()
    out = psd_step_fixed(coef, st_, sign * 10, c)
    assert st_.s_channel == sign * coef.limit_raw
    assert out.s == sign * 2000
    assert (out.d, out.u, out.saturated) == (-sign * 100, sign * 1900, False)
    assert c.snapshot() == {"psd.s_channel": 1}
    # float reference: same rule
    g = make_gains(kp=0.0, ki=1.0 / RPI * NPM / 0.002, kd=1.0 / RPI * NPM * 0.002, tf=0.0)
    sf = PSDStateFloat(s_channel=sign * 1999 * NPM, prev_error=sign * 110 * RPI)
    of = psd_step_float(g, sf, sign * 10 * RPI)
    assert sf.s_channel == sign * 40.0
    assert not of.saturated


def test_anti_windup_holds_only_when_pushing_further() -> None:
    coef = PSDCoefficients.from_gains(make_gains())
    st_ = PSDState()
    s_hist = []
    for _ in range(600):
        out = psd_step_fixed(coef, st_, 2000)
        s_hist.append(st_.s_channel)
        assert abs(st_.s_channel) <= coef.limit_raw
    assert all(b >= a for a, b in itertools.pairwise(s_hist))  # monotone while e > 0
    assert s_hist[-1] == s_hist[-300]  # held for the last 300 steps
    assert s_hist[-1] < coef.limit_raw  # stopped before the clamp: conditional integration
    inc = KI_Q.to_float(coef.ki_ts) * 2000  # ‰ the Sum would add per step
    assert 2000 - inc < out.u <= 2000  # the output sits within one increment below the limit
    held = st_.s_channel
    psd_step_fixed(coef, st_, -1)  # error reverses: the Sum unwinds at once
    assert st_.s_channel < held
    # saturated positive output but a negative error: integration continues (it reduces windup)
    st2 = PSDState(s_channel=1900 << 16, prev_error=-5000)
    out = psd_step_fixed(coef, st2, -10)
    assert out.saturated and out.u == 2000
    assert st2.s_channel < 1900 << 16


def test_overflow_counter_sites() -> None:
    c = OverflowCounter()
    coef = unit_coef(kp=127.0, ki_ts=0.99, b=127.0)
    out = psd_step_fixed(coef, PSDState(), 5, c)
    assert c.total == 0 and not out.saturated
    st_ = PSDState(prev_error=-(2**31))
    psd_step_fixed(coef, st_, 2**40, c)
    snap = c.snapshot()
    assert snap["psd.error"] == 1
    assert snap["psd.delta_error"] == 1
    assert snap["psd.p"] == 1
    assert snap["psd.s_increment"] == 1
    assert snap["psd.d"] == 1  # b·Δe saturates; the sum a·d + b·Δe then fits (a = 0)
    assert snap["psd.u"] == 1
    assert st_.prev_error == 2**31 - 1
    assert c.total == sum(snap.values())


# --------------------------------------------------------------------------------------------
# State, reset, special gains


def test_reset_restores_zero_state() -> None:
    coef = PSDCoefficients.from_gains(make_gains())
    st_ = PSDState()
    for e in (100, 250, -40, 7):
        psd_step_fixed(coef, st_, e)
    assert (st_.s_channel, st_.prev_error, st_.d_state) != (0, 0, 0)
    st_.reset()
    assert (st_.s_channel, st_.prev_error, st_.d_state) == (0, 0, 0)
    assert psd_step_fixed(coef, st_, 55) == psd_step_fixed(coef, PSDState(), 55)
    sf = PSDStateFloat(1.0, 2.0, 3.0)
    sf.reset()
    assert (sf.s_channel, sf.prev_error, sf.d_state) == (0.0, 0.0, 0.0)


def test_ki_zero_keeps_sum_zero() -> None:
    coef = PSDCoefficients.from_gains(make_gains(ki=0.0, kp=5000.0, kd=50.0))
    assert coef.ki_ts == 0
    rng = random.Random(7)
    st_ = PSDState()
    for _ in range(500):
        out = psd_step_fixed(coef, st_, rng.randint(-20000, 20000))
        assert st_.s_channel == 0 and out.s == 0


@pytest.mark.parametrize("kp", [50.0, 600.0, 5000.0])
@pytest.mark.parametrize("e", [1, 7, -123, 4000])
def test_constant_error_gives_p_equal_kp_times_e(kp: float, e: int) -> None:
    coef = PSDCoefficients.from_gains(make_gains(kp=kp, ki=0.0, kd=0.0))
    st_ = PSDState()
    exact = kp * e * RPI / NPM  # ‰
    expected = round_half_away(Fraction(round_half_away(Fraction(coef.kp * e, 2**8)), 2**16))
    for _ in range(3):
        out = psd_step_fixed(coef, st_, e)
        assert out.p == expected  # the stated double rounding, bit for bit
        assert abs(out.p - exact) <= 0.5 + HALF_ACC + D_KP * abs(e)
        if abs(exact) < 2000:
            assert out.u == out.p


@pytest.mark.parametrize(("kd", "tf"), [(9.0, 0.001), (20.0, 0.05), (50.0, 0.0005)])
def test_derivative_step_response_is_geometric(kd: float, tf: float) -> None:
    gains = make_gains(kp=0.0, ki=0.0, kd=kd, tf=tf)
    coef = PSDCoefficients.from_gains(gains)
    a = tf / (tf + gains.ts)
    b = kd / (tf + gains.ts) * RPI / NPM  # ‰/inc
    step = 300
    st_ = PSDState()
    eps = 0.0
    for k in range(400):
        psd_step_fixed(coef, st_, step)
        analytic = b * step * a**k
        kick = HALF_ACC + D_B * step if k == 0 else 0.0  # b·Δe only at the step itself
        eps = (a + D_A) * eps + D_A * abs(analytic) + HALF_ACC + kick
        assert abs(STATE_Q.to_float(st_.d_state) - analytic) <= eps, k
    # once the geometric sequence is below the rounding floor the state stops in a deadband of
    # |d| <= 0.5/(1 - a) raw LSB (round-to-nearest of a·d returns d): negligible (< 1e-3 ‰)
    for _ in range(5000):
        psd_step_fixed(coef, st_, step)
    a_q = KD_A_Q.to_float(coef.kd_a)
    assert abs(st_.d_state) <= 0.5 / (1 - a_q) + 1
    assert STATE_Q.to_float(abs(st_.d_state)) < 1e-3


def test_sum_state_conversion_helpers() -> None:
    coef = PSDCoefficients.from_gains(make_gains())
    rng = random.Random(3)
    for _ in range(1000):
        raw = rng.randint(-coef.limit_raw * 2, coef.limit_raw * 2)
        assert coef.s_from_nm(coef.s_to_nm(raw)) == raw
        nm = rng.uniform(-80.0, 80.0)
        assert abs(coef.s_to_nm(coef.s_from_nm(nm)) - nm) <= 0.5 * STATE_Q.lsb * NPM * (1 + 1e-9)
    assert math.isclose(coef.s_to_nm(coef.limit_raw), 40.0, rel_tol=ULPS)  # 2000 ‰ exactly, to a few ulps
    c = OverflowCounter()
    assert coef.s_from_nm(1e6, c) == STATE_Q.max_raw
    assert c["psd.s_from_nm"] == 1


def test_sum_written_by_projection_is_used_next_step() -> None:
    """The projection writes s_channel between steps; the next step must continue from it."""
    coef = PSDCoefficients.from_gains(make_gains())
    st_ = PSDState()
    psd_step_fixed(coef, st_, 100)
    st_.s_channel = coef.s_from_nm(-3.0)
    out = psd_step_fixed(coef, st_, 0)
    assert out.s == round(-3.0 / NPM)


def test_output_objects_are_frozen_dataclasses() -> None:
    coef = PSDCoefficients.from_gains(make_gains())
    out = psd_step_fixed(coef, PSDState(), 100)
    assert out == PSDOutput(out.p, out.s, out.d, out.u, out.saturated)
    assert dataclasses.asdict(out)["u"] == out.u
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.u = 0  # type: ignore[misc]
    of = psd_step_float(make_gains(), PSDStateFloat(), 1e-3)
    with pytest.raises(dataclasses.FrozenInstanceError):
        of.u = 0.0  # type: ignore[misc]


def test_odd_symmetry() -> None:
    """Round half away from zero makes the fixed law exactly odd in e (no format saturation)."""
    rng = random.Random(11)
    for _ in range(40):
        gains = make_gains(kp=rng.uniform(50, 5000), ki=rng.uniform(0, 50000), kd=rng.uniform(0, 50),
                           tf=rng.uniform(0, 0.05))  # fmt: skip
        coef = PSDCoefficients.from_gains(gains)
        sp, sn = PSDState(), PSDState()
        for _ in range(50):
            e = rng.randint(-3000, 3000)
            op, on = psd_step_fixed(coef, sp, e), psd_step_fixed(coef, sn, -e)
            assert (on.p, on.s, on.d, on.u, on.saturated) == (-op.p, -op.s, -op.d, -op.u, op.saturated)
            assert (sn.s_channel, sn.d_state) == (-sp.s_channel, -sp.d_state)  # raw Q15.16 too


@pytest.mark.parametrize("sign", [1, -1])
def test_rounding_ties_at_every_shift(sign: int) -> None:
    """Exact ties at each product shift and at the final rounding go away from zero."""
    # Ki·Ts·e = 2^14 raw · 1 → Q31.31 value 2^14, shifted by 15: a tie of 0.5 raw → 1 raw
    st_ = PSDState()
    psd_step_fixed(PSDCoefficients(0, 2**14, 0, 0, 2000, 2000 << 16, NPM), st_, sign)
    assert st_.s_channel == sign
    # a·d = 0.5 · 1 raw → 1 raw (Q15.47 → Q15.16)
    st_ = PSDState(d_state=sign)
    psd_step_fixed(PSDCoefficients(0, 0, 2**30, 0, 2000, 2000 << 16, NPM), st_, 0)
    assert st_.d_state == sign
    # b·Δe = 128 · 1 → 0.5 raw → 1 raw (Q39.24 → Q15.16)
    st_ = PSDState()
    psd_step_fixed(PSDCoefficients(0, 0, 0, 128, 2000, 2000 << 16, NPM), st_, sign)
    assert st_.d_state == sign
    # the Q15.16 sum exactly 0.5 ‰ → u = 1 ‰
    out = psd_step_fixed(
        PSDCoefficients(0, 0, 0, 0, 2000, 2000 << 16, NPM), PSDState(s_channel=sign * 2**15), 0
    )
    assert (out.u, out.s) == (sign, sign)


@pytest.mark.parametrize("e", [-3, -1, 1, 3])
@pytest.mark.parametrize("s0", [-(2**15), 2**15, 3 * 2**15])
def test_p_rounding_tie_is_visible_at_the_output(e: int, s0: int) -> None:
    """kp·e = 128·e is an exact tie of the Q39.24 → Q15.16 shift; with the Sum at a half ‰ the
    tie decides the integer command, so the stated rounding is observable at the output."""
    coef = PSDCoefficients(128, 0, 0, 0, 2000, 2000 << 16, NPM)
    p_raw = round_half_away(Fraction(128 * e, 2**8))
    assert abs(p_raw) == (abs(e) + 1) // 2  # the product really is a tie
    expected_u = round_half_away(Fraction(p_raw + s0, 2**16))
    out = psd_step_fixed(coef, PSDState(s_channel=s0), e)
    assert out.u == expected_u


# --------------------------------------------------------------------------------------------
# Coefficients


@settings(max_examples=300, deadline=None)
@given(
    kp=st.floats(50.0, 5000.0),
    ki=st.floats(0.25, 50000.0),
    kd=st.floats(0.01, 50.0),
    tf=st.floats(0.0, 0.05),
    ts=st.sampled_from([0.001, 0.002]),
)
def test_coefficient_quantisation_below_0_1_percent(
    kp: float, ki: float, kd: float, tf: float, ts: float
) -> None:
    gains = make_gains(kp=kp, ki=ki * 0.002 / ts, kd=kd, tf=tf, ts=ts)  # Ki·Ts as at Ts = 2 ms
    coef = PSDCoefficients.from_gains(gains)
    c = RPI / NPM
    eff_kp = KP_Q.to_float(coef.kp) / c
    eff_ki = KI_Q.to_float(coef.ki_ts) / c / ts
    eff_kd = KD_B_Q.to_float(coef.kd_b) / c * (tf + ts)
    eff_a = KD_A_Q.to_float(coef.kd_a)
    assert abs(eff_kp - kp) <= 1e-3 * kp
    assert abs(eff_ki - gains.ki) <= 1e-3 * gains.ki
    assert abs(eff_kd - kd) <= 1e-3 * kd
    assert abs(eff_a - tf / (tf + ts)) <= 2**-32
    rq = coef.relative_quantisation(gains)
    assert max(rq["kp"], rq["ki_ts"], rq["kd_b"]) < 1e-3
    assert rq["kd_a"] <= 2**-32


def test_zero_gains_are_exact() -> None:
    coef = PSDCoefficients.from_gains(make_gains(ki=0.0, kd=0.0, tf=0.0))
    assert (coef.ki_ts, coef.kd_b, coef.kd_a) == (0, 0, 0)


def test_one_increment_integrates_visibly_at_ki_2000() -> None:
    coef = PSDCoefficients.from_gains(make_gains(ki=2000.0))
    st_ = PSDState()
    psd_step_fixed(coef, st_, 1)
    expected = 2000 * 0.002 * RPI / NPM  # 1.9e-3 ‰
    assert st_.s_channel >= 100  # ≥ 100 LSB of Q15.16
    assert abs(STATE_Q.to_float(st_.s_channel) - expected) <= HALF_ACC + D_KI


@pytest.mark.parametrize(
    ("kw", "word"),
    [
        ({"kp": -1.0}, "kp"),
        ({"ki": float("nan")}, "ki"),
        ({"ts": 0.0}, "ts"),
        ({"kp": 1e8}, "kp"),  # 47 937 ‰/inc does not fit even Q15.16
        ({"kd": 1e4, "tf": 0.0, "ts": 1e-4}, "kd_b"),  # Kd/Ts = 1e8 N·m/rad: 47 937 ‰/inc
        ({"torque_limit": 1000.0}, "torque limit"),  # 50 000 ‰ > 16383
    ],
)
def test_from_gains_rejects_bad_gains(kw: dict[str, float], word: str) -> None:
    with pytest.raises(ValueError, match=word):
        PSDCoefficients.from_gains(make_gains(**kw))


def test_limit_rounds_down_to_whole_permille() -> None:
    assert PSDCoefficients.from_gains(make_gains(torque_limit=40.0)).limit == 2000
    assert PSDCoefficients.from_gains(make_gains(torque_limit=40.019)).limit == 2000
    assert PSDCoefficients.from_gains(make_gains(torque_limit=20.0)).limit == 1000


# --------------------------------------------------------------------------------------------
# Coefficients beyond their default formats (a direct drive: one increment is 40× coarser)


def test_a_coefficient_that_fits_keeps_its_default_format() -> None:
    coef = PSDCoefficients.from_gains(make_gains())
    assert (coef.kp_q, coef.ki_q, coef.kd_b_q) == (KP_Q, KI_Q, KD_B_Q)
    assert (coef.sh_p, coef.sh_i, coef.sh_b) == (8, 15, 8)


@pytest.mark.parametrize("value", [127.99, 128.0, 143.811, 2300.97, 10228.0, 32767.99])
def test_a_large_coefficient_takes_the_most_fraction_bits_that_hold_it(value: float) -> None:
    fmt = coefficient_format(value, KP_Q)
    assert fmt is not None and fmt.word_bits == 32 and 16 <= fmt.frac_bits <= 24
    raw = fmt.from_float(value)
    assert raw <= fmt.max_raw
    if fmt.frac_bits < 24:  # one more fraction bit would not hold it
        assert round(value * 2 ** (fmt.frac_bits + 1)) > fmt.max_raw
        assert abs(fmt.to_float(raw) - value) / value <= 2.0**-31
    assert coefficient_format(32768.0, KP_Q) is None
    assert coefficient_format(0.5, KI_Q) == KI_Q and coefficient_format(958.7, KI_Q).frac_bits == 21


def test_direct_drive_gains_run_the_datapath_exactly_in_their_wider_formats() -> None:
    """Gear 1 (1 inc = 2π/16384 rad, 1 ‰ = 0.5 mN·m) with the shipped gains: kp = 2301 ‰/inc, the
    Sum step 12.3 ‰/inc, b = 10 228 ‰/inc — none fits its default format, all fit Q15.16."""
    gains = PSDGains(3000.0, 8000.0, 40.0, 0.001, 0.002, 1.0, 2 * math.pi / 16384, 0.0005)
    coef = PSDCoefficients.from_gains(gains)
    assert (coef.kp_q.frac_bits, coef.ki_q.frac_bits, coef.kd_b_q.frac_bits) == (19, 27, 17)
    assert all(r.fits for r in coefficient_limits(gains))
    assert max(coef.relative_quantisation(gains)[k] for k in ("kp", "ki_ts", "kd_b")) <= 2.0**-31
    # every product exact, then one rounding: the P component against exact rational arithmetic
    state = PSDState()
    out = psd_step_fixed(coef, state, 1)
    p_exact = round_half_away(Fraction(coef.kp * 1, 2 ** (coef.kp_q.frac_bits - 16)))
    assert out.p == round_half_away(Fraction(p_exact, 2**16)) == 2301
    assert out.saturated and out.u == coef.limit == 2000  # one increment saturates 1 N·m: physics
    # and the fast path equals the primitives on a random sequence
    rng = random.Random(4)
    fast, slow = PSDState(), PSDState()
    cf, cs = OverflowCounter(), OverflowCounter()
    for _ in range(200):
        e = rng.randint(-3, 3)
        o = psd_step_fixed(coef, fast, e, cf)
        assert (o.p, o.s, o.d, o.u, o.saturated) == step_by_primitives(coef, slow, e, cs)
    assert fast == slow and cf.snapshot() == cs.snapshot()


def test_coefficient_limits_are_where_q15_16_ends() -> None:
    gains = make_gains()
    for r in coefficient_limits(gains):
        below = dataclasses.replace(gains, **{r.gain: r.limit * (1 - 1e-9)})
        above = dataclasses.replace(gains, **{r.gain: r.limit * (1 + 1e-9)})
        assert PSDCoefficients.from_gains(below)  # fits
        with pytest.raises(ValueError, match=f"PSD gain {r.gain} "):
            PSDCoefficients.from_gains(above)
