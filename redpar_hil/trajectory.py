"""Reference trajectories: line/arc paths, time parametrisation, preview windows (DESIGN.md §3).

A :class:`ToolPath` is a chain of :class:`LineSegment` and :class:`ArcSegment` pieces, checked to join
(gap < 1e-9 m) and to be tangent-continuous (turn < 1e-6 rad) except at junctions marked as stops.
:meth:`Trajectory.from_path` gives it a time law s(t) along the arc length and samples it at the
control period Ts:

* Every stretch between stops (the whole path if there are none) is driven rest to rest with a
  jerk-limited profile: the tangential acceleration ramps up and down along a smoothstep
  ``3u² − 2u³`` over ``MotionLimits.ramp_time`` (so acceleration *and* jerk are continuous), is held
  at ``peak_acceleration`` in between, then the path speed cruises at ``peak_speed`` and the
  deceleration mirrors the acceleration. Stretches too short to reach the peak speed get a
  lower one (and, if needed, a lower peak acceleration) with the same shape.
* Each stretch's duration is rounded *up* to a whole number of periods by slowing its time law
  uniformly (factor c ≤ 1, so speed × c, acceleration × c²; < 0.1 % for the reference path), so
  every stop, and the end, falls exactly on a sample.
* The end is followed by ``MotionLimits.hold`` seconds (rounded to whole periods) at rest on the
  end point — the stop sequence of the paper's Figure 3.

The Cartesian acceleration is ``s̈·T + ṡ²·κ·N`` (T unit tangent, N = T turned +90°, κ signed
curvature). Where a line meets an arc, κ jumps, so the *normal* component of the acceleration
jumps while the tangential one is smooth. That is inherent to line/arc paths. To keep the total
bounded, a stretch containing an arc of radius r is driven at most at
``sqrt(peak_normal_acceleration · r)``; for the reference path (r = 0.02 m, 0.2 m/s, 2 m/s²)
this does not lower the speed, and |ẍ| ≤ 2 m/s² (acceleration and deceleration happen on the
straight lead-in and lead-out). In general |ẍ| ≤ sqrt(a_t² + a_n²) ≤ 2.83 m/s² with the defaults.

Indexing: sample k is at t = k·Ts, k = 0 … n_samples − 1. Past the last sample the robot holds
the end point: :meth:`Trajectory.sample` and :meth:`Trajectory.preview` clamp there. For repeated
runs of a closed path (end point = start point, at rest at both ends), :meth:`Trajectory.sample_wrapped`
maps k to ``k mod n_samples``, i.e. the period of the repetition is ``n_samples·Ts`` and the last
hold sample is followed by sample 0 of the next lap.
"""

from __future__ import annotations

import bisect
import itertools
import math
import os
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from typing import Any, TypeAlias

import numpy as np

__all__ = [
    "JUNCTION_ANGLE_TOLERANCE",
    "JUNCTION_GAP_TOLERANCE",
    "WORKSPACE_HALF_WIDTH",
    "ArcSegment",
    "LineSegment",
    "MotionLimits",
    "Sample",
    "Segment",
    "ToolPath",
    "Trajectory",
    "TrajectoryError",
    "check_start",
    "load_path",
    "reference_path",
    "reference_trajectory",
]

JUNCTION_GAP_TOLERANCE = 1e-9
"""Largest allowed distance (m) between one segment's end and the next one's start."""
JUNCTION_ANGLE_TOLERANCE = 1e-6
"""Largest allowed tangent turn (rad) at a junction that is not a stop."""
WORKSPACE_HALF_WIDTH = 0.08
"""Default workspace: |x|, |y| ≤ this (m), DESIGN.md §2."""
TOOL_START: tuple[float, float] = (0.0, 0.0)
"""Where the tool is when a run starts (m): the rig powers the mechanism up there (DESIGN.md §2)."""
START_TOLERANCE = 1e-6
"""Largest distance (m) between a path's first point and TOOL_START: a third of an encoder
increment at the tool of the reference robot, so a path that starts there starts there."""

_S_TOLERANCE = 1e-12  # how far (m) outside [0, length] an arc-length argument may stray

Vec2: TypeAlias = tuple[float, float]
Sample: TypeAlias = tuple[Vec2, Vec2, Vec2]
"""One trajectory sample: (position, velocity, acceleration), each an (x, y) tuple of floats."""


class TrajectoryError(ValueError):
    """A path or trajectory definition is invalid; the message says what and where."""


def _ordinal(i: int) -> str:
    n = i + 1
    suffix = "th" if 10 <= n % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"{n}{suffix}"


def _label(i: int, kind: str | None = None) -> str:
    """Segment label used in all messages: 0-based index, 1-based position, type if known."""
    return f"segment[{i}] ({_ordinal(i)}{', ' + kind if kind else ''})"


def _fmt(p: Sequence[float]) -> str:
    return f"({p[0]:.6g}, {p[1]:.6g})"


def _is_number(c: Any) -> bool:
    return isinstance(c, (int, float, np.floating, np.integer)) and not isinstance(c, bool)


def _vec2(value: Any, what: str) -> Vec2:
    """A finite 2-vector of floats, or TrajectoryError naming ``what``."""
    ok = isinstance(value, (list, tuple, np.ndarray)) and len(value) == 2
    if ok:
        ok = all(_is_number(c) for c in value)
    if not ok:
        raise TrajectoryError(f"{what} must be a pair of numbers [x, y] in m, got {value!r}")
    x, y = float(value[0]), float(value[1])
    if not (math.isfinite(x) and math.isfinite(y)):
        raise TrajectoryError(f"{what} must be finite, got {value!r}")
    return (x, y)


def _number(value: Any, what: str) -> float:
    if not _is_number(value):
        raise TrajectoryError(f"{what} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise TrajectoryError(f"{what} must be finite, got {value!r}")
    return v


def _check_s(s: float, length: float) -> float:
    if s < -_S_TOLERANCE or s > length + _S_TOLERANCE or s != s:
        raise TrajectoryError(f"arc length s = {s!r} m outside [0, {length!r}] m")
    return min(max(s, 0.0), length)


# --------------------------------------------------------------------------------------------
# segments


@dataclass(frozen=True)
class LineSegment:
    """Straight segment from ``start`` to ``end`` (m)."""

    start: Vec2
    end: Vec2

    kind = "line"

    def __post_init__(self) -> None:
        object.__setattr__(self, "start", _vec2(self.start, "start"))
        object.__setattr__(self, "end", _vec2(self.end, "end"))
        if self.length <= 0.0:
            raise TrajectoryError(f"line has zero length: start == end == {_fmt(self.start)} m")

    @property
    def length(self) -> float:
        """Length (m)."""
        return math.hypot(self.end[0] - self.start[0], self.end[1] - self.start[1])

    def point(self, s: float) -> Vec2:
        """Point at arc length s (m) from the start; exact at both ends."""
        u = _check_s(s, self.length) / self.length
        (x0, y0), (x1, y1) = self.start, self.end
        return ((1.0 - u) * x0 + u * x1, (1.0 - u) * y0 + u * y1)

    def tangent(self, s: float) -> Vec2:
        """Unit tangent (direction of travel) at arc length s."""
        _check_s(s, self.length)
        n = self.length
        return ((self.end[0] - self.start[0]) / n, (self.end[1] - self.start[1]) / n)

    def curvature(self, s: float) -> float:
        """Signed curvature (1/m), 0 for a line."""
        _check_s(s, self.length)
        return 0.0

    def _evaluate(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        u = (s / self.length)[:, None]
        p0, p1 = np.array(self.start), np.array(self.end)
        pos = (1.0 - u) * p0 + u * p1
        tan = np.broadcast_to(np.array(self.tangent(0.0)), pos.shape)
        return pos, tan, np.zeros_like(s)

    def _extremes(self) -> list[tuple[float, Vec2]]:
        return [(0.0, self.start), (self.length, self.end)]


@dataclass(frozen=True)
class ArcSegment:
    """Circular arc: ``center`` (m), ``radius`` > 0 (m), ``start_angle`` of the start point seen
    from the centre (rad, ccw from +x) and signed ``sweep`` (rad, ccw positive, 0 < |sweep| ≤ 2π)."""

    center: Vec2
    radius: float
    start_angle: float
    sweep: float

    kind = "arc"

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _vec2(self.center, "center"))
        r = _number(self.radius, "radius")
        if r <= 0.0:
            raise TrajectoryError(f"arc radius must be > 0 m, got {r!r}")
        object.__setattr__(self, "radius", r)
        object.__setattr__(self, "start_angle", _number(self.start_angle, "start_angle"))
        sweep = _number(self.sweep, "sweep")
        if sweep == 0.0 or abs(sweep) > 2.0 * math.pi + 1e-12:
            raise TrajectoryError(f"arc sweep must satisfy 0 < |sweep| <= 2*pi rad, got {sweep!r}")
        object.__setattr__(self, "sweep", sweep)

    @classmethod
    def from_start(cls, start: Sequence[float], center: Sequence[float], sweep: float) -> ArcSegment:
        """Arc beginning at ``start`` around ``center`` by the signed ``sweep`` (rad)."""
        start = _vec2(start, "start")
        center = _vec2(center, "center")
        dx, dy = start[0] - center[0], start[1] - center[1]
        r = math.hypot(dx, dy)
        if r <= 0.0:
            raise TrajectoryError(f"arc radius must be > 0 m: start == center == {_fmt(start)} m")
        return cls(center, r, math.atan2(dy, dx), sweep)

    @property
    def length(self) -> float:
        """Length (m) = radius · |sweep|."""
        return self.radius * abs(self.sweep)

    @property
    def _dir(self) -> float:
        return 1.0 if self.sweep > 0.0 else -1.0

    def _angle(self, s: float) -> float:
        return self.start_angle + self._dir * s / self.radius

    def point(self, s: float) -> Vec2:
        """Point at arc length s (m) from the start."""
        th = self._angle(_check_s(s, self.length))
        return (self.center[0] + self.radius * math.cos(th), self.center[1] + self.radius * math.sin(th))

    def tangent(self, s: float) -> Vec2:
        """Unit tangent (direction of travel) at arc length s."""
        th = self._angle(_check_s(s, self.length))
        d = self._dir
        return (-d * math.sin(th), d * math.cos(th))

    def curvature(self, s: float) -> float:
        """Signed curvature (1/m): +1/r turning left (ccw), −1/r turning right."""
        _check_s(s, self.length)
        return self._dir / self.radius

    def _evaluate(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        th = self.start_angle + self._dir * s / self.radius
        c, sn = np.cos(th), np.sin(th)
        pos = np.column_stack((self.center[0] + self.radius * c, self.center[1] + self.radius * sn))
        tan = np.column_stack((-self._dir * sn, self._dir * c))
        return pos, tan, np.full_like(s, self._dir / self.radius)

    def _extremes(self) -> list[tuple[float, Vec2]]:
        """Ends plus the points where the arc crosses an axis direction (bounding-box extremes)."""
        out = [(0.0, self.point(0.0)), (self.length, self.point(self.length))]
        d, half_pi = self._dir, 0.5 * math.pi
        lo, hi = sorted((self.start_angle, self.start_angle + self.sweep))
        for m in range(math.ceil(lo / half_pi), math.floor(hi / half_pi) + 1):
            phi = d * (m * half_pi - self.start_angle)  # angle travelled from the start, ≥ 0
            th = m * half_pi
            p = (self.center[0] + self.radius * math.cos(th), self.center[1] + self.radius * math.sin(th))
            out.append((phi * self.radius, p))
        return out


Segment: TypeAlias = LineSegment | ArcSegment


# --------------------------------------------------------------------------------------------
# path


@dataclass(frozen=True)
class ToolPath:
    """Chain of segments, arc-length parametrised from 0 to :attr:`length`.

    ``stop_at_junction`` lists junction indices j (between segment j and j + 1) where the motion
    must come to rest; only there may the tangent turn. Construction checks the chain.
    """

    segments: tuple[Segment, ...]
    stop_at_junction: tuple[int, ...] = ()
    name: str = ""
    _starts: tuple[float, ...] = field(init=False, repr=False, compare=False)
    length: float = field(init=False, compare=False)

    def __post_init__(self) -> None:
        segs = tuple(self.segments)
        if not segs:
            raise TrajectoryError("path has no segments")
        for i, seg in enumerate(segs):
            if not isinstance(seg, (LineSegment, ArcSegment)):
                raise TrajectoryError(f"{_label(i)}: not a LineSegment or ArcSegment: {seg!r}")
        stops = tuple(sorted({int(j) for j in self.stop_at_junction}))
        for j in stops:
            if not 0 <= j < len(segs) - 1:
                raise TrajectoryError(
                    f"stop_at_junction {j} out of range: junctions are 0 .. {len(segs) - 2} "
                    f"(junction j joins segment[j] and segment[j+1])"
                )
        for j in range(len(segs) - 1):
            a, b = segs[j], segs[j + 1]
            pa, pb = a.point(a.length), b.point(0.0)
            gap = math.hypot(pb[0] - pa[0], pb[1] - pa[1])
            if gap >= JUNCTION_GAP_TOLERANCE:
                raise TrajectoryError(
                    f"junction {j}: {_label(j, a.kind)} ends at {_fmt(pa)} m but {_label(j + 1, b.kind)} "
                    f"starts at {_fmt(pb)} m, a gap of {gap:.3g} m "
                    f"(must be < {JUNCTION_GAP_TOLERANCE:g} m)"
                )
            ta, tb = a.tangent(a.length), b.tangent(0.0)
            turn = abs(math.atan2(ta[0] * tb[1] - ta[1] * tb[0], ta[0] * tb[0] + ta[1] * tb[1]))
            if turn >= JUNCTION_ANGLE_TOLERANCE and j not in stops:
                raise TrajectoryError(
                    f"junction {j}: tangent breaks between {_label(j, a.kind)}, leaving along "
                    f"{_fmt(ta)}, and {_label(j + 1, b.kind)}, starting along {_fmt(tb)}, at "
                    f"{_fmt(pa)} m: the direction turns by {turn:.3g} rad ({math.degrees(turn):.3g}°), "
                    f"must be < {JUNCTION_ANGLE_TOLERANCE:g} rad; make the path tangent-continuous or "
                    f"mark the junction as a stop (stop_at_end = true on {_label(j)})"
                )
        starts = [0.0]
        for seg in segs:
            starts.append(starts[-1] + seg.length)
        object.__setattr__(self, "segments", segs)
        object.__setattr__(self, "stop_at_junction", stops)
        object.__setattr__(self, "_starts", tuple(starts[:-1]))
        object.__setattr__(self, "length", starts[-1])

    # -- arc-length queries --------------------------------------------------------------

    def _locate(self, s: float) -> tuple[Segment, float]:
        s = _check_s(s, self.length)
        i = max(bisect.bisect_right(self._starts, s) - 1, 0)
        seg = self.segments[i]
        return seg, min(s - self._starts[i], seg.length)

    def point(self, s: float) -> Vec2:
        """Point at arc length s (m); at a junction the following segment is used."""
        seg, sl = self._locate(s)
        return seg.point(sl)

    def tangent(self, s: float) -> Vec2:
        """Unit tangent at arc length s."""
        seg, sl = self._locate(s)
        return seg.tangent(sl)

    def curvature(self, s: float) -> float:
        """Signed curvature (1/m) at arc length s (the following segment's at a junction)."""
        seg, sl = self._locate(s)
        return seg.curvature(sl)

    def evaluate(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vectorised: positions (N, 2), unit tangents (N, 2), signed curvatures (N,) at s (N,)."""
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.length)
        idx = np.clip(np.searchsorted(self._starts, s, side="right") - 1, 0, len(self.segments) - 1)
        pos = np.empty((s.size, 2))
        tan = np.empty((s.size, 2))
        kap = np.empty(s.size)
        for i, seg in enumerate(self.segments):
            m = idx == i
            if m.any():
                sl = np.minimum(s[m] - self._starts[i], seg.length)
                pos[m], tan[m], kap[m] = seg._evaluate(sl)
        return pos, tan, kap

    # -- structure ------------------------------------------------------------------------

    @property
    def junctions(self) -> tuple[float, ...]:
        """Arc lengths (m) of the junctions between consecutive segments."""
        return self._starts[1:]

    @property
    def start(self) -> Vec2:
        """First point."""
        return self.segments[0].point(0.0)

    @property
    def end(self) -> Vec2:
        """Last point."""
        seg = self.segments[-1]
        return seg.point(seg.length)

    @property
    def is_closed(self) -> bool:
        """True if the end point coincides with the start point (within the junction tolerance)."""
        (x0, y0), (x1, y1) = self.start, self.end
        return math.hypot(x1 - x0, y1 - y0) < JUNCTION_GAP_TOLERANCE

    def pieces(self) -> list[tuple[int, int]]:
        """Segment index ranges [first, last) driven rest to rest (split at the stop junctions)."""
        bounds = [0, *(j + 1 for j in self.stop_at_junction), len(self.segments)]
        return list(itertools.pairwise(bounds))

    def check_workspace(self, half_width: float = WORKSPACE_HALF_WIDTH) -> None:
        """Raise TrajectoryError if any point of the path has |x| or |y| > ``half_width`` (m)."""
        w = _number(half_width, "workspace_half_width")
        if w <= 0.0:
            raise TrajectoryError(f"workspace_half_width must be > 0 m, got {w!r}")
        for i, seg in enumerate(self.segments):
            sl, p = max(seg._extremes(), key=lambda c: max(abs(c[1][0]), abs(c[1][1])))
            excess = max(abs(p[0]), abs(p[1])) - w
            if excess > 1e-12:
                axis = "x" if abs(p[0]) >= abs(p[1]) else "y"
                raise TrajectoryError(
                    f"{_label(i, seg.kind)} leaves the workspace |x|, |y| <= {w:g} m: its point "
                    f"{_fmt(p)} m (at {sl:.6g} m along the segment, {self._starts[i] + sl:.6g} m along "
                    f"the path) has |{axis}| = {abs(p[0] if axis == 'x' else p[1]):.6g} m, "
                    f"{excess:.3g} m outside"
                )


# --------------------------------------------------------------------------------------------
# time law


@dataclass(frozen=True)
class MotionLimits:
    """Limits of the time law along the path (SI).

    peak_speed (m/s), peak_acceleration (tangential, m/s²), hold (s at rest on the end point),
    ramp_time (s over which the tangential acceleration ramps 0 ↔ peak along a smoothstep; peak
    jerk = 1.5·peak_acceleration/ramp_time), peak_normal_acceleration (m/s²: caps the speed of a
    stretch with an arc of radius r at sqrt(peak_normal_acceleration·r)).
    """

    peak_speed: float = 0.2
    peak_acceleration: float = 2.0
    hold: float = 1.0
    ramp_time: float = 0.05
    peak_normal_acceleration: float = 2.0

    def __post_init__(self) -> None:
        for name in ("peak_speed", "peak_acceleration", "ramp_time", "peak_normal_acceleration"):
            v = _number(getattr(self, name), name)
            if v <= 0.0:
                raise TrajectoryError(f"MotionLimits.{name} must be > 0, got {v!r}")
            object.__setattr__(self, name, v)
        hold = _number(self.hold, "hold")
        if hold < 0.0:
            raise TrajectoryError(f"MotionLimits.hold must be >= 0 s, got {hold!r}")
        object.__setattr__(self, "hold", hold)


@dataclass(frozen=True)
class _RestToRest:
    """Jerk-limited rest-to-rest profile over ``length``, time-scaled to ``steps`` periods."""

    length: float
    speed: float  # cruise speed before time scaling
    accel: float  # peak acceleration before time scaling
    ramp: float  # smoothstep ramp time
    accel_hold: float  # time at peak acceleration
    cruise: float  # time at cruise speed
    steps: int  # sampled duration in periods
    scale: float  # c = unscaled duration / sampled duration (≤ 1)

    @classmethod
    def plan(cls, length: float, v_max: float, a_max: float, ramp: float, period: float) -> _RestToRest:
        knee = a_max * ramp  # smallest speed at which the full peak acceleration is reached

        def run_up(v: float) -> float:  # distance to accelerate from rest to v
            return 0.5 * v * (v / a_max + ramp) if v >= knee else v * ramp

        if 2.0 * run_up(v_max) <= length:
            v = v_max
        elif 2.0 * run_up(knee) >= length:
            v = length / (2.0 * ramp)
        else:  # v²/a + v·ramp = length
            v = 0.5 * a_max * (math.sqrt(ramp * ramp + 4.0 * length / a_max) - ramp)
        a = a_max if v >= knee else v / ramp
        t_hold = max(v / a - ramp, 0.0)
        t_acc = 2.0 * ramp + t_hold
        t_cruise = max((length - v * t_acc) / v, 0.0)
        duration = 2.0 * t_acc + t_cruise
        steps = max(math.ceil(duration / period - 1e-9), 1)
        return cls(length, v, a, ramp, t_hold, t_cruise, steps, duration / (steps * period))

    @property
    def _t_acc(self) -> float:
        return 2.0 * self.ramp + self.accel_hold

    def _run_up(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s, v, a) of the acceleration phase at times 0 ≤ tau ≤ t_acc (unscaled)."""
        A, R, H, V = self.accel, self.ramp, self.accel_hold, self.speed

        def ramp_up(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            u = np.clip(x / R, 0.0, 1.0)
            return (
                A * R * R * (u**4 / 4.0 - u**5 / 10.0),
                A * R * (u**3 - u**4 / 2.0),
                A * (3.0 - 2.0 * u) * u * u,
            )

        s1, v1, a1 = ramp_up(tau)
        w = np.clip(tau - R, 0.0, H)
        sh = 0.15 * A * R * R + 0.5 * A * R * w + 0.5 * A * w * w
        vh = 0.5 * A * R + A * w
        m = np.clip(self._t_acc - tau, 0.0, R)  # mirror of the first ramp
        sm, vm, am = ramp_up(m)
        d_acc = 0.5 * V * self._t_acc
        s3, v3, a3 = d_acc - (V * m - sm), V - vm, am
        first, second = tau <= R, tau <= R + H
        s = np.where(first, s1, np.where(second, sh, s3))
        v = np.where(first, v1, np.where(second, vh, v3))
        a = np.where(first, a1, np.where(second, A, a3))
        return s, v, a

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s, ṡ, s̈) at sampled times 0 ≤ t ≤ steps·period (time-scaled)."""
        c = self.scale
        t_acc = self._t_acc
        total = 2.0 * t_acc + self.cruise
        tau = np.clip(c * t, 0.0, total)
        sa, va, aa = self._run_up(np.minimum(tau, t_acc))
        sd, vd, ad = self._run_up(np.minimum(total - tau, t_acc))
        sc = 0.5 * self.speed * t_acc + self.speed * (tau - t_acc)
        acc_phase, dec_phase = tau <= t_acc, tau >= t_acc + self.cruise
        s = np.where(acc_phase, sa, np.where(dec_phase, self.length - sd, sc))
        v = np.where(acc_phase, va, np.where(dec_phase, vd, self.speed))
        a = np.where(acc_phase, aa, np.where(dec_phase, -ad, 0.0))
        return s, c * v, c * c * a


# --------------------------------------------------------------------------------------------
# sampled trajectory


def _frozen_array(x: Any, shape_tail: tuple[int, ...], name: str) -> np.ndarray:
    a = np.array(x, dtype=float)
    if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail:
        raise TrajectoryError(f"{name} must have shape (N, {', '.join(map(str, shape_tail))}), got {a.shape}")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Trajectory sampled at ``period``: sample k at ``t[k] = k·period``.

    Arrays (read-only): ``t`` (N,), path coordinate ``s``/``s_dot``/``s_ddot`` (N,), ``position``,
    ``velocity``, ``acceleration`` (N, 2). ``hold_start_index`` is the first sample of the final
    rest on the end point. Build with :meth:`from_path`.
    """

    period: float
    t: np.ndarray
    s: np.ndarray
    s_dot: np.ndarray
    s_ddot: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    hold_start_index: int
    path: ToolPath | None = None
    limits: MotionLimits | None = None
    _samples: list[Sample] = field(init=False, repr=False)
    _n: int = field(init=False, repr=False)
    _closed: bool = field(init=False, repr=False)

    def __post_init__(self) -> None:
        n = len(self.t)
        for name in ("t", "s", "s_dot", "s_ddot"):
            object.__setattr__(self, name, _frozen_array(getattr(self, name), (), name))
        for name in ("position", "velocity", "acceleration"):
            object.__setattr__(self, name, _frozen_array(getattr(self, name), (2,), name))
        names = ("s", "s_dot", "s_ddot", "position", "velocity", "acceleration")
        if n < 1 or any(len(getattr(self, f)) != n for f in names):
            raise TrajectoryError("trajectory arrays must be non-empty and of equal length")
        pos, vel, acc = self.position.tolist(), self.velocity.tolist(), self.acceleration.tolist()
        samples = [(tuple(p), tuple(v), tuple(a)) for p, v, a in zip(pos, vel, acc, strict=True)]
        at_rest = all(abs(c) < 1e-12 for c in (*vel[0], *acc[0], *vel[-1], *acc[-1]))
        gap = math.hypot(pos[-1][0] - pos[0][0], pos[-1][1] - pos[0][1])
        object.__setattr__(self, "_samples", samples)
        object.__setattr__(self, "_n", n)
        object.__setattr__(self, "_closed", at_rest and gap < JUNCTION_GAP_TOLERANCE)

    @classmethod
    def from_path(
        cls, path: ToolPath, limits: MotionLimits | None = None, period: float = 0.002
    ) -> Trajectory:
        """Time-parametrise ``path`` within ``limits`` and sample it every ``period`` s."""
        limits = MotionLimits() if limits is None else limits
        period = _number(period, "period")
        if period <= 0.0:
            raise TrajectoryError(f"period must be > 0 s, got {period!r}")
        s_parts, v_parts, a_parts = [], [], []
        s0 = 0.0
        for n_piece, (first, last) in enumerate(path.pieces()):
            segs = path.segments[first:last]
            length = sum(seg.length for seg in segs)
            v_max = limits.peak_speed
            for seg in segs:
                if isinstance(seg, ArcSegment):
                    v_arc = math.sqrt(limits.peak_normal_acceleration * seg.radius)
                    if v_arc < v_max * (1.0 - 1e-12):
                        v_max = v_arc
            prof = _RestToRest.plan(length, v_max, limits.peak_acceleration, limits.ramp_time, period)
            k_local = np.arange(0 if n_piece == 0 else 1, prof.steps + 1)  # local 0 = previous piece's end
            s, v, a = prof.evaluate(k_local * period)
            s_parts.append(s0 + s)
            v_parts.append(v)
            a_parts.append(a)
            s0 += length
        s = np.concatenate(s_parts)
        s[-1] = path.length
        hold_start = len(s) - 1
        n_hold = round(limits.hold / period)
        s = np.concatenate((s, np.full(n_hold, path.length)))
        sd = np.concatenate((*v_parts, np.zeros(n_hold)))
        sdd = np.concatenate((*a_parts, np.zeros(n_hold)))
        pos, tan, kap = path.evaluate(s)
        pos[hold_start:] = pos[hold_start]
        normal = np.column_stack((-tan[:, 1], tan[:, 0]))
        vel = sd[:, None] * tan
        acc = sdd[:, None] * tan + (sd * sd * kap)[:, None] * normal
        t = np.arange(len(s)) * period
        return cls(period, t, s, sd, sdd, pos, vel, acc, hold_start, path, limits)

    def __repr__(self) -> str:
        name = f" {self.path.name!r}" if self.path is not None and self.path.name else ""
        return (
            f"<Trajectory{name}: {self._n} samples at {self.period:g} s, motion {self.motion_duration:.4g} s "
            f"+ hold {self.duration - self.motion_duration:.4g} s>"
        )

    # -- sizes -------------------------------------------------------------------------------

    @property
    def n_samples(self) -> int:
        """Number of samples N."""
        return self._n

    @property
    def duration(self) -> float:
        """Time of the last sample, t[N−1] = (N−1)·period (s); motion plus hold."""
        return float(self.t[-1])

    @property
    def motion_duration(self) -> float:
        """Time at which the motion reaches the end point and the hold starts (s)."""
        return float(self.t[self.hold_start_index])

    @property
    def is_closed(self) -> bool:
        """True if it ends where it starts, at rest at both ends: safe to repeat."""
        return self._closed

    # -- per-period access (hot path) ---------------------------------------------------------

    def sample(self, k: int) -> Sample:
        """(x, ẋ, ẍ) of sample k as float tuples; k ≥ N gives the final (held) sample."""
        if k < 0:
            raise IndexError(f"sample index must be >= 0, got {k}")
        return self._samples[k] if k < self._n else self._samples[-1]

    def sample_wrapped(self, k: int) -> Sample:
        """Sample ``k mod N`` for repeated runs (lap = N periods); needs :attr:`is_closed`."""
        if not self._closed:
            raise TrajectoryError(
                "cannot wrap a trajectory that does not end at rest on its start point "
                "(the reference would jump); close the path or run it once"
            )
        return self._samples[k % self._n]

    def preview(self, k: int, horizon: int) -> np.ndarray:
        """Desired positions of samples k+1 … k+horizon, (horizon, 2), read-only; clamped at the end."""
        if k < 0 or horizon < 1:
            raise IndexError(f"need k >= 0 and horizon >= 1, got k={k}, horizon={horizon}")
        stop = k + 1 + horizon
        if stop <= self._n:
            return self.position[k + 1 : stop]
        out = self.position[np.minimum(np.arange(k + 1, stop), self._n - 1)]
        out.setflags(write=False)
        return out

    def table(self) -> tuple[np.ndarray, int]:
        """The positions (N, 2) and where the reference ends (N: the last sample held after it), for
        the C firmware, which reads a table instead of calling `sample` (laws/base.Reference)."""
        return self.position, self._n

    def preview_wrapped(self, k: int, horizon: int) -> np.ndarray:
        """Like :meth:`preview` but continuing into the next lap (indices mod N); needs :attr:`is_closed`."""
        if not self._closed:
            raise TrajectoryError("cannot wrap a trajectory that does not end at rest on its start point")
        if horizon < 1:
            raise IndexError(f"need horizon >= 1, got {horizon}")
        k %= self._n
        if k + 1 + horizon <= self._n:
            return self.position[k + 1 : k + 1 + horizon]
        out = self.position[np.arange(k + 1, k + 1 + horizon) % self._n]
        out.setflags(write=False)
        return out

    def repeated(self, n: int) -> Trajectory:
        """``n`` laps back to back (each with its hold); needs :attr:`is_closed`. ``s`` restarts per lap."""
        if n < 1:
            raise TrajectoryError(f"repeat count must be >= 1, got {n}")
        if not self._closed and n > 1:
            raise TrajectoryError("cannot repeat a trajectory that does not end at rest on its start point")

        def tile(a: np.ndarray) -> np.ndarray:
            return np.tile(a, (n, 1)) if a.ndim == 2 else np.tile(a, n)

        return Trajectory(
            self.period,
            np.arange(n * self._n) * self.period,
            tile(self.s),
            tile(self.s_dot),
            tile(self.s_ddot),
            tile(self.position),
            tile(self.velocity),
            tile(self.acceleration),
            (n - 1) * self._n + self.hold_start_index,
            self.path,
            self.limits,
        )


# --------------------------------------------------------------------------------------------
# TOML


_KEYS = {
    "line": {"required": ("type", "start", "end"), "optional": ("stop_at_end",)},
    "arc": {"required": ("type", "start", "center"), "optional": ("sweep", "sweep_deg", "stop_at_end")},
}
_TOP_KEYS = ("description", "name", "segment")


def _segment_from_table(table: Mapping[str, Any]) -> tuple[Segment, bool]:
    if "type" not in table:
        raise TrajectoryError(f"missing key 'type'; valid types: {', '.join(map(repr, sorted(_KEYS)))}")
    kind = table["type"]
    if kind not in _KEYS:
        raise TrajectoryError(f"unknown type {kind!r}; valid types: {', '.join(map(repr, sorted(_KEYS)))}")
    spec = _KEYS[kind]
    valid = (*spec["required"], *spec["optional"])
    for key in table:
        if key not in valid:
            raise TrajectoryError(
                f"unknown key {key!r} for type {kind!r}; valid keys: {', '.join(sorted(valid))}"
            )
    for key in spec["required"]:
        if key not in table:
            raise TrajectoryError(
                f"missing key {key!r} for type {kind!r}; required keys: {', '.join(spec['required'])}"
            )
    stop = table.get("stop_at_end", False)
    if not isinstance(stop, bool):
        raise TrajectoryError(f"'stop_at_end' must be true or false, got {stop!r}")
    if kind == "line":
        return LineSegment(_vec2(table["start"], "'start'"), _vec2(table["end"], "'end'")), stop
    has_rad, has_deg = "sweep" in table, "sweep_deg" in table
    if has_rad == has_deg:
        raise TrajectoryError(
            "an arc needs exactly one of 'sweep' (rad) or 'sweep_deg' (degrees), signed, ccw positive; "
            + ("got both" if has_rad else "got neither")
        )
    if has_rad:
        sweep = _number(table["sweep"], "'sweep'")
    else:
        sweep = math.radians(_number(table["sweep_deg"], "'sweep_deg'"))
    if sweep == 0.0 or abs(sweep) > 2.0 * math.pi + 1e-12:
        key = "sweep" if has_rad else "sweep_deg"
        raise TrajectoryError(f"{key!r} must be nonzero and at most one full turn, got {table[key]!r}")
    start, center = _vec2(table["start"], "'start'"), _vec2(table["center"], "'center'")
    return ArcSegment.from_start(start, center, sweep), stop


def load_path(
    source: str | os.PathLike[str] | Mapping[str, Any], *, workspace_half_width: float = WORKSPACE_HALF_WIDTH
) -> ToolPath:
    """The path from a TOML file (or its parsed dict): a list of ``[[segment]]`` tables.

    ``type = "line"``: ``start``, ``end``. ``type = "arc"``: ``start``, ``center`` and exactly one
    of ``sweep`` (rad) / ``sweep_deg``, signed, ccw positive. Optional on both: ``stop_at_end``.
    Optional top-level ``name``, ``description``. Raises :class:`TrajectoryError` naming the
    segment and the offending key, or the junction, or the point that leaves the workspace.
    """
    if isinstance(source, Mapping):
        data, where = source, "path"
    else:
        where = os.fspath(source)
        try:
            with open(where, "rb") as f:
                data = tomllib.load(f)
        except OSError as exc:
            raise TrajectoryError(f"cannot read path file {where}: {exc.strerror or exc}") from exc
        except tomllib.TOMLDecodeError as exc:
            raise TrajectoryError(f"{where}: not valid TOML: {exc}") from exc
    for key in data:
        if key not in _TOP_KEYS:
            valid = ", ".join(_TOP_KEYS)
            raise TrajectoryError(f"{where}: unknown top-level key {key!r}; valid keys: {valid}")
    for key in ("name", "description"):
        if key in data and not isinstance(data[key], str):
            raise TrajectoryError(f"{where}: {key!r} must be a string, got {data[key]!r}")
    tables = data.get("segment")
    if not isinstance(tables, list) or not tables:
        raise TrajectoryError(
            f"{where}: no segments; give a list of [[segment]] tables (type = 'line' or 'arc')"
        )
    segments: list[Segment] = []
    stops: list[int] = []
    for i, table in enumerate(tables):
        if not isinstance(table, Mapping):
            raise TrajectoryError(f"{where}: {_label(i)}: must be a table, got {table!r}")
        try:
            seg, stop = _segment_from_table(table)
        except TrajectoryError as exc:
            kind = table.get("type")
            label = _label(i, kind if kind in _KEYS else None)
            raise TrajectoryError(f"{where}: {label}: {exc}") from None
        segments.append(seg)
        if stop and i < len(tables) - 1:
            stops.append(i)
    try:
        path = ToolPath(tuple(segments), tuple(stops), name=str(data.get("name", "")))
        path.check_workspace(workspace_half_width)
    except TrajectoryError as exc:
        raise TrajectoryError(f"{where}: {exc}") from None
    return path


def check_start(path: ToolPath, where: str = "path", start: Sequence[float] = TOOL_START) -> None:
    """Refuse a path that does not begin where the tool is (``start``, m): the first reference
    sample would be a step the drives can only answer saturated. No approach is planned: the
    message says which segment to put first."""
    (x0, y0), (sx, sy) = path.start, start
    gap = math.hypot(x0 - sx, y0 - sy)
    if gap > START_TOLERANCE:
        raise TrajectoryError(
            f"{where}: the path starts at {_fmt(path.start)} m, {gap * 1e3:.3g} mm from where the tool "
            f"is when a run starts, {_fmt(start)} m; begin it there, e.g. with a first segment "
            f'type = "line", start = [{sx:g}, {sy:g}], end = [{x0:g}, {y0:g}], stop_at_end = true'
        )


def reference_path(*, workspace_half_width: float = WORKSPACE_HALF_WIDTH) -> ToolPath:
    """The shipped reference path (``redpar_hil/data/reference_path.toml``)."""
    ref = resources.files("redpar_hil").joinpath("data", "reference_path.toml")
    with resources.as_file(ref) as p:
        return load_path(p, workspace_half_width=workspace_half_width)


def reference_trajectory(period: float = 0.002, limits: MotionLimits | None = None) -> Trajectory:
    """The reference trajectory (DESIGN.md §3) sampled every ``period`` s."""
    return Trajectory.from_path(reference_path(), limits, period)
