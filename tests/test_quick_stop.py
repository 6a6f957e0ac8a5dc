"""The CiA 402 quick stop through the full loop: after the firmware stops the drives (here: drive 3's
EMCY), each drive brakes its own axis to standstill (0x605A, 0x6085), is disabled only at standstill,
a holding brake holds the mechanism, and the run goes on recording until the axes are at rest."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

from firmware_model.cia402 import PowerState
from redpar_hil.faults import parse_fault
from redpar_hil.rig.rig import REST_SPEED
from redpar_hil.runners.driver import STOP_LIMIT
from redpar_hil.runners.run import RunOptions, run
from redpar_hil.settings import load_run_config
from redpar_hil.wire.bus import BusSettings

CFG = load_run_config()
TS = CFG.robot.period
EMCY = "emcy:drive3@1s,code=0x2310"
REST_WITHIN = 0.1  # s after the stop: the tool slower than REST_SPEED (measured 52 ms, option 3)
_channel = itertools.count()


class Trace:
    """Per period after the stop: each drive's power state and motor rate, the tool's speed and
    position, the internal torque."""

    def __init__(self, loop) -> None:
        self.rows: list[dict] = []

    def __call__(self, loop, n: int) -> None:
        if not loop.stopped:
            return
        plant = loop.rig.plant
        self.rows.append(
            {
                "power": [d.state.power for d in loop.rig.drives],
                "rate": plant.drive_rates(),
                "speed": math.hypot(plant.state.vx, plant.state.vy),
                "x": (plant.state.x, plant.state.y),
                "window": [d.standstill_rate for d in loop.rig.drives],
            }
        )

    def close(self) -> None:
        pass


def _stop(cfg=CFG, option: int | None = None):
    if option is not None:
        cfg = replace(cfg, boot=replace(cfg.boot, quick_stop_option=option))
    traces: list[Trace] = []
    result = run(
        cfg,
        RunOptions(
            mode="lockstep",
            bus=BusSettings("virtual", f"qs-{next(_channel)}"),
            faults=(parse_fault(EMCY, TS),),
            dashboard=lambda loop: traces.append(Trace(loop)) or traces[-1],
        ),
    )
    return result, traces[0].rows


def test_after_an_emcy_stop_the_tool_comes_to_rest_and_the_run_ends_there() -> None:
    result, rows = _stop()
    assert result.ended_by == "firmware stop: drive 3 reported EMCY 0x2310"
    assert rows[0]["speed"] > 0.15  # m/s: it was moving along the path
    at_rest = next(k for k, r in enumerate(rows) if r["speed"] < REST_SPEED)
    assert at_rest * TS < REST_WITHIN
    assert result.final_tool_speed < REST_SPEED  # the run went on until the axes were at rest ...
    assert len(rows) * TS < REST_WITHIN + 0.05  # ... and not much longer
    st = result.stats
    assert st.stop_periods == len(rows)
    assert 1e-3 < st.stop_max_drift < 5e-3  # m: braked (measured 2.1 mm; coasting took 40 mm)
    assert st.stop_peak_internal < 1.0  # N·m: the drives' own braking barely loads the mechanism


def test_the_drives_are_disabled_only_at_standstill() -> None:
    """Each drive that brakes (1, 2, 4; drive 3 is in fault) leaves quick stop active for switch on
    disabled only once its motor has been within the standstill window 0x606F for 0x6070 ms."""
    _, rows = _stop()
    still = round(10e-3 / TS)  # 0x6070 = 10 ms
    for i in (0, 1, 3):
        states = [r["power"][i] for r in rows]
        assert (
            states[0] is PowerState.OPERATION_ENABLED
        )  # the stop period: the quick stop acts at the next SYNC
        assert states[1] is PowerState.QUICK_STOP_ACTIVE
        k = states.index(PowerState.SWITCH_ON_DISABLED)
        # the rate the drive latched at the SYNCs before: within the window for the standstill time
        assert all(abs(r["rate"][i]) <= r["window"][i] for r in rows[k - still : k])
        assert any(abs(r["rate"][i]) > r["window"][i] for r in rows[: k - still])
        assert all(s is PowerState.SWITCH_ON_DISABLED for s in states[k:])
    assert all(r["power"][2] is PowerState.FAULT for r in rows)


def test_each_option_code_stops_as_documented() -> None:
    """0 coasts (ends at rest or at STOP_LIMIT); 1 brakes on the gentle 0x6084 ramp, 2 on the 0x6085
    ramp, 3 (the boot-up's default) on the velocity loop alone within the torque limit: each shorter."""
    drift = {}
    for option in (0, 1, 2, 3):
        result, rows = _stop(option=option)
        drift[option] = result.stats.stop_max_drift
        if option == 0:
            assert all(p in (PowerState.SWITCH_ON_DISABLED, PowerState.FAULT) for p in rows[1]["power"])
            assert len(rows) * TS <= STOP_LIMIT + TS
    assert drift[0] > drift[1] > drift[2] > drift[3]
    assert drift[0] > 5 * drift[2]


def test_consistent_braking_loads_the_mechanism_least() -> None:
    """All four drives braking (drive 2's TPDO1 lost: the firmware quick-stops them all), ideal robot:
    with a reference ramp per axis (2) the four loops fight - the ramps are not the joint rates of any
    one tool motion - with the reference zero at once (3) each is a damper on its axis, whose torques
    the mechanism takes whole (no internal part)."""
    ideal = replace(CFG, robot=CFG.robot.ideal())
    peaks = {}
    for option in (2, 3):
        cfg = replace(ideal, boot=replace(ideal.boot, quick_stop_option=option))
        r = run(
            cfg,
            RunOptions(
                mode="lockstep",
                bus=BusSettings("virtual", f"qs-{next(_channel)}"),
                faults=(parse_fault("drop:TPDO1_DRIVE2@1s", TS),),
            ),
        )
        assert r.final_tool_speed < REST_SPEED
        peaks[option] = r.stats.stop_peak_internal
    assert peaks[3] < 0.1 < 0.5 < peaks[2]  # N·m (measured 0.02 and 1.02)


def test_a_holding_brake_holds_the_mechanism_once_the_drives_are_disabled() -> None:
    braked = replace(CFG, robot=replace(CFG.robot, holding_brake=True))
    result, rows = _stop(braked)
    disabled = (PowerState.SWITCH_ON_DISABLED, PowerState.FAULT)
    off = next(k for k, r in enumerate(rows) if all(p in disabled for p in r["power"]))
    assert all(r["x"] == rows[off + 1]["x"] and r["speed"] == 0.0 for r in rows[off + 1 :])
    assert result.final_tool_speed == 0.0
