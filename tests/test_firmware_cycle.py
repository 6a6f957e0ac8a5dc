"""The firmware cycle against the simulated drives over a real python-can virtual bus."""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator

import can
import pytest

from firmware_model.cia402 import NmtCommand, PowerState
from firmware_model.codec import MessageSet
from firmware_model.cycle import Mode
from redpar_hil.rig.rig import Rig
from redpar_hil.runners.loop import HilLoop
from redpar_hil.runners.session import build_firmware, build_reference
from redpar_hil.settings import load_run_config

_channel = itertools.count()


@pytest.fixture
def loop(message_set: MessageSet) -> Iterator[tuple[HilLoop, can.BusABC]]:
    """Firmware + rig on their own handles, plus a third handle acting as another party."""
    cfg = load_run_config()
    name = f"cycle-{next(_channel)}"
    with (
        can.Bus(interface="virtual", channel=name) as rig_bus,
        can.Bus(interface="virtual", channel=name) as ctrl_bus,
        can.Bus(interface="virtual", channel=name) as other,
    ):
        _, reference = build_reference(cfg, None, False)
        rig = Rig(cfg.robot, rig_bus, message_set)
        fw = build_firmware(cfg, message_set, reference)
        yield HilLoop(fw, rig, ctrl_bus), other


def test_enable_sequence_reaches_operation_enabled_on_all_drives(loop) -> None:
    hil, _ = loop
    for _ in range(100):
        hil.step()
        if hil.firmware.status.mode is Mode.RUNNING:
            break
    assert hil.firmware.status.mode is Mode.RUNNING
    assert all(s is PowerState.OPERATION_ENABLED for s in hil.firmware.status.drive_states)
    assert all(d.state.power is PowerState.OPERATION_ENABLED for d in hil.rig.drives)
    enable_periods = hil.n
    for _ in range(20):
        hil.step()
    boot = hil.firmware.status.boot_periods
    assert boot == hil.firmware.boot.transfers + 1  # one SDO transfer per period, after the boot-ups
    # the enabling period already ran the law
    assert hil.firmware.status.k == 21 and enable_periods - boot <= 5
    assert any(c != 0 for c in hil.firmware.status.command)


def test_a_drive_that_stops_answering_quick_stops_all_after_max_missing_periods(loop, message_set) -> None:
    hil, other = loop
    while hil.firmware.status.mode is not Mode.RUNNING:
        hil.step()
    for _ in range(50):
        hil.step()
    # another party puts drive 3 into NMT stopped: it sends no more TPDO1
    nmt = message_set.frame("NMT")
    other.send(
        can.Message(
            arbitration_id=nmt.frame_id, data=nmt.encode_raw(NmtCommand.STOP, 3), is_extended_id=False
        )
    )
    hil.step()  # the rig takes the NMT stop with this period's frames: no TPDO1 from drive 3
    periods = 1
    while hil.firmware.status.mode is Mode.RUNNING and periods < 5:
        hil.step()
        periods += 1
    assert hil.firmware.status.mode is Mode.QUICK_STOP  # the controller's own supervision (not a drive fault)
    assert periods <= hil.firmware.settings.max_missing + 1  # held max_missing periods, then stopped
    assert "drive 3" in hil.firmware.status.stop_reason and "TPDO1 missing" in hil.firmware.status.stop_reason
    hil.step()  # the quick stop reaches the drives at the next SYNC
    hil.step()
    # drive 3 (NMT stopped) is off; the others brake their axes on their own (0x605A), then disable
    assert hil.rig.drives[2].arm_torque == 0.0
    assert all(d.state.power is PowerState.QUICK_STOP_ACTIVE for i, d in enumerate(hil.rig.drives) if i != 2)
    for _ in range(200):
        hil.step()
    assert hil.rig.arm_torques() == [0.0, 0.0, 0.0, 0.0]
    assert hil.rig.axes_at_rest()


def test_no_command_is_computed_from_missing_feedback(loop, message_set) -> None:
    hil, other = loop
    while hil.firmware.status.mode is not Mode.RUNNING:
        hil.step()
    for _ in range(30):
        hil.step()
    k_before = hil.firmware.status.k
    law_steps = []
    original = hil.firmware.law.step

    def counting_step(inp, ref):  # the law must not run on a period without all four TPDO1
        law_steps.append(inp.k)
        return original(inp, ref)

    hil.firmware.law.step = counting_step
    nmt = message_set.frame("NMT")
    other.send(
        can.Message(
            arbitration_id=nmt.frame_id, data=nmt.encode_raw(NmtCommand.STOP, 1), is_extended_id=False
        )
    )
    held = hil.firmware.status.command
    hil.step()
    assert law_steps == []  # held: the last command went out again, nothing new was computed
    assert hil.firmware.status.command == held
    assert hil.firmware.status.k == k_before + 1


def test_emcy_from_a_drive_quick_stops_and_names_the_code(loop) -> None:
    hil, _ = loop
    while hil.firmware.status.mode is not Mode.RUNNING:
        hil.step()
    hil.step()
    for fid, data in hil.rig.drives[1].fault(0x7300):  # the drive's EMCY goes out on the rig's handle
        hil.rig.bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
    for _ in range(3):
        hil.step()
    assert hil.firmware.status.mode is Mode.FAULT
    assert "drive 2" in hil.firmware.status.stop_reason and "7300" in hil.firmware.status.stop_reason


@pytest.mark.parametrize("law", ["decentralized", "centralized", "gpc"])
def test_the_state_estimator_runs_only_for_a_law_that_uses_it(message_set: MessageSet, law: str) -> None:
    """PSD laws act on the measurement: the cycle spends no estimator work on them and reports the
    measured tool point with its backward-difference velocity; GPC gets the model-based estimate."""
    cfg = load_run_config().with_law(law)
    name = f"cycle-{next(_channel)}"
    with (
        can.Bus(interface="virtual", channel=name) as rig_bus,
        can.Bus(interface="virtual", channel=name) as ctrl_bus,
    ):
        _, reference = build_reference(cfg, None, False)
        fw = build_firmware(cfg, message_set, reference)
        hil = HilLoop(fw, Rig(cfg.robot, rig_bus, message_set), ctrl_bus)
        while fw.status.mode is not Mode.RUNNING:
            hil.step()
        for _ in range(200):
            before = fw.status.x_meas
            hil.step()
        st = fw.status
        if law == "gpc":
            assert fw.estimator.k == 200 and st.x_est[:2] != st.x_meas
        else:
            assert fw.estimator.k == 0
            velocity = tuple((a - b) / cfg.robot.period for a, b in zip(st.x_meas, before, strict=True))
            assert st.x_est == (*st.x_meas, *velocity) and math.hypot(*velocity) > 0.01
