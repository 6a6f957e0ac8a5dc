"""The firmware model's per-period arithmetic compiled by numba - optional, and the same bits.

The controller's kinematics run with the firmware's own elementary functions (elementary.py),
written as plain float arithmetic so that the model and the C firmware agree bit for bit, and its
float32 parts as numpy scalars; in CPython that costs µs per call, dozens of calls a period.  Here the
*same* Python functions - their own code objects, not a second copy - are compiled by numba without
fast-math (IEEE semantics: no reassociation, no contraction to a fused multiply-add), so they return
the same bits.  `rebound` makes the copy numba compiles: the function's code with the names it calls
replaced by their compiled versions.  Compiled (each builder below says what it compiles): the
kinematics and reduced dynamics (mechanism.py; the firmware's functions or the C library's), the
float32 friction mean (friction.py), the estimator's prediction (estimator.py), the GPC's ordered
products and friction feedforward (laws/gpc.py), the float32 projection (projection.py).

Used only when numba is installed (the project's ``fast`` extra, which `make` installs) and
``REDPAR_HIL_JIT`` is not ``0``; otherwise the same functions run in CPython and nothing else
changes.  numba caches the machine code next to the sources; its cache does not notice an edit of a
*called* function in another file, so every compiled function is checked against its Python self
on fixed arguments when it is first loaded, and recompiled (uncached) if they disagree.
"""

from __future__ import annotations

import functools
import math
import os
import types
import warnings
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

ENV = "REDPAR_HIL_JIT"


@functools.cache
def numba_module() -> Any | None:
    """numba if it is installed (imported on first need: the import alone takes ≈ 0.4 s)."""
    try:
        import numba
    except ImportError:
        return None
    return numba


def available() -> bool:
    """Whether compiled functions are used here (numba installed, not switched off by REDPAR_HIL_JIT=0)."""
    return os.environ.get(ENV, "1") != "0" and numba_module() is not None


def rebound(fn: Callable[..., Any], names: dict[str, Any]) -> types.FunctionType:
    """A copy of ``fn`` (its own code object) that finds the global ``names`` given here instead of
    its module's: how a compiled function comes to call compiled functions."""
    assert isinstance(fn, types.FunctionType)
    scope = dict(fn.__globals__)
    scope.update(names)
    copy = types.FunctionType(fn.__code__, scope, fn.__name__, fn.__defaults__, fn.__closure__)
    copy.__qualname__ = fn.__qualname__
    return copy


def _same(a: Any, b: Any) -> bool:
    """Bit for bit (NaN equals NaN, -0.0 is not 0.0), through tuples and lists; arrays by their bytes."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and (a.dtype, a.shape) == (b.dtype, b.shape)
            and a.tobytes() == b.tobytes()
        )
    if isinstance(a, tuple | list) and isinstance(b, tuple | list):
        return len(a) == len(b) and all(_same(u, v) for u, v in zip(a, b, strict=True))
    if isinstance(a, float | np.floating) and isinstance(b, float | np.floating):  # numba: float32 as float
        a, b = float(a), float(b)
        return (a == b and math.copysign(1.0, a) == math.copysign(1.0, b)) or (a != a and b != b)
    return bool(a == b) and type(a) is type(b)


def compile_checked(
    fn: Callable[..., Any], names: dict[str, Any], probes: Iterable[tuple[Any, ...]], tag: str = ""
) -> Callable[..., Any]:
    """``fn`` compiled (machine code from numba's cache when it has it), calling ``names``; checked
    to return what ``fn`` itself returns on each of ``probes`` (argument tuples) - recompiled
    without the cache if not, and a RuntimeError if even that disagrees.  ``tag`` names the copy in
    numba's cache, which knows a function by its name: one per set of ``names`` of the same ``fn``."""
    numba = numba_module()
    assert numba is not None
    probes = list(probes)
    copy = rebound(fn, names)
    if tag:
        copy.__qualname__ = f"{fn.__qualname__}_{tag}"
    for cache in (True, False):
        compiled = numba.njit(cache=cache, fastmath=False, error_model="numpy")(copy)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # numba's notes on reflected lists and the like
            if all(_same(compiled(*args), fn(*args)) for args in probes):
                return compiled
    raise RuntimeError(f"numba's {fn.__qualname__} does not compute what the Python one does; set {ENV}=0")


# probes: the reference robot's arms (DESIGN.md §2), tool points in reach, out of reach and singular
_PROBE_ARMS = tuple((bx, by, 0.3, 0.3) for bx, by in ((-0.3, -0.3), (0.3, -0.3), (0.3, 0.3), (-0.3, 0.3)))
_PROBE_KIN = tuple((bx, by, l1, l2, l1 * l1, l2 * l2, 2.0 * l1) for bx, by, l1, l2 in _PROBE_ARMS)
_PROBE_POINTS = ((0.0, 0.0), (0.013, -0.021), (-0.04, 0.035), (0.3, 0.3), (0.0, 0.55), (0.12, 0.12))
_SPECIAL = (0.0, -0.0, math.inf, -math.inf, math.nan, 1.0, -1.0, 0.5, -2.0, 1e-300)


@functools.cache
def _firmware_elementary() -> tuple[Callable[..., Any], Callable[..., Any], Callable[..., Any]]:
    """The firmware's atan2, acos and sincos compiled."""
    from . import elementary as el

    def pairs(values: Iterable[float]) -> list[tuple[float, float]]:
        values = list(values)
        return [(a, b) for a in values for b in values]

    atan01 = compile_checked(el._atan01, {}, [(t / 16.0,) for t in range(17)])
    atan2 = compile_checked(el.atan2, {"_atan01": atan01}, pairs((*_SPECIAL, 0.3, -0.7)))
    acos = compile_checked(el.acos, {"atan2": atan2}, [(v,) for v in (*_SPECIAL, 0.3, -0.999)])
    sincos = compile_checked(el.sincos, {}, [(v,) for v in (*_SPECIAL, 0.785, 2.4, -7.0, 1000000.0)])
    return atan2, acos, sincos


def kinematics_kernels(
    functions: Any,
    inverse_arms: Callable[..., Any],
    forward_arms: Callable[..., Any],
    reduced_terms: Callable[..., Any],
) -> tuple[Callable[..., Any], Callable[..., Any], Callable[..., Any]] | None:
    """mechanism.inverse_arms and forward_arms compiled, calling ``functions`` (an
    elementary.ElementaryFunctions: the firmware's own, compiled, or the C library's), and
    mechanism._reduced_terms; None without numba, switched off, or for other functions.  Loaded
    once per process (≈ 0.3 s from numba's cache, ≈ 5 s to compile the first time)."""
    if not available():
        return None
    return _kinematics_kernels(functions, inverse_arms, forward_arms, reduced_terms)


@functools.cache
def _kinematics_kernels(
    functions: Any,
    inverse_arms: Callable[..., Any],
    forward_arms: Callable[..., Any],
    reduced_terms: Callable[..., Any],
) -> tuple[Callable[..., Any], Callable[..., Any], Callable[..., Any]] | None:
    from . import elementary as el

    if functions is not el.FIRMWARE and functions is not el.LIBM:
        return None
    if functions is el.FIRMWARE:
        atan2, acos, sincos = _firmware_elementary()
    else:  # numba's math.atan2 and math.acos are the C library's, as CPython's are
        angles = [
            (v,) for v in (0.0, -0.0, 1.0, -1.0, 0.5, -2.0, 1e-300, 0.785, 2.4, -7.0)
        ]  # finite: CPython raises
        atan2, acos = math.atan2, math.acos
        sincos = compile_checked(el.LIBM.sincos, {}, angles, "libm")
    names = {"_atan2": atan2, "_acos": acos, "_sincos": sincos}
    python_names = {"_atan2": functions.atan2, "_acos": functions.acos, "_sincos": functions.sincos}
    python = rebound(inverse_arms, python_names)
    inverse_probes = [
        (x, y, _PROBE_KIN, 1, 0.2, angles, passive)
        for x, y in _PROBE_POINTS
        for angles, passive in ((True, True), (True, False), (False, True))
    ]
    inverse = compile_checked(python, names, inverse_probes, functions.name)
    forward_probes = [
        (tuple(python(x, y, _PROBE_KIN, 1, 0.2, True, True)[3]), gx, gy, _PROBE_ARMS, 1e-13, 30)
        for x, y in _PROBE_POINTS[:3]
        for gx, gy in ((0.0, 0.0), (x + 1e-4, y - 2e-4))
    ]
    forward = compile_checked(rebound(forward_arms, python_names), names, forward_probes, functions.name)
    reduced_probes = []
    for x, y in _PROBE_POINTS[:3]:
        _, _, _, _, _, c1, s1, c2, s2, se = python(x, y, _PROBE_KIN, 1, 0.2, False, False)
        arms = tuple((0.3, 0.3, 0.1, 0.02, 0.01, *u) for u in zip(c1, s1, c2, s2, se, strict=True))
        reduced_probes += [(2.0, arms, vx, vy) for vx, vy in ((0.0, 0.0), (0.1, -0.2), (-1.5, 0.7))]
    return inverse, forward, compiled_function(reduced_terms, reduced_probes)


_COMPILED: dict[Callable[..., Any], Callable[..., Any]] = {}


def compiled_function(fn: Callable[..., Any], probes: Iterable[tuple[Any, ...]]) -> Callable[..., Any]:
    """``fn`` (calling nothing of its own module's) compiled, once per process."""
    if fn not in _COMPILED:
        _COMPILED[fn] = compile_checked(fn, {}, probes)
    return _COMPILED[fn]


@functools.cache
def firmware_friction(mean32: Callable[..., Any]) -> Callable[..., Any] | None:
    """friction's float32 mean torque compiled, calling the firmware's float32 exp, log1p and tanh
    compiled (None without numba)."""
    if not available():
        return None
    from . import elementary as el

    f32 = np.float32
    specials = [f32(v) for v in (*_SPECIAL, -87.5, 88.5, -10.0, -0.001, 3.0)]
    expf = compile_checked(el.expf, {}, [(v,) for v in specials])
    log1pf = compile_checked(el.log1pf, {}, [(f32(t / 8.0),) for t in range(9)])
    tanhf = compile_checked(el.tanhf, {"expf": expf}, [(v,) for v in specials])
    band = 0.01  # the reference robot's drives (DESIGN.md §2): b = 0.05 N·m·s/rad, τc = 0.3 N·m
    constants = (f32(0.025), f32(0.3), f32(1.0 / band), f32(0.5), f32(2.0), f32(0.05), f32(20.0 * band))
    rates = [f32(v) for v in (-0.5, -0.2, -0.01, -0.003, 0.0, 0.0004, 0.002, 0.015, 0.19, 0.21, 1.0)]
    probes = [(w0, w1, constants) for w0 in rates for w1 in rates]
    return compile_checked(mean32, {"_tanh": tanhf, "_exp": expf, "_log1p": log1pf}, probes)


@functools.cache
def firmware_estimator(
    predict32: Callable[..., Any], forces32: Callable[..., Any], mean32: Callable[..., Any]
) -> Callable[..., Any] | None:
    """estimator's float32 prediction with friction compiled, calling its model_forces and the
    friction mean compiled (None without numba)."""
    mean = firmware_friction(mean32)
    if mean is None:
        return None
    f32 = np.float32
    constants = (f32(0.025), f32(0.3), f32(100.0), f32(0.5), f32(2.0), f32(0.05), f32(0.2))
    rows = ((3.3, -0.2), (0.1, 3.4), (-3.2, 0.3), (-0.2, -3.3))
    probes = []
    for v in (0.0, 0.004, -0.05, 0.3):
        state = (f32(0.01), f32(-0.02), f32(v), f32(-0.5 * v), f32(0.1), f32(-0.2), f32(v), f32(0.0))
        terms = (2.3, 0.01, 2.2, -0.3 * v, 0.2 * v, rows, (1.5, -0.25, 0.0, 3.0))
        probes.append((*state, *terms, f32(0.002), f32(2e-6), constants))
    forces = compile_checked(forces32, {}, [p[8:15] for p in probes])
    return compile_checked(predict32, {"model_forces": forces, "_mean": mean}, probes)


@functools.cache
def firmware_feedforward(
    feedforward32: Callable[..., Any], mean32: Callable[..., Any]
) -> Callable[..., Any] | None:
    """gpc's float32 friction feedforward compiled, calling the friction mean compiled (None
    without numba)."""
    mean = firmware_friction(mean32)
    if mean is None:
        return None
    f32 = np.float32
    constants = (f32(0.025), f32(0.3), f32(100.0), f32(0.5), f32(2.0), f32(0.05), f32(0.2))
    jac = ((f32(3.3), f32(-0.2)), (f32(0.1), f32(3.4)), (f32(-3.2), f32(0.3)), (f32(-0.2), f32(-3.3)))
    velocities = ((0.0, 0.0, 0.0, 0.0), (0.001, -0.002, 0.0012, -0.0019), (0.05, 0.0, -0.05, 0.01))
    probes = [(jac, *v, constants) for v in velocities]
    return compile_checked(feedforward32, {"_mean": mean}, probes)


@functools.cache
def firmware_projection(
    generic: tuple[Callable[..., Any], ...], round32: Callable[[float], float]
) -> tuple[Callable[..., Any], Callable[..., Any]] | None:
    """projection's generic path rounding to float32 (``generic``: its project, redistribute,
    normal_solve, combine with struct's to_float32) compiled with ``round32`` (None without numba)."""
    if not available():
        return None
    project, redistribute, normal_solve, combine = generic
    rows = ((3.3, -0.21), (0.13, 3.4), (-3.2, 0.3), (-0.2, -3.31))
    values = [(1.25, -2.5, 0.75, 3.0), (1e-3, 0.0, -0.0, 7.0), (30.0, -41.0, 0.5, -0.125)]
    rnd = compile_checked(round32, {}, [(v,) for v in (0.1, -1e-30, 3.0, 1e-45, -7.123456789)], "f32")
    names = {"_rnd": rnd}
    names["_normal_solve_generic"] = compile_checked(normal_solve, names, [(rows, 1.5, -0.2)], "f32")
    names["_combine_generic"] = compile_checked(combine, names, [(rows, 1.5, -0.2)], "f32")
    project32 = compile_checked(project, names, [(rows, u) for u in values], "f32")
    redistribute32 = compile_checked(redistribute, names, [(rows, u[0], u[1]) for u in values], "f32")
    return project32, redistribute32
