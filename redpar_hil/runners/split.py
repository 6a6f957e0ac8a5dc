"""`--role split`: the controller, the rig and the monitor as three OS processes on one shared bus.

The bus: the one given (--interface/--channel, not `virtual`), else SocketCAN `vcan0` when it is
up, else a python-can-remote bus server this command starts on 127.0.0.1 and a free port
(redpar_hil.wire.remote) and stops at the end.  Start order: monitor and controller, then - once
both are on the bus - the rig, whose boot-up the controller waits for (so SYNC 0 reaches it).

Each party runs `redpar-hil run --role R` with the same options, in its own process group, with
SIGTERM sent to it should this command die in any way (PR_SET_PDEATHSIG), so none is left behind.
The monitor draws the dashboard on this terminal; the controller's and the rig's lines are shown
at the end.  The run ends when the controller ends (its periods done, or a firmware stop, or a
bus loss); then the rig and the monitor get SIGTERM, then the server.  Ctrl-C / SIGTERM / SIGHUP
here stop the controller first (its recording is written), then the others.

A party that dies is reported by the others through the wire: the rig gone - the firmware's
missing-TPDO1 quick stop (exit code FIRMWARE_STOP); the controller gone - the drives fault on
their SYNC watchdog; the bus server gone - every party ends with one "CAN bus lost" line (exit
code BUS_LOST).  --record is merged from the parties' parts: the controller's rows with the plant's
truth of the rig (x_true, internal_torque per SYNC); --can-log is the controller's (it logs the wire
from a handle of its own: runners.canlog).  In lockstep both are bit-identical to the `all` run's.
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
from ..wire.bus import BusSettings, resolve_bus_settings, socketcan_available
from ..wire.remote import BusServer, BusServerError, die_with_parent
from .canlog import CAN_LOG_SUFFIXES
from .recorder import Recorder, RecorderError, load_recording, running_rows
from .roles import LOCKSTEP_SYNC_SILENCE, RoleError, _check_output
from .signals import StopRequest, stop_on_signals

READY_TIMEOUT = 60.0  # s for a party to start and open the bus (imports on a busy machine)
STOP_TIMEOUT = 10.0  # s a party has to end after SIGTERM before it is killed
BUS_LOSS_TIMEOUT = 10.0  # s the parties have to notice a dead bus server by themselves
CONTROLLER_LOSS_WAIT = LOCKSTEP_SYNC_SILENCE + 0.5  # s the rig gets to react to a dead controller
PARTIES = ("monitor", "controller", "rig")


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
    """The options every party gets: the run's configuration, not its outputs or bus."""
    out: list[str] = []
    for flag, value in (
        ("--controller", args.controller),
        ("--arith", args.arith),
        ("--config", str(Path(args.config).resolve()) if args.config else None),
        ("--seed", args.seed),
        ("--mode", args.mode),
        ("--duration", repr(args.duration) if args.duration else None),
        ("--busy-wait", repr(args.busy_wait) if args.busy_wait is not None else None),
        ("--bitrate", args.bitrate),
    ):
        if value is not None:
            out += [flag, str(value)]
    for flag, on in (
        ("--no-projection", args.no_projection),
        ("--ideal", args.ideal),
        ("--repeat", args.repeat),
        ("--force", args.force),
    ):
        if on:
            out.append(flag)
    return out


def _shared_bus(bus: BusSettings, cfg: RunConfig) -> BusSettings | None:
    """The bus the parties share, or None: start a loopback bus server."""
    settings = resolve_bus_settings(bus, BusSettings(cfg.bus.interface, cfg.bus.channel, cfg.bus.bitrate))
    if settings.interface != "virtual":
        return settings
    if bus.interface == "virtual":
        raise SplitError(
            "--role split needs a bus shared between processes, not python-can's in-process virtual "
            "bus; leave out --interface (SocketCAN vcan0 if present, else a loopback bus server)"
        )
    ok, _ = socketcan_available()
    return BusSettings("socketcan", "vcan0", settings.bitrate) if ok else None


def run_split(cfg: RunConfig, bus: BusSettings, args: argparse.Namespace, console: Console) -> int:
    """Start the parties, supervise them, merge what they wrote; the exit code."""
    if args.plot:
        raise SplitError("--plot is not available with --role split: plot the --record file afterwards")
    for path, what in ((args.record, "record to"), (args.can_log, "log CAN frames to")):
        if path is not None:
            _check_output(path, what)
    if args.can_log is not None and args.can_log.suffix.lower() not in CAN_LOG_SUFFIXES:
        raise RecorderError(
            f"cannot log CAN frames to {args.can_log}: unknown format {args.can_log.suffix!r}; "
            f"use one of {', '.join(CAN_LOG_SUFFIXES)}"
        )
    cfg = cfg.resolved()
    shared = _shared_bus(bus, cfg)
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
            console.print(f"split: {', '.join(PARTIES)} on {shared}", highlight=False, soft_wrap=True)
            parties = _start(args, shared, work, server, stop)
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
    merged = _merge(args, work)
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
    args: argparse.Namespace, shared: BusSettings, work: Path, server: BusServer | None, stop: StopRequest
) -> dict[str, Party]:
    base = [sys.executable, "-m", "redpar_hil.cli", "run", *_forward(args)]
    base += ["--interface", str(shared.interface), "--channel", str(shared.channel)]
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    parties: dict[str, Party] = {}

    def spawn(role: str, extra: list[str], terminal: bool) -> Party:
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
            preexec_fn=die_with_parent,
        )
        party = Party(role, proc, log, ready, _log_file=out)
        parties[role] = party
        return party

    dashboard = not args.no_dashboard
    spawn("monitor", [] if dashboard else ["--no-dashboard"], terminal=dashboard)
    ctrl = ["--no-dashboard", "--wait-boot"]
    if args.record:
        ctrl += ["--record", str(work / "controller.npz")]
    if args.can_log:
        ctrl += ["--can-log", str(args.can_log.resolve())]
    spawn("controller", ctrl, terminal=False)
    _await_ready(parties, ("monitor", "controller"), server, stop)
    rig = ["--no-dashboard"]
    if args.record:
        rig += ["--record", str(work / "rig.npz")]
    spawn("rig", rig, terminal=False)
    _await_ready(parties, ("rig",), server, stop)
    (work / "parties.json").write_text(
        json.dumps(
            {
                **{r: p.process.pid for r, p in parties.items()},
                "server": server.process.pid if server and server.process else None,
                "interface": shared.interface,
                "channel": shared.channel,
            }
        )
    )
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
def _merge(args: argparse.Namespace, work: Path) -> list[str]:
    written = []
    if args.record is not None and (work / "controller.npz").exists():
        merge_recording(work / "controller.npz", work / "rig.npz", args.record)
        written.append(str(args.record))
    if args.can_log is not None and args.can_log.exists():
        written.append(str(args.can_log))  # the controller's
    return written


def merge_recording(controller: Path, rig: Path, out: Path) -> Path:
    """The controller's rows with the rig's truth of the plant at each SYNC (x_true,
    internal_torque: NaN where the rig had gone); metadata of both."""
    arrays, meta = load_recording(controller)
    n = len(arrays["t"])
    x_true = np.full((n, 2), math.nan)
    internal = np.full(n, math.nan)
    if rig.exists():
        with np.load(rig, allow_pickle=False) as z:
            rig_meta = json.loads(str(z["meta"]))
            m = min(n, len(z["t"]))
            if not np.array_equal(z["t"][:m], arrays["t"][:m]):
                raise RecorderError(f"cannot merge {rig} into {controller}: the SYNC times differ")
            x_true[:m] = z["x_true"][:m]
            internal[:m] = z["internal_torque"][:m]
        for key in ("rig_rejected", "rig_rejections", "sync_timeouts", "drive_faults", "syncs"):
            if key in rig_meta:
                meta[f"rig_{key}" if not key.startswith("rig_") else key] = rig_meta[key]
        meta["bus_losses"] = {**meta.get("bus_losses", {}), **rig_meta.get("bus_losses", {})}
    arrays["x_true"] = x_true
    arrays["internal_torque"] = internal
    rec = Recorder(out, {**meta, "role": "split"})
    for name in rec.rows:
        rec.rows[name] = list(arrays[name])
    return rec.save()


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
