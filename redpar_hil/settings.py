"""The run configuration: robot, controller, firmware, rig and bus, from one TOML file.

A user file names only what it changes; everything else comes from the shipped defaults
(`data/reference_robot.toml` under `[robot]`, `data/controllers.toml` for the rest).  Layout:

    [robot]            any table of reference_robot.toml, e.g. [robot.inaccuracy]
    [controller]       law, arithmetic, and [controller.decentralized|centralized|gpc]
    [firmware]         cycle parameters
    [rig]              simulated drive parameters
    [bus]              interface / channel / bitrate, as python-can names them
    [trajectory]       path = "my_path.toml" (line/arc segments), peak_speed, peak_acceleration, hold
    [[fault]]          scheduled faults, one table each (redpar_hil.faults, docs/FAULTS.md):
                       kind = "drop", target = "TPDO1", at = 500 or "1s", for = 10 or "20ms", p = 0.01

`[firmware] max_forward_residual` (m) is the encoder-consistency limit; "auto" (the default) is
0.5 mm + 4 × the robot's manufacturing tolerance (the largest geometric deviation it allows), which
stays above the residual any robot within that tolerance shows (≈ 2.9 × tolerance at worst), and
0 switches the check off.  "auto" follows the robot: `RunConfig.resolved()` recomputes it after
the robot was replaced (--seed, --ideal, a tolerance study).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from firmware_model import native
from firmware_model.cycle import FirmwareSettings
from firmware_model.laws.centralized import AxisGains, CentralizedSettings
from firmware_model.laws.decentralized import DecentralizedSettings
from firmware_model.native import IMPLEMENTATIONS
from firmware_model.psd import PSDGains, coefficient_limits

from .boot_config import BootOptions, boot_options
from .config import ConfigError, RobotConfig, Table, deep_merge, packaged_toml, read_toml, robot_from_dict
from .faults import Fault, faults_from_toml
from .laws import CustomLaw, custom_law

LAWS = ("decentralized", "centralized", "gpc")
FOLLOWING_ERROR_TIME = 0.02  # s: [firmware] following_error_time default (FirmwareSettings counts periods)
ARITHMETICS = ("fixed", "float")


@dataclass(frozen=True)
class GPCConfig:
    horizon: int = 20
    penalization: float = 1e-11
    constrained: bool = False
    anti_backlash_preload: float = 0.0
    friction_compensation: bool = True  # the drives' nominal friction in the estimator and the law
    soft_start: float = 0.1  # s: the start offset (estimate vs reference) is blended out over this


@dataclass(frozen=True)
class RigSettings:
    tpdo2_divider: int = 20
    telemetry_divider: int = 20
    rpdo_timeout: int = 5
    sync_timeout: int = 5
    # the simulated drives' true friction as a multiple of the identified values in the robot's [drive]
    # table, which the firmware is given: 1 = identified exactly; 1.3 = 30 % more than the model knows
    friction_scale: float = 1.0


@dataclass(frozen=True)
class BusConfig:
    interface: str | None = None
    channel: str | None = None
    bitrate: int = 1_000_000


@dataclass(frozen=True)
class TrajectoryConfig:
    path: str | None = None  # user path TOML; None = the reference path
    peak_speed: float = 0.2
    peak_acceleration: float = 2.0
    hold: float = 1.0


@dataclass(frozen=True)
class RunConfig:
    """Everything one run needs, validated."""

    robot: RobotConfig
    law: str
    arithmetic: str
    decentralized: DecentralizedSettings
    centralized: CentralizedSettings
    gpc: GPCConfig
    firmware: FirmwareSettings
    rig: RigSettings
    bus: BusConfig
    trajectory: TrajectoryConfig
    faults: tuple[Fault, ...] = ()
    forward_residual_auto: bool = True  # firmware.max_forward_residual follows the robot's tolerance
    source: str = field(default="defaults", compare=False)
    custom_law: CustomLaw | None = None  # a user's own law (law = its name; docs/LAWS.md)
    boot: BootOptions = BootOptions()  # [boot]: how the controller boots its drives (boot_config.py)
    # [controller] anti_backlash_preload, N·m: internal torque holds every drive on one flank of its
    # gear (firmware_model.antibacklash; the GPC's is its QP's, [controller.gpc] anti_backlash_preload)
    anti_backlash_preload: float = 0.0

    @property
    def preload(self) -> float:
        """The anti-backlash preload of the configured law (N·m; 0: none)."""
        return self.gpc.anti_backlash_preload if self.law == "gpc" else self.anti_backlash_preload

    @property
    def law_name(self) -> str:
        """The law as telemetry names it (decentralized without projection is its own entry)."""
        if self.law == "decentralized" and not self.decentralized.projection:
            return "decentralized_no_projection"
        return self.law

    def with_law(self, law: str, projection: bool = True) -> RunConfig:
        return replace(self, law=law, decentralized=replace(self.decentralized, projection=projection))

    def resolved(self) -> RunConfig:
        """The configuration with its "auto" settings computed for the robot it now has."""
        if not self.forward_residual_auto:
            return self
        limit = auto_forward_residual(self.robot)
        return replace(self, firmware=replace(self.firmware, max_forward_residual=limit))


def auto_forward_residual(robot: RobotConfig) -> float:
    """Encoder-consistency limit for a robot: 0.5 mm + 4 × its tolerance (largest deviation), m.

    An encoder zero offset e or half a gear's play b/2 moves an elbow by l1·e (l1·b/2): they count
    as deviations of that size (an uncalibrated ±2 mrad offset is 0.6 mm at l1 = 0.3 m)."""
    inac = robot.inaccuracy
    d = inac.deviations()
    l1 = max(robot.nominal.proximal_lengths)
    random_mode = inac.mode == "random"
    angles = [inac.encoder_offset_tolerance if random_mode else 0.0, *map(abs, d.encoder_offset)]
    angles.append(0.5 * max(robot.true_backlash))
    tolerance = max(
        [inac.tolerance if random_mode else 0.0]
        + [abs(v) for p in d.base_point_deviation for v in p]
        + [abs(v) for v in (*d.proximal_length_deviation, *d.distal_length_deviation)]
        + [l1 * a for a in angles]
    )
    return 0.0005 + 4.0 * tolerance


def run_config_from_dict(data: dict[str, Any], source: str) -> RunConfig:
    top = Table(data, "", source)
    robot_table = top.table("robot", required=False)
    robot = robot_from_dict(
        deep_merge(packaged_toml("reference_robot.toml"), robot_table.take_all()), f"{source} [robot]"
    )

    c = top.table("controller")
    law_spec = c.value("law")
    custom = None
    if not isinstance(law_spec, str):
        raise c.error(
            "law",
            f"{law_spec!r} is not one of {', '.join(map(repr, LAWS))} "
            '(or your own: "file.py:Class", "module:Class", an entry point; docs/LAWS.md)',
        )
    if law_spec in LAWS:
        law = law_spec
    else:  # a user's own: "package.module:ClassName" or an entry point of redpar_hil.laws
        custom = custom_law(law_spec, c, None if source == "defaults" else Path(source).parent)
        law = custom.name
    arith = c.choice("arithmetic", ARITHMETICS)
    preload = c.number("anti_backlash_preload", 0.0, low=0.0, high=robot.drive.arm_torque_limit)
    d = c.table("decentralized")
    dec = DecentralizedSettings(
        kp=d.number("kp", low=0.0, low_open=True),
        ki=d.number("ki", low=0.0),
        kd=d.number("kd", low=0.0),
        derivative_filter=d.number("derivative_filter", low=0.0),
        projection=d.boolean("projection"),
    )
    d.finish()
    z = c.table("centralized")
    kp, ki, kd = z.vector("kp", 2), z.vector("ki", 2), z.vector("kd", 2)
    for key, vec in (("kp", kp), ("ki", ki), ("kd", kd)):
        if min(vec) < 0 or (key == "kp" and min(vec) == 0):
            raise z.error(key, f"{list(vec)}: gains must be {'> 0' if key == 'kp' else '>= 0'}")
    cen = CentralizedSettings(
        x=AxisGains(kp[0], ki[0], kd[0]),
        y=AxisGains(kp[1], ki[1], kd[1]),
        derivative_filter=z.number("derivative_filter", low=0.0),
        force_limit=z.number("force_limit", low=0.0, low_open=True, high=327.0),
    )
    z.finish()
    _check_fixed_point_gains(d, z, robot, dec, cen)
    g = c.table("gpc")
    gpc = GPCConfig(
        horizon=g.number("horizon", integer=True, low=1, high=200),
        penalization=g.number("penalization", low=0.0, low_open=True),
        constrained=g.boolean("constrained"),
        anti_backlash_preload=g.number("anti_backlash_preload", low=0.0, high=robot.drive.arm_torque_limit),
        friction_compensation=g.boolean("friction_compensation"),
        soft_start=g.number("soft_start", GPCConfig.soft_start, low=0.0, high=10.0),
    )
    g.finish()
    c.finish()
    if law == "gpc" and preload:  # one preload per law: the GPC's is part of its QP
        if gpc.anti_backlash_preload and gpc.anti_backlash_preload != preload:
            raise c.error(
                "anti_backlash_preload",
                f"{preload} N·m and [controller.gpc] anti_backlash_preload = {gpc.anti_backlash_preload} "
                "N·m disagree; the GPC's preload is its QP's: give one of them",
            )
        gpc = replace(gpc, anti_backlash_preload=preload)

    f = top.table("firmware")
    residual_value = f.value("max_forward_residual", "auto")
    residual_auto = residual_value == "auto"
    if isinstance(residual_value, str) and not residual_auto:
        raise f.error("max_forward_residual", f'expected metres or "auto", got {residual_value!r}')
    residual = (
        auto_forward_residual(robot) if residual_auto else f.number("max_forward_residual", low=0.0, high=1.0)
    )
    fw = FirmwareSettings(
        telemetry_divider=f.number("telemetry_divider", integer=True, low=1, high=10000),
        max_missing=f.number("max_missing", integer=True, low=0, high=1000),
        enable_timeout=f.number("enable_timeout", integer=True, low=3, high=100000),
        max_joint_speed=f.number("max_joint_speed", low=0.0, low_open=True),
        workspace_half_width=robot.workspace_half_width,
        heartbeat_periods=max(1, round(1.0 / robot.period)),
        max_forward_residual=residual,
        following_error_window=f.number(
            "following_error_window", FirmwareSettings.following_error_window, low=0.0, high=1.0
        ),
        following_error_periods=round(
            f.number("following_error_time", FOLLOWING_ERROR_TIME, low=0.0, high=60.0) / robot.period
        ),
        implementation=f.choice("implementation", IMPLEMENTATIONS, "model"),
    )
    f.finish()
    r = top.table("rig")
    rig = RigSettings(
        tpdo2_divider=r.number("tpdo2_divider", integer=True, low=1, high=10000),
        telemetry_divider=r.number("telemetry_divider", integer=True, low=1, high=10000),
        rpdo_timeout=r.number("rpdo_timeout", integer=True, low=1, high=100000),
        sync_timeout=r.number("sync_timeout", integer=True, low=1, high=100000),
        friction_scale=r.number("friction_scale", RigSettings.friction_scale, low=0.0, high=10.0),
    )
    r.finish()
    b = top.table("bus")
    iface = b.value("interface", None)
    chan = b.value("channel", None)
    if iface is not None and not isinstance(iface, str):
        raise b.error("interface", f"expected a python-can interface name, got {iface!r}")
    if chan is not None and not isinstance(chan, str | int):
        raise b.error("channel", f"expected a channel name, got {chan!r}")
    bus = BusConfig(
        iface,
        None if chan is None else str(chan),
        b.number("bitrate", integer=True, low=10_000, high=8_000_000),
    )
    b.finish()
    t = top.table("trajectory", required=False)
    path = t.value("path", None)
    if path is not None and not isinstance(path, str):
        raise t.error("path", f"expected a file name, got {path!r}")
    if path is not None and not Path(path).is_absolute() and source not in ("defaults",):
        path = str(Path(source).parent / path)
    traj = TrajectoryConfig(
        path=path,
        peak_speed=t.number("peak_speed", TrajectoryConfig.peak_speed, low=0.0, low_open=True, high=2.0),
        peak_acceleration=t.number(
            "peak_acceleration", TrajectoryConfig.peak_acceleration, low=0.0, low_open=True, high=50.0
        ),
        hold=t.number("hold", TrajectoryConfig.hold, low=0.0, high=3600.0),
    )
    t.finish()
    faults = faults_from_toml(top.value("fault", None), robot.period, source)
    boot = boot_options(top.table("boot", required=False))
    top.finish()
    cfg = RunConfig(
        robot,
        law,
        arith,
        dec,
        cen,
        gpc,
        fw,
        rig,
        bus,
        traj,
        faults,
        residual_auto,
        source,
        custom,
        boot,
        preload,
    )
    why = implementation_problem(cfg)
    if why:
        raise f.error("implementation", why)
    return cfg


def implementation_problem(cfg: RunConfig) -> str | None:
    """Why ``[firmware] implementation = "c"`` cannot run this configuration (None: it can, or the
    model runs): the C firmware is not built here, or the configuration uses what is model-only."""
    if cfg.firmware.implementation != "c":
        return None
    g = cfg.gpc
    return (
        native.unsupported(
            cfg.law,
            cfg.arithmetic,
            user_law=cfg.custom_law is not None and cfg.law == cfg.custom_law.name,
            gpc_qp=g.constrained or g.anti_backlash_preload > 0,
            horizon=g.horizon,
            anti_backlash=cfg.law != "gpc" and cfg.anti_backlash_preload > 0,
        )
        or native.available()
    )


def _check_fixed_point_gains(
    dec_table: Table,
    cen_table: Table,
    robot: RobotConfig,
    dec: DecentralizedSettings,
    cen: CentralizedSettings,
) -> None:
    """Refuse PSD gains the firmware's integer datapath cannot hold (psd.coefficient_limits): a
    coefficient of 32768 ‰ per count or more does not fit Q15.16, the widest format it may take —
    one count of error would alone fill the Q15.16 state. Smaller ones always fit (a direct drive's
    coefficients are held with fewer fraction bits)."""
    from firmware_model.laws.centralized import FORCE_LSB, POSITION_LSB

    drive = robot.drive
    units = {"kp": "N·m/rad", "ki": "N·m/(rad·s)", "kd": "N·m·s/rad"}
    dec_gains = PSDGains(
        dec.kp,
        dec.ki,
        dec.kd,
        dec.derivative_filter,
        robot.period,
        drive.arm_torque_limit,
        drive.rad_per_increment,
        drive.nm_per_permille,
    )
    for r in coefficient_limits(dec_gains):
        if not r.fits:
            raise dec_table.error(
                r.gain,
                f"{r.value:g} {units[r.gain]} is too large for the fixed-point PSD: it must be below "
                f"{r.limit:.4g} {units[r.gain]} with this robot and period ({r.coefficient} = "
                f"{r.coefficient_value:.4g} ‰ per increment{' per period' if r.gain == 'ki' else ''}, "
                "and Q15.16 holds below 32768)",
            )
    cart = {"kp": "N/m", "ki": "N/(m·s)", "kd": "N·s/m"}
    for axis, a in (("x", cen.x), ("y", cen.y)):
        gains = PSDGains(
            a.kp, a.ki, a.kd, cen.derivative_filter, robot.period, cen.force_limit, POSITION_LSB, FORCE_LSB
        )
        for r in coefficient_limits(gains):
            if not r.fits:
                raise cen_table.error(
                    r.gain,
                    f"{r.value:g} {cart[r.gain]} ({axis}) is too large for the fixed-point PSD: it must be "
                    f"below {r.limit:.4g} {cart[r.gain]} at this period ({r.coefficient} = "
                    f"{r.coefficient_value:.4g} ‰ of {FORCE_LSB} N per {POSITION_LSB:g} m count, and "
                    "Q15.16 holds below 32768)",
                )


def load_run_config(path: str | Path | None = None) -> RunConfig:
    """Shipped defaults, with a user file laid over them if given."""
    data = packaged_toml("controllers.toml")
    if path is None:
        return run_config_from_dict(data, "defaults")
    user = read_toml(path)
    if not isinstance(user, dict):  # pragma: no cover - tomllib always returns a dict
        raise ConfigError(f"{path}: not a TOML table")
    return run_config_from_dict(deep_merge(data, user), str(path))
