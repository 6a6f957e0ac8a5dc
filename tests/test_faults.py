"""Fault injection end to end: the schedule as data, its grammar, and for every kind of fault the
reaction of the firmware and the rig within a stated number of periods, ending with all four drives
at zero torque; and nothing recorded is lost however a run ends.

Timeline used below: period n starts with SYNC n (t = n·Ts). A fault starting at T acts from SYNC T.
The firmware decides in period n (`Trace.stop`), its quick stop reaches the drives at SYNC n + 1.
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import can
import numpy as np
import pytest

from firmware_model.cia402 import PowerState
from firmware_model.codec import MessageSet
from firmware_model.cycle import Mode
from redpar_hil.config import ConfigError
from redpar_hil.faults import Fault, FaultError, FaultInjector, faults_from_toml, parse_fault, parse_time
from redpar_hil.rig.drive import DriveConfig
from redpar_hil.rig.rig import Rig
from redpar_hil.runners.loop import HilLoop
from redpar_hil.runners.recorder import COLUMNS, load_recording
from redpar_hil.runners.run import RunOptions, run
from redpar_hil.runners.session import build_firmware, build_reference
from redpar_hil.settings import RunConfig, load_run_config, run_config_from_dict
from redpar_hil.wire.bus import BusSettings

MESSAGES = MessageSet.load()
CFG = load_run_config()
TS = CFG.robot.period
T = 300  # fault start: the tool is moving along the path (boot-up and enabling take periods 0..39)
M = CFG.firmware.max_missing  # periods a missing TPDO1 is held (2 by default) before the quick stop
_channel = itertools.count()


# ---------------------------------------------------------------------------- harness


@dataclass
class Row:
    n: int
    mode: Mode
    reason: str
    torque: tuple[int, ...]  # the drives' active torques during period n (‰)
    power: tuple[PowerState, ...]
    command: tuple[int, ...]
    error: float  # m, true tracking error |x_des - x_true| (0 outside the cyclic phase)


class Trace:
    """Observer: one row per period."""

    def __init__(self) -> None:
        self.rows: list[Row] = []

    def __call__(self, loop: HilLoop, n: int) -> None:
        st = loop.firmware.status
        drives = loop.rig.drives
        out = st.last_output
        error = math.dist(out.x_des, loop.x_true) if out is not None and st.mode is Mode.RUNNING else 0.0
        self.rows.append(
            Row(
                n,
                st.mode,
                st.stop_reason,
                tuple(d.state.active_torque for d in drives),
                tuple(d.state.power for d in drives),
                st.command,
                error,
            )
        )

    @property
    def stop(self) -> int | None:
        """Period in which the firmware stopped (None: it did not)."""
        return next((r.n for r in self.rows if r.mode in (Mode.FAULT, Mode.QUICK_STOP)), None)

    def safe_from(self, drive: int | None = None) -> int | None:
        """First period from which the drive (all four) no longer follow the controller's command to
        the end of the trace: zero torque, or braking on their own in quick stop active (0x605A)."""
        first = None
        qsa = PowerState.QUICK_STOP_ACTIVE
        for r in self.rows:
            safe = [t == 0 or p is qsa for t, p in zip(r.torque, r.power, strict=True)]
            zero = all(safe) if drive is None else safe[drive]
            if zero and first is None:
                first = r.n
            elif not zero:
                first = None
        return first


@contextmanager
def hil(
    faults: Sequence[Fault] = (), cfg: RunConfig | None = None, drive_config: DriveConfig | None = None
) -> Iterator[tuple[HilLoop, Trace]]:
    """Firmware + rig with an injector on a fresh virtual channel, and a trace of every period."""
    cfg = (cfg or CFG).resolved()
    name = f"faults-{next(_channel)}"
    with (
        can.Bus(interface="virtual", channel=name) as rig_bus,
        can.Bus(interface="virtual", channel=name) as ctrl_bus,
    ):
        _, reference = build_reference(cfg, None, False)
        dc = drive_config or DriveConfig(
            rpdo_timeout_periods=cfg.rig.rpdo_timeout, sync_timeout_periods=cfg.rig.sync_timeout
        )
        rig = Rig(cfg.robot, rig_bus, MESSAGES, drive_config=dc)
        fw = build_firmware(cfg, MESSAGES, reference)
        loop = HilLoop(fw, rig, ctrl_bus, injector=FaultInjector(faults, MESSAGES))
        trace = Trace()
        loop.observers.append(trace)
        yield loop, trace


def run_to(loop: HilLoop, n: int) -> None:
    while loop.n < n:
        loop.step()


def with_firmware(**kw: object) -> RunConfig:
    return replace(CFG, firmware=replace(CFG.firmware, **kw))


def assert_safe_after_stop(trace: Trace, within: int = 1) -> None:
    """The firmware stopped, and all four drives are safe (`Trace.safe_from`) from at most `within`
    periods on."""
    assert trace.stop is not None
    safe = trace.safe_from()
    assert safe is not None and safe <= trace.stop + within, (trace.stop, safe)
    last = trace.rows[-1]
    assert all(p is not PowerState.OPERATION_ENABLED for p in last.power)


# ---------------------------------------------------------------------------- the schedule as data


def test_grammar_parses_every_part_and_round_trips() -> None:
    f = parse_fault("drop:TPDO1_DRIVE2@1s+20ms,p=0.25,count=7,seed=3", TS)
    assert (f.kind, f.target, f.start, f.duration, f.p, f.count, f.seed) == (
        "drop",
        "TPDO1_DRIVE2",
        500,
        10,
        0.25,
        7,
        3,
    )
    assert parse_fault(f.spec(), TS) == f
    e = parse_fault("emcy:DRIVE3@600,code=0x2310", TS)
    assert (e.target, e.code, e.duration, e.drive_index) == ("drive3", 0x2310, None, 2)
    assert parse_fault(e.spec(), TS) == e
    g = parse_fault("encoder_glitch:drive1@10,inc=-4000", TS)
    assert g.duration == 1 and g.inc == -4000  # a glitch lasts one period unless given
    alt = parse_fault("delay,target=RPDO1,at=250ms,for=4,n=2", TS)
    assert (alt.target, alt.start, alt.duration, alt.n) == ("RPDO1", 125, 4, 2)
    assert parse_fault("corrupt:0x181", TS).bits == 1  # the default corruption: one random bit
    assert parse_fault("sync_stall@5", TS).target == "all"
    assert parse_fault("fault_reset@2s", TS).start == 1000
    assert parse_time("1.5s", TS) == 750 and parse_time("3ms", TS) == 2 and parse_time(7, TS) == 7


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("explode", "unknown fault kind 'explode'"),
        ("drop:TPDO9", "unknown frame target 'TPDO9'"),
        ("drop:0x123", "no frame of the message set has COB-ID 0x123"),
        ("drop,p=1.5", "p = 1.5 is outside [0, 1]"),
        ("drop,p=abc", "p must be a number"),
        ("drop,n=2", "drop takes no key 'n'"),
        ("drop,colour=red", "unknown key 'colour'"),
        ("drop@-5", "is not a time"),
        ("drop@1.5", "is not a time"),
        ("drop@1+0.1ms", "shorter than one period"),
        ("emcy:drive5", "is not one of drive1, drive2, drive3, drive4"),
        ("emcy:drive1,code=0", "code = 0 is outside"),
        ("bus_off:monitor", "is not one of controller, rig, drive1"),
        ("torque_limit:drive2", "needs limit="),
        ("encoder_glitch:drive2", "needs inc="),
        ("fault_reset@5+3", "takes no duration"),
        ("sync_stall:drive1", "takes no target"),
        ("drop,p", "is not KEY=VALUE"),
        ("drop:TPDO1@5,at=6", "at given twice"),
    ],
)
def test_bad_specs_are_refused_with_what_is_valid(spec: str, message: str) -> None:
    with pytest.raises(FaultError, match=None) as err:
        parse_fault(spec, TS)
    assert message in str(err.value)
    assert isinstance(err.value, ConfigError)  # the CLI turns it into one line and exit code 2


def test_toml_fault_tables_are_validated_strictly() -> None:
    base = {
        "controller": {"law": "decentralized", "arithmetic": "fixed"},
        "fault": [
            {"kind": "drop", "target": "TPDO1", "at": "1s", "for": 10, "p": 0.5},
            {"kind": "emcy", "target": "drive2", "at": 700, "code": 0x7300},
        ],
    }
    data = {**load_raw(), **base, "controller": {**load_raw()["controller"], **base["controller"]}}
    cfg = run_config_from_dict(data, "test.toml")
    assert [f.spec() for f in cfg.faults] == ["drop:TPDO1@500+10,p=0.5", "emcy:drive2@700,code=0x7300"]
    bad = {**data, "fault": [{"kind": "drop", "prob": 0.5}]}
    with pytest.raises(ConfigError, match=r"test.toml: unknown key\(s\) 'prob' in \[fault\[0\]\]"):
        run_config_from_dict(bad, "test.toml")
    bad = {**data, "fault": [{"kind": "drop", "at": 1.5}]}
    with pytest.raises(ConfigError, match=r"fault\[0\] \(drop\): at: 1.5 has no unit"):
        run_config_from_dict(bad, "test.toml")
    bad = {**data, "fault": [{"kind": "torque_limit", "target": "drive1", "limit": "low"}]}
    with pytest.raises(ConfigError, match=r"fault\[0\].limit: expected an integer"):
        run_config_from_dict(bad, "test.toml")
    with pytest.raises(ConfigError, match=r"fault: expected an array of tables"):
        run_config_from_dict({**data, "fault": {"kind": "drop"}}, "test.toml")
    assert faults_from_toml(None, TS, "x") == ()


def load_raw() -> dict:
    from redpar_hil.config import packaged_toml

    return packaged_toml("controllers.toml")


def test_a_fault_schedule_is_deterministic_under_its_seed() -> None:
    def commands(seed: int) -> tuple[list[tuple[int, ...]], dict[str, int]]:
        faults = [
            parse_fault(f"drop:TPDO1@{T}+200,p=0.05,seed={seed}", TS),
            parse_fault(f"corrupt:TPDO2@{T},p=0.5,bits=2,seed={seed}", TS),
        ]
        with hil(faults, with_firmware(max_missing=3)) as (loop, trace):
            run_to(loop, T + 200)
            return [r.command for r in trace.rows], loop.injector.counters.as_dict()  # type: ignore[union-attr]

    a, b, c = commands(1), commands(1), commands(2)
    assert a == b
    assert a[1]["dropped"] > 0 and a[1]["corrupted"] > 0
    assert a[0] != c[0]  # another seed, other frames lost


# ---------------------------------------------------------------------------- frames: drop, delay, corrupt


def test_missing_tpdo1_is_held_for_max_missing_periods_then_quick_stop() -> None:
    assert M >= 1
    with hil([Fault("drop", "TPDO1_DRIVE2", T, M)]) as (loop, trace):
        run_to(loop, T)
        steps: list[int] = []
        law_step = loop.firmware.law.step
        loop.firmware.law.step = lambda inp, ref: (steps.append(inp.k), law_step(inp, ref))[1]  # type: ignore[method-assign]
        run_to(loop, T + M)
        assert steps == []  # M periods held: nothing computed from missing data
        assert all(trace.rows[T + i].command == trace.rows[T - 1].command for i in range(M))
        run_to(loop, T + 50)
        assert trace.stop is None and len(steps) == 50 - M
    with hil([Fault("drop", "TPDO1_DRIVE2", T, M + 1)]) as (loop, trace):
        run_to(loop, T + M + 4)
        assert trace.stop == T + M
        assert f"drive 2: TPDO1 missing for {M + 1} periods" in trace.rows[-1].reason
        assert_safe_after_stop(trace)


def test_max_missing_zero_stops_at_the_first_missing_tpdo1() -> None:
    with hil([Fault("drop", "TPDO1_DRIVE4", T, 1)], with_firmware(max_missing=0)) as (loop, trace):
        run_to(loop, T + 3)
        assert trace.stop == T
        assert_safe_after_stop(trace)


def test_a_burst_of_n_frames_is_dropped_and_counted() -> None:
    with hil([Fault("drop", "TPDO1", T, count=3)]) as (loop, trace):
        run_to(loop, T + 20)
        inj = loop.injector
        assert inj is not None and inj.counters.dropped == 3 and inj.per_fault[0]["dropped"] == 3
        assert loop.firmware.status.missing_total == 1  # drives 1..3 missed period T only
        assert trace.stop is None


def test_delayed_feedback_arrives_a_period_late_and_the_fresh_one_wins() -> None:
    with hil([Fault("delay", "TPDO1_DRIVE3", T, 1)]) as (loop, trace):
        run_to(loop, T + 1)
        assert 0x183 not in [fid for fid, _ in loop.received]
        run_to(loop, T + 2)
        late = [data for fid, data in loop.received if fid == 0x183]
        assert len(late) == 2  # period T's TPDO1, then period T+1's
        q_late = MESSAGES.frame("TPDO1_DRIVE3").decode_raw(late[0])[1]
        q_fresh = MESSAGES.frame("TPDO1_DRIVE3").decode_raw(late[1])[1]
        assert q_late != q_fresh and loop.firmware.status.q_inc[2] == q_fresh  # type: ignore[index]
        inj = loop.injector
        assert inj is not None and (inj.counters.delayed, inj.counters.released) == (1, 1)
        run_to(loop, T + 20)
        assert trace.stop is None
    with hil([Fault("delay", "TPDO1_DRIVE3", T, 10, n=M + 2)]) as (loop, trace):
        run_to(loop, T + M + 4)
        assert trace.stop == T + M  # late is missing: held M periods, then stopped
        assert_safe_after_stop(trace)


def test_delayed_commands_reach_the_drive_a_period_late() -> None:
    with hil([Fault("delay", "RPDO1_DRIVE1", T, 1)]) as (loop, trace):
        run_to(loop, T + 3)
        d1 = loop.rig.drives[0].state.counters
        assert d1.rpdo_overwritten == 1  # two RPDO1 in period T+1: the late one, then the fresh one
        assert trace.rows[T + 1].torque[0] == trace.rows[T].torque[0]  # nothing new at SYNC T+1
        assert trace.stop is None


def test_corrupted_position_bits_are_an_encoder_fault_in_the_same_period() -> None:
    bit = 16 + 20  # position_actual starts at bit 16: flip its bit 20 (~1e6 increments)
    with hil([Fault("corrupt", "TPDO1_DRIVE1", T, 1, bit=bit)]) as (loop, trace):
        run_to(loop, T + 3)
        assert trace.stop == T
        assert "drive 1: encoder jump" in trace.rows[T].reason
        assert_safe_after_stop(trace)


def test_corrupted_statusword_stops_in_the_same_period() -> None:
    with hil([Fault("corrupt", "TPDO1_DRIVE2", T, 1, bit=2)]) as (loop, trace):  # "operation enabled" bit
        run_to(loop, T + 3)
        assert trace.stop == T
        assert "drive 2 left operation enabled" in trace.rows[T].reason
        assert_safe_after_stop(trace)


def test_feedback_with_a_wrong_dlc_is_rejected_counted_and_held_over() -> None:
    with hil([Fault("corrupt", "TPDO1_DRIVE1", T, 1, dlc=3)]) as (loop, trace):
        run_to(loop, T + 10)
        assert loop.firmware.status.rejected_frames == 1
        assert loop.firmware.status.missing_total == 1
        assert trace.stop is None


def test_commands_with_a_wrong_dlc_are_rejected_logged_and_the_drive_watchdog_trips() -> None:
    timeout = CFG.rig.rpdo_timeout
    with hil([Fault("corrupt", "RPDO1_DRIVE2", T, dlc=2)]) as (loop, trace):
        run_to(loop, T + timeout + 3)
        assert loop.rig.stats.rejected["dlc"] >= timeout
        last = loop.rig.stats.rejection_log[-1]
        assert (last.arbitration_id, last.reason, len(last.data)) == (0x202, "dlc", 2)
        # RPDO1s of periods T.. never applied: the drive answers the first with EMCY 0x8210 (PDO
        # length error) as it receives it, early in period T + 1, and the firmware stops on it;
        # the RPDO watchdog trips at the SYNC closing the `timeout`-th period without one
        assert trace.stop == T + 1
        assert "drive 2 reported EMCY 0x8210" in trace.rows[-1].reason
        assert loop.rig.drives[1].state.counters.rpdo_timeouts == 1
        # drive 2 gets no quick stop either: it holds its last target until its watchdog cuts it
        assert_safe_after_stop(trace, within=timeout - 1)


# ---------------------------------------------------------------------------- drives


def test_a_drive_that_stops_answering_is_stopped_with_the_others() -> None:
    with hil([Fault("silent", "drive4", T)]) as (loop, trace):
        run_to(loop, T + M + 4)
        assert trace.stop == T + M
        assert "drive 4: TPDO1 missing" in trace.rows[-1].reason
        assert_safe_after_stop(trace)  # it still hears the quick stop


def test_emcy_stops_all_drives_names_drive_and_code_and_reset_waits_for_the_cause() -> None:
    faults = [
        Fault("emcy", "drive2", T, 100, code=0x7300),  # its cause lasts 100 periods
        Fault("fault_reset", start=T + 50),  # the operator resets while the cause is still there
    ]
    with hil(faults) as (loop, trace):
        run_to(loop, T + 3)
        assert trace.stop == T
        assert trace.rows[T].reason == "drive 2 reported EMCY 0x7300"
        assert trace.rows[T].torque[1] == 0  # the faulty drive: at once
        assert_safe_after_stop(trace)
        run_to(loop, T + 99)
        assert loop.rig.drives[1].state.power is PowerState.FAULT  # the reset cannot clear it yet
        assert loop.firmware.status.mode is Mode.ENABLING
        assert trace.safe_from() == T + 1  # the others brake to standstill on their own, then hold none
        run_to(loop, T + 110)  # cause gone: the next reset edge clears it, the drives enable
        assert loop.firmware.status.mode is Mode.RUNNING
        assert all(d.state.power is PowerState.OPERATION_ENABLED for d in loop.rig.drives)
        events = [str(e) for e in loop.injector.events]  # type: ignore[union-attr]
        assert any("fault reset: firmware FAULT -> ENABLING" in e for e in events)


def test_no_recovery_without_a_reset_and_a_lasting_cause_times_the_reset_out() -> None:
    timeout = CFG.firmware.enable_timeout
    faults = [Fault("emcy", "drive1", T, 1000), Fault("fault_reset", start=T + 10)]
    with hil(faults) as (loop, trace):
        run_to(loop, T + 10)
        assert loop.firmware.status.mode is Mode.FAULT  # stopped, and it stays so by itself
        run_to(loop, T + 10 + timeout + 2)
        assert loop.firmware.status.mode is Mode.FAULT
        assert "enable timeout" in loop.firmware.status.stop_reason
        assert "drive 1: FAULT" in loop.firmware.status.stop_reason
        assert trace.safe_from() == T + 1


def test_encoder_glitch_beyond_the_physical_limit_is_an_encoder_fault() -> None:
    with hil([Fault("encoder_glitch", "drive3", T, inc=6000)]) as (loop, trace):
        run_to(loop, T + 3)
        assert trace.stop == T
        m = re.match(r"drive 3: encoder jump of (-?\d+) increments in 1 period", trace.rows[T].reason)
        assert m is not None and abs(int(m[1]) - 6000) < 300  # the glitch plus one period's motion
        assert_safe_after_stop(trace)
    with hil([Fault("encoder_glitch", "drive3", T, inc=150)]) as (loop, trace):  # within physics
        run_to(loop, T + 30)
        assert trace.stop is None


def test_stuck_encoder_is_caught_by_the_consistency_of_the_four_encoders() -> None:
    with hil([Fault("encoder_stuck", "drive2", T)]) as (loop, trace):
        run_to(loop, T + 150)
        assert trace.stop is not None and trace.stop - T <= 100, trace.stop
        reason = trace.rows[-1].reason
        assert reason.startswith("encoder fault: the four positions disagree") and "arm 2" in reason
        assert_safe_after_stop(trace)


def test_an_estimate_driven_out_of_the_workspace_stops() -> None:
    """All four encoders drift together (a consistent offset, 12 steps each below the jump limit)
    towards the nominal angles of (0.12, 0) m: the estimate leaves |x| <= 0.08 + 0.01 m -> stop. The
    consistency check is off here to isolate this reaction (with it on, it trips two periods earlier)."""
    mech, rpi = CFG.robot.nominal_mechanism(), CFG.robot.drive.rad_per_increment
    q0, q1 = mech.inverse(0.0, 0.0).q1, mech.inverse(0.12, 0.0).q1
    start, steps = 60, 12  # once running (the boot-up and the enable sequence take ~41 periods)
    faults = [
        Fault("encoder_glitch", f"drive{i + 1}", start + j, 1000, inc=round((q1[i] - q0[i]) / rpi / steps))
        for i in range(4)
        for j in range(steps)
    ]
    cfg = replace(CFG, forward_residual_auto=False, firmware=replace(CFG.firmware, max_forward_residual=0.0))
    with hil(faults, cfg) as (loop, trace):
        run_to(loop, start + steps + 5)
        assert trace.stop is not None and start < trace.stop < start + steps
        m = re.match(
            r"tool estimate \((-?[\d.]+), (-?[\d.]+)\) m is outside the workspace", trace.rows[-1].reason
        )
        assert m is not None and abs(float(m[1])) > 0.09 >= abs(float(m[2]))
        assert abs(loop.x_true[0]) < 0.03  # the real tool never went there
        assert_safe_after_stop(trace)
    with hil(faults) as (loop, trace):  # the default: the four encoders disagree first
        run_to(loop, start + steps + 5)
        assert trace.rows[-1].reason.startswith("encoder fault")


def test_torque_saturation_is_clamped_flagged_and_the_loop_stays_stable() -> None:
    limit = 5  # ‰ = 0.1 N·m at the arm: drive 3 is all but gone; the other three carry the tool
    window = slice(T, T + 400)
    with hil() as (loop, clean):
        run_to(loop, T + 400)
    with hil([Fault("torque_limit", "drive3", T, 400, limit=limit)]) as (loop, trace):
        run_to(loop, T + 420)
        rows = trace.rows[window]
        assert all(abs(r.torque[2]) <= limit for r in rows)
        assert sum(abs(r.command[2]) > limit for r in rows) > 200  # the firmware asked for more
        assert loop.firmware.status.torque_limited[2] > 200  # statusword bit 11 seen
        assert loop.rig.drives[2].state.counters.torque_clamped > 200
        assert trace.stop is None
        worst = max(r.error for r in rows)
        clean_worst = max(r.error for r in clean.rows[window])
        assert worst != clean_worst and worst < 2 * clean_worst  # it shows, and it stays bounded
        assert loop.rig.drives[2].hooks.torque_limit is None  # lifted after the window
        assert any(abs(r.torque[2]) > limit for r in trace.rows[T + 400 :])


# ---------------------------------------------------------------------------- SYNC and bus-off


def test_sync_stall_stops_the_firmware_and_the_quick_stop_acts_at_the_first_sync_back() -> None:
    with hil([Fault("sync_stall", start=T, duration=3)]) as (loop, trace):
        run_to(loop, T + 6)
        assert trace.stop == T + M  # no SYNC, no TPDO1 (held M periods)
        assert loop.rig.stats.coasted == 3  # the mechanism kept moving meanwhile
        assert trace.safe_from() == T + 3  # the quick stop is applied at the first SYNC back
        assert_safe_after_stop(trace, within=2)


def test_permanent_sync_stall_is_ended_by_the_drives_sync_watchdog() -> None:
    timeout = CFG.rig.sync_timeout
    with hil([Fault("sync_stall", start=T)]) as (loop, trace):
        run_to(loop, T + timeout + 3)
        assert trace.stop == T + M
        assert trace.safe_from() == T + timeout  # watchdog: torque off without any SYNC
        assert all(d.state.counters.sync_timeouts == 1 for d in loop.rig.drives)
        assert_safe_after_stop(trace, within=timeout)


def test_rig_bus_off_for_a_while() -> None:
    with hil([Fault("bus_off", "rig", T, 3)]) as (loop, trace):
        run_to(loop, T + 6)
        assert trace.stop == T + M
        assert loop.rig.stats.rx_blocked > 0 and loop.injector.counters.blocked_tx == 0  # type: ignore[union-attr]
        assert trace.safe_from() == T + 3  # back on the bus: SYNC and the quick stop
        assert_safe_after_stop(trace, within=2)


def test_controller_bus_off_is_ended_by_the_drives_watchdogs() -> None:
    timeout = CFG.rig.sync_timeout
    with hil([Fault("bus_off", "controller", T)]) as (loop, trace):
        run_to(loop, T + timeout + 3)
        assert trace.stop == T + M
        assert loop.injector.counters.blocked_tx > 0 and loop.injector.counters.blocked_rx > 0  # type: ignore[union-attr]
        assert trace.safe_from() == T + timeout
        assert_safe_after_stop(trace, within=timeout)


def test_one_drive_bus_off_the_others_stop_at_once_it_stops_by_its_own_watchdog() -> None:
    timeout = CFG.rig.sync_timeout
    with hil([Fault("bus_off", "drive2", T)]) as (loop, trace):
        run_to(loop, T + timeout + 3)
        assert trace.stop == T + M
        others = [trace.safe_from(i) for i in (0, 2, 3)]
        assert others == [T + M + 1] * 3
        assert trace.safe_from(1) == T + timeout
        assert loop.rig.drives[1].state.counters.sync_timeouts == 1
        assert_safe_after_stop(trace, within=timeout)


# ---------------------------------------------------------------------------- runs: loss, nothing lost


def _run(tmp_path: Path, name: str, cfg: RunConfig = CFG, should_stop=None, **kw: object):
    opts = RunOptions(
        mode="lockstep",
        record=tmp_path / f"{name}.npz",
        can_log=tmp_path / f"{name}.log",
        bus=BusSettings("virtual", f"faults-run-{next(_channel)}"),
        **kw,  # type: ignore[arg-type]
    )
    return run(cfg, opts, should_stop)


def test_one_percent_feedback_loss_keeps_tracking_within_twice_the_loss_free_error(tmp_path: Path) -> None:
    """1 % of all TPDO1 lost at random over the whole reference trajectory, max_missing = 2."""
    cfg = with_firmware(max_missing=2)
    clean = _run(tmp_path, "clean", cfg)
    lossy = _run(tmp_path, "lossy", cfg, faults=(parse_fault("drop:TPDO1,p=0.01,seed=7", TS),))
    assert clean.ended_by == lossy.ended_by == "completed"
    assert lossy.faults["counters"]["dropped"] > 50  # ~1 % of 4 × 1900
    assert lossy.stats.running_periods == clean.stats.running_periods
    assert lossy.stats.max_error < 2 * clean.stats.max_error
    assert lossy.stats.rms_error < 2 * clean.stats.rms_error
    print(
        f"\nmax error {clean.stats.max_error * 1e6:.1f} -> {lossy.stats.max_error * 1e6:.1f} µm, "
        f"RMS {clean.stats.rms_error * 1e6:.1f} -> {lossy.stats.rms_error * 1e6:.1f} µm, "
        f"{lossy.faults['counters']['dropped']} TPDO1 dropped"
    )


def assert_complete(result, tmp_path: Path, name: str) -> None:
    """The recording has every column with one row per period run; the CAN log reads back with
    frames for exactly those periods."""
    arrays, meta = load_recording(tmp_path / f"{name}.npz")
    n = result.stats.periods
    assert n > 0
    assert set(arrays) == set(COLUMNS)
    assert all(len(a) == n for a in arrays.values())
    assert meta["periods"] == n and meta["ended_by"] == result.ended_by
    stamps = {round(m.timestamp, 6) for m in can.LogReader(str(tmp_path / f"{name}.log"))}
    assert len(stamps) == n
    assert max(stamps) == pytest.approx((n - 1) * TS)


def test_nothing_lost_after_ctrl_c_by_should_stop(tmp_path: Path) -> None:
    calls = itertools.count()
    result = _run(tmp_path, "stop", periods=400, should_stop=lambda: next(calls) >= 123)
    assert result.stats.periods == 123
    assert_complete(result, tmp_path, "stop")


class _Raising:
    """A dashboard-slot observer that raises in period `at` (after the recorder and the CAN log)."""

    def __init__(self, at: int, exc: BaseException) -> None:
        self.at, self.exc, self.closed = at, exc, False

    def __call__(self, loop: HilLoop, n: int) -> None:
        if n == self.at:
            raise self.exc

    def close(self) -> None:
        self.closed = True


def test_nothing_lost_after_keyboard_interrupt_in_the_loop(tmp_path: Path) -> None:
    obs = _Raising(200, KeyboardInterrupt())
    result = _run(tmp_path, "kbd", periods=400, dashboard=lambda loop: obs)
    assert result.ended_by == "interrupted" and obs.closed
    assert result.stats.periods == 201  # period 200 completed; its observers ran up to the raise
    assert_complete(result, tmp_path, "kbd")


def test_nothing_lost_after_an_exception_in_the_loop(tmp_path: Path) -> None:
    obs = _Raising(150, RuntimeError("observer broke"))
    with pytest.raises(RuntimeError, match="observer broke"):
        _run(tmp_path, "exc", periods=400, dashboard=lambda loop: obs)
    arrays, meta = load_recording(tmp_path / "exc.npz")
    assert meta["ended_by"] == "error: RuntimeError: observer broke"
    assert meta["periods"] == 151 and all(len(a) == 151 for a in arrays.values())
    assert set(arrays) == set(COLUMNS)
    assert len({m.timestamp for m in can.LogReader(str(tmp_path / "exc.log"))}) == 151
    assert obs.closed


def test_nothing_lost_after_a_fault_stop_and_the_run_ends_with_the_drives_safe(tmp_path: Path) -> None:
    torques: list[list[float]] = []
    at_rest: list[bool] = []

    class Watch:
        def __call__(self, loop: HilLoop, n: int) -> None:
            torques.append(loop.rig.arm_torques())
            at_rest.append(loop.rig.axes_at_rest())

        def close(self) -> None:
            pass

    result = _run(
        tmp_path,
        "fault",
        faults=(Fault("emcy", "drive3", T, code=0x2310),),
        dashboard=lambda loop: Watch(),
    )
    assert result.ended_by == "firmware stop: drive 3 reported EMCY 0x2310"
    # the run goes on while the drives brake the axes to rest (0x605A), and ends once they are
    assert at_rest[-1] and not any(at_rest[T:-1]) and result.stats.periods > T + 2
    assert torques[-1] == [0.0] * 4 and torques[T + 2] != [0.0] * 4
    assert_complete(result, tmp_path, "fault")
    _, meta = load_recording(tmp_path / "fault.npz")
    assert meta["faults"]["faults"] == ["emcy:drive3@300,code=0x2310"]
    assert meta["faults"]["per_fault"] == [{"emcy_sent": 1}]
    modes = load_recording(tmp_path / "fault.npz")[0]["mode"]
    assert modes[-1] == int(Mode.FAULT) and modes[T - 1] == int(Mode.RUNNING)
    assert np.all(load_recording(tmp_path / "fault.npz")[0]["torque_cmd"][T:] == 0.0)  # the controller's
