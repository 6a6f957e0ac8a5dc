"""The single-party roles for a bus shared between processes (SocketCAN, or any real interface):

- `controller`: the firmware alone, paced by the wall clock; the rig (simulated or real drives)
  answers from elsewhere on the bus;
- `rig`: the plant and the four simulated drives alone, driven by the SYNCs of another
  controller (the firmware model in another process, or a real controller board: HIL);
- `monitor`: listen, decode, show.

On `virtual` these roles cannot meet anyone (the virtual bus lives inside one process), so they
are refused with a hint.
"""

from __future__ import annotations

import argparse
import time

import can
from rich.console import Console

from firmware_model.codec import MessageSet

from ..settings import RunConfig
from ..wire.bus import BusSettings, open_bus, resolve_bus_settings
from .pacer import Pacer
from .session import build_firmware, build_reference, build_rig


class RoleError(ValueError):
    """A role that cannot work on the chosen bus."""


def run_role(role: str, cfg: RunConfig, bus: BusSettings, args: argparse.Namespace, console: Console) -> int:
    settings = resolve_bus_settings(bus, BusSettings(cfg.bus.interface, cfg.bus.channel, cfg.bus.bitrate))
    if settings.interface == "virtual":
        raise RoleError(
            f"role {role!r} needs a bus shared with another process, but {settings} is python-can's "
            "in-process virtual bus; use --interface socketcan --channel vcan0 (or a real interface), "
            "or --role all"
        )
    messages = MessageSet.load()
    with open_bus(settings) as handle:
        try:
            if role == "controller":
                _controller(cfg, messages, handle, args, console)
            elif role == "rig":
                _rig(cfg, messages, handle, console)
            else:
                from ..ui.dashboard import run_monitor

                run_monitor(handle, messages, dashboard=not args.no_dashboard)
        except KeyboardInterrupt:
            console.print("stopped")
    return 0


def _controller(
    cfg: RunConfig, messages: MessageSet, bus: can.BusABC, args: argparse.Namespace, console: Console
) -> None:
    periods = round(args.duration / cfg.robot.period) if args.duration else None
    traj, reference = build_reference(cfg, periods, args.repeat)
    total = periods or (None if args.repeat else traj.n_samples)
    fw = build_firmware(cfg, messages, reference)
    ts = cfg.robot.period
    clock = time.perf_counter
    pacer = Pacer(ts, busy_wait=None, start_delay=0.05)
    n = 0
    while total is None or n < total:
        if pacer.wait(n) > 0.5 * ts:
            fw.note_overrun()
        due = pacer.boundary(n)
        for fid, data in fw.start_period():
            bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
        frames = []
        deadline = due + 0.6 * ts
        while (remaining := deadline - clock()) > 0:
            msg = bus.recv(remaining)
            if msg is None:
                break
            frames.append((msg.arbitration_id, bytes(msg.data)))
        for fid, data in fw.finish_period(frames):
            bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
        n += 1
    console.print(f"controller: {n} periods, mode {fw.status.mode.name}, {fw.status.stop_reason}")


def _rig(cfg: RunConfig, messages: MessageSet, bus: can.BusABC, console: Console) -> None:
    with build_rig(cfg, bus, messages) as rig:
        rig.realtime = True
        console.print(f"rig: serving drives 1-4 on {bus.channel_info}; Ctrl-C stops")
        t0 = time.perf_counter()
        while True:
            rig.poll(timeout=0.001)
            rig.on_time(time.perf_counter() - t0)
