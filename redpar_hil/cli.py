"""`redpar-hil` - the command line.  `tools/hil_sim.py` is `redpar-hil run`.

Bad input (options, config files, paths, buses, fault specs) ends with one line on stderr and
exit code 2, never a traceback; what was being recorded is written first.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import signal
import sys
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

from rich.console import Console
from rich.markup import escape

from firmware_model.codec import FrameError
from firmware_model.mechanism import WorkspaceError
from firmware_model.native import IMPLEMENTATIONS

from . import exit_codes
from .argtypes import at_least, bounded
from .config import ConfigError
from .faults import KINDS, parse_fault
from .runners.pacer import ROLE_BUSY_WAIT, SPLIT_RT_PRIORITY, PriorityError, fifo_priority
from .runners.recorder import RecorderError
from .runners.roles import RoleError
from .runners.signals import stop_on_signals
from .settings import ARITHMETICS, LAWS, RunConfig, implementation_problem, load_run_config
from .trajectory import TrajectoryError
from .wire.bus import BusOpenError, BusSettings
from .wire.busload import BusLoadError

EXIT_USAGE = exit_codes.USAGE
USER_ERRORS = (
    ConfigError,
    BusOpenError,
    RecorderError,
    BusLoadError,
    TrajectoryError,
    WorkspaceError,
    FrameError,
    RoleError,
    PriorityError,
)
MAX_DURATION = 3600.0  # s of simulated time for --duration (longer: --repeat, which streams the path)

FAULT_HELP = (
    "inject a fault (repeatable). SPEC = KIND[:TARGET][@AT][+FOR][,KEY=VALUE...]; AT and FOR in "
    "periods of the run (500) or seconds with a unit (1s, 20ms), from the first SYNC; without FOR "
    "to the end. KIND: " + ", ".join(KINDS) + ". Frame kinds (drop, delay, corrupt) take TARGET "
    "all | controller | rig | driveN | a group (TPDO1, TPDO2, RPDO1, EMCY, HEARTBEAT) | a frame "
    "name | a COB-ID (0x182), and keys p (probability per frame), count (at most this many "
    "frames), seed; delay: n (periods); corrupt: bits (random flips), bit (this bit), dlc (wrong "
    "length). Drive kinds take driveN: emcy code=0x7300 (FOR: the cause lasts), encoder_glitch "
    "inc=N, encoder_stuck, torque_limit limit=PERMILLE, silent. bus_off: controller | rig | "
    "driveN. sync_stall and fault_reset take no target. Examples: drop:TPDO1,p=0.01  "
    "delay:RPDO1_DRIVE2@1s+50ms,n=2  emcy:drive3@600,code=0x2310  bus_off:rig@1s+10  "
    "fault_reset@2s. See docs/FAULTS.md"
)


EXIT_CODES_HELP = f"""exit codes:
  {exit_codes.COMPLETED}    completed: the trajectory and its hold, or --duration, ran to the end
  {exit_codes.INTERNAL_ERROR}    internal error (a bug: the traceback is printed)
  {exit_codes.USAGE}    bad input: option, config file, path, bus, fault spec (one line on stderr)
  {exit_codes.FIRMWARE_STOP}    the firmware stopped the drives: drive fault / EMCY, missing TPDO1,
       encoder fault, workspace, ... (the reason is in the summary and the recording)
  {exit_codes.BUS_LOST}    the CAN bus went away (interface down, the split's bus server gone; one line)
  128+N interrupted by signal N: Ctrl-C {exit_codes.interrupted(signal.SIGINT)}, SIGTERM \
{exit_codes.interrupted(signal.SIGTERM)}, SIGHUP {exit_codes.interrupted(signal.SIGHUP)}
       (the period in progress completes; recording, CAN log and summary are complete)"""


# subcommands that live in redpar_hil.reports.<module>, each with register(subparsers, name)
REPORT_COMMANDS = (
    ("compare", "compare"),
    ("tolerance", "compare"),
    ("tune", "tune"),
    ("bench", "bench"),
    ("calibrate", "calibrate"),
    ("plot", "recordings"),
    ("replay", "recordings"),
    ("sweep", "sweep_command"),
    ("backlash", "backlash"),
    ("pil", "pil"),
)


class UsageError(Exception):
    """A command-line value that cannot be used."""


class _ArgumentError(Exception):
    """argparse found a bad option; main() prints it as one line."""


class _Parser(argparse.ArgumentParser):
    """argparse without the usage dump on errors: one line on stderr, exit code 2 (from main), with a
    "did you mean" for a misspelled option or choice."""

    def error(self, message: str) -> None:  # type: ignore[override]
        hint = _did_you_mean(self, message)
        raise _ArgumentError(f"{self.prog}: error: {message}{hint} (see {self.prog} --help)")


def _option_strings(parser: argparse.ArgumentParser) -> list[str]:
    """Every --option of a parser and of its subcommands."""
    out = []
    for action in parser._actions:
        out += [o for o in action.option_strings if o.startswith("--")]
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                out += _option_strings(sub)
    return out


def _did_you_mean(parser: argparse.ArgumentParser, message: str) -> str:
    """'; did you mean --duration?' for an unknown option or choice close to a valid one, else ''."""
    import difflib
    import re

    if m := re.match(r"unrecognized arguments: (.*)", message):
        known = sorted(set(_option_strings(parser)))
        hints = []
        for word in m.group(1).split():
            option = word.split("=", 1)[0]
            if option.startswith("-") and (close := difflib.get_close_matches(option, known, n=1)):
                hints.append(close[0])
        return f"; did you mean {', '.join(hints)}?" if hints else ""
    if m := re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)", message):
        choices = re.findall(r"'([^']*)'", m.group(2))
        close = difflib.get_close_matches(m.group(1), choices, n=1)
        return f"; did you mean {close[0]!r}?" if close else ""
    return ""


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    if not v <= MAX_DURATION:
        raise argparse.ArgumentTypeError(
            f"{text} s is more than {MAX_DURATION:g} s; use --repeat for longer runs (Ctrl-C stops)"
        )
    return v


_busy_wait_seconds = bounded(
    float, "a number of seconds", lambda v: 0 <= v <= 1, "must be between 0 and 1 s, got {text}"
)


_bitrate = bounded(
    int,
    "bit/s as a whole number",
    lambda v: 10_000 <= v <= 8_000_000,
    "{text} bit/s is outside 10000 .. 8000000",
)


_nonneg_int = at_least(0)


def add_run_options(p: argparse.ArgumentParser) -> None:
    """The options of `run` (and of tools/hil_sim.py)."""
    g = p.add_argument_group("controller")
    g.add_argument(
        "--controller",
        choices=LAWS,
        help="control law (default: decentralized, or the config file's)",
    )
    g.add_argument(
        "--no-projection",
        action="store_true",
        help="decentralized PSD without the S-channel projection of eq. (11): shows the windup",
    )
    g.add_argument(
        "--arith",
        choices=ARITHMETICS,
        help="fixed: integer PSD, float32 matrix work (the MCU); float: float64 reference",
    )
    g.add_argument(
        "--firmware",
        choices=IMPLEMENTATIONS,
        help="model: the Python firmware model; c: the C firmware (firmware/, bit-identical; "
        "docs/FIRMWARE.md). Default: [firmware] implementation, model",
    )
    g = p.add_argument_group("robot and run")
    g.add_argument(
        "--config",
        type=Path,
        metavar="FILE.toml",
        help="run configuration laid over the shipped defaults (see docs/CONFIG.md)",
    )
    g.add_argument("--ideal", action="store_true", help="no geometric inaccuracy (true = nominal geometry)")
    g.add_argument("--seed", type=_nonneg_int, help="seed of the geometric inaccuracy draw")
    g.add_argument(
        "--mode",
        choices=("lockstep", "realtime"),
        default="realtime",
        help="lockstep: simulated time as fast as possible (bit-reproducible); "
        "realtime: paced by the wall clock (default)",
    )
    g.add_argument(
        "--duration",
        type=_positive_float,
        metavar="SECONDS",
        help="run length in simulated seconds (default: the reference trajectory and its hold; "
        "longer repeats the trajectory)",
    )
    g.add_argument("--repeat", action="store_true", help="loop the trajectory until interrupted (Ctrl-C)")
    g.add_argument(
        "--busy-wait",
        type=_busy_wait_seconds,
        metavar="SECONDS",
        help="real time: sleep until this long before each period boundary, then spin (default in the "
        "all role: spin the whole period - one CPU busy, but on time even where the kernel wakes sleepers "
        "late; the controller role, --rt-priority: 0.0005, leaving the CPU to the other parties)",
    )
    g.add_argument(
        "--rt-priority",
        type=bounded(int, "a whole number", lambda v: 0 <= v <= 99, "must be in 0 .. 99, got {text}"),
        metavar="N",
        help="run the loop under SCHED_FIFO priority N (Linux; root or CAP_SYS_NICE), so that other "
        "processes of the machine cannot delay it (the pacer then sleeps before each boundary: default "
        "--busy-wait 0.0005); 0: off. --role split gives it to the controller and the rig, by default "
        f"{SPLIT_RT_PRIORITY} where this is permitted: the hand-offs between the processes then wait "
        "for no one",
    )
    g.add_argument("--fault", action="append", metavar="SPEC", default=[], help=FAULT_HELP)
    g = p.add_argument_group("CAN bus (python-can names)")
    g.add_argument(
        "--interface",
        help="python-can interface, e.g. virtual, socketcan, pcan, kvaser "
        "(default: python-can config, then socketcan on vcan0 if present, else virtual)",
    )
    g.add_argument("--channel", help="channel, e.g. vcan0, can0")
    g.add_argument("--bitrate", type=_bitrate, help="bit rate in bit/s (for the bus load; default 1000000)")
    g.add_argument(
        "--role",
        choices=("all", "split", "controller", "rig", "monitor"),
        default="all",
        help="all: firmware and rig here (the only role on virtual); split: controller, rig and "
        "monitor (dashboard) as three processes on one shared bus (SocketCAN vcan0 if present, else a "
        "loopback bus server it starts); controller / rig: one party on a shared bus; monitor: "
        "listen, decode, show",
    )
    # internal, for --role split: the parties' start-up handshake
    g.add_argument("--ready-file", type=Path, help=argparse.SUPPRESS)
    g.add_argument("--split-faults", action="store_true", help=argparse.SUPPRESS)
    g.add_argument("--split-dir", type=Path, help=argparse.SUPPRESS)
    g.add_argument("--force", action="store_true", help="run even if the bus load exceeds 100 %%")
    g = p.add_argument_group("output")
    g.add_argument("--record", type=Path, metavar="FILE.npz", help="record one row per period")
    g.add_argument(
        "--can-log",
        type=Path,
        metavar="FILE",
        help="log every frame; format by suffix: .asc .blf .log .csv .trc",
    )
    g.add_argument(
        "--no-dashboard",
        action="store_true",
        help="no live dashboard (also when standard output is not a terminal); the summary is printed "
        "at the end either way",
    )
    g.add_argument("--plot", type=Path, metavar="DIR", help="write PNG figures of the run into DIR")


def config_from_args(args: argparse.Namespace) -> RunConfig:
    cfg = load_run_config(args.config)
    if args.controller:
        cfg = replace(cfg, law=args.controller)
    if args.no_projection:
        if cfg.law != "decentralized":
            raise UsageError(f"--no-projection applies to the decentralized controller, not {cfg.law}")
        cfg = cfg.with_law("decentralized", projection=False)
    if args.arith:
        cfg = replace(cfg, arithmetic=args.arith)
    if args.firmware:
        cfg = replace(cfg, firmware=replace(cfg.firmware, implementation=args.firmware))
    why = implementation_problem(cfg)  # also after --controller / --arith
    if why:
        raise UsageError(
            f"--firmware c: {why}" if args.firmware == "c" else f"[firmware] implementation: {why}"
        )
    robot = cfg.robot
    if args.seed is not None:
        robot = robot.with_inaccuracy(robot.inaccuracy.tolerance or 0.0005, args.seed)
    if args.ideal:
        robot = robot.ideal()
    return replace(cfg, robot=robot)


def cmd_run(args: argparse.Namespace, console: Console) -> int:
    from .reports.summary import summary_table
    from .runners.recorder import load_recording
    from .runners.run import RunOptions, run

    cfg = config_from_args(args)
    bus = BusSettings(args.interface, args.channel, args.bitrate)
    if args.role != "all":
        if args.role == "monitor" and args.fault:
            raise UsageError(
                "the monitor only listens: give --fault to the controller, the rig or --role split"
            )
        if args.role == "split":
            from .runners.split import run_split

            return run_split(cfg, bus, args, console)
        from .runners.roles import run_role

        with fifo_priority(args.rt_priority or None if args.role in ("controller", "rig") else None):
            return run_role(args.role, cfg, bus, args, console)
    if args.repeat and args.duration:
        raise UsageError("--repeat runs until interrupted; leave out --duration (or leave out --repeat)")
    faults = tuple(parse_fault(spec, cfg.robot.period) for spec in args.fault)
    record = args.record
    if args.plot:
        try:
            args.plot.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UsageError(
                f"--plot {args.plot}: cannot create the directory: {exc.strerror or exc}"
            ) from None
    if args.plot and record is None:
        record = args.plot / "recording.npz"
    periods = round(args.duration / cfg.robot.period) if args.duration else None
    dashboard = None
    from .ui.dashboard import stdout_is_terminal

    if not args.no_dashboard and stdout_is_terminal():  # through a pipe: the summary only
        from .ui.live import dashboard_observer

        dashboard = dashboard_observer(cfg, bus, lockstep=args.mode == "lockstep")
    opts = RunOptions(
        mode=args.mode,
        periods=periods,
        repeat=args.repeat,
        record=record,
        can_log=args.can_log,
        bus=bus,
        dashboard=dashboard,
        force_bus_load=args.force,
        faults=faults,
        busy_wait=ROLE_BUSY_WAIT if args.busy_wait is None and args.rt_priority else args.busy_wait,
    )
    with stop_on_signals() as stop:  # SIGINT/SIGTERM/SIGHUP: the run ends cleanly, the rest is done
        with fifo_priority(args.rt_priority or None):
            result = run(cfg, opts)
        console.print(summary_table(result, title=f"{cfg.law_name} ({cfg.arithmetic}, {args.mode})"))
        if args.plot:
            from .reports.plots import write_run_plots

            arrays, meta = load_recording(record)
            files = write_run_plots(arrays, meta, cfg.robot.controller_mechanism(), args.plot)
            console.print("figures: " + ", ".join(str(f) for f in files))
        summary = result.faults
        for spec, reached, done in zip(
            summary.get("faults", ()), summary.get("reached", ()), summary.get("per_fault", ()), strict=True
        ):
            what = ", ".join(f"{k} {v}" for k, v in done.items()) or ("active" if reached else "not reached")
            console.print(f"fault {escape(spec)}: {what}")
        if result.ended_by.startswith("firmware stop"):
            console.print(f"[yellow]the firmware stopped the drives: {escape(result.stop_reason)}[/]")
            for who, losses in result.bus_losses.items():  # a cause the stop reason cannot see
                console.print(f"[yellow]  kernel losses, {who}: {losses.describe()}[/]")
    code = result.exit_code
    if code == exit_codes.COMPLETED and stop():  # a signal after the run ended (e.g. while plotting)
        code = stop.exit_code or code
    return code


def cmd_busload(args: argparse.Namespace, console: Console) -> int:
    from firmware_model.codec import MessageSet

    from .runners.session import configured_bus_load

    cfg = load_run_config(args.config)
    report = configured_bus_load(cfg, MessageSet.load(), args.bitrate or cfg.bus.bitrate)
    console.print(report.format_table(per_frame=True))
    if report.warning:
        console.print(f"[yellow]{report.warning}[/]")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="redpar-hil",
        description=__doc__.splitlines()[0],
        epilog="Without a COMMAND, run is run: `redpar-hil --mode lockstep` is `redpar-hil run --mode "
        "lockstep` (see redpar-hil run --help).",
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    r = sub.add_parser(
        "run",
        help="run the HIL simulation (the default command)",
        epilog=EXIT_CODES_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_run_options(r)
    r.set_defaults(func=cmd_run)
    b = sub.add_parser(
        "busload",
        help="worst-case bus load of the configured message set",
        description="Worst-case bus load of the message set per frame and in total: bits per frame "
        "with worst-case bit stuffing (DESIGN.md §4), at the configured period, dividers and bit rate.",
    )
    b.add_argument(
        "--config",
        type=Path,
        metavar="FILE.toml",
        help="run configuration laid over the shipped defaults: its [robot.timing] period, "
        "[firmware] telemetry_divider, [rig] tpdo2_divider and [bus] bitrate set the load",
    )
    b.add_argument(
        "--bitrate",
        type=_bitrate,
        metavar="BIT/S",
        help="bit rate in bit/s (default: the config's [bus] bitrate, 1000000)",
    )
    b.set_defaults(func=cmd_busload)
    for name, module in REPORT_COMMANDS:
        if importlib.util.find_spec(f"redpar_hil.reports.{module}") is None:
            continue  # not installed in this build
        importlib.import_module(f"redpar_hil.reports.{module}").register(sub, name)
    return p


def main(argv: Sequence[str] | None = None, default_command: str | None = None) -> int:
    """Entry point; returns the exit code (redpar_hil.exit_codes).

    Arguments that do not start with a subcommand are `run`'s (`redpar-hil --mode lockstep`); only
    a bare -h/--help shows the top-level help, unless ``default_command`` is given
    (tools/hil_sim.py: everything, --help too, is `run`)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    commands = parser._subparsers._group_actions[0].choices
    if not argv or argv[0] not in commands:
        if default_command:
            argv = [default_command, *argv]
        elif argv[:1] not in (["-h"], ["--help"]):
            argv = ["run", *argv]
    err = Console(stderr=True)
    try:
        args = parser.parse_args(argv)
    except _ArgumentError as exc:
        err.print(escape(" ".join(str(exc).split())), highlight=False, soft_wrap=True)
        return EXIT_USAGE
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE
    console = Console()
    func: Callable[[argparse.Namespace, Console], int] = args.func
    # `run` takes a signal at a period boundary (cmd_run); a command of many runs (bench, compare,
    # tune) stops on SIGTERM / SIGHUP as on Ctrl-C, at once, instead of going on with its next run
    stop = None
    try:
        with contextlib.nullcontext() if func is cmd_run else stop_on_signals(defer=False) as stop:
            return func(args, console)
    except (UsageError, *USER_ERRORS) as exc:
        line = escape(" ".join(str(exc).split()))  # one line, and brackets are text, not markup
        err.print(f"[bold red]redpar-hil: error:[/] {line}", highlight=False, soft_wrap=True)
        return EXIT_USAGE
    except KeyboardInterrupt:
        err.print("redpar-hil: interrupted")
        return exit_codes.interrupted(getattr(stop, "signum", None) or signal.SIGINT)


if __name__ == "__main__":
    sys.exit(main())
