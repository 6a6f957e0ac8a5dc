"""The firmware model's compiled functions (numba, optional: firmware_model/jit.py) compute what the
same functions compute in CPython, bit for bit, and a run with them records what a run without
them records."""

from __future__ import annotations

import math
import os
import random
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from firmware_model import elementary as el
from firmware_model import friction, jit, mechanism
from firmware_model.mechanism import WorkspaceError
from redpar_hil.config import load_robot
from redpar_hil.runners.recorder import load_recording

ROOT = Path(__file__).resolve().parents[1]
needs_numba = pytest.mark.skipif(not jit.available(), reason="numba is not installed (extra 'fast')")
ROBOT = load_robot()


def bits(value: object) -> object:
    """A value as comparable bits: floats (and numpy's) by their IEEE pattern, through sequences."""
    if isinstance(value, tuple | list):
        return tuple(bits(v) for v in value)
    if isinstance(value, float | np.floating):
        return float(value).hex()
    return value


def _kernels() -> tuple:
    compiled = jit.kinematics_kernels(
        el.FIRMWARE, mechanism.inverse_arms, mechanism.forward_arms, mechanism._reduced_terms
    )
    assert compiled is not None
    return compiled


@needs_numba
def test_the_controller_mechanism_runs_the_compiled_kinematics() -> None:
    """What the firmware's Mechanism calls is numba's, where numba is installed - the plant's is not."""
    inverse, forward, reduced = _kernels()
    ctrl = ROBOT.controller_mechanism()
    assert (ctrl._inverse_arms, ctrl._forward_arms, ctrl._reduced_terms) == (inverse, forward, reduced)
    assert ROBOT.true_mechanism()._inverse_arms is not inverse  # the C library's atan2 and acos
    assert type(ROBOT.true_mechanism()._inverse_arms) is type(inverse)  # compiled too


@needs_numba
def test_compiled_elementary_functions_give_the_same_bits() -> None:
    """atan2, acos, sincos on 20 000 random arguments each (and the special values), expf, log1pf,
    tanhf in float32: numba's equal CPython's, bit for bit."""
    inverse, _, _ = _kernels()
    scope = inverse.py_func.__globals__  # the compiled functions the compiled inverse calls
    atan2, acos = scope["_atan2"], scope["_acos"]
    sincos = _kernels()[1].py_func.__globals__["_sincos"]
    rnd = random.Random(20)
    special = [0.0, -0.0, math.inf, -math.inf, math.nan, 1.0, -1.0, 5e-324]
    pairs = [(a, b) for a in special for b in special]
    pairs += [(rnd.uniform(-4, 4), rnd.uniform(-4, 4)) for _ in range(20000)]
    assert [bits(atan2(y, x)) for y, x in pairs] == [bits(el.atan2(y, x)) for y, x in pairs]
    xs = [rnd.uniform(-1.0, 1.0) for _ in range(20000)] + special
    assert [bits(acos(x)) for x in xs] == [bits(el.acos(x)) for x in xs]
    angles = [rnd.uniform(-30.0, 30.0) for _ in range(20000)] + special
    assert [bits(sincos(q)) for q in angles] == [bits(el.sincos(q)) for q in angles]

    mean = jit.firmware_friction(friction._python_mean32)
    scope = mean.py_func.__globals__
    f32 = np.float32
    args = [f32(rnd.uniform(-90.0, 90.0)) for _ in range(5000)] + [f32(v) for v in special]
    assert [bits(scope["_exp"](v)) for v in args] == [bits(el.expf(v)) for v in args]
    assert [bits(scope["_tanh"](v)) for v in args] == [bits(el.tanhf(v)) for v in args]
    unit = [f32(rnd.uniform(0.0, 1.0)) for _ in range(5000)]
    assert [bits(scope["_log1p"](u)) for u in unit] == [bits(el.log1pf(u)) for u in unit]


@needs_numba
@pytest.mark.parametrize("model", ["controller", "plant"])
def test_compiled_kinematics_and_dynamics_give_the_same_bits(model: str) -> None:
    """Mechanism.inverse (every combination of angles/passive), forward and reduced_dynamics through
    numba and through CPython on 3000 random tool points over and beyond the workspace: the same
    Pose, ForwardResult, (Mr, n, q1') and WorkspaceError - with the firmware's own functions (the
    controller's nominal model) and with the C library's (the plant's true one)."""
    build = ROBOT.controller_mechanism if model == "controller" else ROBOT.true_mechanism
    compiled, python = build(), build()
    kernels = mechanism._python_kernels(python.functions)
    python._inverse_arms, python._forward_arms, _, python._reduced_terms = kernels
    assert compiled._inverse_arms is not python._inverse_arms
    rnd = random.Random(21)
    raised = 0
    for _ in range(3000):
        x, y = rnd.uniform(-0.35, 0.35), rnd.uniform(-0.35, 0.35)
        for angles, passive in ((True, True), (True, False), (False, True)):
            try:
                want = python.inverse(x, y, angles, passive)
            except WorkspaceError as exc:
                raised += 1
                with pytest.raises(WorkspaceError) as got:
                    compiled.inverse(x, y, angles, passive)
                assert (got.value.kind, got.value.arm, bits(got.value.value)) == (
                    exc.kind,
                    exc.arm,
                    bits(exc.value),
                )
                continue
            assert bits(compiled.inverse(x, y, angles, passive)) == bits(want)
        if not -0.1 < x < 0.1 or not -0.1 < y < 0.1:
            continue
        pose = python.inverse(x, y)
        vx, vy = rnd.uniform(-1.0, 1.0), rnd.uniform(-1.0, 1.0)
        assert bits(compiled.reduced_dynamics(pose, vx, vy)) == bits(python.reduced_dynamics(pose, vx, vy))
        q = pose.q1
        guess = (x + rnd.uniform(-1e-3, 1e-3), y + rnd.uniform(-1e-3, 1e-3))
        got, want = compiled.forward(q, guess), python.forward(q, guess)
        assert (bits(got.x), bits(got.y), bits(got.residual), got.iterations) == (
            bits(want.x),
            bits(want.y),
            bits(want.residual),
            want.iterations,
        )
    assert raised > 100  # the draw reached beyond the workspace


@needs_numba
def test_compiled_friction_mean_gives_the_same_bits() -> None:
    """The float32 mean friction torque on 20 000 random rate ramps, saturated, narrow and wide:
    numba's equals CPython's, and its result is a numpy.float32 as CPython's is."""
    model = friction.FrictionModel(0.05, 0.3, 0.01)
    compiled = model.evaluator("float32")
    c = friction.mean_constants(model, "float32")
    rnd = random.Random(22)
    f32 = np.float32
    for _ in range(20000):
        w0 = f32(rnd.choice((0.3, 0.03, 0.003)) * rnd.uniform(-1, 1))
        w1 = f32(w0 + rnd.choice((0.1, 0.001, 1e-5)) * rnd.uniform(-1, 1))
        got = compiled(w0, w1)
        assert type(got) is np.float32
        assert bits(got) == bits(friction._python_mean32(w0, w1, c))


def _lockstep_recording(law: str, env: dict[str, str], out: Path) -> tuple[dict[str, bytes], dict]:
    code = (
        "import sys;"
        "from redpar_hil.settings import load_run_config;"
        "from redpar_hil.runners.run import RunOptions, run;"
        "from redpar_hil.wire.bus import BusSettings;"
        f"cfg = load_run_config().with_law({law!r});"
        "opts = RunOptions(mode='lockstep', periods=400, bus=BusSettings('virtual', 'jit'),"
        f" record={str(out)!r}); run(cfg, opts)"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, env=env, timeout=300)
    columns, meta = load_recording(out)
    return {name: column.tobytes() for name, column in columns.items()}, meta


@needs_numba
@pytest.mark.parametrize("law", ["decentralized", "gpc"])
def test_a_run_with_the_compiled_functions_records_what_one_without_does(law: str, tmp_path: Path) -> None:
    """The same lockstep run with REDPAR_HIL_JIT unset and =0 (the plant's kernel and the firmware's
    switched off together): the recordings are the same bytes."""
    env = dict(os.environ)
    env.pop(jit.ENV, None)
    with_jit = _lockstep_recording(law, env, tmp_path / "jit.npz")
    without = _lockstep_recording(law, {**env, jit.ENV: "0"}, tmp_path / "python.npz")
    assert with_jit[0] == without[0]
    assert with_jit[1] == without[1]


def test_without_numba_the_python_functions_run(monkeypatch: pytest.MonkeyPatch) -> None:
    """REDPAR_HIL_JIT=0: the firmware's Mechanism and friction run their CPython functions."""
    monkeypatch.setenv(jit.ENV, "0")
    mech = replace(ROBOT).controller_mechanism()
    assert mech._inverse_arms is mechanism._python_kernels(el.FIRMWARE)[0]
    mean = friction.FrictionModel(0.05, 0.3, 0.01).evaluator("float32")
    assert type(mean(np.float32(0.001), np.float32(0.004))) is np.float32


@needs_numba
def test_compiled_estimator_prediction_gives_the_same_bits() -> None:
    """The estimator's float32 prediction with friction on 3000 random states, models and torques:
    numba's equals CPython's, value for value."""
    from firmware_model import estimator

    python = estimator._python_kernels("float32")[1]
    compiled = estimator._kernels("float32", True)[1]
    assert compiled is not python
    c = friction.mean_constants(friction.FrictionModel(0.05, 0.3, 0.01), "float32")
    rnd = random.Random(23)
    f32 = np.float32
    for _ in range(3000):
        state = [f32(rnd.uniform(-0.1, 0.1)) for _ in range(2)] + [
            f32(rnd.uniform(-0.5, 0.5)) for _ in range(6)
        ]
        rows = tuple((rnd.uniform(-5, 5), rnd.uniform(-5, 5)) for _ in range(4))
        terms = (
            rnd.uniform(1, 3),
            rnd.uniform(-0.1, 0.1),
            rnd.uniform(1, 3),
            rnd.uniform(-1, 1),
            rnd.uniform(-1, 1),
        )
        tau = tuple(rnd.uniform(-20, 20) for _ in range(4))
        args = (*state, *terms, rows, tau, f32(0.002), f32(2e-6), c)
        assert bits(compiled(*args)) == bits(python(*args))


def test_ordered_matmul_loops_are_the_numpy_form_bit_for_bit() -> None:
    """The GPC's ordered products: the loops (CPython here, numba below) give the accumulate form's
    bits, float32 and float64, for every horizon shape the law meets (N = 1 … 40) and views."""
    from firmware_model.laws.gpc import compiled_ordered_matmul, ordered_matmul, ordered_matmul_loops

    rng = np.random.default_rng(24)
    forms = [ordered_matmul_loops] + ([compiled_ordered_matmul()] if jit.available() else [])
    for n in (1, 2, 7, 20, 40):
        for dt in (np.float32, np.float64):
            p = rng.standard_normal((n, n)).astype(dt)
            g = (rng.standard_normal((n, 2)) * 1e3).astype(dt)
            buf = rng.standard_normal((n, 4)).astype(dt)
            h = ordered_matmul(p, g)
            for form in forms:
                assert form(p, g).tobytes() == h.tobytes()
                assert form(h.T, buf).tobytes() == ordered_matmul(h.T, buf).tobytes()


@needs_numba
def test_compiled_friction_feedforward_gives_the_same_bits() -> None:
    """The GPC's float32 friction feedforward on 3000 random R1 rows and tool velocities: numba's
    equals CPython's (the Python floats taken to float32 as numpy does with them)."""
    from firmware_model.laws import gpc

    python = gpc._FEEDFORWARD["float32"]
    compiled = jit.firmware_feedforward(python, friction._python_mean32)
    c = friction.mean_constants(friction.FrictionModel(0.05, 0.3, 0.01), "float32")
    rnd = random.Random(25)
    f32 = np.float32
    for _ in range(3000):
        jac = tuple((f32(rnd.uniform(-5, 5)), f32(rnd.uniform(-5, 5))) for _ in range(4))
        v = [rnd.choice((0.05, 0.005, 0.0005)) * rnd.uniform(-1, 1) for _ in range(4)]
        assert bits(compiled(jac, *v, c)) == bits(python(jac, *v, c))


@needs_numba
def test_compiled_projection_and_redistribution_give_the_same_bits() -> None:
    """Eq. (11) and eq. (18) rounding to float32 through numba (the laws' `projector` and
    `redistributor`) and through CPython's struct-batched fast path, on 3000 random R1 and
    vectors: the same values."""
    from firmware_model import projection as pj

    project32, redistribute32 = pj.projector(pj.to_float32), pj.redistributor(pj.to_float32)
    assert pj._compiled_generic() is not None
    rnd = random.Random(26)
    for _ in range(3000):
        x, y = rnd.uniform(-0.08, 0.08), rnd.uniform(-0.08, 0.08)
        r1 = ROBOT.controller_mechanism().r1(ROBOT.controller_mechanism().inverse(x, y))
        u = [rnd.uniform(-50, 50) * 10.0 ** rnd.randint(-3, 2) for _ in range(4)]
        f = [rnd.uniform(-300, 300), rnd.uniform(-300, 300)]
        assert bits(project32(r1, u)) == bits(pj.project(r1, u, pj.to_float32))
        assert bits(redistribute32(r1, f)) == bits(pj.redistribute(r1, f, pj.to_float32))
    with pytest.raises(ValueError, match="one per drive"):
        project32(r1, u[:3])
