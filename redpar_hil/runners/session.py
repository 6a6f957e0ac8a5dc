"""Building the parties of a run from its configuration: reference, control law, firmware, rig.

Only this module knows how a `RunConfig` maps onto firmware and rig objects; the runners take
the built objects and move frames between them.
"""

from __future__ import annotations

import math
from dataclasses import replace

import can
import numpy as np

from firmware_model.antibacklash import Preloaded, sides_at
from firmware_model.boot import BootConfig
from firmware_model.codec import MessageSet
from firmware_model.cycle import Firmware
from firmware_model.fixed_point import OverflowCounter
from firmware_model.friction import FrictionModel
from firmware_model.laws.base import ControlLaw, LawContext, Reference
from firmware_model.laws.centralized import CentralizedPSD
from firmware_model.laws.decentralized import DecentralizedPSD
from firmware_model.mechanism import Mechanism
from firmware_model.native import CFirmware

from ..boot_config import boot_config
from ..rig.drive import DriveConfig
from ..rig.rig import Rig
from ..settings import RunConfig
from ..trajectory import TOOL_START, MotionLimits, Trajectory, check_start, load_path, reference_path
from ..wire.busload import BusLoadReport, bus_load


class LapReference:
    """A closed trajectory driven lap after lap without copying it: `laps` laps, then the end point
    held (as `Trajectory.repeated(laps)` would give), or forever with `laps=None` (`--repeat`)."""

    def __init__(self, trajectory: Trajectory, laps: int | None = None):
        self.trajectory = trajectory
        self.end = None if laps is None else laps * trajectory.n_samples  # first index past the last lap

    def sample(self, k: int) -> tuple[tuple[float, float], ...]:
        if self.end is not None and k >= self.end:
            return self.trajectory.sample(k)  # past the end: the final, held sample
        return self.trajectory.sample_wrapped(k)

    def table(self) -> tuple[np.ndarray, int]:
        """One lap's positions and the period the laps end (0: lapped forever), for the C firmware."""
        return self.trajectory.position, self.end or 0

    def preview(self, k: int, horizon: int) -> np.ndarray:
        traj = self.trajectory
        if self.end is None or k + horizon < self.end:
            return traj.preview_wrapped(k, horizon)
        idx = np.minimum(np.arange(k + 1, k + 1 + horizon), self.end - 1) % traj.n_samples
        out = traj.position[idx]
        out.setflags(write=False)
        return out


def build_trajectory(cfg: RunConfig) -> Trajectory:
    """The configured path (the paper's reference by default), time-parametrised at Ts."""
    t = cfg.trajectory
    half = cfg.robot.workspace_half_width
    path = (
        load_path(t.path, workspace_half_width=half) if t.path else reference_path(workspace_half_width=half)
    )
    check_start(path, t.path or "reference path")  # the rig starts the tool at TOOL_START
    limits = MotionLimits(peak_speed=t.peak_speed, peak_acceleration=t.peak_acceleration, hold=t.hold)
    return Trajectory.from_path(path, limits, cfg.robot.period)


def build_reference(cfg: RunConfig, periods: int | None, repeat: bool) -> tuple[Trajectory, Reference]:
    """The trajectory, and what the firmware follows: enough laps to cover `periods`, or looped."""
    traj = build_trajectory(cfg)
    if repeat:
        return traj, LapReference(traj)
    if periods is not None and periods > traj.n_samples:
        return traj, LapReference(traj, math.ceil(periods / traj.n_samples))
    return traj, traj


def controller_friction(cfg: RunConfig) -> FrictionModel | None:
    """The drives' friction as the firmware is given it (the identified parameters of the robot
    configuration's [drive] table), when the configured law compensates it: GPC with
    ``friction_compensation`` on.  The plant uses the same values unless ``[rig] friction_scale``
    makes its drives' true friction differ (a friction mismatch, see build_rig)."""
    if cfg.law != "gpc" or not cfg.gpc.friction_compensation:
        return None
    fr = cfg.robot.friction
    return FrictionModel(fr.viscous, fr.coulomb, fr.velocity_band)


def build_law(cfg: RunConfig, counter: OverflowCounter, mechanism: Mechanism | None = None) -> ControlLaw:
    """The configured law on the controller's model (the firmware's own, when it passes it): the
    nominal geometry, or the calibrated one where the robot configuration names it."""
    robot = cfg.robot
    mech = mechanism or robot.controller_mechanism()
    custom = cfg.custom_law
    if custom is not None and cfg.law == custom.name:  # a user's own law (docs/LAWS.md)
        fr = robot.friction
        context = LawContext(
            mech,
            robot.drive,
            robot.period,
            cfg.arithmetic,
            counter,
            FrictionModel(fr.viscous, fr.coulomb, fr.velocity_band),
        )
        return _preloaded(cfg, mech, custom.factory(context, custom.settings))
    if cfg.law == "decentralized":
        return _preloaded(
            cfg,
            mech,
            DecentralizedPSD(mech, robot.drive, cfg.decentralized, robot.period, cfg.arithmetic, counter),
        )
    if cfg.law == "centralized":
        return _preloaded(
            cfg, mech, CentralizedPSD(mech, cfg.centralized, robot.period, cfg.arithmetic, counter)
        )
    from firmware_model.laws.gpc import GPC, GPCLaw, GPCSettings

    g = cfg.gpc
    settings = GPCSettings(
        horizon=g.horizon,
        penalization=g.penalization,
        constrained=g.constrained or g.anti_backlash_preload > 0,
        torque_limit=robot.drive.arm_torque_limit,
        anti_backlash_preload=g.anti_backlash_preload or None,
        precision="float32" if cfg.arithmetic == "fixed" else "float64",
    )
    gpc = GPC(mech, settings, robot.period, friction=controller_friction(cfg))
    return GPCLaw(gpc, soft_start_periods=round(g.soft_start / robot.period))


def _preloaded(cfg: RunConfig, mechanism: Mechanism, law: ControlLaw) -> ControlLaw:
    """The law with the configured anti-backlash preload on its command (none: the law as it is)."""
    return Preloaded(law, mechanism, cfg.anti_backlash_preload) if cfg.anti_backlash_preload > 0 else law


def home_offsets(cfg: RunConfig) -> tuple[int, ...] | None:
    """The home offsets (0x607C, increments) the boot-up writes into the drives, None for none: minus
    the calibrated encoder zero offsets ([robot.calibrated] encoder_offsets) and, with an
    anti-backlash preload and [boot] flank_compensation, minus half the nominal backlash on each
    drive's preload side at the tool's start (where its motor rests, ahead of its arm); each part
    rounded to whole increments on its own (a calibration made on these counts adds to the first)."""
    robot = cfg.robot
    lsb = robot.drive.rad_per_increment
    inc = [-round(e / lsb) for e in robot.calibrated_encoder_offsets or (0.0,) * 4]
    if cfg.boot.flank_compensation and cfg.preload > 0 and robot.backlash > 0:
        sides = sides_at(robot.controller_mechanism(), *TOOL_START)
        inc = [h - s * round(0.5 * robot.backlash / lsb) for h, s in zip(inc, sides, strict=True)]
    return tuple(inc) if any(inc) else None


def build_boot(cfg: RunConfig) -> BootConfig | None:
    """What the firmware's boot-up writes into the drives ([boot], the robot's units, home offsets)."""
    return boot_config(cfg.boot, cfg.robot.period, cfg.rig, cfg.robot.drive, home_offsets(cfg))


def build_firmware(cfg: RunConfig, messages: MessageSet, reference: Reference) -> Firmware | CFirmware:
    """The controller of the configuration: the model's cycle, or the C firmware built on the same
    objects (``[firmware] implementation``)."""
    counter = OverflowCounter()
    mechanism = cfg.robot.controller_mechanism()  # one model for the cycle, the estimator and the law
    law = build_law(cfg, counter, mechanism)
    fw_settings = replace(cfg.firmware, workspace_half_width=cfg.robot.workspace_half_width)
    cls = CFirmware if cfg.firmware.implementation == "c" else Firmware
    return cls(
        messages,
        law,
        reference,
        mechanism,
        cfg.robot.drive,
        cfg.robot.period,
        fw_settings,
        precision="float32" if cfg.arithmetic == "fixed" else "float64",
        counter=counter,
        friction=controller_friction(cfg),
        boot=build_boot(cfg),
    )


class LateBus:
    """A party's bus handle before its bus is open: what the party sends until then (the rig's
    power-on boot-ups) is kept and goes out in order once :meth:`attach` gives it the bus; reading
    returns nothing until then.  So the slow parts of a party are built first and its bus is read
    from the moment it is open: traffic of other nodes cannot fill the receive queue meanwhile."""

    def __init__(self) -> None:
        self.bus: can.BusABC | None = None
        self._pending: list[can.Message] = []

    @property
    def channel_info(self) -> str:
        return self.bus.channel_info if self.bus is not None else "not yet open"

    def attach(self, bus: can.BusABC) -> None:
        """Open for business: the pending frames go out, and from now on the handle's recv and send
        (and the virtual bus's send_data, for frame_sender) are the bus's own, without a detour."""
        self.bus = bus
        pending, self._pending = self._pending, []
        for msg in pending:
            bus.send(msg)
        self.recv = bus.recv  # type: ignore[method-assign]
        self.send = bus.send  # type: ignore[method-assign]
        if hasattr(bus, "send_data"):
            self.send_data = bus.send_data

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.bus is None:
            self._pending.append(msg)
        else:
            self.bus.send(msg, timeout)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.bus.recv(timeout) if self.bus is not None else None

    def shutdown(self) -> None:
        if self.bus is not None:
            self.bus.shutdown()


def build_rig(cfg: RunConfig, bus: can.BusABC | LateBus, messages: MessageSet) -> Rig:
    """The four drives and the plant on `bus`, with the configuration's [rig] settings."""
    drive_config = DriveConfig(
        tpdo2_every=cfg.rig.tpdo2_divider,
        rpdo_timeout_periods=cfg.rig.rpdo_timeout,
        sync_timeout_periods=cfg.rig.sync_timeout,
    )
    robot = cfg.robot
    if cfg.rig.friction_scale != 1.0:  # a friction mismatch: the plant's drives, not the firmware's model
        s, fr = cfg.rig.friction_scale, robot.friction
        robot = replace(robot, friction=replace(fr, viscous=s * fr.viscous, coulomb=s * fr.coulomb))
    return Rig(
        robot,
        bus,  # type: ignore[arg-type]  # a LateBus sends and receives as a bus does
        messages,
        drive_config=drive_config,
        telemetry_every=cfg.rig.telemetry_divider,
        start=TOOL_START,  # where every path must begin (check_start)
    )


def configured_bus_load(cfg: RunConfig, messages: MessageSet, bitrate: int) -> BusLoadReport:
    """The worst-case bus load of the message set at this configuration's period and dividers."""
    return bus_load(
        messages,
        cfg.robot.period,
        bitrate,
        telemetry_divider=cfg.firmware.telemetry_divider,
        tpdo2_divider=cfg.rig.tpdo2_divider,
    )
