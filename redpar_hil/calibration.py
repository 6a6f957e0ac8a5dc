"""Kinematic calibration of the inaccurate robot from its own redundant encoders (docs/CALIBRATION.md).

Four encoders for two degrees of freedom: at every pose the four arms must close on one tool point,
which gives two equations about the geometry per pose (implicit-loop self-calibration).  The tool
point of each pose is eliminated by the firmware's own forward kinematics (`Mechanism.forward`, a
least-squares fit over the arms, variable projection), so the residuals are exactly the loop-closure
misses the firmware sees; their derivatives come from `Mechanism.closure_jacobians`.

The parameters: the 16 of the geometry and, by default, the four encoder zero offsets (what each
encoder reads minus its arm's true angle; `identify(offsets=False)` takes them as zero).  Angles
do not change when the whole mechanism is moved or scaled, and with offsets a rotation of the
whole mechanism changes every angle by the same amount, which the offsets absorb: the encoders
alone cannot see the placement (x, y), the scale and - with offsets - the rotation of the
mechanism.  The identification reports them (singular values, the directions named) and keeps
them at the nominal values (the gauge: the estimate is the member of the family the encoders
cannot tell apart that differs from the nominal geometry only in seen directions); external
measurements of the tool point (a simulated laser tracker, from the true plant) fix them: one
point fixes the translation, two fix all four.

Pipeline: `calibration_run` (a lockstep run over the wire through a grid of stops, the encoder
counts as the controller decoded them from TPDO1) -> `measurements_from_recording` -> `identify`
-> `calibrated_config_text` (a run configuration with `[robot.calibrated]`).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from firmware_model.mechanism import (
    GEOMETRY_PARAMETERS,
    N_ARMS,
    Geometry,
    Mechanism,
    WorkspaceError,
    geometry_from_vector,
    geometry_vector,
)

from .config import ConfigError, read_toml
from .runners.recorder import RecorderError, load_recording, running_rows
from .settings import RunConfig

POSE_KINDS = ("grid", "path")
NULL_TOLERANCE = 1e-9  # singular values below this × the largest: directions the data cannot see


class CalibrationError(ValueError):
    """Calibration input that cannot be used (a recording without encoder rows, too few poses)."""


@dataclass(frozen=True)
class CalibrationPlan:
    """Where the calibration run goes and what it measures besides the encoders."""

    poses: str = "grid"  # "grid": stops on a grid; "path": rows along the configured trajectory
    grid: int = 7  # grid × grid stops
    extent: float = 0.9  # grid half width as a fraction of the workspace half width
    samples: int = 60  # "path": this many rows, evenly spaced over the run
    external: int = 6  # tool-point measurements (laser tracker) at this many of the poses
    tracker_sigma: float = 5e-6  # m, standard deviation per coordinate of the tracker
    tracker_seed: int | None = None  # None: the robot's inaccuracy seed

    def __post_init__(self) -> None:
        if self.poses not in POSE_KINDS:
            raise CalibrationError(f"poses {self.poses!r} is not one of {', '.join(POSE_KINDS)}")
        if not 2 <= self.grid <= 30:
            raise CalibrationError(f"grid {self.grid}: use 2 .. 30 stops per side")
        if not 0.0 < self.extent <= 1.0:
            raise CalibrationError(f"extent {self.extent}: must be in (0, 1] of the workspace half width")
        if not 4 <= self.samples <= 100000:
            raise CalibrationError(f"samples {self.samples}: use 4 .. 100000 rows")
        if self.external < 0:
            raise CalibrationError(f"external {self.external}: must be >= 0 points")
        if not 0.0 <= self.tracker_sigma <= 1e-3:
            raise CalibrationError(f"tracker sigma {self.tracker_sigma} m: must be in [0, 1e-3] m")


# ---------------------------------------------------------------------------- the calibration run
def grid_points(half_width: float, n: int, extent: float) -> list[tuple[float, float]]:
    """n × n stops over ±extent·half_width, row by row in serpentine order (short moves)."""
    h = extent * half_width
    xs = np.linspace(-h, h, n)
    points = []
    for j, y in enumerate(np.linspace(-h, h, n)):
        row = xs if j % 2 == 0 else xs[::-1]
        points.extend((float(x), float(y)) for x in row)
    return points


def grid_path_toml(points: list[tuple[float, float]], start: tuple[float, float] = (0.0, 0.0)) -> str:
    """A path file (redpar_hil.trajectory.load_path) of straight moves from `start` through every
    point, coming to rest at each."""
    lines = ['name = "calibration grid"', ""]
    prev = start
    for p in points:
        if math.dist(prev, p) < 1e-9:
            continue
        lines += [
            "[[segment]]",
            'type = "line"',
            f"start = [{prev[0]!r}, {prev[1]!r}]",
            f"end = [{p[0]!r}, {p[1]!r}]",
            "stop_at_end = true",
            "",
        ]
        prev = p
    return "\n".join(lines)


def _stop_rows(arrays: dict[str, np.ndarray], points: list[tuple[float, float]]) -> np.ndarray:
    """For each stop, the running row in which the desired point reached it (first time)."""
    running = np.flatnonzero(running_rows(arrays))
    x_des = arrays["x_des"][running]
    rows = []
    start = 0
    for p in points:
        d = np.hypot(x_des[start:, 0] - p[0], x_des[start:, 1] - p[1])
        hit = np.flatnonzero(d < 1e-9)
        if not len(hit):
            raise CalibrationError(f"the calibration run never reached the stop {p} (did it end early?)")
        start += int(hit[0])
        rows.append(int(running[start]))
    return np.array(rows, dtype=np.int64)


def _spread(points: np.ndarray, k: int) -> np.ndarray:
    """k indices of well spread points: farthest-point order from the one farthest out."""
    if k <= 0:
        return np.zeros(0, dtype=np.int64)
    chosen = [int(np.argmax(np.hypot(points[:, 0], points[:, 1])))]
    dist = np.hypot(*(points - points[chosen[0]]).T)
    while len(chosen) < min(k, len(points)):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.hypot(*(points - points[nxt]).T))
    return np.array(chosen, dtype=np.int64)


def tracker_measurements(
    x_true: np.ndarray, k: int, sigma: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """The simulated laser tracker: (pose indices, measured tool points) at k well spread poses,
    the true tool point plus N(0, sigma²) per coordinate (seeded)."""
    idx = _spread(x_true, k)
    rng = np.random.default_rng(seed)
    return idx, x_true[idx] + rng.normal(0.0, sigma, (len(idx), 2))


def calibration_run(cfg: RunConfig, plan: CalibrationPlan, out: Path) -> Path:
    """The calibration run over the wire (lockstep, the configured law on the firmware's current
    model): the robot visits the poses; the recording `out` gets, besides the usual columns, the
    pose rows (`cal_rows`) and the tracker's measurements (`ext_rows` into the poses, `ext_xy`)."""
    from .runners.run import RunOptions, run
    from .wire.bus import BusSettings

    half = cfg.robot.workspace_half_width
    with tempfile.TemporaryDirectory() as tmp:
        if plan.poses == "grid":
            points = grid_points(half, plan.grid, plan.extent)
            path_file = Path(tmp) / "calibration_path.toml"
            path_file.write_text(grid_path_toml(points))
            cfg = replace(cfg, trajectory=replace(cfg.trajectory, path=str(path_file), hold=0.1))
        rec = Path(tmp) / "run.npz"
        opts = RunOptions(mode="lockstep", record=rec, bus=BusSettings("virtual", f"calibrate-{os.getpid()}"))
        result = run(cfg, opts)
        if result.ended_by != "completed":
            raise CalibrationError(f"the calibration run did not complete: {result.ended_by}")
        arrays, meta = load_recording(rec)
    rows = _stop_rows(arrays, points) if plan.poses == "grid" else _even_rows(arrays, plan.samples)
    seed = cfg.robot.inaccuracy.seed if plan.tracker_seed is None else plan.tracker_seed
    ext_rows, ext_xy = tracker_measurements(arrays["x_true"][rows], plan.external, plan.tracker_sigma, seed)
    meta["calibration"] = {
        "poses": plan.poses,
        "grid": plan.grid,
        "extent": plan.extent,
        "samples": plan.samples,
        "external": len(ext_rows),
        "tracker_sigma": plan.tracker_sigma,
        "tracker_seed": seed,
    }
    _save(out, arrays, meta, cal_rows=rows, ext_rows=ext_rows, ext_xy=ext_xy)
    return out


def _even_rows(arrays: dict[str, np.ndarray], n: int) -> np.ndarray:
    running = np.flatnonzero(running_rows(arrays))
    if len(running) < n:
        raise CalibrationError(f"the recording has {len(running)} running rows, fewer than {n} poses")
    return running[np.linspace(0, len(running) - 1, n).round().astype(np.int64)]


def _save(path: Path, arrays: dict[str, np.ndarray], meta: dict[str, Any], **extra: np.ndarray) -> None:
    fd, tmp = tempfile.mkstemp(suffix=".npz", dir=path.parent if str(path.parent) else ".")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, meta=np.array(json.dumps(meta, default=str)), **arrays, **extra)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# ---------------------------------------------------------------------------- measurements
@dataclass(frozen=True)
class Measurements:
    """What the identification gets: drive angles per pose as the firmware decoded them, tracker
    points at some poses, and (for the report only) the truth the simulation knows."""

    q1: np.ndarray  # (M, 4) rad at the arm: encoder counts × rad per increment (TPDO1 as decoded)
    nominal: Geometry
    lsb: float  # rad per encoder increment at the arm
    ext_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # into q1
    ext_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # m
    tracker_sigma: float = 5e-6  # m
    true: Geometry | None = None
    x_true: np.ndarray | None = None  # (M, 2) m
    min_sin_elbow: float = 0.2
    meta: dict[str, Any] = field(default_factory=dict, compare=False)
    # the encoders' true zero offsets as the counts carry them (the robot's, plus the home offsets
    # the run's boot-up wrote), rad at the arm; None where unknown
    true_offsets: np.ndarray | None = None
    applied_offsets: np.ndarray = field(default_factory=lambda: np.zeros(4))  # home offsets, rad

    def with_external(self, k: int) -> Measurements:
        """The same data with only the first k tracker points (k = 0: encoders only)."""
        return replace(self, ext_rows=self.ext_rows[:k], ext_xy=self.ext_xy[:k])


def _geometry(d: dict[str, Any]) -> Geometry:
    return Geometry(
        tuple(tuple(float(v) for v in b) for b in d["base_points"]),
        tuple(float(v) for v in d["proximal_lengths"]),
        tuple(float(v) for v in d["distal_lengths"]),
        int(d.get("elbow", 1)),
    )


def measurements_from_recording(
    path: str | Path,
    samples: int = 60,
    external: int | None = None,
    tracker_sigma: float = 5e-6,
    tracker_seed: int | None = None,
) -> Measurements:
    """The calibration data of a recording: a calibration run's poses and tracker points, or, for
    any other `--record` file, `samples` rows evenly over the run and `external` tracker points
    simulated from its true tool points (default: none)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files if k != "meta"}
            meta = json.loads(str(data["meta"]))
    except FileNotFoundError:
        raise RecorderError(f"{path}: no such recording") from None
    except (OSError, ValueError, KeyError) as exc:
        raise RecorderError(f"{path}: not a redpar-hil recording (.npz with meta): {exc}") from None
    try:
        robot = meta["robot"]
        drive = robot["drive"]
        lsb = 2.0 * math.pi / (drive["encoder_increments"] * drive["gear_ratio"])
        nominal = _geometry(robot["nominal"])
        true = _geometry(meta["true_geometry"]) if "true_geometry" in meta else None
        q_enc, x_true = arrays["q_enc"], arrays["x_true"]
    except (KeyError, TypeError) as exc:
        raise RecorderError(f"{path}: recording without the robot or encoder columns ({exc})") from None
    cal = meta.get("calibration")
    if "cal_rows" in arrays and external is None:
        rows, ext_rows, ext_xy = arrays["cal_rows"], arrays["ext_rows"], arrays["ext_xy"]
        tracker_sigma = float(cal["tracker_sigma"])
    else:
        rows = arrays["cal_rows"] if "cal_rows" in arrays else _even_rows(arrays, samples)
        seed = int(meta.get("seed", 0)) if tracker_seed is None else tracker_seed
        ext_rows, ext_xy = tracker_measurements(x_true[rows], external or 0, tracker_sigma, seed)
    counts = np.round(q_enc[rows] / lsb)
    if len(rows) < 4:
        raise CalibrationError(f"{path}: {len(rows)} poses; the identification needs at least 4")
    applied = np.array(meta.get("home_offsets") or [0, 0, 0, 0], dtype=float) * lsb
    dev = meta.get("inaccuracy_deviations", {})
    true_offsets = (
        np.array(dev.get("encoder_offset", (0.0,) * 4), dtype=float) + applied if true is not None else None
    )
    return Measurements(
        q1=counts * lsb,
        nominal=nominal,
        lsb=lsb,
        ext_rows=np.asarray(ext_rows, dtype=np.int64),
        ext_xy=np.asarray(ext_xy, dtype=float).reshape(-1, 2),
        tracker_sigma=tracker_sigma,
        true=true,
        x_true=x_true[rows],
        min_sin_elbow=float(robot.get("min_sin_elbow", 0.2)),
        meta=meta,
        true_offsets=true_offsets,
        applied_offsets=applied,
    )


# ---------------------------------------------------------------------------- identification
OFFSET_PARAMETERS = tuple(f"e{i + 1}" for i in range(N_ARMS))
"""Names of the encoder zero offsets, after the geometry's `GEOMETRY_PARAMETERS`."""


def parameter_names(offsets: bool) -> tuple[str, ...]:
    return (*GEOMETRY_PARAMETERS, *OFFSET_PARAMETERS) if offsets else GEOMETRY_PARAMETERS


def similarity_basis(theta: np.ndarray) -> dict[str, np.ndarray]:
    """Unit parameter directions at `theta` (16 geometric parameters, then 4 offsets if it has 20):
    translation x, y and scale about the origin, which leave every measured drive angle unchanged,
    and the rotation about the origin, which turns every arm's angle by the same amount - unchanged
    only where the offsets absorb it (with 16 parameters the encoders see it)."""
    t = _similarity_matrix(theta, rotation=True)
    names = ("x translation", "y translation", "scale", "rotation")
    return {k: t[:, j] / np.linalg.norm(t[:, j]) for j, k in enumerate(names)}


class _Problem:
    """Weighted residuals and their Jacobian: loop closure of every pose (1/σ_r), tracker points (1/σ_t).

    The drive angles are read at the middle of each encoder increment, as the firmware reads them
    ((count + ½)·LSB: no mean bias), less the offsets being identified.  σ_r = l1·σ_q with
    σ_q = LSB/√12 (uniform quantisation) is the size of an arm's closure miss that one encoder's
    rounding makes; σ_t is the tracker's (at least σ_r: a noise-free tracker is not trusted beyond
    the encoders)."""

    def __init__(self, m: Measurements, offsets: bool):
        self.m = m
        self.offsets = offsets
        self.n_par = 4 * N_ARMS + (N_ARMS if offsets else 0)
        self.q_mid = m.q1 + 0.5 * m.lsb
        self.sigma_q = m.lsb / math.sqrt(12.0)
        self.sigma_r = float(np.mean(m.nominal.proximal_lengths)) * self.sigma_q
        self.sigma_t = max(m.tracker_sigma, self.sigma_r)
        self.guess = [(0.0, 0.0)] * len(m.q1)
        self.ext = dict(zip(m.ext_rows.tolist(), range(len(m.ext_rows)), strict=True))

    def evaluate(self, theta: np.ndarray, derivatives: bool = True) -> dict[str, np.ndarray]:
        """Residuals r (weighted), Jacobian J = dr/dθ, and the noise maps G = dr/dq (per angle),
        H = dr/dm (per tracker coordinate), all weighted.  The derivatives of the eliminated tool
        point are Gauss-Newton's (Kaufman's variable projection): exact where the arms close; an
        offset enters as minus its angle (dr/de_i = −dr/dq_i)."""
        m = self.m
        mech = Mechanism(geometry_from_vector(theta[:16], m.nominal.elbow), min_sin_elbow=m.min_sin_elbow)
        offsets = theta[16:] if self.offsets else np.zeros(N_ARMS)
        n_pose, n_ext = len(m.q1), len(m.ext_rows)
        rows = 4 * n_pose + 2 * n_ext
        r = np.zeros(rows)
        jac = np.zeros((rows, self.n_par))
        g = np.zeros((rows, 4 * n_pose))
        h = np.zeros((rows, 2 * n_ext))
        tool = np.zeros((n_pose, 2))
        wr, wt = 1.0 / self.sigma_r, 1.0 / self.sigma_t
        for k, q in enumerate((self.q_mid - offsets).tolist()):
            try:
                fr = mech.forward(q, self.guess[k])
            except (ZeroDivisionError, ValueError, OverflowError):
                fr = None
            if fr is None or not all(math.isfinite(v) for v in (fr.x, fr.y, *fr.residual)):
                raise CalibrationError(f"pose {k}: the forward kinematics do not converge on this geometry")
            self.guess[k] = (fr.x, fr.y)
            tool[k] = (fr.x, fr.y)
            sl = slice(4 * k, 4 * k + 4)
            r[sl] = np.array(fr.residual) * wr
            e = self.ext.get(k)
            if e is not None:
                r[4 * n_pose + 2 * e : 4 * n_pose + 2 * e + 2] = (tool[k] - m.ext_xy[e]) * wt
            if not derivatives:
                continue
            jp, jg = mech.closure_jacobians(q, fr.x, fr.y)
            # dr/dq_i at fixed P: E_i moves by l1·u'(q1_i); r_i = |P - E_i| - l2 changes by -u_iᵀ·that
            l1 = np.array(mech.geometry.proximal_lengths)
            dq = -l1 * (-jp[:, 0] * np.sin(q) + jp[:, 1] * np.cos(q))
            # the tool point is the least-squares fit: dP = -A⁻¹ jpᵀ dr (variable projection)
            solve = -np.linalg.solve(jp.T @ jp, jp.T)
            dp_dp, dp_dq = solve @ jg, solve * dq
            g[sl, sl] = (np.diag(dq) + jp @ dp_dq) * wr
            jac[sl, :16] = (jg + jp @ dp_dp) * wr
            if self.offsets:
                jac[sl, 16:] = -g[sl, sl]
            if e is not None:
                er = slice(4 * n_pose + 2 * e, 4 * n_pose + 2 * e + 2)
                jac[er, :16] = dp_dp * wt
                g[er, sl] = dp_dq * wt
                if self.offsets:
                    jac[er, 16:] = -g[er, sl]
                h[er, 2 * e : 2 * e + 2] = -np.eye(2) * wt
        return {"r": r, "J": jac, "G": g, "H": h, "tool": tool}


@dataclass(frozen=True)
class Identification:
    """The calibrated geometry and encoder offsets and what the data could tell about them (SI)."""

    nominal: Geometry
    estimate: Geometry
    true: Geometry | None
    n_poses: int
    n_external: int
    tracker_sigma: float
    lsb: float
    singular_values: np.ndarray  # of the weighted identification Jacobian at the estimate
    unseen: dict[str, float]  # named direction -> share of it the data cannot see (1 = unseen)
    unseen_mix: np.ndarray  # (3 or 4) × n: the combinations of the similarity family kept at nominal
    loop_rms_before: float  # m, RMS loop-closure miss on the nominal geometry
    loop_rms_after: float  # m, on the estimate
    tracker_rms_before: float  # m, tool point vs tracker
    tracker_rms_after: float
    predicted_std: np.ndarray  # (n,) m and rad, quantisation and tracker noise, propagated
    nfev: int
    offsets: np.ndarray | None = None  # (4,) rad, the encoder zero offsets identified (None: not)
    true_offsets: np.ndarray | None = None  # (4,) rad, as the counts carry them (None: unknown)
    # the weakest directions the data sees: (singular value / largest, the largest components of the
    # unit direction), the offsets scaled by l1 (metres at the elbow, comparable with the lengths)
    weakest: tuple[tuple[float, tuple[tuple[str, float], ...]], ...] = ()

    @property
    def names(self) -> tuple[str, ...]:
        return parameter_names(self.offsets is not None)

    @property
    def theta(self) -> np.ndarray:
        """The estimate as one vector: the geometry (m), then the offsets (rad) if identified."""
        return _theta(self.estimate, self.offsets)

    @property
    def true_theta(self) -> np.ndarray | None:
        """The truth as `theta` has it; None where it is unknown."""
        if self.true is None or (self.offsets is not None and self.true_offsets is None):
            return None
        return _theta(self.true, self.true_offsets if self.offsets is not None else None)

    @property
    def error(self) -> np.ndarray | None:
        """Estimate - truth (m, rad), in `names` order; None where the truth is unknown."""
        true = self.true_theta
        return None if true is None else self.theta - true

    @property
    def seen_error(self) -> np.ndarray | None:
        """The error without its unseen part (removed by a least-squares fit of the directions the
        data cannot see): what the identification is answerable for."""
        e = self.error
        return None if e is None else self.remove_unseen(e)

    @property
    def null_rank(self) -> int:
        """How many directions the data cannot see (kept at the nominal values)."""
        return self.unseen_mix.shape[1]

    def remove_unseen(self, e: np.ndarray) -> np.ndarray:
        """`e` without its least-squares fit by the unseen directions (at the true parameters)."""
        if self.null_rank == 0:
            return e
        at = self.true_theta if self.true_theta is not None else self.theta
        t = _similarity_matrix(at, rotation=self.offsets is not None) @ self.unseen_mix
        return e - t @ np.linalg.lstsq(t, e, rcond=None)[0]

    def within_bound(self, k: float = 4.0) -> np.ndarray:
        """Per parameter: |seen error| <= k·predicted std (+ 1e-12 m or rad)."""
        e = self.seen_error
        if e is None:
            raise CalibrationError("the recording does not hold the true geometry and offsets")
        return np.abs(e) <= k * self.predicted_std + 1e-12


def _theta(geometry: Geometry, offsets: np.ndarray | None) -> np.ndarray:
    v = geometry_vector(geometry)
    return v if offsets is None else np.concatenate([v, np.asarray(offsets, dtype=float)])


def identify(m: Measurements, max_nfev: int = 50, offsets: bool = True) -> Identification:
    """Least squares of the geometry (16 parameters) and, with `offsets`, the four encoder zero
    offsets from the loop closure of every pose and the tracker points; the directions the data
    cannot see stay at the nominal values (offsets 0), reported."""
    prob = _Problem(m, offsets)
    p0 = _theta(m.nominal, np.zeros(N_ARMS) if offsets else None)
    try:
        at_nominal = prob.evaluate(p0)
    except WorkspaceError as exc:  # pragma: no cover - forward does not raise
        raise CalibrationError(str(exc)) from None
    v, mix = _gauge(at_nominal["J"], len(m.q1), p0, offsets)

    def fun(z: np.ndarray) -> np.ndarray:
        return prob.evaluate(p0 + v @ z, derivatives=False)["r"]

    def jac(z: np.ndarray) -> np.ndarray:
        return prob.evaluate(p0 + v @ z)["J"] @ v

    tol = 1e-14
    sol = least_squares(
        fun, np.zeros(v.shape[1]), jac=jac, method="lm", xtol=tol, ftol=tol, gtol=tol, max_nfev=max_nfev
    )
    p = p0 + v @ sol.x
    at_est = prob.evaluate(p)
    jw = at_est["J"]
    s = np.linalg.svd(jw, compute_uv=False)
    # what stays unseen, taken at the estimate: there the tracker points' tool points are the
    # measured ones, so e.g. "scale about the one tracker point" is exact, not the nominal's guess
    _, mix = _gauge(jw, len(m.q1), p, offsets)
    n = prob.n_par
    fixed = np.linalg.qr(_similarity_matrix(p, offsets) @ mix)[0] if mix.size else np.zeros((n, 0))
    unseen = {k: float(np.linalg.norm(fixed.T @ b)) for k, b in similarity_basis(p).items()}
    weakest = _weakest(jw, len(fixed.T), m.nominal, offsets)
    # linear propagation into the estimate: δθ = -V (J V)⁺ (G δq + H δm)
    pinv = -v @ np.linalg.pinv(jw @ v)
    cov = prob.sigma_q**2 * (pinv @ at_est["G"]) @ (pinv @ at_est["G"]).T
    if len(m.ext_rows):
        ph = pinv @ at_est["H"]
        cov += m.tracker_sigma**2 * ph @ ph.T
    ident = Identification(
        nominal=m.nominal,
        estimate=geometry_from_vector(p[:16], m.nominal.elbow),
        true=m.true,
        n_poses=len(m.q1),
        n_external=len(m.ext_rows),
        tracker_sigma=m.tracker_sigma,
        lsb=m.lsb,
        singular_values=s,
        unseen=unseen,
        unseen_mix=mix,
        loop_rms_before=_rms(at_nominal["r"][: 4 * len(m.q1)] * prob.sigma_r),
        loop_rms_after=_rms(at_est["r"][: 4 * len(m.q1)] * prob.sigma_r),
        tracker_rms_before=_rms(at_nominal["r"][4 * len(m.q1) :] * prob.sigma_t),
        tracker_rms_after=_rms(at_est["r"][4 * len(m.q1) :] * prob.sigma_t),
        predicted_std=np.zeros(n),
        nfev=sol.nfev,
        offsets=p[16:].copy() if offsets else None,
        true_offsets=m.true_offsets,
        weakest=weakest,
    )
    std_seen = np.sqrt(np.clip(np.diag(_project_cov(ident, cov)), 0.0, None))
    return replace(ident, predicted_std=std_seen)


def _weakest(
    jw: np.ndarray, unseen: int, nominal: Geometry, offsets: bool, count: int = 3
) -> tuple[tuple[float, tuple[tuple[str, float], ...]], ...]:
    """The `count` weakest seen directions of the weighted Jacobian (the SVD's smallest singular values
    after the `unseen` zero ones), each with its four largest components (offsets scaled by l1)."""
    names = parameter_names(offsets)
    scale = np.ones(len(names))
    scale[16:] = float(np.mean(nominal.proximal_lengths))
    _, s, vt = np.linalg.svd(jw / scale, full_matrices=False)
    out = []
    for k in range(len(s) - unseen - 1, max(-1, len(s) - unseen - 1 - count), -1):
        v = vt[k] / np.linalg.norm(vt[k])
        top = np.argsort(-np.abs(v))[:4]
        out.append((float(s[k] / s[0]), tuple((names[i], float(v[i])) for i in top)))
    return tuple(out)


def _gauge(jw: np.ndarray, n_pose: int, p0: np.ndarray, offsets: bool) -> tuple[np.ndarray, np.ndarray]:
    """(V, mix): the directions the identification moves (n × rank, orthonormal), and the
    combinations of the similarity family (x, y translation, scale and, with offsets, rotation) it
    keeps at p0 (3 or 4 × unseen).

    Translation and scale of the whole mechanism change no drive angle (nor, absorbed by the
    offsets, does a rotation), so the loop-closure rows see them only through the misfit of the
    starting geometry (r(s·p) = s·r(p)): not at all at the solution.  What of them the data sees
    comes from the tracker rows alone: the part of that family the tracker rows do not see is kept
    at p0 (reported as unseen)."""
    t = _similarity_matrix(p0, offsets)
    tracker = jw[4 * n_pose :] @ t
    k = t.shape[1]
    seen, vt = 0, np.eye(k)
    if tracker.size:
        _, s, vt = np.linalg.svd(tracker)
        seen = int((s > NULL_TOLERANCE * s[0]).sum()) if s[0] > 0 else 0
    mix = vt[seen:].T  # k × (k - seen): unseen combinations of the family
    n = len(p0)
    if not mix.size:
        return np.eye(n), mix
    fixed = t @ mix
    q, _ = np.linalg.qr(np.column_stack([fixed, np.eye(n)]))
    return q[:, fixed.shape[1] :], mix


def _similarity_matrix(theta: np.ndarray, rotation: bool) -> np.ndarray:
    """n × (3 or 4): the x translation, y translation, scale and (`rotation`) rotation directions at
    θ, unnormalised (a unit move of every base point; the geometry itself; the base points turned
    by a unit angle about the origin, every offset by minus it), so that a combination means the
    same at any θ: scaling about a point c is the scale column - c_x·t_x - c_y·t_y wherever θ is."""
    n = len(theta)
    tx, ty, sc = np.zeros(n), np.zeros(n), np.zeros(n)
    tx[0:8:2] = 1.0
    ty[1:8:2] = 1.0
    sc[:16] = theta[:16]
    cols = [tx, ty, sc]
    if rotation:
        rot = np.zeros(n)
        rot[0:8:2], rot[1:8:2] = -theta[1:8:2], theta[0:8:2]
        if n > 16:
            rot[16:] = -1.0
        cols.append(rot)
    return np.column_stack(cols)


def _project_cov(ident: Identification, cov: np.ndarray) -> np.ndarray:
    """The covariance of the seen error (`Identification.remove_unseen` applied to both sides)."""
    n = len(cov)
    q = np.column_stack([ident.remove_unseen(c) for c in np.eye(n)])
    return q @ cov @ q.T


def _rms(v: np.ndarray) -> float:
    return float(np.sqrt(np.mean(v * v))) if len(v) else math.nan


def identifiability_by_external(
    m: Measurements, counts: tuple[int, ...] = (0, 1, 2, 3, 4), offsets: bool = True
) -> list[dict]:
    """One identification per number k of tracker points (the first k of the recording's): the
    directions left unseen, the smallest singular value of the seen ones (relative to the largest),
    the residual and, where the truth is known, the tool-point error of the model over the workspace."""
    out = []
    for k in counts:
        if k > len(m.ext_rows):
            break
        ident = identify(m.with_external(k), offsets=offsets)
        s = ident.singular_values[: len(ident.singular_values) - ident.null_rank]
        row: dict[str, Any] = {
            "external": k,
            "unseen": [n for n, share in ident.unseen.items() if share > 0.5],
            "null": ident.null_rank,
            "smallest_seen": float(s[-1] / s[0]),
            "loop_rms_after": ident.loop_rms_after,
            "identification": ident,
        }
        out.append(row)
    return out


def tool_point_error(
    model: Geometry,
    true: Geometry,
    half_width: float,
    n: int = 17,
    angle_error: np.ndarray | tuple[float, ...] = (0.0, 0.0, 0.0, 0.0),
) -> tuple[float, float]:
    """Static accuracy of a model: the true robot at an n × n grid over the workspace, its exact drive
    angles (plus `angle_error`: what the model's offsets leave, true − identified) through the
    model's forward kinematics; (max, RMS) distance to the true tool point, m."""
    true_mech, mech = Mechanism(true, min_sin_elbow=0.05), Mechanism(model, min_sin_elbow=0.05)
    errs = []
    for x in np.linspace(-half_width, half_width, n):
        for y in np.linspace(-half_width, half_width, n):
            q = [a + d for a, d in zip(true_mech.inverse(float(x), float(y)).q1, angle_error, strict=True)]
            fr = mech.forward(q, (float(x), float(y)))
            errs.append(math.hypot(fr.x - x, fr.y - y))
    a = np.array(errs)
    return float(a.max()), float(np.sqrt(np.mean(a * a)))


def model_error(ident: Identification, half_width: float) -> tuple[float, float] | None:
    """`tool_point_error` of an identification's model (geometry and offsets) against the truth."""
    if ident.true is None:
        return None
    left = (0.0,) * N_ARMS
    if ident.offsets is not None and ident.true_offsets is not None:
        left = tuple(ident.true_offsets - ident.offsets)
    return tool_point_error(ident.estimate, ident.true, half_width, angle_error=left)


# ---------------------------------------------------------------------------- the configuration file
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return repr(int(v))
    if isinstance(v, float):
        return repr(float(v))  # (a numpy float too: its repr is not TOML)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ConfigError(f"cannot write {v!r} to TOML")


def dump_toml(data: dict[str, Any], prefix: str = "") -> str:
    """A small TOML writer for configuration dicts: tables, arrays of tables, scalars, lists."""
    lines = []
    scalars = {k: v for k, v in data.items() if not isinstance(v, dict) and not _is_table_list(v)}
    for k, v in scalars.items():
        lines.append(f"{k} = {_toml_value(v)}")
    for k, v in data.items():
        name = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            if any(not isinstance(x, dict) and not _is_table_list(x) for x in v.values()) or not v:
                lines += ["", f"[{name}]"]
            else:
                lines.append("")  # only sub-tables: they bring their own headers
            lines.append(dump_toml(v, name).rstrip("\n"))
        elif _is_table_list(v):
            for item in v:
                lines += ["", f"[[{name}]]", dump_toml(item, name).rstrip("\n")]
    return "\n".join(lines).strip("\n") + "\n"


def _is_table_list(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def calibrated_config(ident: Identification, meta: dict[str, Any]) -> dict[str, Any]:
    """The run configuration of the calibrated robot: the recording's own configuration file (if it
    still exists), the robot it ran (nominal geometry, inaccuracy: the plant's truth in this
    simulation) and `[robot.calibrated]`, the geometry and encoder zero offsets the firmware is given
    (the offsets: the identified ones plus those the run's counts were already corrected by)."""
    base: dict[str, Any] = {}
    source = meta.get("config_source", "defaults")
    if source not in ("defaults", "") and Path(source).is_file():
        base = _absolute_paths(read_toml(source), Path(source).resolve().parent)
    robot = meta["robot"]
    nominal = robot["nominal"]
    inac = robot["inaccuracy"]
    inaccuracy: dict[str, Any] = {"mode": inac["mode"]}
    if inac["mode"] == "random":
        inaccuracy.update(tolerance=inac["tolerance"], seed=inac["seed"])
        for key, name in (("encoder_offset_tolerance", "encoder_offset"), ("backlash_tolerance",) * 2):
            if inac.get(key):
                inaccuracy[name] = inac[key]
    elif inac["mode"] == "explicit":
        inaccuracy.update(
            base_point_deviation=inac["base_point_deviation"],
            proximal_length_deviation=inac["proximal_length_deviation"],
            distal_length_deviation=inac["distal_length_deviation"],
        )
        for key in ("encoder_offset", "backlash_deviation"):
            if any(inac.get(key, ())):
                inaccuracy[key] = inac[key]
    est = ident.estimate
    robot_tables = dict(base.get("robot", {}))
    robot_tables["geometry"] = {
        **robot_tables.get("geometry", {}),
        "base_points": [list(b) for b in nominal["base_points"]],
        "proximal_length": nominal["proximal_lengths"][0],
        "distal_length": nominal["distal_lengths"][0],
        "elbow": nominal["elbow"],
    }
    robot_tables["inaccuracy"] = inaccuracy
    robot_tables["calibrated"] = {
        "base_points": [list(b) for b in est.base_points],  # repr: the floats round-trip exactly
        "proximal_lengths": list(est.proximal_lengths),
        "distal_lengths": list(est.distal_lengths),
    }
    if ident.offsets is not None:
        prior = robot.get("calibrated_encoder_offsets")
        robot_tables["calibrated"]["encoder_offsets"] = list(calibrated_offsets(ident, prior, ident.lsb))
    out = dict(base)
    out["robot"] = robot_tables
    return out


def _absolute_paths(data: dict[str, Any], base_dir: Path) -> dict[str, Any]:
    """A run file's relative file names (trajectory path, a law's .py file) made absolute, so that
    the calibrated file works from wherever it is written."""
    out = dict(data)
    traj = out.get("trajectory")
    if isinstance(traj, dict) and isinstance(traj.get("path"), str) and not Path(traj["path"]).is_absolute():
        out["trajectory"] = {**traj, "path": str(base_dir / traj["path"])}
    ctrl = out.get("controller")
    law = ctrl.get("law") if isinstance(ctrl, dict) else None
    if isinstance(law, str) and ".py:" in law and not Path(law.split(".py:")[0] + ".py").is_absolute():
        out["controller"] = {**ctrl, "law": str(base_dir / law)}
    return out


def calibrated_offsets(
    ident: Identification, prior: tuple[float, ...] | None, lsb: float
) -> tuple[float, ...]:
    """The encoder offsets a configuration gets: the identified ones plus the `prior` ones the
    counts were already corrected by (as the boot-up applied them: whole increments)."""
    assert ident.offsets is not None
    return tuple(
        float(e + round(p / lsb) * lsb) for e, p in zip(ident.offsets, prior or (0.0,) * 4, strict=True)
    )


def calibrate(
    cfg: RunConfig, plan: CalibrationPlan, law: str = "decentralized"
) -> tuple[RunConfig, Identification]:
    """`cfg` with the firmware's model calibrated on its own robot: the calibration run (moved by
    `law` on the current model), the identification of the geometry and the encoder offsets, and
    `cfg` with them as `[robot.calibrated]` (the plant keeps its truth)."""
    with tempfile.TemporaryDirectory() as tmp:
        run_file = calibration_run(cfg.with_law(law), plan, Path(tmp) / "calibration.npz")
        m = measurements_from_recording(run_file)
    ident = identify(m)
    robot = cfg.robot
    offsets = calibrated_offsets(ident, robot.calibrated_encoder_offsets, m.lsb)
    robot = replace(robot, calibrated=ident.estimate, calibrated_encoder_offsets=offsets)
    return replace(cfg, robot=robot), ident


def calibrated_config_text(ident: Identification, meta: dict[str, Any]) -> str:
    """`calibrated_config` as TOML with a header saying where it came from."""
    header = [
        "# Kinematic calibration written by `redpar-hil calibrate` (docs/CALIBRATION.md).",
        f"# {ident.n_poses} poses, {ident.n_external} external tool points "
        f"(tracker sigma {ident.tracker_sigma * 1e6:g} um); loop-closure RMS "
        f"{ident.loop_rms_before * 1e6:.3f} um nominal -> {ident.loop_rms_after * 1e6:.3f} um calibrated.",
        "# [robot.inaccuracy] is the simulated robot the calibration belongs to (the plant's truth);",
        "# [robot.calibrated] is the geometry the firmware is given. Run: tools/hil_sim.py --config FILE",
        "",
    ]
    return "\n".join(header) + dump_toml(calibrated_config(ident, meta))


__all__ = [
    "GEOMETRY_PARAMETERS",
    "N_ARMS",
    "CalibrationError",
    "CalibrationPlan",
    "Identification",
    "Measurements",
    "calibrated_config_text",
    "calibration_run",
    "identify",
    "measurements_from_recording",
]
