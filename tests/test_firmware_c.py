"""The C firmware (firmware/) against the model (firmware_model/), bit for bit (issue 22, SIL).

Stage by stage: the elementary functions, the kinematics, the PSD channel, the projection, the
friction, the estimator, the GPC step and the checks, each fed the same inputs in C and in the model;
period by period: a shadow runs both firmwares on the frames one rig sends, under faults, and
compares every output frame and the status after every period; whole runs: lockstep over the full
reference trajectory with each firmware, recording and CAN log compared (ideal and ±0.5 mm robot,
one fault scenario each).  Skipped, saying why, where the C firmware is not built.
"""

from __future__ import annotations

import itertools
import math
import struct
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from fractions import Fraction
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from firmware_model import elementary, native
from firmware_model.cia402 import PowerState
from firmware_model.codec import MessageSet
from firmware_model.cycle import (
    Firmware,
    Mode,
    check_drive_states,
    check_encoder_jump,
    check_forward_residual,
    check_workspace,
)
from firmware_model.fixed_point import OverflowCounter
from firmware_model.mechanism import ForwardResult, WorkspaceError
from firmware_model.native import CFirmware
from firmware_model.projection import project, redistribute, to_float32, unproductive
from firmware_model.psd import PSDState, psd_step_fixed
from firmware_model.stops import StopCode
from redpar_hil.faults import FaultInjector, parse_fault
from redpar_hil.rig.drive import DriveConfig
from redpar_hil.rig.rig import Rig
from redpar_hil.runners.loop import HilLoop
from redpar_hil.runners.recorder import load_recording
from redpar_hil.runners.run import RunOptions, run
from redpar_hil.runners.session import build_firmware, build_reference
from redpar_hil.settings import RunConfig, load_run_config
from redpar_hil.wire.bus import BusSettings

WHY = native.available()
needs_c = pytest.mark.skipif(WHY is not None, reason=f"C firmware: {WHY}")

CFG = load_run_config()
MESSAGES = MessageSet.load()
_channel = itertools.count()


def _lib() -> tuple[Any, Any]:
    return native._load()


def _bits(v: float) -> bytes:
    return struct.pack("<d", v)


def _same(a: float, b: float) -> bool:
    """Bit for bit (NaN equals NaN)."""
    return _bits(a) == _bits(b) or (math.isnan(a) and math.isnan(b))


def _same32(a: Any, b: Any) -> bool:
    return struct.pack("<f", a) == struct.pack("<f", b) or (math.isnan(a) and math.isnan(b))


# ---------------------------------------------------------------------------- the stages
@needs_c
def test_elementary_functions_are_the_models_bit_for_bit() -> None:
    ffi, lib = _lib()
    rng = np.random.default_rng(22)
    s, c = ffi.new("double *"), ffi.new("double *")
    angles = [*rng.uniform(-20.0, 20.0, 20000), *rng.uniform(-1e5, 1e5, 2000), 0.0, -0.0, math.pi, 1e-300]
    for x in [*angles, math.inf, -math.inf, math.nan]:
        lib.fw_sincos(float(x), s, c)
        ps, pc = elementary.sincos(float(x))
        assert _same(s[0], ps) and _same(c[0], pc), x
    pairs = [
        *rng.normal(0.0, 1.0, (20000, 2)),
        (0.0, -0.0), (-0.0, -0.0), (0.0, 0.0), (1.0, 0.0), (0.0, -1.0), (math.inf, math.inf),
        (-math.inf, 1.0), (1.0, -math.inf), (math.nan, 1.0), (1e-310, 1e300), (3.0, 3.0),
    ]  # fmt: skip
    for y, x in pairs:
        assert _same(lib.fw_atan2(float(y), float(x)), elementary.atan2(float(y), float(x))), (y, x)
    for x in [*rng.uniform(-1.0, 1.0, 20000), -1.0, 1.0, 0.0, 1.0000001, math.nan]:
        assert _same(lib.fw_acos(float(x)), elementary.acos(float(x))), x
    f32 = np.float32
    exps = [*rng.uniform(-100.0, 1.0, 20000).astype(f32), *rng.uniform(1.0, 88.0, 2000).astype(f32)]
    for x in [*exps, f32(-87.0), f32(-86.99), f32(87.99), f32(88.0), f32(88.5), f32("nan")]:
        assert _same32(lib.fw_expf(x), elementary.expf(x)), x
        assert _same32(lib.fw_tanhf(x), elementary.tanhf(x)), x
    for u in [*rng.uniform(0.0, 1.0, 20000).astype(f32), f32(0.0), f32(1.0)]:
        assert _same32(lib.fw_log1pf(u), elementary.log1pf(u)), u


@needs_c
def test_elementary_functions_are_within_an_ulp_of_the_exact_values() -> None:
    """Against the C library's (correctly rounded but for rare cases): within 1 ulp (double) or 2 ulp
    (float32, against the double value rounded) - the firmware's own are accurate, not just alike."""
    rng = np.random.default_rng(7)
    for x in rng.uniform(-10.0, 10.0, 5000):
        s, c = elementary.sincos(x)
        assert abs(s - math.sin(x)) <= math.ulp(math.sin(x)) and abs(c - math.cos(x)) <= math.ulp(math.cos(x))
    for y, x in rng.normal(0.0, 1.0, (5000, 2)):
        ref = math.atan2(y, x)
        assert abs(elementary.atan2(y, x) - ref) <= math.ulp(ref)
    for x in rng.uniform(-1.0, 1.0, 5000):
        assert abs(elementary.acos(x) - math.acos(x)) <= 2 * math.ulp(math.acos(x))
    for x in rng.uniform(-80.0, 0.0, 5000).astype(np.float32):
        ref = np.float32(math.exp(float(x)))
        assert abs(float(elementary.expf(x)) - float(ref)) <= 2 * float(np.spacing(ref))
    for u in rng.uniform(0.0, 1.0, 5000).astype(np.float32):
        ref = np.float32(math.log1p(float(u)))
        assert abs(float(elementary.log1pf(u)) - float(ref)) <= 2 * float(np.spacing(ref))


def _atan_exact(x: Fraction, terms: int = 170) -> Fraction:
    """atan x by Euler's series Σ 2^2n (n!)^2 / (2n+1)! · x^(2n+1) / (1+x²)^(n+1) (|x| <= 1: error
    below (x²/(1+x²))^terms, 2^-170 here)."""
    y = x * x / (1 + x * x)
    total, term = Fraction(0), x / (1 + x * x)
    for n in range(terms):
        total += term
        term *= y * Fraction(2 * n + 2, 2 * n + 3)
    return total


@needs_c
def test_elementary_constants_are_their_exact_values() -> None:
    """Every hexadecimal constant is the nearest double (float) of its exact value, the split ones
    (π/2 in three parts, atan(j/8) as hi + lo) exact to far beyond double precision."""
    for k, c in enumerate(elementary.SIN_COEF, start=1):
        assert c == float(Fraction((-1) ** k, math.factorial(2 * k + 1)))
    for k, c in enumerate(elementary.COS_COEF, start=2):
        assert c == float(Fraction((-1) ** k, math.factorial(2 * k)))
    for k, c in enumerate(elementary.ATAN_COEF, start=1):
        assert c == float(Fraction((-1) ** k, 2 * k + 1))
    pi = 4 * (4 * _atan_exact(Fraction(1, 5)) - _atan_exact(Fraction(1, 239)))  # Machin
    parts = Fraction(elementary.PIO2_1) + Fraction(elementary.PIO2_2) + Fraction(elementary.PIO2_3)
    assert abs(parts - pi / 2) < Fraction(1, 2**120)
    assert (Fraction(elementary.PIO2_1) * 2**32).denominator == 1  # 33 bits: k·PIO2_1 exact
    assert float(pi / 2) == elementary.PIO2_HI and float(pi) == elementary.PI_HI
    assert abs(Fraction(elementary.PI_HI) + Fraction(elementary.PI_LO) - pi) < Fraction(1, 2**105)
    assert float(2 / pi) == elementary.INV_PIO2
    for j in range(9):
        exact = _atan_exact(Fraction(j, 8))
        assert elementary.ATAN_HI[j] == float(exact)
        assert abs(Fraction(elementary.ATAN_HI[j]) + Fraction(elementary.ATAN_LO[j]) - exact) < Fraction(
            1, 2**105
        )
    f32 = np.float32
    assert f32(1 / math.log(2)) == elementary.LOG2E_F
    for k, c in enumerate(elementary.EXP_COEF_F, start=2):
        assert c == f32(float(Fraction(1, math.factorial(k))))
    for k, c in enumerate(elementary.ATANH_COEF_F, start=1):
        assert c == f32(float(Fraction(1, 2 * k + 1)))


def _mechanism_case(rng: np.random.Generator) -> tuple[float, float, float, float]:
    x, y = rng.uniform(-0.09, 0.09, 2)
    vx, vy = rng.uniform(-0.3, 0.3, 2)
    return float(x), float(y), float(vx), float(vy)


@needs_c
def test_kinematics_and_the_model_terms_are_the_models_bit_for_bit() -> None:
    ffi, lib = _lib()
    mech = CFG.robot.controller_mechanism()
    fw = CFirmware(*_firmware_args(CFG))
    m = fw._cfg.mech
    pose = ffi.new("fw_pose_t *")
    q1 = ffi.new("double[4]")
    err = ffi.new("fw_workspace_t *")
    fwd = ffi.new("fw_forward_t *")
    mr, n, r1 = ffi.new("double[3]"), ffi.new("double[2]"), ffi.new("double[4][2]")
    rng = np.random.default_rng(5)
    for _ in range(3000):
        x, y, vx, vy = _mechanism_case(rng)
        p = mech.inverse(x, y)
        assert lib.fw_inverse(ffi.addressof(m), x, y, pose, q1, err) == 0
        for name in ("c1", "s1", "c2", "s2", "sin_elbow"):
            assert all(_same(a, b) for a, b in zip(getattr(pose, name), getattr(p, name), strict=True)), name
        assert all(_same(a, b) for a, b in zip(q1, p.q1, strict=True))
        guess = (float(x + rng.normal(0, 1e-3)), float(y + rng.normal(0, 1e-3)))
        angles = [q + float(rng.normal(0.0, 1e-4)) for q in p.q1]  # an inconsistent reading too
        ref = mech.forward(angles, guess)
        lib.fw_forward(ffi.addressof(m), angles, guess[0], guess[1], fwd)
        assert _same(fwd.x, ref.x) and _same(fwd.y, ref.y) and fwd.iterations == ref.iterations
        assert all(_same(a, b) for a, b in zip(fwd.residual, ref.residual, strict=True))
        _, (m11, m12, m22), (n1, n2), rows = mech.model_terms(x, y, vx, vy, angles=False)
        assert lib.fw_model_terms(ffi.addressof(m), x, y, vx, vy, mr, n, r1, err) == 0
        assert all(_same(a, b) for a, b in zip(mr, (m11, m12, m22), strict=True))
        assert _same(n[0], n1) and _same(n[1], n2)
        assert all(_same(r1[i][j], rows[i][j]) for i in range(4) for j in range(2))
    for x, y in ((0.5, 0.0), (0.0, 0.29), (math.nan, 0.0)):  # out of reach / singular: the same error
        with pytest.raises(WorkspaceError) as exc:
            mech.inverse(x, y)
        assert lib.fw_inverse(ffi.addressof(m), x, y, pose, ffi.NULL, err) != 0
        e = exc.value
        assert (err.kind, err.arm) == ({"reach": 1, "singular": 2}[e.kind], e.arm)
        assert _same(err.value, e.value)


@needs_c
def test_psd_channel_is_the_models_bit_for_bit_saturations_included() -> None:
    ffi, lib = _lib()
    for law in ("decentralized", "centralized"):
        fw = CFirmware(*_firmware_args(CFG.with_law(law)))
        coefs = [fw.law.coefficients] if law == "decentralized" else list(fw.law.coefficients)
        for j, coef in enumerate(coefs):
            c = fw._cfg.psd[j]
            rng = np.random.default_rng(100 + j)
            state, cstate = PSDState(), ffi.new("fw_psd_state_t *")
            counter, sats = OverflowCounter(), ffi.new("uint32_t *")
            errors = np.concatenate(
                [rng.integers(-2000, 2000, 3000), rng.integers(-(2**40), 2**40, 300), [2**31, -(2**31) - 5]]
            )
            for e in errors.tolist():
                u = psd_step_fixed(coef, state, int(e), counter)
                assert lib.fw_psd_step(ffi.addressof(c), cstate, int(e), sats) == u.u
                assert (cstate.s_channel, cstate.d_state, cstate.prev_error) == (
                    state.s_channel,
                    state.d_state,
                    state.prev_error,
                )
            assert sats[0] == counter.total > 0
            for v in [*rng.normal(0.0, 30.0, 2000), 1e12, -1e12, math.inf]:
                assert lib.fw_psd_s_from_nm(ffi.addressof(c), float(v), sats) == coef.s_from_nm(float(v))
                assert _same(lib.fw_psd_s_to_nm(ffi.addressof(c), 123456), coef.s_to_nm(123456))


@needs_c
def test_projection_and_redistribution_are_the_models_bit_for_bit() -> None:
    ffi, lib = _lib()
    mech = CFG.robot.controller_mechanism()
    rng = np.random.default_rng(11)
    r1c, u, out = ffi.new("fw_r1_t *"), ffi.new("double[4]"), ffi.new("double[4]")
    for _ in range(3000):
        x, y, _, _ = _mechanism_case(rng)
        rows = mech.r1(mech.inverse(x, y, angles=False))
        for i in range(4):
            r1c.row[i][0], r1c.row[i][1] = rows[i]
        vec = [float(v) for v in rng.normal(0.0, 5.0, 4)]
        for i in range(4):
            u[i] = vec[i]
        lib.fw_project_f32(r1c, u, out)
        assert all(_same(a, b) for a, b in zip(out, project(rows, vec, to_float32), strict=True))
        lib.fw_redistribute_f32(r1c, u, out)
        assert all(_same(a, b) for a, b in zip(out, redistribute(rows, vec[:2], to_float32), strict=True))
        lib.fw_unproductive_f64(r1c, u, out)
        assert all(_same(a, b) for a, b in zip(out, unproductive(rows, vec), strict=True))


@needs_c
def test_friction_mean_is_the_models_bit_for_bit() -> None:
    ffi, lib = _lib()
    fw = CFirmware(*_firmware_args(CFG.with_law("gpc")))
    mean = fw.law.gpc._friction_mean
    rng = np.random.default_rng(3)
    band = CFG.robot.friction.velocity_band
    rates = np.concatenate([rng.normal(0.0, 3 * band, (4000, 2)), rng.normal(0.0, 1.0, (2000, 2))]).astype(
        np.float32
    )
    for w0, w1 in [
        *rates,
        (np.float32(20 * band), np.float32(20 * band)),
        (np.float32(0.2), np.float32(0.3)),
    ]:
        assert _same32(lib.fw_friction_mean(ffi.addressof(fw._cfg.friction), w0, w1), mean(w0, w1)), (w0, w1)


@needs_c
def test_estimator_and_gpc_step_are_the_models_bit_for_bit() -> None:
    """Along a sequence of states and torques: the estimator's update (with the friction model)
    and the GPC's step with its friction feedforward, the model's and the C's side by side."""
    ffi, lib = _lib()
    fw = CFirmware(*_firmware_args(CFG.with_law("gpc")))
    est, gpc = fw._model.estimator, fw.law.gpc
    st = fw._st
    err = ffi.new("fw_workspace_t *")
    x_est, x_meas, tau = ffi.new("double[4]"), ffi.new("double[2]"), ffi.new("double[4]")
    rng = np.random.default_rng(9)
    est.reset((0.01, -0.02))
    lib.fw_estimator_reset(ffi.addressof(st.est), 0.01, -0.02)
    n = gpc.horizon
    w = ffi.new(f"double[{n + 1}][2]")
    torque = ffi.new("double[4]")
    x, y = 0.01, -0.02
    for k in range(400):
        x += float(rng.normal(0.0, 2e-4))
        y += float(rng.normal(0.0, 2e-4))
        t = [float(v) for v in rng.normal(0.0, 3.0, 4)]
        ref_state = est.update((x, y), t)
        x_meas[0], x_meas[1] = x, y
        for i in range(4):
            tau[i] = t[i]
        assert lib.fw_estimator_update(fw._cfg, ffi.addressof(st.est), x_meas, tau, x_est, err) == 0
        assert all(_same(a, b) for a, b in zip(x_est, ref_state, strict=True)), k
        ref = np.array([[x + 1e-4 * j * math.cos(k / 30), y + 2e-4 * j] for j in range(n + 1)])
        for j in range(n + 1):
            w[j][0], w[j][1] = ref[j]
        u = gpc.step(ref_state[:2], ref_state[2:], t, ref, est.accel_bias)
        bias = ffi.new("double[2]", est.accel_bias)
        assert lib.fw_gpc_step(st, x_est, tau, w, bias, torque, err) == 0
        assert all(_same(a, b) for a, b in zip(torque, u, strict=True)), k


@needs_c
def test_the_checks_are_the_models() -> None:
    """Each check of the cycle with the same inputs: the same stop, code and values."""
    ffi, lib = _lib()
    stop = ffi.new("fw_stop_t *")
    enabled = [int(PowerState.OPERATION_ENABLED)] * 4
    for states in (enabled, [4, 4, 7, 4], [4, -1, 4, 4], [0, 4, 4, 4]):
        model = check_drive_states([None if s < 0 else PowerState(s) for s in states])
        assert bool(lib.fw_check_drive_states(states, stop)) == (model is not None)
        if model is not None:
            assert (stop.code, stop.drive, stop.ints[0]) == (model.code, model.drive, model.ints[0])
    for q, last, age in (
        ((10, 0, 0, 0), (0, 0, 0, 0), 1),
        ((0, 0, 9000, 0), (0, 0, 0, 0), 2),
        ((0,) * 4, (0, 5000, 0, 0), 1),
    ):
        model = check_encoder_jump(q, last, age, 4172.0)
        assert bool(lib.fw_check_encoder_jump(q, last, age, 4172.0, stop)) == (model is not None)
        if model is not None:
            assert (stop.drive, *stop.ints, stop.reals[0]) == (model.drive, *model.ints, model.reals[0])
    fwd = ffi.new("fw_forward_t *")
    for x, y, res in (
        (0.0, 0.0, (1e-4, 0, 0, 0)),
        (0.095, 0.0, (0, 0, 0, 0)),
        (0.0, math.nan, (0, 3e-3, -4e-3, 0)),
    ):
        fwd.x, fwd.y = x, y
        for i in range(4):
            fwd.residual[i] = res[i]
        ref = ForwardResult(x, y, res, 3)
        for check, c_check, limit in (
            (check_forward_residual, lib.fw_check_forward_residual, 2.5e-3),
            (check_workspace, lib.fw_check_workspace, 0.09),
        ):
            model = check(ref, limit)
            assert bool(c_check(fwd, limit, stop)) == (model is not None)
            if model is not None:
                assert stop.code == model.code and stop.drive == model.drive
                assert all(_same(a, b) for a, b in zip(stop.reals, model.reals, strict=False))


@needs_c
def test_stop_codes_modes_and_cia402_constants_agree() -> None:
    _, lib = _lib()
    for code in StopCode:
        assert getattr(lib, f"FW_STOP_{code.name}") == code.value
    from firmware_model.cia402 import Controlword

    for cw in Controlword:
        assert getattr(lib, f"FW_CW_{cw.name}") == cw.value
    from firmware_model.cia402 import SW_INTERNAL_LIMIT, NmtCommand, NmtState

    assert (lib.FW_NMT_START, lib.FW_NMT_OPERATIONAL) == (NmtCommand.START, NmtState.OPERATIONAL)
    assert lib.FW_SW_INTERNAL_LIMIT == SW_INTERNAL_LIMIT
    for state in PowerState:
        assert getattr(lib, f"FW_PS_{state.name}") == state.value
    for sw in range(0, 0x10000, 7):
        model = __import__("firmware_model.cia402", fromlist=["x"]).decode_statusword(sw)
        assert lib.fw_power_state(sw) == (-1 if model is None else int(model))


# ---------------------------------------------------------------------------- period by period
def _firmware_args(cfg: RunConfig) -> tuple[Any, ...]:
    """What session.build_firmware builds the firmware with (for the stage tests)."""
    from redpar_hil.boot_config import boot_config
    from redpar_hil.runners.session import build_law, controller_friction

    cfg = replace(cfg, firmware=replace(cfg.firmware, implementation="c")).resolved()
    counter = OverflowCounter()
    mech = cfg.robot.controller_mechanism()
    law = build_law(cfg, counter, mech)
    _, reference = build_reference(cfg, None, False)
    settings = replace(cfg.firmware, workspace_half_width=cfg.robot.workspace_half_width)
    return (
        MESSAGES, law, reference, mech, cfg.robot.drive, cfg.robot.period, settings, "float32", counter,
        controller_friction(cfg), boot_config(cfg.boot, cfg.robot.period, cfg.rig),
    )  # fmt: skip


_STATUS = (
    "mode", "periods", "k", "enable_periods", "missing", "missing_total", "rejected_frames",
    "foreign_frames", "overruns", "torque_limited", "stop_reason", "drive_states", "q_inc", "command",
    "last_output", "x_meas", "x_est", "forward_residual", "boot_periods",
)  # fmt: skip


class Shadow:
    """The model firmware, with the C firmware run on the same frames beside it: every period's
    frames and status compared (the loop sees the model)."""

    def __init__(self, model: Firmware, c: CFirmware) -> None:
        self.model, self.c = model, c
        self.periods = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.model, name)

    def start_period(self) -> list[tuple[int, bytes]]:
        a, b = self.model.start_period(), self.c.start_period()
        assert a == b, (self.periods, a, b)
        return a

    def finish_period(self, frames: Any) -> list[tuple[int, bytes]]:
        frames = list(frames)
        a, b = self.model.finish_period(frames), self.c.finish_period(frames)
        assert a == b, (self.periods, a, b)
        for name in _STATUS:
            assert getattr(self.model.status, name) == getattr(self.c.status, name), (self.periods, name)
        self.periods += 1
        return a

    def fault_reset(self) -> None:
        self.model.fault_reset()
        self.c.fault_reset()

    def note_overrun(self) -> None:
        self.model.note_overrun()
        self.c.note_overrun()


@contextmanager
def _shadow_loop(cfg: RunConfig, faults: tuple[str, ...]) -> Iterator[HilLoop]:
    cfg = cfg.resolved()
    name = f"shadow-{next(_channel)}"
    with (
        can.Bus(interface="virtual", channel=name) as rig_bus,
        can.Bus(interface="virtual", channel=name) as ctrl_bus,
    ):
        _, reference = build_reference(cfg, None, False)
        dc = DriveConfig(rpdo_timeout_periods=cfg.rig.rpdo_timeout, sync_timeout_periods=cfg.rig.sync_timeout)
        rig = Rig(cfg.robot, rig_bus, MESSAGES, drive_config=dc)
        model = build_firmware(cfg, MESSAGES, reference)
        c = build_firmware(
            replace(cfg, firmware=replace(cfg.firmware, implementation="c")), MESSAGES, reference
        )
        assert isinstance(model, Firmware) and isinstance(c, CFirmware)
        injector = FaultInjector([parse_fault(f, cfg.robot.period) for f in faults], MESSAGES)
        yield HilLoop(Shadow(model, c), rig, ctrl_bus, injector=injector)  # type: ignore[arg-type]


SHADOW_CASES = [  # law, faults, periods, the stop expected ("": still running)
    (
        "decentralized",
        ("drop:TPDO1,p=0.02,seed=3", "encoder_glitch:drive2@0.5s,inc=9000"),
        700,
        "encoder jump",
    ),
    ("decentralized", ("emcy:drive3@0.4s,code=0x2310,for=20", "fault_reset@0.6s"), 900, "following"),
    ("centralized", ("corrupt:TPDO1,p=0.01,seed=5", "delay:TPDO1_DRIVE4@0.3s,for=3"), 600, "encoder jump"),
    ("centralized", ("encoder_stuck:drive1@0.3s",), 900, "encoder fault"),
    ("centralized", ("drop:HEARTBEAT_DRIVE3@0.3s,for=2s",), 1400, "heartbeat lost"),
    ("gpc", ("drop:TPDO1,p=0.02,seed=8", "torque_limit:drive3@0.2s,limit=50,for=60"), 700, ""),
    ("gpc", ("silent:drive4@0.5s",), 500, "TPDO1 missing"),
    ("gpc", ("drop:HEARTBEAT,p=0.3,seed=1", "sync_stall@0.3s,for=3"), 500, "TPDO1 missing"),
    ("decentralized", ("silent:drive2",), 300, "enable timeout"),
]


@needs_c
@pytest.mark.parametrize(("law", "faults", "periods", "stop"), SHADOW_CASES)
def test_every_period_the_c_firmware_sends_and_reports_what_the_model_does(
    law: str, faults: tuple[str, ...], periods: int, stop: str
) -> None:
    """Under faults (holds, stops, a fault reset, the boot-up): the same frames and status."""
    with _shadow_loop(CFG.with_law(law), faults) as loop:
        for _ in range(periods):
            loop.step()
        shadow = loop.firmware
        assert shadow.periods == periods  # type: ignore[attr-defined]
        status = shadow.model.status  # type: ignore[attr-defined]
        assert (status.boot_periods > 0 and status.stop_reason.startswith(stop)) or stop in status.stop_reason
        assert bool(stop) == (status.mode is not Mode.RUNNING)


@needs_c
def test_a_boot_up_that_fails_fails_alike(tmp_path: Path) -> None:
    """A drive whose identity is not the configured one: the boot-up master's reason, mode FAULT."""
    path = tmp_path / "boot.toml"
    path.write_text("[boot]\nvendor_id = 0x1234\n")
    with _shadow_loop(load_run_config(path), ()) as loop:
        for _ in range(60):
            loop.step()
        status = loop.firmware.model.status  # type: ignore[attr-defined]
        assert status.mode is Mode.FAULT and status.stop_reason.startswith("boot-up: drive 1")


# ---------------------------------------------------------------------------- whole runs
def _run(cfg: RunConfig, impl: str, where: Path, faults: tuple[str, ...]) -> tuple[Any, dict, bytes]:
    cfg = replace(cfg, firmware=replace(cfg.firmware, implementation=impl))
    where.mkdir()
    opts = RunOptions(
        mode="lockstep",
        record=where / "run.npz",
        can_log=where / "run.log",
        bus=BusSettings("virtual", f"whole-{next(_channel)}"),
        faults=tuple(parse_fault(f, cfg.robot.period) for f in faults),
    )
    result = run(cfg.resolved(), opts)
    arrays, meta = load_recording(where / "run.npz")
    return result, {"arrays": arrays, "meta": meta}, (where / "run.log").read_bytes()


FAULT_PER_LAW = {
    "decentralized": ("emcy:drive3@2s,code=0x2310",),
    "centralized": ("encoder_stuck:drive2@1.5s",),
    "gpc": ("drop:TPDO1,p=0.01,seed=7",),
}


@needs_c
@pytest.mark.slow
@pytest.mark.parametrize("law", ["decentralized", "centralized", "gpc"])
@pytest.mark.parametrize("robot", ["ideal", "inaccurate", "fault"])
def test_whole_lockstep_run_recording_and_can_log_are_the_models_bit_for_bit(law: str, robot: str) -> None:
    """The full reference trajectory (its hold included) on each firmware: every recording column and
    every byte of the CAN log equal; the meta equal but for the firmware's implementation."""
    cfg = CFG.with_law(law)
    if robot == "ideal":
        cfg = replace(cfg, robot=cfg.robot.ideal())
    faults = FAULT_PER_LAW[law] if robot == "fault" else ()
    with tempfile.TemporaryDirectory() as tmp:
        res_m, rec_m, log_m = _run(cfg, "model", Path(tmp) / "model", faults)
        res_c, rec_c, log_c = _run(cfg, "c", Path(tmp) / "c", faults)
    assert res_m.ended_by == res_c.ended_by
    assert (res_m.ended_by == "completed") == (robot != "fault" or law == "gpc"), res_m.ended_by
    assert rec_m["arrays"].keys() == rec_c["arrays"].keys()
    for name, a in rec_m["arrays"].items():
        b = rec_c["arrays"][name]
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), name
    assert log_m == log_c and len(log_m) > 100_000
    meta_m, meta_c = rec_m["meta"], rec_c["meta"]
    assert (
        meta_m["firmware"].pop("implementation") == "model"
        and meta_c["firmware"].pop("implementation") == "c"
    )
    meta_m.pop("bus"), meta_c.pop("bus")  # the channel names differ
    assert meta_m == meta_c


# ---------------------------------------------------------------------------- the configuration
def _toml(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "run.toml"
    path.write_text(text)
    return path


C = '[firmware]\nimplementation = "c"\n'
GPC = '[controller]\nlaw = "gpc"\n[controller.gpc]\n'


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ('[firmware]\nimplementation = "rust"\n', "'model', 'c'"),
        ('[controller]\narithmetic = "float"\n' + C, 'arithmetic = "fixed"'),
        (GPC + "constrained = true\n" + C, "QP"),
        (GPC + "anti_backlash_preload = 1.0\n" + C, "QP"),
        (GPC + "horizon = 41\n" + C, "up to 40"),
    ],
)
def test_what_the_c_firmware_cannot_run_is_refused_at_load_time_in_one_line(
    tmp_path: Path, text: str, words: str
) -> None:
    from redpar_hil.config import ConfigError

    with pytest.raises(ConfigError) as exc:
        load_run_config(_toml(tmp_path, text))
    message = str(exc.value)
    assert words in message and "implementation" in message and "\n" not in message


def test_a_user_law_is_refused_on_the_c_firmware(tmp_path: Path) -> None:
    from redpar_hil.config import ConfigError

    example = Path(__file__).resolve().parents[1] / "examples" / "laws" / "pd_feedforward.py"
    text = f'[controller]\nlaw = "{example}:PDFeedforward"\n' + C
    with pytest.raises(ConfigError, match="user's own law"):
        load_run_config(_toml(tmp_path, text))


def test_without_the_built_c_firmware_c_is_refused_and_the_model_runs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Where no C compiler built it: one line saying how to get it, exit code 2; the model unchanged."""
    from redpar_hil.cli import main
    from redpar_hil.config import ConfigError

    def unbuilt() -> None:
        raise native.FirmwareUnavailable("the C firmware is not built here (test)")

    monkeypatch.setattr(native, "_load", unbuilt)
    with pytest.raises(ConfigError, match="not built here"):
        load_run_config(_toml(tmp_path, C))
    assert main(["run", "--mode", "lockstep", "--no-dashboard", "--firmware", "c", "--duration", "0.1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--firmware c" in err and "not built here" in err and len(err.splitlines()) == 1
    args = ["run", "--mode", "lockstep", "--no-dashboard", "--duration", "0.1", "--firmware", "model"]
    assert main(args) == 0


@needs_c
def test_the_command_line_runs_the_c_firmware_and_refuses_what_it_cannot(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from redpar_hil.cli import main

    rec = tmp_path / "run.npz"
    args = ["run", "--mode", "lockstep", "--no-dashboard", "--firmware", "c", "--controller", "gpc"]
    assert main([*args, "--duration", "0.3", "--record", str(rec)]) == 0
    _, meta = load_recording(rec)
    assert meta["firmware"]["implementation"] == "c" and meta["law"] == "gpc"
    capsys.readouterr()
    assert main([*args, "--arith", "float", "--duration", "0.1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--firmware c" in err and 'arithmetic = "fixed"' in err and len(err.splitlines()) == 1


@needs_c
def test_the_benchmark_runs_both_firmwares_side_by_side() -> None:
    """`redpar-hil bench`'s lockstep section: the model and the C firmware in the same interleaved
    runs, the C only with fixed arithmetic; the same run outcome (timing changes nothing)."""
    from redpar_hil.reports import bench

    settings = bench.BenchSettings.quick(controllers=("decentralized",))
    rows = bench.lockstep_speeds(settings, progress=lambda _text: None)
    assert [(r["arithmetic"], r["firmware"]) for r in rows] == [
        ("fixed", "model"),
        ("fixed", "c"),
        ("float", "model"),
    ]
    model, c = (bench.lockstep_once("decentralized", "fixed", 100, firmware=f) for f in ("model", "c"))
    assert (model["max_error"], model["rms_error"]) == (c["max_error"], c["rms_error"])


@needs_c
def test_a_stop_asked_for_from_outside_is_the_same_on_both() -> None:
    """`quick_stop("why")` between periods (a driver's reaction): mode QUICK_STOP, the words kept, the
    drives quick-stopped in the next period - the same frames on both firmwares."""
    with _shadow_loop(CFG, ()) as loop:
        shadow = loop.firmware
        while shadow.model.status.mode is not Mode.RUNNING:  # type: ignore[attr-defined]
            loop.step()
        for fw in (shadow.model, shadow.c):  # type: ignore[attr-defined]
            fw.quick_stop("foreign frames on the bus: SYNC 0x080")
        for _ in range(30):
            loop.step()
        for fw in (shadow.model, shadow.c):  # type: ignore[attr-defined]
            assert fw.status.mode is Mode.QUICK_STOP
            assert fw.status.stop_reason == "foreign frames on the bus: SYNC 0x080"


@needs_c
@pytest.mark.slow
def test_the_split_controller_runs_the_c_firmware_with_the_models_recording(tmp_path: Path) -> None:
    """`--role split --firmware c`: the controller process runs the C firmware; in lockstep the split's
    recording is the in-process model run's, array for array."""
    import os
    import subprocess
    import sys

    from redpar_hil.wire.remote import remote_available

    if not remote_available():
        pytest.skip("python-can-remote is not installed")
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, TMPDIR=str(tmp_path), PYTHONPATH=str(root))
    env.pop("CAN_INTERFACE", None)
    env.pop("CAN_CHANNEL", None)
    split = tmp_path / "split.npz"
    cmd = [sys.executable, "-m", "redpar_hil.cli", "run", "--role", "split", "--no-dashboard", "--mode"]
    cmd += ["lockstep", "--firmware", "c", "--duration", "1", "--record", str(split)]
    proc = subprocess.run(
        cmd, capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path, check=False
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    a, a_meta = load_recording(split)
    assert a_meta["firmware"]["implementation"] == "c"
    model = tmp_path / "model.npz"
    opts = RunOptions(mode="lockstep", periods=500, record=model, bus=BusSettings("virtual", "split-c"))
    run(CFG.resolved(), opts)
    b, _ = load_recording(model)
    n = min(len(a["t"]), len(b["t"]))
    assert n > 500
    for name in a:
        assert a[name][:n].tobytes() == b[name][:n].tobytes(), name


def shadow_mode(loop: HilLoop) -> Mode:
    return loop.firmware.model.status.mode  # type: ignore[attr-defined,no-any-return]


def test_a_tpdo1_missing_while_enabling_holds_that_drives_controlword() -> None:
    """A late bus during the enable sequence: the drive without a TPDO1 this period is sent its last
    controlword again (not SHUTDOWN, which would walk it back); the drives enable. Both firmwares."""
    from firmware_model.cia402 import Controlword

    if WHY is not None:
        pytest.skip(f"C firmware: {WHY}")
    rpdo2 = MESSAGES.frame("RPDO1_DRIVE2")
    words: list[tuple[int, bool]] = []  # (controlword to drive 2, its TPDO1 in that period)
    tpdo2 = MESSAGES.frame("TPDO1_DRIVE2").frame_id
    with _shadow_loop(CFG, ()) as loop:  # where the enable sequence begins (after the boot-up's SDOs)
        while shadow_mode(loop) is not Mode.ENABLING and loop.n < 200:
            loop.step()
        enabling = loop.n - 1
    # its fourth period: the drives answer from its second on; SWITCH_ON would go out then
    with _shadow_loop(CFG, (f"drop:TPDO1_DRIVE2@{enabling + 3},for=1",)) as loop:
        shadow = loop.firmware
        while shadow.model.status.mode is not Mode.RUNNING and loop.n < 200:  # type: ignore[attr-defined]
            loop.step()
            got = any(fid == tpdo2 for fid, _ in loop.received)
            for fid, data in loop.sent_after_rig:
                if fid == rpdo2.frame_id and shadow.model.status.mode is Mode.ENABLING:  # type: ignore[attr-defined]
                    words.append((rpdo2.decode_raw(data)[0], got))
    assert shadow.model.status.mode is Mode.RUNNING  # type: ignore[attr-defined]
    held = [i for i, (_, got) in enumerate(words) if not got and i > 0]
    assert held, words  # the drop fell into the enable sequence
    assert all(words[i][0] == words[i - 1][0] for i in held)  # the last step held ...
    assert any(words[i][0] != Controlword.SHUTDOWN for i in held)  # ... where SHUTDOWN would go back
