"""Configuration as data: TOML files validated into typed, immutable objects.

Every key is checked: unknown keys are refused with the list of valid ones, missing keys and wrong
types are named with their full dotted path, and physically impossible values (a negative length, a
base point from which no arm reaches the workspace) are refused with the valid range.
"""

from __future__ import annotations

import difflib
import random
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

from firmware_model.elementary import FIRMWARE
from firmware_model.mechanism import Geometry, MassModel, Mechanism, WorkspaceError
from firmware_model.units import DriveScaling

_MISSING: Any = object()


class ConfigError(ValueError):
    """A configuration value that cannot be used; the message names the key and what is valid."""


class Table:
    """A TOML table being read: typed getters that name the dotted key on error, and `finish()`
    that refuses any key nobody asked for."""

    def __init__(self, data: dict[str, Any], path: str, source: str):
        self._data = data
        self._path = path
        self._source = source
        self._seen: list[str] = []

    def _key(self, key: str) -> str:
        return f"{self._path}.{key}" if self._path else key

    def error(self, key: str, message: str) -> ConfigError:
        return ConfigError(f"{self._source}: {self._key(key)}: {message}")

    def _get(self, key: str, default: Any) -> Any:
        self._seen.append(key)
        if key in self._data:
            return self._data[key]
        if default is _MISSING:
            raise self.error(key, "missing (required)")
        return default

    def has(self, key: str) -> bool:
        return key in self._data

    def value(self, key: str, default: Any = _MISSING) -> Any:
        """The raw value of a key (for values validated elsewhere)."""
        return self._get(key, default)

    def take_all(self) -> dict[str, Any]:
        """The whole table, every key counted as read (a sub-validator checks it)."""
        self._seen.extend(self._data)
        return self._data

    def number(
        self,
        key: str,
        default: Any = _MISSING,
        *,
        low: float | None = None,
        high: float | None = None,
        low_open: bool = False,
        integer: bool = False,
    ) -> Any:
        """A float (or int with `integer`) within [low, high] ((low, high] with `low_open`)."""
        value = self._get(key, default)
        if integer:
            if isinstance(value, bool) or not isinstance(value, int):
                raise self.error(key, f"expected an integer, got {value!r}")
        else:
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise self.error(key, f"expected a number, got {value!r}")
            value = float(value)
        below = low is not None and (value <= low if low_open else value < low)
        above = high is not None and value > high
        if below or above:
            lo = "-inf" if low is None else f"{low:g}"
            hi = "inf" if high is None else f"{high:g}"
            bracket = "(" if low_open else "["
            raise self.error(key, f"{value!r} is outside the valid range {bracket}{lo}, {hi}]")
        return value

    def boolean(self, key: str, default: Any = _MISSING) -> bool:
        value = self._get(key, default)
        if not isinstance(value, bool):
            raise self.error(key, f"expected true or false, got {value!r}")
        return value

    def choice(self, key: str, choices: tuple[str, ...], default: Any = _MISSING) -> str:
        value = self._get(key, default)
        if value not in choices:
            raise self.error(key, f"{value!r} is not one of {', '.join(map(repr, choices))}")
        return value

    def vector(self, key: str, length: int, default: Any = _MISSING) -> tuple[float, ...]:
        value = self._get(key, default)
        if (
            not isinstance(value, list | tuple)
            or len(value) != length
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
        ):
            raise self.error(key, f"expected a list of {length} numbers, got {value!r}")
        return tuple(float(v) for v in value)

    def points(self, key: str, count: int, default: Any = _MISSING) -> tuple[tuple[float, float], ...]:
        value = self._get(key, default)
        ok = isinstance(value, list | tuple) and len(value) == count
        if ok:
            try:
                pts = tuple((float(p[0]), float(p[1])) for p in value if len(p) == 2)
            except (TypeError, ValueError):
                pts = ()
            ok = len(pts) == count
        if not ok:
            raise self.error(key, f"expected a list of {count} [x, y] pairs, got {value!r}")
        return pts

    def table(self, key: str, required: bool = True) -> Table:
        value = self._get(key, _MISSING if required else {})
        if not isinstance(value, dict):
            raise self.error(key, f"expected a table [{self._key(key)}], got {value!r}")
        return Table(value, self._key(key), self._source)

    def finish(self) -> None:
        unknown = sorted(set(self._data) - set(self._seen))
        if unknown:
            valid = ", ".join(sorted(set(self._seen)))
            where = f"[{self._path}]" if self._path else "the top level"
            close = [m for k in unknown for m in difflib.get_close_matches(k, sorted(set(self._seen)), n=1)]
            hint = f"; did you mean {', '.join(map(repr, close))}?" if close else ""
            raise ConfigError(
                f"{self._source}: unknown key(s) {', '.join(map(repr, unknown))} in {where}; "
                f"valid keys: {valid}{hint}"
            )


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; syntax errors and missing files become ConfigError with the file name."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such configuration file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: TOML syntax error: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None


def packaged_toml(name: str) -> dict[str, Any]:
    """A TOML file shipped in redpar_hil/data."""
    with resources.files("redpar_hil.data").joinpath(name).open("rb") as fh:
        return tomllib.load(fh)


def deep_merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """`override` on top of `base`, table by table (a user file names only what it changes)."""
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


# ---------------------------------------------------------------------------- the robot


@dataclass(frozen=True)
class Friction:
    """Drive friction at the arm side: the plant applies it; the GPC may compensate the same values."""

    viscous: float  # N·m·s/rad
    coulomb: float  # N·m
    velocity_band: float  # rad/s, tanh smoothing of sign(q')


@dataclass(frozen=True)
class Inaccuracy:
    """How the true robot differs from the nominal one: the geometry (m), the drives' encoder zero
    offsets (rad at the arm: what an encoder reads minus the arm's true angle) and their gear
    backlash (relative: the true play of drive i is the nominal ``[drive] backlash`` × (1 + d_i))."""

    mode: str  # "random", "explicit" or "ideal"
    tolerance: float = 0.0
    seed: int = 0
    base_point_deviation: tuple[tuple[float, float], ...] = ((0.0, 0.0),) * 4
    proximal_length_deviation: tuple[float, ...] = (0.0,) * 4
    distal_length_deviation: tuple[float, ...] = (0.0,) * 4
    encoder_offset_tolerance: float = 0.0  # rad, random mode: each drive's offset uniform within ±
    encoder_offset: tuple[float, ...] = (0.0,) * 4  # rad at the arm, per drive
    backlash_tolerance: float = 0.0  # random mode: each drive's play uniform within nominal × (1 ± this)
    backlash_deviation: tuple[float, ...] = (0.0,) * 4  # relative, per drive

    def deviations(self) -> Inaccuracy:
        """The explicit deviations this inaccuracy stands for (random ones drawn from the seed: the
        16 geometric ones first, then the 4 encoder offsets, then the 4 backlash factors, so that a
        seed draws the same geometry whatever the other two tolerances are)."""
        if self.mode == "ideal":
            return Inaccuracy("explicit")
        if self.mode == "explicit":
            return self
        rng = random.Random(self.seed)

        def draw(tol: float) -> float:
            return rng.uniform(-tol, tol)

        tol = self.tolerance
        base = tuple((draw(tol), draw(tol)) for _ in range(4))
        prox = tuple(draw(tol) for _ in range(4))
        dist = tuple(draw(tol) for _ in range(4))
        enc = tuple(draw(self.encoder_offset_tolerance) for _ in range(4))
        bl = tuple(draw(self.backlash_tolerance) for _ in range(4))
        return replace(
            self,
            mode="explicit",
            base_point_deviation=base,
            proximal_length_deviation=prox,
            distal_length_deviation=dist,
            encoder_offset=enc,
            backlash_deviation=bl,
        )

    def apply(self, nominal: Geometry) -> Geometry:
        d = self.deviations()
        return Geometry(
            base_points=tuple(
                (b[0] + e[0], b[1] + e[1])
                for b, e in zip(nominal.base_points, d.base_point_deviation, strict=True)
            ),
            proximal_lengths=tuple(
                v + e for v, e in zip(nominal.proximal_lengths, d.proximal_length_deviation, strict=True)
            ),
            distal_lengths=tuple(
                v + e for v, e in zip(nominal.distal_lengths, d.distal_length_deviation, strict=True)
            ),
            elbow=nominal.elbow,
        )


@dataclass(frozen=True)
class RobotConfig:
    """The robot: nominal geometry, masses, drives, timing, workspace and inaccuracy."""

    nominal: Geometry
    masses: MassModel
    drive: DriveScaling
    friction: Friction
    period: float
    plant_substeps: int
    workspace_half_width: float
    min_sin_elbow: float
    inaccuracy: Inaccuracy
    # the geometry the firmware is given instead of the nominal one (a kinematic calibration,
    # redpar_hil.calibration; the [calibrated] table); the plant keeps the true geometry
    calibrated: Geometry | None = None
    source: str = field(default="", compare=False)
    backlash: float = 0.0  # rad at the arm: the nominal total play of every drive's gear ([drive])
    backlash_restitution: float = 0.0  # coefficient of restitution of a flank impact (0: plastic)
    holding_brake: bool = False  # every drive has a holding brake (engaged while disabled at rest)
    # the encoder zero offsets the calibration identified (rad at the arm): the boot-up writes their
    # negatives as home offsets (0x607C) into the drives ([calibrated] encoder_offsets)
    calibrated_encoder_offsets: tuple[float, ...] | None = None

    @property
    def true_geometry(self) -> Geometry:
        return self.inaccuracy.apply(self.nominal)

    @property
    def true_encoder_offsets(self) -> tuple[float, ...]:
        """What each drive's encoder reads minus its motor's true angle, rad at the arm."""
        return self.inaccuracy.deviations().encoder_offset

    @property
    def true_backlash(self) -> tuple[float, ...]:
        """The total play of each drive's gear, rad at the arm (0: no backlash, today's rigid gear)."""
        d = self.inaccuracy.deviations().backlash_deviation
        return tuple(self.backlash * (1.0 + v) for v in d)

    @property
    def controller_geometry(self) -> Geometry:
        """What the firmware knows: the calibrated geometry if configured, else the nominal one."""
        return self.calibrated or self.nominal

    def nominal_mechanism(self) -> Mechanism:
        return Mechanism(self.nominal, self.masses, self.min_sin_elbow)

    def controller_mechanism(self) -> Mechanism:
        """The firmware's model: `controller_geometry` with the nominal masses, computed with the
        firmware's own elementary functions (the C firmware's, bit for bit)."""
        return Mechanism(self.controller_geometry, self.masses, self.min_sin_elbow, functions=FIRMWARE)

    def true_mechanism(self) -> Mechanism:
        # the plant may move slightly closer to a singularity than the controller allows itself
        return Mechanism(self.true_geometry, self.masses, 0.5 * self.min_sin_elbow)

    def ideal(self) -> RobotConfig:
        return replace(self, inaccuracy=Inaccuracy("ideal"))

    def with_inaccuracy(self, tolerance: float, seed: int | None = None) -> RobotConfig:
        """A random robot of this geometric tolerance (and this robot's encoder offset and backlash
        tolerances, if it has random ones)."""
        cur = self.inaccuracy
        seed = cur.seed if seed is None else seed
        inac = Inaccuracy(
            "random",
            tolerance,
            seed,
            encoder_offset_tolerance=cur.encoder_offset_tolerance,
            backlash_tolerance=cur.backlash_tolerance,
        )
        return replace(self, inaccuracy=inac)

    def workspace_corners(self) -> Iterator[tuple[float, float]]:
        h = self.workspace_half_width
        yield from ((0.0, 0.0), (h, h), (-h, h), (-h, -h), (h, -h))


def robot_from_dict(data: dict[str, Any], source: str = "robot config") -> RobotConfig:
    """Validate a robot table (the layout of redpar_hil/data/reference_robot.toml)."""
    top = Table(data, "", source)

    g = top.table("geometry")
    base = g.points("base_points", 4)
    l1 = g.number("proximal_length", low=0.0, low_open=True, high=10.0)
    l2 = g.number("distal_length", low=0.0, low_open=True, high=10.0)
    elbow = g.number("elbow", 1, integer=True, low=-1, high=1)
    if elbow == 0:
        raise g.error("elbow", "0 is not a branch; use +1 or -1")
    g.finish()

    def link(name: str) -> tuple[float, float, float]:
        t = top.table(name)
        length = l1 if name == "proximal" else l2
        mass = t.number("mass", low=0.0, low_open=True)
        com = t.number("com", low=0.0, high=length)
        inertia = t.number("inertia", mass * length**2 / 12.0, low=0.0)
        t.finish()
        return mass, com, inertia

    m1, c1, j1 = link("proximal")
    m2, c2, j2 = link("distal")
    ee = top.table("end_effector")
    me = ee.number("mass", low=0.0, low_open=True)
    ee.finish()

    d = top.table("drive")
    gear = d.number("gear_ratio", low=0.0, low_open=True)
    rotor = d.number("rotor_inertia", low=0.0)
    viscous = d.number("viscous_friction", low=0.0)
    coulomb = d.number("coulomb_friction", low=0.0)
    band = d.number("coulomb_velocity_band", 0.01, low=0.0, low_open=True)
    rated = d.number("rated_torque", low=0.0, low_open=True)
    limit = d.number("torque_limit", low=0.0, low_open=True)
    if limit / rated * 1000 > 16383:
        raise d.error(
            "torque_limit",
            f"{limit} N·m is over 16.383 × rated torque: the firmware's PSD keeps its Sum state "
            "in Q15.16 per-mille of rated torque, which must hold ±2 × the limit (and the int16 "
            "target torque carries ±32.767 × rated)",
        )
    enc = d.number("encoder_increments", integer=True, low=4, high=1 << 24)
    backlash = d.number("backlash", 0.0, low=0.0, high=0.05)
    restitution = d.number("backlash_restitution", 0.0, low=0.0, high=1.0)
    brake = d.boolean("holding_brake", False)
    d.finish()

    t = top.table("timing")
    period = t.number("period", low=1e-4, high=0.1)
    substeps = t.number("plant_substeps", 1, integer=True, low=1, high=100)
    t.finish()

    w = top.table("workspace")
    half = w.number("half_width", low=0.0, low_open=True, high=1.0)
    min_sin = w.number("min_sin_elbow", 0.2, low=0.0, low_open=True, high=0.99)
    w.finish()

    inac = _inaccuracy(top.table("inaccuracy", required=False))
    calibrated, cal_offsets = (
        _calibrated(top.table("calibrated"), elbow) if top.has("calibrated") else (None, None)
    )
    top.finish()

    robot = RobotConfig(
        nominal=Geometry(base, (l1,) * 4, (l2,) * 4, elbow),
        masses=MassModel(m1, c1, j1, m2, c2, j2, me, rotor * gear**2),
        drive=DriveScaling(gear, enc, rated, limit),
        friction=Friction(viscous, coulomb, band),
        period=period,
        plant_substeps=substeps,
        workspace_half_width=half,
        min_sin_elbow=min_sin,
        inaccuracy=inac,
        calibrated=calibrated,
        source=source,
        backlash=backlash,
        backlash_restitution=restitution,
        holding_brake=brake,
        calibrated_encoder_offsets=cal_offsets,
    )
    _check_reach(robot, source)
    return robot


MAX_ENCODER_OFFSET = 0.05  # rad at the arm (≈ 2.9°): a larger zero error is a homing fault, not an offset


def _inaccuracy(t: Table) -> Inaccuracy:
    """[inaccuracy]: random (tolerances + seed), explicit (the deviations) or ideal (none).
    `encoder_offset` is a tolerance (±rad) in random mode and four offsets (rad) in explicit mode;
    `backlash_tolerance` / `backlash_deviation` likewise, relative to the nominal backlash."""
    mode = t.choice("mode", ("random", "explicit", "ideal"), "ideal")
    tol = t.number("tolerance", 0.0, low=0.0, high=0.01)
    seed = t.number("seed", 0, integer=True, low=0)
    bl_tol = t.number("backlash_tolerance", 0.0, low=0.0, high=1.0)
    zero4 = (0.0,) * 4
    if mode == "explicit":
        base = t.points("base_point_deviation", 4, ((0.0, 0.0),) * 4)
        prox = t.vector("proximal_length_deviation", 4, zero4)
        dist = t.vector("distal_length_deviation", 4, zero4)
        enc = t.vector("encoder_offset", 4, zero4)
        bl = t.vector("backlash_deviation", 4, zero4)
        for key, values, limit, unit in (
            ("base_point_deviation", [v for p in base for v in p], 0.01, "m: that is a different robot"),
            ("proximal_length_deviation", prox, 0.01, "m: that is a different robot"),
            ("distal_length_deviation", dist, 0.01, "m: that is a different robot"),
            ("encoder_offset", enc, MAX_ENCODER_OFFSET, "rad: that is a homing fault, not an offset"),
            ("backlash_deviation", bl, 1.0, "(relative to the nominal backlash)"),
        ):
            if any(abs(v) > limit for v in values):
                raise t.error(key, f"{list(values)} has a deviation beyond ±{limit:g} {unit}")
        t.finish()
        return Inaccuracy(
            mode,
            tol,
            seed,
            base,
            prox,
            dist,
            encoder_offset=enc,
            backlash_deviation=bl,
        )
    if t.has("encoder_offset") and isinstance(t.value("encoder_offset"), list):
        raise t.error(
            "encoder_offset",
            f'four offsets are for mode = "explicit"; mode = "{mode}" takes one tolerance (±rad) or none',
        )
    enc_tol = t.number("encoder_offset", 0.0, low=0.0, high=MAX_ENCODER_OFFSET)
    t.finish()
    return Inaccuracy(mode, tol, seed, encoder_offset_tolerance=enc_tol, backlash_tolerance=bl_tol)


def _calibrated(t: Table, elbow: int) -> tuple[Geometry, tuple[float, ...] | None]:
    """The [calibrated] table: a full geometry per arm and, optionally, the four encoder zero
    offsets (rad at the arm) - what `redpar-hil calibrate` writes."""
    base = t.points("base_points", 4)
    prox = t.vector("proximal_lengths", 4)
    dist = t.vector("distal_lengths", 4)
    for key, values in (("proximal_lengths", prox), ("distal_lengths", dist)):
        if not all(0.0 < v <= 10.0 for v in values):
            raise t.error(key, f"{list(values)}: every length must be in (0, 10] m")
    offsets = t.vector("encoder_offsets", 4) if t.has("encoder_offsets") else None
    if offsets is not None and any(abs(v) > MAX_ENCODER_OFFSET for v in offsets):
        raise t.error("encoder_offsets", f"{list(offsets)}: beyond ±{MAX_ENCODER_OFFSET} rad")
    t.finish()
    return Geometry(base, prox, dist, elbow), offsets


def _check_reach(robot: RobotConfig, source: str) -> None:
    """Every arm, nominal, true and calibrated, must reach the whole workspace square away from
    singularities."""
    models = [("nominal", robot.nominal_mechanism()), ("true", robot.true_mechanism())]
    if robot.calibrated is not None:
        models.append(("calibrated", robot.controller_mechanism()))
    for label, mech in models:
        for x, y in robot.workspace_corners():
            try:
                mech.inverse(x, y)
            except WorkspaceError as exc:
                raise ConfigError(
                    f"{source}: the {label} geometry cannot serve the workspace "
                    f"(workspace.half_width = {robot.workspace_half_width} m): {exc}. Check "
                    f"geometry.base_points, the link lengths and workspace.half_width."
                ) from None


def load_robot(path: str | Path | None = None) -> RobotConfig:
    """The reference robot, or a user TOML file laid over it (name only the keys you change)."""
    data = packaged_toml("reference_robot.toml")
    if path is None:
        return robot_from_dict(data, "reference_robot.toml")
    user = read_toml(path)
    return robot_from_dict(deep_merge(data, user), str(path))
