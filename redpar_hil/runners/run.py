"""Running the HIL loop: lockstep (simulated time, as fast as the machine allows) or real time
(periods paced by the wall clock), with recording, CAN log, dashboard feed and a summary.

Everything opened here is closed on every exit path - normal end, Ctrl-C, a fault stop, an
exception inside the loop - and the recording and the CAN log are written completely first.
SIGINT, SIGTERM and SIGHUP end a run as Ctrl-C does (runners.signals): the loop stops at the next
period boundary, so the periods counted, the recording's rows, the CAN log's SYNCs and the
lateness samples are one number; RunResult.signal says which signal it was.

Faults (RunOptions.faults after the configuration's [[fault]] tables) are applied by one
FaultInjector inside the loop; what it did is in RunResult.faults and the recording's metadata.
After a firmware stop (stop_on_fault) the run goes on, recording, until the axes are at rest - the
quick stop reaches the drives at the next SYNC and each brakes its axis to standstill, then
disables (0x605A), or their own watchdogs cut the torque; the true tool point slower than 1 mm/s
(`Rig.axes_at_rest`) - or at most STOP_LIMIT after the stop (at least the drives' watchdog time plus
two periods), so that the recording ends with the mechanism at rest and the drives safe.
"""

from __future__ import annotations

import math
import platform
import signal
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from firmware_model.codec import MessageSet
from firmware_model.units import DriveScaling

from .. import __version__, exit_codes
from ..faults import Fault, FaultInjector
from ..settings import RunConfig
from ..wire.bus import BusCounters, BusSettings, bus_counters, open_bus, resolve_bus_settings
from .canlog import CanLog
from .driver import EndRule
from .loop import HilLoop, LoopStats
from .pacer import LatenessHistogram, Pacer, freeze_start_up
from .recorder import Recorder, check_outputs
from .session import LateBus, build_firmware, build_reference, build_rig, configured_bus_load, home_offsets
from .signals import stop_on_signals

MODES = ("lockstep", "realtime")
__all__ = ["MODES", "RunOptions", "RunResult", "run", "run_meta"]


@dataclass(frozen=True)
class RunOptions:
    """How to run (the CLI's options); the physics and the laws are in RunConfig."""

    mode: str = "lockstep"
    periods: int | None = None  # cyclic periods; None: the trajectory once with its hold (or forever)
    repeat: bool = False
    record: Path | None = None
    can_log: Path | None = None
    bus: BusSettings = BusSettings()
    stop_on_fault: bool = True  # end the run once the firmware has stopped the drives
    force_bus_load: bool = False  # run even above 100 % bus load
    dashboard: Callable[[HilLoop], Any] | None = None  # factory of an observer with close()
    faults: tuple[Fault, ...] = ()  # injected faults, after the configuration's [[fault]] tables
    # real time: how long before each period boundary the pacer stops sleeping and spins (s);
    # None spins the whole period.  Sleep wake-ups are often 0.3-1 ms late on a VM (docs/PERFORMANCE.md)
    busy_wait: float | None = None


@dataclass
class RunResult:
    """What a run did: its statistics and why it ended."""

    stats: LoopStats
    sim_time: float
    wall_time: float
    ended_by: str  # "completed", "interrupted", "quit" (q on the dashboard), "firmware stop: …", "error: …"
    stop_reason: str
    bus: str
    bus_load: float
    rejected_by_controller: int
    rejected_by_rig: int
    final_unproductive: float
    final_internal_torque: float
    # real time only (empty in lockstep): the lateness of every period, binned (bounded memory)
    lateness: LatenessHistogram
    record: Path | None = None
    can_log: Path | None = None
    faults: dict[str, Any] = field(default_factory=dict)  # FaultInjector.summary() (empty: none)
    filtered_frames: int = 0  # extended/remote/error frames the controller's driver dropped
    foreign_frames: int = 0  # frames with IDs the controller does not take (or its own, from others)
    rig_rejections: list[str] = field(default_factory=list)  # the rig's rejection log, oldest first
    boot_periods: int = 0  # periods the boot-up of the drives took (SDO configuration, before enabling)
    signal: int | None = None  # the signal that interrupted the run (SIGINT for a KeyboardInterrupt)
    final_tool_speed: float = 0.0  # m/s, the true tool's speed when the run ended (still moving?)
    # per bus handle ("controller", "rig", "CAN log") with any: the frames the kernel dropped from its
    # receive queue or could not send (SocketCAN; wire.bus.bus_counters)
    bus_losses: dict[str, BusCounters] = field(default_factory=dict)

    @property
    def exit_code(self) -> int:
        """How the command line ends for this run (redpar_hil.exit_codes): 128 + signal if a signal
        interrupted it, FIRMWARE_STOP if the firmware stopped the drives, else COMPLETED."""
        if self.signal is not None:
            return exit_codes.interrupted(self.signal)
        if self.ended_by.startswith("firmware stop"):
            return exit_codes.FIRMWARE_STOP
        return exit_codes.COMPLETED

    @property
    def speed(self) -> float:
        """Simulated seconds per wall second."""
        return self.sim_time / self.wall_time if self.wall_time > 0 else math.inf

    @property
    def late_periods(self) -> int:
        """Real-time periods that started more than Ts/2 after their boundary."""
        return self.lateness.late

    def lateness_percentiles(self) -> dict[str, float]:
        return self.lateness.percentiles()


def run_meta(cfg: RunConfig, opts: RunOptions, bus: BusSettings) -> dict[str, Any]:
    """The full resolved configuration, including the true geometry drawn, for the recording."""
    robot = cfg.robot
    return {
        "version": __version__,
        "law": cfg.law_name,
        "arithmetic": cfg.arithmetic,
        "mode": opts.mode,
        "seed": robot.inaccuracy.seed,
        "period": robot.period,
        "bus": str(bus),
        "config_source": cfg.source,
        "robot": asdict(robot),
        "true_geometry": asdict(robot.true_geometry),
        "inaccuracy_deviations": asdict(robot.inaccuracy.deviations()),
        "controller": {
            "decentralized": asdict(cfg.decentralized),
            "centralized": asdict(cfg.centralized),
            "gpc": asdict(cfg.gpc),
        },
        "firmware": asdict(cfg.firmware),
        "rig": asdict(cfg.rig),
        "trajectory": asdict(cfg.trajectory),
        "faults": [f.spec() for f in (*cfg.faults, *opts.faults)],
        "home_offsets": home_offsets(cfg),  # 0x607C the boot-up wrote (increments; None: none)
        "python": platform.python_version(),
        **_custom_law_meta(cfg),
    }


def _custom_law_meta(cfg: RunConfig) -> dict[str, Any]:
    """A user's own law: how the run file named it and its settings (docs/LAWS.md)."""
    custom = cfg.custom_law
    if custom is None:
        return {}
    return {"law_spec": custom.spec, "law_settings": asdict(custom.settings)}


def _recorder_observer(recorder: Recorder, scaling: DriveScaling) -> Callable[[HilLoop, int], None]:
    nm, rpi = scaling.nm_per_permille, scaling.rad_per_increment

    def observe(loop: HilLoop, n: int) -> None:
        st = loop.firmware.status
        out = st.last_output
        q = st.q_inc or (0, 0, 0, 0)
        recorder.add(
            t=loop.t,
            x_des=out.x_des if out else (math.nan, math.nan),
            x_true=loop.x_true,
            x_est=st.x_est[:2],
            q_enc=[v * rpi for v in q],
            torque_cmd=[c * nm for c in st.command],
            s_channel=out.s_channel if out else (0.0, 0.0, 0.0, 0.0),
            s_unproductive=out.s_unproductive if out else 0.0,
            internal_torque=loop.internal_torque,
            late=loop.late,
            mode=int(st.mode),
        )

    return observe


def run(cfg: RunConfig, opts: RunOptions, should_stop: Callable[[], bool] | None = None) -> RunResult:
    """Run the `all` role (firmware and rig in this process) and return the result.

    Raises BusOpenError / RecorderError / BusLoadError before anything runs if the setup is bad.
    SIGINT, SIGTERM, SIGHUP (in the main thread) and a KeyboardInterrupt end the run cleanly
    (result.ended_by == "interrupted", result.signal); a stop signal takes precedence over a
    firmware stop in ended_by (the stop reason is kept).  Inside a caller's
    ``stop_on_signals(defer=False)`` (a command of many runs) the KeyboardInterrupt is raised again
    once the outputs are written, so the caller stops too."""
    if opts.mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {opts.mode!r}")
    check_outputs(opts.record, opts.can_log)
    cfg = cfg.resolved()
    bus_settings = resolve_bus_settings(
        opts.bus, BusSettings(cfg.bus.interface, cfg.bus.channel, cfg.bus.bitrate)
    )
    messages = MessageSet.load()
    faults = (*cfg.faults, *opts.faults)
    injector = FaultInjector(faults, messages) if faults else None
    load = configured_bus_load(cfg, messages, bus_settings.bitrate)  # bitrate resolved: never None
    load.check(force=opts.force_bus_load)
    traj, reference = build_reference(cfg, opts.periods, opts.repeat)
    periods = opts.periods if opts.periods is not None else (None if opts.repeat else traj.n_samples)
    lockstep = opts.mode == "lockstep"

    with ExitStack() as stack:
        stop = stack.enter_context(stop_on_signals())  # from here on a signal is a clean stop
        rig_handle = LateBus()  # the buses are opened last: everything slow is built by then
        rig = stack.enter_context(build_rig(cfg, rig_handle, messages))
        rig.realtime = not lockstep
        firmware = build_firmware(cfg, messages, reference)
        real_bus = bus_settings.interface != "virtual"
        loop = HilLoop(
            firmware,
            rig,
            None,
            feedback_timeout=0.5 * cfg.robot.period if real_bus else 0.0,
            injector=injector,
        )
        recorder = Recorder(opts.record, run_meta(cfg, opts, bus_settings)) if opts.record else None
        canlog = None
        if opts.can_log:  # its own handle on the bus, opened before anyone sends: the boot-ups are in it
            canlog = CanLog(
                opts.can_log, bus_settings, lockstep=lockstep, period=cfg.robot.period, messages=messages
            )
            stack.callback(canlog.close)  # (idempotent: closed in order below on the normal path)
        if recorder is not None:
            loop.observers.append(_recorder_observer(recorder, firmware.scaling))
        if canlog is not None:
            loop.observers.append(canlog)
        dashboard = opts.dashboard(loop) if opts.dashboard else None
        if dashboard is not None:
            loop.observers.append(dashboard)
        try:  # read from the moment they are open: the rig's power-on boot-ups go out with its own
            loop.bus = stack.enter_context(open_bus(bus_settings))
            rig_handle.attach(stack.enter_context(open_bus(bus_settings)))
        except BaseException:
            if dashboard is not None:
                dashboard.close()
            raise

        def losses() -> dict[str, BusCounters]:
            found = {"controller": bus_counters(loop.bus), "rig": bus_counters(rig_handle.bus)}
            if canlog is not None:
                found["CAN log"] = BusCounters(rx_dropped=canlog.dropped)
            return {k: c for k, c in found.items() if c}

        lateness = loop.lateness
        ended_by = "completed"
        last_sent: tuple[int, bytes] | None = None  # the run's last frame: its NMT stop
        failed = False
        reraise = False
        finished = EndRule.for_rig(
            periods,
            cfg.rig,
            cfg.robot.period,
            at_rest=loop.rig.axes_at_rest,  # in-process: the true axes at rest, not only the words
            stop_on_fault=opts.stop_on_fault,
            should_stop=lambda: (
                stop()
                or bool(should_stop and should_stop())
                or bool(getattr(dashboard, "quit_requested", False))  # q on the dashboard
            ),
        )
        loop.should_stop = finished.should_stop
        if not lockstep:
            freeze_start_up()  # before the pacer's clock starts
        wall0 = time.perf_counter()
        try:
            loop.run_until(finished, None if lockstep else Pacer(loop.period, opts.busy_wait))
            if stop():
                ended_by = "interrupted"
            elif loop.stopped:
                ended_by = f"firmware stop: {firmware.status.stop_reason}"
            elif getattr(dashboard, "quit_requested", False):
                ended_by = "quit"  # q on the live dashboard: a normal end, at a period boundary
            ended = loop.end()  # NMT stop: the drives are told the run is over
            last_sent = ended[-1] if ended else None  # the CAN log waits for it at close
        except KeyboardInterrupt:
            if not stop():
                stop.note(signal.SIGINT)
            ended_by = "interrupted"
            reraise = not stop.defer  # the caller takes signals as KeyboardInterrupt: pass it on
        except Exception as exc:  # the loop died: keep what was recorded, then report it
            ended_by = f"error: {type(exc).__name__}: {exc}"
            failed = True
            raise
        finally:
            wall = time.perf_counter() - wall0
            # what was recorded first, each on its own: one failing close must not lose the others
            closers: list[Callable[[], object]] = []
            if canlog is not None:
                closers.append(lambda: canlog.close(last_sent))
            if recorder is not None:
                closers.append(
                    lambda: recorder.save(
                        ended_by=ended_by,
                        signal=stop.name if ended_by == "interrupted" else None,
                        periods=loop.stats.periods,
                        faults=injector.summary() if injector else {},
                        rig_rejected=dict(rig.stats.rejected),
                        rig_rejections=[str(r) for r in rig.stats.rejection_log],
                        controller_rejected=firmware.status.rejected_frames,
                        controller_foreign=firmware.status.foreign_frames,
                        controller_filtered=loop.stats.filtered_frames,
                        bus_losses={k: asdict(c) for k, c in losses().items()},
                    )
                )
            if dashboard is not None:  # its final frame says how the run ended
                finish = getattr(dashboard, "finish", None)
                closers.append((lambda: finish(ended_by)) if finish else dashboard.close)
            errors = []
            with stop.shield():  # a signal now must not cut a file short
                for close in closers:
                    try:
                        close()
                    except Exception as exc:
                        errors.append(exc)
            if errors and not failed:
                raise errors[0]
        if reraise:
            raise KeyboardInterrupt
        out = firmware.status.last_output
        return RunResult(
            stats=loop.stats,
            sim_time=loop.n * cfg.robot.period,
            wall_time=wall,
            ended_by=ended_by,
            stop_reason=firmware.status.stop_reason,
            bus=str(bus_settings),
            bus_load=load.load,
            rejected_by_controller=firmware.status.rejected_frames,
            rejected_by_rig=sum(rig.stats.rejected.values()),
            final_unproductive=out.s_unproductive if out else 0.0,
            final_internal_torque=loop.internal_torque,
            lateness=lateness,
            record=opts.record,
            can_log=opts.can_log,
            faults=injector.summary() if injector else {},
            filtered_frames=loop.stats.filtered_frames,
            foreign_frames=firmware.status.foreign_frames,
            rig_rejections=[str(r) for r in rig.stats.rejection_log],
            boot_periods=firmware.status.boot_periods,
            signal=stop.signum if ended_by == "interrupted" else None,
            final_tool_speed=math.hypot(rig.plant.state.vx, rig.plant.state.vy),
            bus_losses=losses(),
        )
    raise AssertionError("unreachable")  # pragma: no cover
