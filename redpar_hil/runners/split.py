"""`--role split`: the controller, the rig and the monitor as three OS processes on one shared bus.

The bus: the one given (--interface/--channel, not `virtual`), else SocketCAN `vcan0` when it is
up, else python-can's udp_multicast on an interface-local IPv6 group of its own (``ff11:…``: the
datagrams never leave this machine; redpar_hil.wire.udp), else - where no interface can carry the
group, or with ``--interface remote`` - a python-can-remote bus server this command starts on
127.0.0.1 and a free port (redpar_hil.wire.remote) and stops at the end.  Start order: the monitor,
then the rig (the drives power up first, as on a machine), then the controller: as NMT master it
resets the drives and waits for their boot-ups (any order works: docs/HARDWARE.md).

Each party runs `redpar-hil run --role R` with the same options, in its own process group, with
SIGTERM sent to it should this command die in any way (PR_SET_PDEATHSIG), so none is left behind;
the monitor runs at a lower priority (nice), so that drawing the dashboard never delays the rig.
The monitor draws the dashboard on this terminal; the controller's and the rig's lines are shown
at the end.  The run ends when the controller ends (its periods done, or a firmware stop, or a
bus loss); then the rig and the monitor get SIGTERM, then the server.  Ctrl-C / SIGTERM / SIGHUP
here stop the controller first (its recording is written), then the others.  Faults (--fault) go
to both parties, and each applies those that act in it.

A party that dies is reported by the others through the wire: the rig gone - the firmware's
missing-TPDO1 quick stop (exit code FIRMWARE_STOP); the controller gone - the drives fault on
their SYNC watchdog; the bus server gone - every party ends with one "CAN bus lost" line (exit
code BUS_LOST).  --record and --can-log are merged from the parties' parts: the controller's rows
with the plant's truth of the rig (x_true, internal_torque per SYNC), and the frames of both in
the order the `all` role logs them; in lockstep both are bit-identical to the `all` run's.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from rich.console import Console

from .. import exit_codes
from ..settings import RunConfig
from ..wire.bus import BusOpenError, BusSettings, open_bus, resolve_bus_settings, socketcan_available
from ..wire.remote import BusServer, BusServerError, die_with_parent, shutdown_quietly
from ..wire.udp import interface_local_group
from .pacer import SPLIT_RT_PRIORITY, fifo_permitted
from .recorder import Recorder, check_outputs, load_recording, running_rows
from .roles import LOCKSTEP_SYNC_SILENCE, RoleError
from .signals import StopRequest, stop_on_signals

READY_TIMEOUT = 180.0  # s for a party to start and open the bus: a hang guard (imports on a busy
# machine, 4x slower inside User-Mode Linux, a babbling node taking its share of the CPU)
STOP_TIMEOUT = 10.0  # s a party has to end after SIGTERM before it is killed
BUS_LOSS_TIMEOUT = 10.0  # s the parties have to notice a dead bus server by themselves
CONTROLLER_LOSS_WAIT = LOCKSTEP_SYNC_SILENCE + 0.5  # s the rig gets to react to a dead controller
PARTIES = ("monitor", "rig", "controller")  # in the order they start
MONITOR_NICE = 10  # the monitor (and its dashboard) yields the CPU to the controller and the rig


class SplitError(RoleError):
    """The split could not be started."""


@dataclass
class Party:
    """One child process and where its output goes."""

    role: str
    process: subprocess.Popen[bytes]
    log: Path | None
    ready: Path
    code: int | None = None
    _log_file: IO[bytes] | None = field(default=None, repr=False)

    @property
    def alive(self) -> bool:
        return self.process.poll() is None

    def signal(self, signum: int) -> None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.process.pid, signum)

    def stop(self, timeout: float = STOP_TIMEOUT) -> int:
        """SIGTERM, then SIGKILL after ``timeout``; the exit code (negative: killed by signal)."""
        if self.alive:
            self.signal(signal.SIGTERM)
            try:
                self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                self.signal(signal.SIGKILL)
                self.process.wait()
        self.code = self.process.wait()
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None
        return self.code

    def lines(self, limit: int = 20) -> list[str]:
        if self.log is None or not self.log.exists():
            return []
        text = self.log.read_text(errors="replace").splitlines()
        return [ln for ln in text if ln.strip()][-limit:]


def _forward(args: argparse.Namespace) -> list[str]:
    """The options every party gets: the run's configuration, not its outputs, bus or faults
    (--duration is the controller's: it ends the run)."""
    out: list[str] = []
    for flag, value in (
        ("--controller", args.controller),
        ("--arith", args.arith),
        ("--firmware", args.firmware),
        ("--config", str(Path(args.config).resolve()) if args.config else None),
        ("--seed", args.seed),
        ("--mode", args.mode),
        ("--busy-wait", repr(args.busy_wait) if args.busy_wait is not None else None),
        ("--bitrate", args.bitrate),
    ):
        if value is not None:
            out += [flag, str(value)]

    for flag, on in (
        ("--no-projection", args.no_projection),
        ("--ideal", args.ideal),
        ("--force", args.force),
    ):
        if on:
            out.append(flag)
    return out


def _shared_bus(bus: BusSettings, cfg: RunConfig, console: Console) -> BusSettings | None:
    """The bus the parties share, or None: start a loopback bus server."""
    settings = resolve_bus_settings(bus, BusSettings(cfg.bus.interface, cfg.bus.channel, cfg.bus.bitrate))
    if bus.interface == "remote" and not bus.channel:
        return None  # asked for the loopback server
    if bus.interface == "udp_multicast" and not bus.channel:
        settings = BusSettings("udp_multicast", interface_local_group(), settings.bitrate)
    elif settings.interface != "virtual":
        return settings
    elif bus.interface == "virtual":
        raise SplitError(
            "--role split needs a bus shared between processes, not python-can's in-process virtual "
            "bus; leave out --interface (SocketCAN vcan0 if present, else an interface-local "
            "udp_multicast group, else a loopback bus server)"
        )
    else:
        ok, _ = socketcan_available()
        if ok:
            return BusSettings("socketcan", "vcan0", settings.bitrate)
        settings = BusSettings("udp_multicast", interface_local_group(), settings.bitrate)
    try:  # can this machine carry the group? (a host with loopback only cannot)
        shutdown_quietly(open_bus(settings))
    except BusOpenError as exc:
        if bus.interface == "udp_multicast":
            raise SplitError(str(exc)) from None
        console.print(
            f"split: no interface-local multicast here ({exc.__cause__ or exc}): "
            "using a loopback bus server instead",
            highlight=False,
            soft_wrap=True,
        )
        return None
    return settings


def _rt_priority(args: argparse.Namespace) -> int | None:
    """The SCHED_FIFO priority of the controller and the rig: --rt-priority (0: none), by default
    SPLIT_RT_PRIORITY where this machine permits it.  Two hand-offs between processes a period: under
    CFS each waits for the woken party's share of a busy machine (≈ 1.4 ms a period at load 10 on
    this 2-CPU VM: lockstep 0.6× real time); under SCHED_FIFO none does (3.1-3.9× at the same load).
    Not by default on a single CPU: there a FIFO party that is busy (reading a babbling node's flood)
    keeps every other process - the other party, the monitor, the split itself - from running."""
    if args.rt_priority is not None:
        return args.rt_priority or None
    if len(os.sched_getaffinity(0)) < 2:
        return None
    return SPLIT_RT_PRIORITY if fifo_permitted(SPLIT_RT_PRIORITY) else None


def run_split(cfg: RunConfig, bus: BusSettings, args: argparse.Namespace, console: Console) -> int:
    """Start the parties, supervise them, merge what they wrote; the exit code."""
    if args.plot:
        raise SplitError("--plot is not available with --role split: plot the --record file afterwards")
    check_outputs(args.record, args.can_log)
    cfg = cfg.resolved()
    shared = _shared_bus(bus, cfg, console)
    keep = getattr(args, "split_dir", None)
    work = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="redpar-split-"))
    work.mkdir(parents=True, exist_ok=True)
    server: BusServer | None = None
    parties: dict[str, Party] = {}
    code = exit_codes.COMPLETED
    # Ctrl-C / SIGTERM / SIGHUP: a stop request; the parties are then stopped in order (finally)
    with stop_on_signals() as stop:
        try:
            if shared is None:
                server = BusServer(log=work / "bus-server.log").start()
                shared = BusSettings("remote", server.channel, bus.bitrate or cfg.bus.bitrate)
            priority = _rt_priority(args)
            under = f"; controller and rig under SCHED_FIFO {priority}" if priority else ""
            console.print(f"split: {', '.join(PARTIES)} on {shared}{under}", highlight=False, soft_wrap=True)
            parties = _start(args, shared, work, server, stop, bool(cfg.faults), priority)
            code = _supervise(parties, server, console, stop)
        except KeyboardInterrupt:  # a second signal while a step did not come round
            code = stop.exit_code or exit_codes.interrupted(signal.SIGINT)
        except BusServerError as exc:
            raise SplitError(str(exc)) from None
        finally:
            with stop.shield():
                _stop_all(parties, server)
        if stop():
            code = stop.exit_code or code
    for role in ("controller", "rig", "monitor"):
        party = parties.get(role)
        if party is None:
            continue
        for line in party.lines():
            console.print(
                line if line.startswith(role) else f"{role}: {line}", highlight=False, soft_wrap=True
            )
        if party.code is not None and party.code < 0:
            console.print(f"{role}: ended by {signal.Signals(-party.code).name}", highlight=False)
    merged = _merge(args, work, cfg.robot.period)
    if merged:
        console.print("split: written " + ", ".join(merged), highlight=False, soft_wrap=True)
    if args.record is not None and args.record.exists() and str(args.record) in merged:
        s = split_summary(args.record)
        console.print(
            f"split: {s['periods']} periods ({s['running']} running), max tracking error (true) "
            f"{s['max_error'] * 1e6:.1f} µm",
            highlight=False,
        )
    if not keep:
        for f in work.iterdir():
            f.unlink(missing_ok=True)
        with contextlib.suppress(OSError):
            work.rmdir()
    return code


def _start(
    args: argparse.Namespace,
    shared: BusSettings,
    work: Path,
    server: BusServer | None,
    stop: StopRequest,
    configured_faults: bool,
    rt_priority: int | None,
) -> dict[str, Party]:
    base = [sys.executable, "-m", "redpar_hil.cli", "run", *_forward(args)]
    faults = [a for spec in args.fault or () for a in ("--fault", spec)]
    if faults or configured_faults:
        faults.append("--split-faults")  # the controller and the rig each apply the faults that act in it
    base += ["--interface", str(shared.interface), "--channel", str(shared.channel)]
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    parties: dict[str, Party] = {}

    def spawn(role: str, extra: list[str], terminal: bool, nice: int = 0) -> Party:
        ready = work / f"{role}.ready"
        ready.unlink(missing_ok=True)
        log = None if terminal else work / f"{role}.out"
        out: IO[bytes] | None = open(log, "wb") if log else None  # noqa: SIM115 - closed in Party.stop
        cmd = [*base, "--role", role, "--ready-file", str(ready), *extra]
        proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=out if out is not None else None,
            env=env,
            start_new_session=True,  # Ctrl-C reaches this command only; it stops the parties in order
            preexec_fn=(lambda: (die_with_parent(), os.nice(nice))) if nice else die_with_parent,
        )
        party = Party(role, proc, log, ready, _log_file=out)
        parties[role] = party
        return party

    dashboard = not args.no_dashboard
    spawn("monitor", [] if dashboard else ["--no-dashboard"], terminal=dashboard, nice=MONITOR_NICE)
    priority = ["--rt-priority", str(rt_priority)] if rt_priority else []
    rig = ["--no-dashboard", *faults, *priority]
    if args.record:
        rig += ["--record", str(work / "rig.npz")]
    spawn("rig", rig, terminal=False)
    _await_ready(parties, ("monitor", "rig"), server, stop)
    ctrl = ["--no-dashboard", *faults, *priority]
    if args.duration:
        ctrl += ["--duration", repr(args.duration)]
    if args.repeat:
        ctrl.append("--repeat")
    if args.record:
        ctrl += ["--record", str(work / "controller.npz")]
    if args.can_log:  # the wire from the controller's own handle on it (runners.canlog)
        ctrl += ["--can-log", str(args.can_log.resolve())]
    spawn("controller", ctrl, terminal=False)
    _await_ready(parties, ("controller",), server, stop)
    info = {
        **{r: p.process.pid for r, p in parties.items()},
        "server": server.process.pid if server and server.process else None,
        "interface": shared.interface,
        "channel": shared.channel,
    }
    partial = work / "parties.json.partial"
    partial.write_text(json.dumps(info))
    partial.replace(work / "parties.json")  # whole or absent for whoever waits for it
    return parties


def _await_ready(
    parties: dict[str, Party], roles: tuple[str, ...], server: BusServer | None, stop: StopRequest
) -> None:
    deadline = time.monotonic() + READY_TIMEOUT
    while not all(parties[r].ready.exists() for r in roles) and not stop():
        for r in roles:
            if not parties[r].alive:
                lines = parties[r].lines(3)
                why = lines[-1] if lines else f"exit code {parties[r].process.returncode}"
                raise SplitError(f"the {r} did not start: {why}")
        if server is not None and not server.alive:
            raise SplitError("the CAN bus server ended while the parties started")
        if time.monotonic() > deadline:
            raise SplitError(f"the {', '.join(roles)} did not open the bus within {READY_TIMEOUT:g} s")
        time.sleep(0.02)


def _supervise(
    parties: dict[str, Party], server: BusServer | None, console: Console, stop: StopRequest
) -> int:
    """Until the controller ends (or the bus server dies); the command's exit code."""
    ctrl = parties["controller"]
    server_lost: float | None = None
    while not stop():
        if not ctrl.alive:
            code = ctrl.process.returncode
            if server_lost is not None:
                return exit_codes.BUS_LOST
            if code >= 0:
                return code
            # killed: give the drives their SYNC watchdog reaction (and the rig its report) first
            console.print(
                f"split: the controller was ended by {signal.Signals(-code).name}; "
                "the drives' SYNC watchdogs take over",
                highlight=False,
            )
            time.sleep(CONTROLLER_LOSS_WAIT)
            return 128 - code
        if server is not None and not server.alive and server_lost is None:
            console.print(
                "split: the CAN bus server ended; waiting for the parties to notice", highlight=False
            )
            server_lost = time.monotonic()
        if server_lost is not None and time.monotonic() - server_lost > BUS_LOSS_TIMEOUT:
            return exit_codes.BUS_LOST
        time.sleep(0.02)
    return stop.exit_code or exit_codes.interrupted(signal.SIGINT)


def _stop_all(parties: dict[str, Party], server: BusServer | None) -> None:
    """Controller first (it writes its recording), then the rig and the monitor, then the server."""
    for role in ("controller", "rig", "monitor"):
        if role in parties:
            parties[role].stop()
    if server is not None:
        server.stop()


# ---------------------------------------------------------------------------------- merging
def _merge(args: argparse.Namespace, work: Path, period: float) -> list[str]:
    written = []
    if args.record is not None and (work / "controller.npz").exists():
        merge_recording(work / "controller.npz", work / "rig.npz", args.record, period)
        written.append(str(args.record))
    if args.can_log is not None and args.can_log.exists():
        written.append(str(args.can_log))  # the controller's: the wire as its own handle saw it
    return written


def merge_recording(controller: Path, rig: Path, out: Path, period: float) -> Path:
    """The controller's rows with the rig's truth of the plant at each SYNC (x_true,
    internal_torque), matched by the SYNC's counter (period n sends counter n mod 240 + 1); NaN in
    the periods the rig did not see (before it came, after it went, a SYNC lost or so late that the
    rig had coasted that period); metadata of both."""
    arrays, meta = load_recording(controller)
    n = len(arrays["t"])
    x_true = np.full((n, 2), math.nan)
    internal = np.full(n, math.nan)
    if rig.exists():
        with np.load(rig, allow_pickle=False) as z:
            rig_meta = json.loads(str(z["meta"]))
            rows = _sync_rows(z["counter"], np.rint(z["t"] / period).astype(np.int64), n)
            kept = np.flatnonzero(rows >= 0)
            x_true[rows[kept]] = z["x_true"][kept]
            internal[rows[kept]] = z["internal_torque"][kept]
        for key in (
            "rig_rejected",
            "rig_rejections",
            "sync_timeouts",
            "drive_faults",
            "syncs",
            "cpu_per_period",
            "faults",
        ):
            if key in rig_meta:
                meta[f"rig_{key}" if not key.startswith("rig_") else key] = rig_meta[key]
        meta["bus_losses"] = {**meta.get("bus_losses", {}), **rig_meta.get("bus_losses", {})}
    arrays["x_true"] = x_true
    arrays["internal_torque"] = internal
    rec = Recorder(out, {**meta, "role": "split"})
    for name in rec.rows:
        rec.rows[name] = list(arrays[name])
    return rec.save()


def _sync_rows(counters: np.ndarray, periods: np.ndarray, n: int) -> np.ndarray:
    """The controller's period of each of the rig's SYNCs (-1: none of the run's): from the rig's
    period count for the first, then the next period whose counter is the SYNC's (a SYNC the rig
    never got skips counters; one it got late and coasted over does not)."""
    rows = np.full(len(counters), -1, dtype=np.int64)
    j = -1
    for i, (c, p) in enumerate(zip(counters.tolist(), periods.tolist(), strict=True)):
        start = p if j < 0 else j + 1
        k = next((k for k in range(start, start + 240) if k % 240 + 1 == c), None)
        if k is None or k >= n:
            break
        rows[i] = j = k
    return rows


def split_summary(record: Path) -> dict[str, Any]:
    """Tracking figures of a merged recording (RUNNING rows; true error where the rig reported)."""
    arrays, _ = load_recording(record)
    rows = running_rows(arrays)
    err = np.linalg.norm(arrays["x_des"][rows] - arrays["x_true"][rows], axis=1)
    return {
        "periods": len(arrays["t"]),
        "running": int(rows.sum()),
        "max_error": float(np.nanmax(err, initial=0.0)),
    }
