"""Reference trajectory: path geometry, time law, sampling, preview, and path validation.

Checks are made against independent computations wherever possible: the rectangle's length in
closed form and as a dense polyline, velocities and accelerations against central finite
differences of the sampled positions and velocities (tolerances from the Taylor remainders, see
``_fd_tolerances``), the tangential acceleration from the change of the speed |v|.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from redpar_hil.trajectory import (
    ArcSegment,
    LineSegment,
    MotionLimits,
    ToolPath,
    Trajectory,
    TrajectoryError,
    load_path,
    reference_path,
    reference_trajectory,
)

TS = 0.002
V_MAX, A_MAX, HOLD = 0.2, 2.0, 1.0
HALF_PI = 0.5 * math.pi


@pytest.fixture(scope="module")
def ref() -> Trajectory:
    return reference_trajectory(TS)


def _line(start, end, **extra):
    return {"type": "line", "start": list(start), "end": list(end), **extra}


def _arc(start, center, sweep_deg, **extra):
    return {"type": "arc", "start": list(start), "center": list(center), "sweep_deg": sweep_deg, **extra}


def _errmsg(source, **kw) -> str:
    with pytest.raises(TrajectoryError) as info:
        load_path(source, **kw)
    return str(info.value)


# ---------------------------------------------------------------------------------------------
# path geometry


def test_reference_path_geometry_and_length():
    path = reference_path()
    # independent closed form: straight parts 0.03 + 0.03 (lead in/out) + 2 x 0.03 (bottom halves)
    # + 2 x 0.06 (sides) + 0.10 (top); six quarter arcs of radius 0.02
    expected = 0.03 + 0.03 + 2 * 0.03 + 2 * 0.06 + 0.10 + 6 * (HALF_PI * 0.02)
    assert path.length == pytest.approx(expected, abs=1e-12)
    assert path.length == pytest.approx(sum(seg.length for seg in path.segments), abs=1e-15)
    # dense polyline (chord error of an arc is r*dtheta^3/24 per chord: ~1e-9 m in total here)
    s = np.linspace(0.0, path.length, 40001)
    pts = np.array([path.point(float(si)) for si in s])
    assert np.hypot(*np.diff(pts, axis=0).T).sum() == pytest.approx(path.length, abs=1e-7)
    # both ends on the origin, and the path never leaves |x|, |y| <= 0.08 (extremes 0.07 / 0.05)
    assert path.start == (0.0, 0.0)
    assert path.end == (0.0, 0.0)
    assert path.is_closed
    assert np.abs(pts[:, 0]).max() == pytest.approx(0.07, abs=1e-12)
    assert np.abs(pts[:, 1]).max() == pytest.approx(0.05, abs=1e-12)
    assert np.abs(pts).max() <= 0.08
    # the corners of the drawing, in order
    corners = [
        (0, 0), (0, -0.03), (0.02, -0.05), (0.05, -0.05), (0.07, -0.03), (0.07, 0.03), (0.05, 0.05),
        (-0.05, 0.05), (-0.07, 0.03), (-0.07, -0.03), (-0.05, -0.05), (-0.02, -0.05), (0, -0.03),
    ]  # fmt: skip
    got = [seg.point(0.0) for seg in path.segments]
    np.testing.assert_allclose(got, corners, atol=1e-12)
    # once around counter-clockwise: the tangent turns by +2*pi in total (+pi/2 in each arc, the
    # lead-in turns left by 90 degrees, the lead-out by another 90 degrees)
    turn = sum(seg.sweep for seg in path.segments if isinstance(seg, ArcSegment))
    assert turn == pytest.approx(6 * HALF_PI)


def test_reference_toml_matches_hand_built_path():
    """The data file equals the path written with the centre/radius/start-angle constructor."""
    r = 0.02
    segs = [
        LineSegment((0, 0), (0, -0.03)),
        ArcSegment((0.02, -0.03), r, math.pi, HALF_PI),
        LineSegment((0.02, -0.05), (0.05, -0.05)),
        ArcSegment((0.05, -0.03), r, -HALF_PI, HALF_PI),
        LineSegment((0.07, -0.03), (0.07, 0.03)),
        ArcSegment((0.05, 0.03), r, 0.0, HALF_PI),
        LineSegment((0.05, 0.05), (-0.05, 0.05)),
        ArcSegment((-0.05, 0.03), r, HALF_PI, HALF_PI),
        LineSegment((-0.07, 0.03), (-0.07, -0.03)),
        ArcSegment((-0.05, -0.03), r, math.pi, HALF_PI),
        LineSegment((-0.05, -0.05), (-0.02, -0.05)),
        ArcSegment((-0.02, -0.03), r, -HALF_PI, HALF_PI),
        LineSegment((0, -0.03), (0, 0)),
    ]
    hand = ToolPath(segs)
    shipped = reference_path()
    assert shipped.stop_at_junction == ()
    for s in np.linspace(0.0, hand.length, 997):
        assert shipped.point(float(s)) == pytest.approx(hand.point(float(s)), abs=1e-12)
        assert shipped.tangent(float(s)) == pytest.approx(hand.tangent(float(s)), abs=1e-9)


def test_tangent_and_curvature_match_finite_differences_of_points():
    path = reference_path()
    h = 1e-6
    for s in np.linspace(2 * h, path.length - 2 * h, 301):
        s = float(s)
        p0, p1 = np.array(path.point(s - h)), np.array(path.point(s + h))
        t = np.array(path.tangent(s))
        np.testing.assert_allclose((p1 - p0) / (2 * h), t, atol=1e-6)
        assert np.hypot(*t) == pytest.approx(1.0, abs=1e-12)
    # curvature: +1/r inside each (ccw) arc, 0 on lines; checked mid-segment against the turn rate
    for seg in path.segments:
        mid = seg.length / 2
        ta, tb = np.array(seg.tangent(mid - h)), np.array(seg.tangent(mid + h))
        rate = (ta[0] * tb[1] - ta[1] * tb[0]) / (2 * h)
        assert seg.curvature(mid) == pytest.approx(rate, abs=1e-3)
        assert seg.curvature(mid) == pytest.approx(50.0 if isinstance(seg, ArcSegment) else 0.0)


def test_vectorised_evaluate_equals_scalar_queries():
    path = reference_path()
    s = np.concatenate((np.linspace(0, path.length, 501), np.array(path.junctions)))
    pos, tan, kap = path.evaluate(s)
    for k, sk in enumerate(s):
        assert tuple(pos[k]) == pytest.approx(path.point(float(sk)), abs=1e-15)
        assert tuple(tan[k]) == pytest.approx(path.tangent(float(sk)), abs=1e-15)
        assert kap[k] == path.curvature(float(sk))


def test_clockwise_arc():
    arc = ArcSegment.from_start((0.01, 0.0), (0.0, 0.0), -HALF_PI)  # cw quarter from +x to -y
    assert arc.radius == pytest.approx(0.01)
    assert arc.point(arc.length) == pytest.approx((0.0, -0.01), abs=1e-15)
    assert arc.tangent(0.0) == pytest.approx((0.0, -1.0), abs=1e-15)
    assert arc.curvature(0.0) == pytest.approx(-100.0)
    with pytest.raises(TrajectoryError, match="outside"):
        arc.point(arc.length + 1e-6)


# ---------------------------------------------------------------------------------------------
# time law of the reference trajectory


def test_sampling_grid_and_sizes(ref):
    n = ref.n_samples
    assert ref.t.shape == (n,) and ref.position.shape == ref.velocity.shape == ref.acceleration.shape == (
        n,
        2,
    )
    np.testing.assert_allclose(ref.t, np.arange(n) * TS, rtol=0, atol=1e-12)
    assert ref.duration == pytest.approx((n - 1) * TS)
    assert ref.period == TS
    # the positions lie on the path at the sampled path coordinate
    for k in range(0, n, 7):
        assert tuple(ref.position[k]) == pytest.approx(ref.path.point(float(ref.s[k])), abs=1e-15)


def test_starts_and_ends_at_rest_on_the_origin_and_holds_one_second(ref):
    assert tuple(ref.position[0]) == (0.0, 0.0)
    assert tuple(ref.position[-1]) == (0.0, 0.0)
    for arr in (ref.velocity, ref.acceleration):
        assert np.all(arr[0] == 0.0) and np.all(arr[-1] == 0.0)
    # the hold: find the trailing run of samples sitting exactly on the final point, at rest
    still = np.all(ref.position == ref.position[-1], axis=1)
    still &= np.all(ref.velocity == 0.0, axis=1) & np.all(ref.acceleration == 0.0, axis=1)
    first_still = len(still) - np.argmin(still[::-1]) if not still.all() else 0
    assert first_still == ref.hold_start_index
    assert ref.t[-1] - ref.t[first_still] == pytest.approx(HOLD, abs=1e-9)
    assert np.hypot(*ref.velocity[first_still - 1]) > 0.0  # still moving one period earlier
    assert ref.motion_duration == pytest.approx(ref.t[first_still])


def test_speed_and_acceleration_limits(ref):
    speed = np.hypot(*ref.velocity.T)
    assert speed.max() <= V_MAX + 1e-12
    assert speed.max() >= 0.19
    # tangential acceleration, independently: the rate of change of |v|
    dspeed = np.diff(speed) / TS
    assert np.abs(dspeed).max() <= A_MAX + 1e-9
    assert np.abs(dspeed).max() >= 0.95 * A_MAX  # the limit is actually used
    moving = speed > 1e-9
    a_tan = np.einsum("ij,ij->i", ref.acceleration[moving], ref.velocity[moving]) / speed[moving]
    assert np.abs(a_tan).max() <= A_MAX + 1e-9
    # total Cartesian acceleration (tangential + centripetal v^2/r = 2 m/s^2 in the arcs)
    assert np.hypot(*ref.acceleration.T).max() <= 3.0
    # velocity is continuous (bounded by a_max per period), so is the tangential acceleration
    # (bounded by the peak jerk 1.5 a_max / ramp_time per period)
    assert np.hypot(*np.diff(ref.velocity, axis=0).T).max() <= 3.0 * TS
    jerk = 1.5 * A_MAX / ref.limits.ramp_time
    assert np.abs(np.diff(dspeed)).max() <= jerk * TS * 1.01


def _curvature_jump_samples(traj: Trajectory) -> np.ndarray:
    """Indices k whose stencil [k-1, k+1] contains a junction where the curvature changes."""
    path = traj.path
    jumps = [
        s_j
        for j, s_j in enumerate(path.junctions)
        if path.segments[j].curvature(path.segments[j].length) != path.segments[j + 1].curvature(0.0)
    ]
    bad = np.zeros(traj.n_samples, dtype=bool)
    for s_j in jumps:
        lo, hi = np.r_[traj.s[0], traj.s[:-1]], np.r_[traj.s[1:], traj.s[-1]]
        bad |= (lo <= s_j) & (s_j <= hi)
    return bad


def _fd_tolerances(traj: Trajectory) -> tuple[float, float, float]:
    """Bounds on the central-difference errors, from Taylor's remainder (h = Ts).

    (x[k+1] - x[k-1]) / 2h - v[k] is at most h²/6 · max|x'''|, and likewise for v with max|x''''|.
    On a path of curvature κ with path speed ṡ: x''' = (s''' - ṡ³κ²) T + 3ṡs̈κ N and
    x'''' = (s'''' - 6ṡ²s̈κ²) T + (4ṡs'''κ + 3s̈²κ - ṡ⁴κ³) N; the smoothstep ramps give
    |s'''| <= 1.5 a/R and |s''''| <= 6 a/R² (R = ramp time). Across a curvature jump Δκ the
    acceleration jumps by ṡ²Δκ, which adds up to ṡ²Δκ·h/4 to the velocity difference.
    """
    lim, h = traj.limits, traj.period
    v, a, r = lim.peak_speed, lim.peak_acceleration, lim.ramp_time
    kappa = max((abs(seg.curvature(0.0)) for seg in traj.path.segments), default=0.0)
    j3 = 1.5 * a / r + v**3 * kappa**2 + 3 * v * a * kappa
    j4 = 6 * a / r**2 + 6 * v**2 * a * kappa**2 + 4 * v * (1.5 * a / r) * kappa + 3 * a**2 * kappa
    j4 += v**4 * kappa**3
    tol_v = h * h / 6 * j3
    tol_a = h * h / 6 * j4
    tol_v_jump = tol_v + v * v * 2 * kappa * h / 4
    return tol_v, tol_a, tol_v_jump


def _check_finite_differences(traj: Trajectory) -> None:
    h = traj.period
    tol_v, tol_a, tol_v_jump = _fd_tolerances(traj)
    x, v, a = traj.position, traj.velocity, traj.acceleration
    dx = (x[2:] - x[:-2]) / (2 * h)
    dv = (v[2:] - v[:-2]) / (2 * h)
    jump = _curvature_jump_samples(traj)[1:-1]
    err_v = np.hypot(*(dx - v[1:-1]).T)
    err_a = np.hypot(*(dv - a[1:-1]).T)
    assert err_v[~jump].max() <= tol_v, (err_v[~jump].max(), tol_v)
    assert err_v.max() <= tol_v_jump, (err_v.max(), tol_v_jump)
    assert err_a[~jump].max() <= tol_a, (err_a[~jump].max(), tol_a)
    # at the curvature jumps only the normal component jumps: the tangential one (d|v|/dt) is smooth
    speed = np.hypot(*v.T)
    moving = speed[1:-1] > 1e-9
    a_tan = np.einsum("ij,ij->i", a[1:-1][moving], v[1:-1][moving]) / speed[1:-1][moving]
    dspeed = ((speed[2:] - speed[:-2]) / (2 * h))[moving]
    tol_t = h * h / 6 * 6 * traj.limits.peak_acceleration / traj.limits.ramp_time**2
    assert np.abs(dspeed - a_tan).max() <= tol_t


def test_position_velocity_acceleration_are_consistent(ref):
    tol_v, tol_a, _ = _fd_tolerances(ref)
    # the tolerances are far below the signal (0.2 m/s, 2 m/s^2): a wrong derivative cannot pass
    assert tol_v < 1e-3 * V_MAX and tol_a < 5e-3 * A_MAX
    _check_finite_differences(ref)
    # the acceleration does jump where a line meets an arc (normal part v^2/r appears at once)
    jumps = _curvature_jump_samples(ref)
    assert 12 <= jumps.sum() <= 3 * 12  # 12 line/arc junctions, at most 3 stencils each
    assert np.hypot(*np.diff(ref.acceleration, axis=0).T).max() > 1.5


def test_other_periods_still_meet_the_limits():
    for ts in (0.001, 0.005):
        traj = reference_trajectory(ts)
        speed = np.hypot(*traj.velocity.T)
        assert 0.19 <= speed.max() <= V_MAX + 1e-12
        assert traj.t[-1] - traj.t[traj.hold_start_index] == pytest.approx(HOLD, abs=1e-9)
        _check_finite_differences(traj)


# ---------------------------------------------------------------------------------------------
# hot-path access


def test_sample_returns_plain_float_tuples(ref):
    for k in (0, 1, 500, ref.n_samples - 1):
        x, xd, xdd = ref.sample(k)
        for vec, arr in ((x, ref.position), (xd, ref.velocity), (xdd, ref.acceleration)):
            assert type(vec) is tuple and len(vec) == 2
            assert all(type(c) is float for c in vec)
            assert vec == tuple(arr[k])
    assert ref.sample(ref.n_samples + 1000) == ref.sample(ref.n_samples - 1)  # past the end: hold
    with pytest.raises(IndexError):
        ref.sample(-1)


def test_preview_equals_slices_and_clamps_at_the_end(ref):
    n = ref.n_samples
    for k in (0, 100, n - 21):
        w = ref.preview(k, 20)
        assert w.shape == (20, 2)
        np.testing.assert_array_equal(w, ref.position[k + 1 : k + 21])
    w = ref.preview(n - 5, 20)
    np.testing.assert_array_equal(w[:4], ref.position[n - 4 :])
    np.testing.assert_array_equal(w[4:], np.repeat(ref.position[-1:], 16, axis=0))
    np.testing.assert_array_equal(ref.preview(n + 50, 3), np.repeat(ref.position[-1:], 3, axis=0))
    with pytest.raises(ValueError):
        w[0, 0] = 1.0  # read-only: cannot corrupt the reference
    with pytest.raises(IndexError):
        ref.preview(0, 0)


def test_wrapping_and_repetition(ref):
    n = ref.n_samples
    assert ref.is_closed
    for k in (0, 3, n - 1):
        assert ref.sample_wrapped(k) == ref.sample(k)
        assert ref.sample_wrapped(k + 2 * n) == ref.sample(k)
    w = ref.preview_wrapped(n - 3, 5)
    np.testing.assert_array_equal(w, np.vstack((ref.position[n - 2 :], ref.position[:3])))
    rep = ref.repeated(3)
    assert rep.n_samples == 3 * n
    np.testing.assert_allclose(rep.t, np.arange(3 * n) * TS, atol=1e-12)
    for k in (0, n - 1, n, 2 * n + 17):
        assert rep.sample(k) == ref.sample_wrapped(k)
    assert rep.hold_start_index == 2 * n + ref.hold_start_index
    # the lap boundary is as smooth as the rest (at rest at the origin on both sides)
    step = np.hypot(*np.diff(rep.position, axis=0).T)
    assert step.max() <= V_MAX * TS + 1e-15


def test_open_path_refuses_to_wrap():
    traj = Trajectory.from_path(ToolPath([LineSegment((0, 0), (0.01, 0))]), period=TS)
    assert not traj.is_closed
    with pytest.raises(TrajectoryError, match="start point"):
        traj.sample_wrapped(0)
    with pytest.raises(TrajectoryError):
        traj.repeated(2)
    assert traj.repeated(1).n_samples == traj.n_samples


# ---------------------------------------------------------------------------------------------
# other paths: short pieces, stops, tight arcs


@settings(max_examples=25, deadline=None)
@given(
    length=st.floats(1e-4, 0.1),
    angle=st.floats(-math.pi, math.pi),
    ts=st.sampled_from([0.001, 0.002, 0.004]),
)
def test_single_line_rest_to_rest(length, angle, ts):
    end = (length * math.cos(angle), length * math.sin(angle))
    traj = Trajectory.from_path(ToolPath([LineSegment((0.0, 0.0), end)]), period=ts)
    speed = np.hypot(*traj.velocity.T)
    assert speed.max() <= V_MAX + 1e-12
    assert np.abs(np.diff(speed) / ts).max() <= A_MAX + 1e-9
    assert tuple(traj.position[-1]) == pytest.approx(end, abs=1e-15)
    assert speed[0] == 0.0 and speed[traj.hold_start_index] == 0.0
    # travelled distance = path length (integrating the speed, trapezoidal; exact to O(h^2))
    travelled = float(np.sum(0.5 * (speed[1:] + speed[:-1])) * ts)
    assert travelled == pytest.approx(length, rel=1e-3, abs=1e-9)
    _check_finite_differences(traj)


def test_short_path_does_not_reach_peak_speed():
    traj = Trajectory.from_path(ToolPath([LineSegment((0, 0), (0.005, 0))]), period=TS)
    speed = np.hypot(*traj.velocity.T)
    assert 0.0 < speed.max() < V_MAX
    _check_finite_differences(traj)


def _square_with_stops() -> dict:
    return {
        "segment": [
            _line((0, 0), (0.04, 0), stop_at_end=True),
            _line((0.04, 0), (0.04, 0.04), stop_at_end=True),
            _line((0.04, 0.04), (0, 0.04), stop_at_end=True),
            _line((0, 0.04), (0, 0)),
        ]
    }


def test_corners_marked_as_stops_are_driven_through_rest():
    path = load_path(_square_with_stops())
    assert path.stop_at_junction == (0, 1, 2)
    traj = Trajectory.from_path(path, period=TS)
    for corner in ((0.04, 0.0), (0.04, 0.04), (0.0, 0.04)):
        at = np.flatnonzero(np.hypot(*(traj.position - corner).T) < 1e-12)
        assert at.size == 1, corner  # the corner is a sample (stops fall on the grid) ...
        assert np.all(traj.velocity[at[0]] == 0.0)  # ... where the robot is at rest
        assert np.all(traj.acceleration[at[0]] == 0.0)
    speed = np.hypot(*traj.velocity.T)
    assert 0.19 <= speed.max() <= V_MAX + 1e-12
    assert traj.is_closed
    _check_finite_differences(traj)


def test_tight_arc_lowers_speed_to_keep_acceleration_bounded():
    r = 0.005
    path = ToolPath(
        [
            LineSegment((0, 0), (0.03, 0)),
            ArcSegment((0.03, r), r, -HALF_PI, math.pi),
            LineSegment((0.03, 2 * r), (0, 2 * r)),
        ]
    )
    traj = Trajectory.from_path(path, period=TS)
    speed = np.hypot(*traj.velocity.T)
    assert speed.max() <= math.sqrt(2.0 * r) + 1e-12  # v^2/r <= 2 m/s^2
    assert np.hypot(*traj.acceleration.T).max() <= 3.0
    _check_finite_differences(traj)


def test_motion_limits_are_used_and_validated():
    slow = reference_trajectory(TS, MotionLimits(peak_speed=0.1, peak_acceleration=1.0, hold=0.5))
    speed = np.hypot(*slow.velocity.T)
    assert 0.099 <= speed.max() <= 0.1 + 1e-12
    assert slow.t[-1] - slow.t[slow.hold_start_index] == pytest.approx(0.5, abs=1e-9)
    for bad in ({"peak_speed": 0.0}, {"peak_acceleration": -1.0}, {"hold": -0.1}, {"ramp_time": 0.0}):
        with pytest.raises(TrajectoryError, match=next(iter(bad))):
            MotionLimits(**bad)
    with pytest.raises(TrajectoryError, match="period"):
        reference_trajectory(0.0)


# ---------------------------------------------------------------------------------------------
# loading and validation


def test_load_from_file_equals_dict(tmp_path: Path):
    text = """
name = "two"
[[segment]]
type = "line"
start = [0, 0]
end = [0.01, 0]
[[segment]]
type = "arc"
start = [0.01, 0]
center = [0.01, 0.01]
sweep = 1.5707963267948966
"""
    f = tmp_path / "p.toml"
    f.write_text(text)
    a = load_path(f)
    b = load_path({"name": "two", "segment": [_line((0, 0), (0.01, 0)), _arc((0.01, 0), (0.01, 0.01), 90)]})
    assert a.name == "two"
    assert a.length == pytest.approx(b.length) == pytest.approx(0.01 + HALF_PI * 0.01)
    assert a.end == pytest.approx(b.end, abs=1e-15)
    assert a.end == pytest.approx((0.02, 0.01), abs=1e-15)


def test_error_unknown_key():
    msg = _errmsg(
        {"segment": [_line((0, 0), (0, -0.01)), {**_arc((0, -0.01), (0.01, -0.01), 90), "centre": 1}]}
    )
    assert "segment[1]" in msg and "2nd" in msg
    assert "'centre'" in msg
    assert "center" in msg and "sweep_deg" in msg  # the valid keys are listed
    msg = _errmsg({"segments": []})
    assert "'segments'" in msg and "segment" in msg


def test_error_unknown_or_missing_type():
    msg = _errmsg({"segment": [{"type": "circle", "start": [0, 0]}]})
    assert "segment[0]" in msg and "'circle'" in msg and "'arc'" in msg and "'line'" in msg
    msg = _errmsg({"segment": [{"start": [0, 0], "end": [0.01, 0]}]})
    assert "missing key 'type'" in msg and "'line'" in msg


def test_error_missing_key():
    msg = _errmsg({"segment": [_line((0, 0), (0.01, 0)), {"type": "line", "start": [0.01, 0]}]})
    assert "segment[1]" in msg and "missing key 'end'" in msg and "start" in msg
    msg = _errmsg({"segment": [{"type": "arc", "start": [0, 0], "center": [0.01, 0]}]})
    assert "'sweep'" in msg and "'sweep_deg'" in msg and "neither" in msg
    msg = _errmsg({"segment": [{**_arc((0, 0), (0.01, 0), 90), "sweep": 1.0}]})
    assert "both" in msg
    assert "no segments" in _errmsg({"name": "empty"})


def test_error_bad_values():
    msg = _errmsg({"segment": [_line((0, 0), (0.01, "x"))]})
    assert "segment[0]" in msg and "'end'" in msg and "pair of numbers" in msg
    msg = _errmsg({"segment": [_line((0, 0), (0.01, 0, 0))]})
    assert "'end'" in msg
    msg = _errmsg({"segment": [_line((0, 0), (0.01, 0), stop_at_end="yes")]})
    assert "stop_at_end" in msg and "true or false" in msg
    msg = _errmsg({"segment": [_arc((0, 0), (0.01, 0), 0.0)]})
    assert "'sweep_deg'" in msg and "nonzero" in msg


def test_error_zero_or_negative_radius_and_zero_length():
    msg = _errmsg({"segment": [_line((0, 0), (0.01, 0)), _arc((0.01, 0), (0.01, 0), 90)]})
    assert "segment[1] (2nd, arc)" in msg and "radius" in msg and "> 0" in msg
    with pytest.raises(TrajectoryError, match=re.escape("radius must be > 0 m, got -0.01")):
        ArcSegment((0, 0), -0.01, 0.0, 1.0)
    with pytest.raises(TrajectoryError, match="radius"):
        ArcSegment((0, 0), 0.0, 0.0, 1.0)
    msg = _errmsg({"segment": [_line((0, 0), (0.01, 0)), _line((0.01, 0), (0.01, 0))]})
    assert "segment[1]" in msg and "zero length" in msg


def test_error_junction_gap():
    msg = _errmsg({"segment": [_line((0, 0), (0.01, 0)), _line((0.011, 0), (0.02, 0))]})
    assert "junction 0" in msg and "segment[0]" in msg and "segment[1]" in msg
    assert "gap of 0.001 m" in msg and "(0.01, 0)" in msg and "(0.011, 0)" in msg
    # within the 1e-9 m tolerance it is accepted
    load_path({"segment": [_line((0, 0), (0.01, 0)), _line((0.01 + 1e-10, 0), (0.02, 0))]})


def test_error_tangent_break_unless_stop():
    corner = [_line((0, 0), (0.01, 0)), _line((0.01, 0), (0.01, 0.01))]
    msg = _errmsg({"segment": corner})
    assert "junction 0" in msg and "tangent" in msg and "segment[0]" in msg and "segment[1]" in msg
    assert "1.57 rad" in msg and "90°" in msg and "stop_at_end" in msg
    # an arc that does not leave tangentially: wrong sweep sign on the lead-in
    msg = _errmsg({"segment": [_line((0, 0), (0, -0.03)), _arc((0, -0.03), (0.02, -0.03), -90)]})
    assert "tangent" in msg and "3.14 rad" in msg
    # marking the junction as a stop allows the corner
    corner[0]["stop_at_end"] = True
    assert load_path({"segment": corner}).stop_at_junction == (0,)
    with pytest.raises(TrajectoryError, match="stop_at_junction 5 out of range"):
        ToolPath([LineSegment((0, 0), (0.01, 0))], stop_at_junction=(5,))


def test_error_leaving_the_workspace():
    msg = _errmsg({"segment": [_line((0, 0), (0.09, 0))]})
    assert "segment[0]" in msg and "workspace" in msg and "0.08 m" in msg
    assert "(0.09, 0)" in msg and "|x| = 0.09 m" in msg and "0.01 m outside" in msg
    # an arc whose ends are inside but which bulges out in the middle (at angle 0 from its centre)
    ang = math.degrees(2 * math.atan2(0.03, 0.02))
    arc = _arc((0.07, -0.03), (0.05, 0.0), ang)
    msg = _errmsg({"segment": [arc]})
    bulge = 0.05 + math.hypot(0.02, 0.03)
    assert f"({bulge:.6g}, 0)" in msg and f"{bulge - 0.08:.3g} m outside" in msg
    # the half width is a parameter
    assert "0.01 m outside" in _errmsg({"segment": [_line((0, 0), (0, -0.07))]}, workspace_half_width=0.06)
    load_path({"segment": [_line((0, 0), (0.09, 0))]}, workspace_half_width=0.1)
    with pytest.raises(TrajectoryError, match="workspace"):
        reference_path(workspace_half_width=0.06)


def test_error_file_problems(tmp_path: Path):
    assert "cannot read path file" in _errmsg(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[[segment]\ntype = 'line'\n")
    msg = _errmsg(bad)
    assert "bad.toml" in msg and "not valid TOML" in msg
    assert issubclass(TrajectoryError, ValueError)


def test_lap_reference_equals_the_repeated_trajectory_without_copying_it() -> None:
    from redpar_hil.runners.session import LapReference

    traj = reference_trajectory()
    laps, n = 3, traj.n_samples
    tiled, lapped = traj.repeated(laps), LapReference(traj, laps)
    for k in [*range(0, 30), *range(n - 30, n + 30), *range(laps * n - 30, laps * n + 30)]:
        assert lapped.sample(k) == tiled.sample(k)
        for horizon in (1, 21):
            assert np.array_equal(lapped.preview(k, horizon), tiled.preview(k, horizon))
    endless = LapReference(traj)
    assert endless.sample(5 * n + 7) == traj.sample(7)
