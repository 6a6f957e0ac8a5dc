"""The ``[boot]`` table of a run configuration: how the controller boots and configures its drives
(``firmware_model.boot``, docs/CANOPEN.md). Everything is optional; what it leaves out follows the
rest of the configuration (SYNC cycle = the robot's period, RPDO deadline and SYNC watchdog = the
``[rig]`` time-outs, TPDO2 transmission type = ``[rig] tpdo2_divider``), so a user names only what
their drives need differently, e.g. another identity::

    [boot]
    vendor_id = 0x0000009A     # -1: not checked
    product_code = -1
    reset = "node"             # "communication" (default), "node", "none"
    [[boot.write]]             # extra SDO writes after the standard ones (replace the default list)
    index = 0x2000
    value = 5
    size = 2
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from firmware_model.boot import DEFAULT_OBJECTS, RESETS, BootConfig
from firmware_model.units import DriveScaling

from .config import Table

__all__ = ["BootOptions", "boot_config", "boot_options"]

_IDENTITY = ("device_type", "vendor_id", "product_code", "revision")
_DEFAULT_IDENTITY = {k: getattr(BootConfig, k) for k in _IDENTITY}


@dataclass(frozen=True)
class BootOptions:
    """The validated ``[boot]`` table (None: follow the rest of the configuration)."""

    enabled: bool = True
    reset: str = "communication"
    boot_timeout: float = 2.0  # s
    sdo_timeout: float = 0.1  # s
    identity: dict[str, int | None] = field(default_factory=lambda: dict(_DEFAULT_IDENTITY))
    heartbeat: float = 1.0  # s, the drives' producer time
    heartbeat_timeout: float = 1.5  # s, the controller's consumer time of each drive
    controller_heartbeat_timeout: float = 1.5  # s, the drives' consumer time of the controller
    objects: dict[str, tuple[int, int]] = field(default_factory=lambda: dict(DEFAULT_OBJECTS))
    writes: tuple[tuple[int, int, int, int], ...] | None = None  # None: the SYNC watchdog (0x2000)
    # 0x605A (docs/FAULTS.md): 3, each drive's velocity loop toward zero at once, within its torque
    # limit - a damper on each axis, consistent on the closed mechanism (the ramps of 1, 2 fight)
    quick_stop_option: int = 3
    quick_stop_deceleration: float = 20.0  # rad/s² at the arm -> 0x6085 in increments/s²
    # with an anti-backlash preload: each drive's home offset (0x607C) takes out the half play its
    # motor sits away from its arm, on the preload's side (docs/BACKLASH.md)
    flank_compensation: bool = True


def _object(t: Table, key: str, value: Any) -> tuple[int, int]:
    if isinstance(value, int) and not isinstance(value, bool) and 0 <= value <= 0xFFFF:
        return value, 0
    pair = isinstance(value, list) and len(value) == 2 and all(isinstance(v, int) for v in value)
    if pair and 0 <= value[0] <= 0xFFFF and 0 <= value[1] <= 0xFF:
        return value[0], value[1]
    raise t.error(key, f"expected an object index (0x6040) or [index, subindex], got {value!r}")


def boot_options(t: Table) -> BootOptions:
    """Read and check a ``[boot]`` table (unknown keys refused, naming the valid ones)."""
    d = BootOptions()
    identity = {}
    for key in _IDENTITY:
        v = t.number(key, _DEFAULT_IDENTITY[key], integer=True, low=-1, high=0xFFFFFFFF)
        identity[key] = None if v == -1 else v
    objects = dict(d.objects)
    o = t.table("objects", required=False)
    for key in list(o.take_all()):
        objects[key] = _object(o, key, o.value(key))
    writes = None
    raw = t.value("write", None)
    if raw is not None:
        if not isinstance(raw, list):
            raise t.error("write", "expected [[boot.write]] tables (index, subindex, value, size)")
        out = []
        for n, item in enumerate(raw):
            if not isinstance(item, dict):
                raise t.error("write", f"entry {n + 1}: expected a table, got {item!r}")
            w = Table(item, f"{t._key('write')}[{n + 1}]", t._source)
            size = w.number("size", 4, integer=True, low=1, high=4)
            index = w.number("index", integer=True, low=0, high=0xFFFF)
            sub = w.number("subindex", 0, integer=True, low=0, high=0xFF)
            value = w.number("value", integer=True, low=-(1 << (8 * size - 1)), high=(1 << (8 * size)) - 1)
            w.finish()
            out.append((index, sub, value, size))
        writes = tuple(out)
    opts = BootOptions(
        enabled=t.boolean("enabled", d.enabled),
        reset=t.choice("reset", RESETS, d.reset),
        boot_timeout=t.number("boot_timeout", d.boot_timeout, low=0.0, low_open=True, high=600.0),
        sdo_timeout=t.number("sdo_timeout", d.sdo_timeout, low=0.0, low_open=True, high=60.0),
        identity=identity,
        heartbeat=t.number("heartbeat", d.heartbeat, low=0.001, high=65.535),
        heartbeat_timeout=t.number("heartbeat_timeout", d.heartbeat_timeout, low=0.0, high=65.535),
        controller_heartbeat_timeout=t.number(
            "controller_heartbeat_timeout", d.controller_heartbeat_timeout, low=0.0, high=65.535
        ),
        objects=objects,
        writes=writes,
        quick_stop_option=t.number("quick_stop_option", d.quick_stop_option, integer=True, low=0, high=8),
        quick_stop_deceleration=t.number(
            "quick_stop_deceleration", d.quick_stop_deceleration, low=0.0, low_open=True, high=1e4
        ),
        flank_compensation=t.boolean("flank_compensation", d.flank_compensation),
    )
    t.finish()
    for key, producer in (("heartbeat_timeout", opts.heartbeat), ("controller_heartbeat_timeout", 1.0)):
        timeout = getattr(opts, key)
        if timeout and timeout <= producer:
            raise t.error(
                key, f"{timeout} s must exceed the heartbeat it watches ({producer} s) or be 0 (off)"
            )
    return opts


def boot_config(
    opts: BootOptions,
    period: float,
    rig: Any,
    scaling: DriveScaling | None = None,
    home_offsets: tuple[int, ...] | None = None,
) -> BootConfig | None:
    """The firmware's boot configuration for a robot period, the [rig] settings, the drives' units
    (`scaling`, for the quick stop deceleration; None: 0x6085 not written) and the home offsets the
    drives get (increments; None: not written) - None if the boot-up is disabled."""
    if not opts.enabled:
        return None
    decel = None if scaling is None else round(opts.quick_stop_deceleration / scaling.rad_per_increment)
    ms = period * 1000.0
    deadline = rig.rpdo_timeout * ms
    writes = opts.writes if opts.writes is not None else ((0x2000, 0, rig.sync_timeout, 2),)
    return BootConfig(
        reset=opts.reset,
        boot_timeout=max(1, math.ceil(opts.boot_timeout / period - 1e-9)),
        sdo_timeout=max(1, math.ceil(opts.sdo_timeout / period - 1e-9)),
        device_type=opts.identity["device_type"],
        vendor_id=opts.identity["vendor_id"],
        product_code=opts.identity["product_code"],
        revision=opts.identity["revision"],
        sync_cycle_us=round(period * 1e6),
        rpdo_deadline_ms=math.floor(deadline + 1e-9),
        tpdo_types={"TPDO1": 1, "TPDO2": rig.tpdo2_divider},
        heartbeat_ms=round(opts.heartbeat * 1000),
        heartbeat_timeout_ms=round(opts.heartbeat_timeout * 1000),
        controller_heartbeat_timeout_ms=round(opts.controller_heartbeat_timeout * 1000),
        objects=dict(opts.objects),
        quick_stop_option=opts.quick_stop_option,
        quick_stop_deceleration=decel,
        home_offsets=home_offsets,
        extra=writes,
    )
