"""CANopen as real drives and masters speak it (issue 14), with independent implementations on the
other side of the virtual bus: the ``canopen`` library as master of the simulated drives, and as a
drive (``LocalNode``, another EDS) booted by the project's controller.

canopen's network runs its own threads (notifier, SYNC and PDO timers); here it is the test's
independent party. The simulated rig is pumped by a thread of the test (``Rig.poll``), never by
canopen.
"""

from __future__ import annotations

import itertools
import re
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import can
import canopen
import pytest
from canopen.profiles.p402 import BaseNode402
from canopen.sdo.exceptions import SdoAbortedError

from firmware_model.boot import BootConfig, BootMaster
from firmware_model.codec import MessageSet
from firmware_model.cycle import Mode
from firmware_model.sdo import AbortCode
from redpar_hil.rig.object_dictionary import default_eds_path
from redpar_hil.rig.rig import Rig
from redpar_hil.runners.loop import HilLoop
from redpar_hil.runners.run import RunOptions, run
from redpar_hil.runners.session import build_firmware, build_reference
from redpar_hil.settings import load_run_config, run_config_from_dict

MESSAGES = MessageSet.load()
CFG = load_run_config()
EDS = default_eds_path()
_channel = itertools.count()
HANG = 60.0  # s: a bound on waiting for canopen's threads, never reached unless something hangs


# ---------------------------------------------------------------------------- the EDS and the DBC


@pytest.mark.parametrize("node", [1, 2, 3, 4])
def test_the_eds_default_pdo_mapping_and_the_dbc_describe_the_same_frames(node: int) -> None:
    """Parsed with canopen's import_od: each default PDO's COB-ID, length and layout is the DBC
    frame's, each mapped object's type is its signal's (width, signedness), and the DBC comment of
    the signal names the object; the PDOs the DBC does not describe are invalid."""
    od = canopen.import_od(str(EDS), node)
    name = f"DRIVE{node}"
    described = {"RPDO1": 0x1400, "TPDO1": 0x1800, "TPDO2": 0x1801}
    for pdo, comm in described.items():
        codec = MESSAGES.frame(f"{pdo}_{name}")
        cob = od[comm][1].default
        assert cob == codec.frame_id, (pdo, hex(cob))  # valid (bit 31 clear), 11-bit, the DBC's ID
        mapping = od[comm + 0x200]
        entries = [mapping[s].default for s in range(1, mapping[0].default + 1)]
        start = 0
        assert len(entries) == len(codec.signals)
        for value, sig in zip(entries, codec.signals, strict=True):
            index, sub, bits = value >> 16, (value >> 8) & 0xFF, value & 0xFF
            var = od[index] if sub == 0 else od[index][sub]
            assert (sig.start, sig.length) == (start, bits) == (start, len(var))
            assert sig.signed == (var.data_type in canopen.objectdictionary.SIGNED_TYPES)
            assert var.pdo_mappable
            comment = MESSAGES.database.get_message_by_name(codec.name).get_signal_by_name(sig.name).comment
            assert f"0x{index:04X}" in comment, (sig.name, comment)
            start += bits
        assert start == 8 * codec.length
    assert od[0x1801][2].default == CFG.rig.tpdo2_divider  # TPDO2 every n-th SYNC, as the rig's default
    for comm in (0x1401, 0x1402, 0x1403, 0x1802, 0x1803):
        assert od[comm][1].default & 0x80000000  # not described by the DBC: invalid
    assert od[0x1014].default == MESSAGES.frame(f"EMCY_{name}").frame_id
    assert 0x700 + node == MESSAGES.frame(f"HEARTBEAT_{name}").frame_id


# ---------------------------------------------------------------------------- canopen as master


@contextmanager
def rig_under_canopen(drive_config=None) -> Iterator[tuple[Rig, canopen.Network, can.BusABC]]:
    """The simulated rig on a virtual channel pumped by a thread; a canopen network on the same
    channel (connected first, so that it sees the drives' boot-ups); a raw handle to watch frames."""
    channel = f"canopen-{next(_channel)}"
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel, receive_own_messages=False)
    stop = threading.Event()
    try:
        with (
            can.Bus(interface="virtual", channel=channel) as rig_bus,
            can.Bus(interface="virtual", channel=channel) as spy,
        ):
            nodes = [BaseNode402(n, str(EDS)) for n in (1, 2, 3, 4)]
            for nd in nodes:
                # canopen's wall-clock waits (its defaults are 0.2-0.8 s) are only bounds on a hang
                # here: each returns as soon as what it waits for has come, and how soon that is on a
                # loaded host is not what these tests are about
                nd.TIMEOUT_SWITCH_STATE_FINAL = nd.TIMEOUT_SWITCH_STATE_SINGLE = HANG
                nd.TIMEOUT_CHECK_TPDO = nd.TIMEOUT_SWITCH_OP_MODE = HANG
                nd.sdo.RESPONSE_TIMEOUT = HANG
                network.add_node(nd)
            rig = Rig(CFG.robot, rig_bus, MESSAGES, drive_config=drive_config)

            def pump() -> None:
                while not stop.is_set():
                    rig.poll(0.001)

            thread = threading.Thread(target=pump, daemon=True)
            thread.start()
            try:
                yield rig, network, spy
            finally:
                stop.set()
                thread.join(2.0)
                rig.close()
    finally:
        network.sync.stop()
        network.disconnect()


def _booted(nd: canopen.RemoteNode) -> None:
    """Wait until canopen has seen the drive's boot-up (sent when the rig was built)."""
    deadline = time.monotonic() + HANG
    while nd.nmt.state != "PRE-OPERATIONAL" and time.monotonic() < deadline:
        time.sleep(0.01)
    assert nd.nmt.state == "PRE-OPERATIONAL"


def test_canopen_master_reads_identity_sets_cst_enables_and_moves_the_plant() -> None:
    with rig_under_canopen() as (rig, network, _):
        for nd in network.values():
            _booted(nd)
            assert nd.sdo[0x1018][1].raw == 0x5250484C  # vendor-ID, expedited upload
            assert nd.sdo[0x1018][4].raw == nd.id  # serial: one per drive
            assert nd.sdo[0x1000].raw == 0x00020192  # CiA 402 servo drive
            assert nd.sdo[0x1008].raw == "redpar-hil simulated CST servo drive"  # segmented upload
            nd.setup_402_state_machine()  # its defaults: the PDOs read from the drive over SDO
            assert nd.tpdo[1].cob_id == 0x180 + nd.id and nd.tpdo[1].enabled
            assert [v.index for v in nd.tpdo[1]] == [0x6041, 0x6064]
            assert [v.index for v in nd.rpdo[1]] == [0x6040, 0x6071]
            nd.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
            assert nd.op_mode == "CYCLIC SYNCHRONOUS TORQUE"
            # no RPDO deadline: canopen's RPDO and SYNC timers are two threads on the wall clock, and a
            # loaded host may pause one and not the other (the watchdog: tests/test_drive.py)
            nd.sdo[0x1400][5].raw = 0
        network.sync.start(CFG.robot.period)
        for nd in network.values():
            nd.rpdo[1]["Target torque"].raw = 0
            nd.rpdo[1].start(CFG.robot.period)  # canopen's own RPDOs, every period
            nd.nmt.state = "OPERATIONAL"
        for nd in network.values():
            nd.state = "OPERATION ENABLED"  # canopen's CiA 402 state machine, over its RPDO/TPDO
        assert all(d.state.power.name == "OPERATION_ENABLED" for d in rig.drives)
        x0 = (rig.plant.state.x, rig.plant.state.y)
        network[1].rpdo[1]["Target torque"].raw = 60  # ‰: 1.2 N·m on arm 1
        deadline = time.monotonic() + HANG
        while rig.drives[0].state.active_torque != 60 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert rig.drives[0].state.active_torque == 60

        def moved() -> float:
            return ((rig.plant.state.x - x0[0]) ** 2 + (rig.plant.state.y - x0[1]) ** 2) ** 0.5

        while moved() <= 1e-4 and time.monotonic() < deadline:  # as many SYNCs as that takes
            time.sleep(0.01)
        network[1].rpdo[1]["Target torque"].raw = 0
        assert moved() > 1e-4  # m: the tool moved under canopen's torque
        position = network[1].tpdo[1]["Position actual value"].raw
        assert abs(position - rig.drives[0].state.position) < 2000  # canopen decodes the drive's TPDO1
        for nd in network.values():
            nd.rpdo[1].stop()


def test_sdo_aborts_and_the_mapping_procedure_take_effect() -> None:
    """CiA 301 abort codes for what a drive refuses; a TPDO remapped by canopen's PdoMap.save() (the
    CiA 301 procedure) changes what the drive sends."""
    with rig_under_canopen() as (rig, network, spy):
        nd = network[2]
        _booted(nd)
        cases = [
            (lambda: nd.sdo[0x6060].__setattr__("raw", 8), AbortCode.INVALID_VALUE),  # CSP not simulated
            (lambda: nd.sdo.upload(0x2FFF, 0), AbortCode.NO_OBJECT),
            (lambda: nd.sdo.upload(0x1018, 9), AbortCode.NO_SUBINDEX),
            (lambda: nd.sdo.download(0x1000, 0, b"\0\0\0\0"), AbortCode.READ_ONLY),
            (lambda: nd.sdo[0x6072].__setattr__("raw", 5000), AbortCode.VALUE_TOO_HIGH),
            (lambda: nd.sdo.download(0x6072, 0, b"\x01"), AbortCode.LENGTH_TOO_LOW),
            (lambda: nd.sdo.download(0x1A00, 0, b"\0"), AbortCode.DEVICE_STATE),  # mapping of a valid PDO
            (lambda: nd.sdo.download(0x605A, 0, b"\x04\x00"), AbortCode.INVALID_VALUE),  # voltage limit
            (lambda: nd.sdo.download(0x1800, 2, b"\xff"), AbortCode.INVALID_VALUE),  # event TPDO
        ]
        for action, code in cases:
            with pytest.raises(SdoAbortedError) as info:
                action()
            assert info.value.code == code, (hex(info.value.code), hex(code))
        nd.sdo.download(0x1800, 1, (0x80000182).to_bytes(4, "little"))
        nd.sdo.download(0x1A00, 0, b"\0")
        with pytest.raises(SdoAbortedError) as info:
            nd.sdo.download(0x1A00, 1, (0x60720010).to_bytes(4, "little"))  # 0x6072 is not mappable
        assert info.value.code == AbortCode.CANNOT_BE_MAPPED
        nd.sdo.download(0x6072, 0, (1500).to_bytes(2, "little"), force_segment=True)  # segmented download
        assert rig.drives[1].max_torque == 1500
        nd.tpdo.read()
        tpdo = nd.tpdo[1]
        tpdo.clear()
        tpdo.add_variable(0x6041)
        tpdo.add_variable(0x6077)
        tpdo.cob_id = 0x182
        tpdo.trans_type = 1
        tpdo.enabled = True
        tpdo.save()  # COB-ID invalid, count 0, entries, count, COB-ID valid
        while spy.recv(0.05) is not None:
            pass
        nd.nmt.state = "OPERATIONAL"
        network.sync.transmit()
        frames = []
        deadline = time.monotonic() + HANG
        while time.monotonic() < deadline and not frames:
            msg = spy.recv(0.1)
            if msg is not None and msg.arbitration_id == 0x182:
                frames.append(msg)
        (frame,) = frames
        assert len(frame.data) == 4  # statusword + torque actual, as remapped
        assert int.from_bytes(frame.data[:2], "little") == rig.drives[1].statusword


# ---------------------------------------------------------------------------- the controller as master


def _other_eds(tmp_path: Path) -> Path:
    """The shipped EDS with another identity, another default mode and another default mapping
    (TPDO1 statusword + mode display, RPDO1 controlword only, TPDO2 off, TPDO3 on)."""
    text = EDS.read_text()

    def set_default(section: str, value: str) -> None:
        nonlocal text
        pattern = rf"(\[{section}\]\n(?:[^\[\n][^\n]*\n)*?DefaultValue=)[^\n]*"
        text, n = re.subn(pattern, rf"\g<1>{value}", text)
        assert n == 1, section

    set_default("1018sub1", "0x0000ABCD")
    set_default("1018sub2", "0x00001234")
    set_default("6060", "8")
    set_default("1A00sub2", "0x60610008")
    set_default("1600sub0", "1")
    set_default("1801sub1", "$NODEID+0x80000280")
    set_default("1802sub1", "$NODEID+0x380")
    path = tmp_path / "other_drive.eds"
    path.write_text(text)
    return path


def test_the_controller_boots_a_canopen_local_node_with_another_default_layout(tmp_path: Path) -> None:
    eds = _other_eds(tmp_path)
    channel = f"local-{next(_channel)}"
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        local = network.create_node(2, str(eds))
        assert local.sdo[0x6060].raw == 8 and local.sdo[0x1A00][2].raw == 0x60610008
        # a "period" here is one wait of up to 0.2 s for canopen's notifier thread; the SDO timeout in
        # those periods (60 s) only bounds a hang
        cfg = BootConfig(
            nodes=(2,), reset="none", vendor_id=0xABCD, product_code=0x1234, extra=(), sdo_timeout=300
        )
        master = BootMaster(cfg, MESSAGES)
        with can.Bus(interface="virtual", channel=channel) as bus:
            for _ in range(5000):
                for fid, data in master.start_frames():
                    bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
                msg = bus.recv(0.2)  # the LocalNode answers from canopen's notifier thread
                while msg is not None:
                    master.on_frame(msg.arbitration_id, bytes(msg.data))
                    msg = bus.recv(0.0)
                for fid, data in master.step():
                    bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
                if master.done or master.error:
                    break
        assert master.error is None and master.done
        writes = [e for e in master.log if e.step.data is not None]
        assert {(e.step.index, e.step.subindex) for e in writes} >= {(0x6060, 0), (0x1A00, 2), (0x1600, 2)}
        assert all(e.abort == 0 for e in master.log)
        assert local.sdo[0x6060].raw == 10  # cyclic synchronous torque
        assert local.sdo[0x1600][0].raw == 2
        assert [local.sdo[0x1600][s].raw for s in (1, 2)] == [0x60400010, 0x60710010]
        assert [local.sdo[0x1A00][s].raw for s in (1, 2)] == [0x60410010, 0x60640020]
        assert [local.sdo[0x1A01][s].raw for s in (1, 2)] == [0x606C0020, 0x60770010]
        assert local.sdo[0x1801][1].raw == 0x282 and local.sdo[0x1801][2].raw == CFG.rig.tpdo2_divider
        assert local.sdo[0x1802][1].raw & 0x80000000  # the PDO the controller does not use: off
        assert local.sdo[0x1016][1].raw == 0x10 << 16 | cfg.controller_heartbeat_timeout_ms
        deadline = time.monotonic() + HANG
        while local.nmt.state != "OPERATIONAL" and time.monotonic() < deadline:
            time.sleep(0.01)  # canopen's notifier thread takes the NMT start
        assert local.nmt.state == "OPERATIONAL"
    finally:
        network.disconnect()


@contextmanager
def controller_and_rig(cfg) -> Iterator[HilLoop]:
    name = f"boot-{next(_channel)}"
    with (
        can.Bus(interface="virtual", channel=name) as rig_bus,
        can.Bus(interface="virtual", channel=name) as ctrl_bus,
    ):
        _, reference = build_reference(cfg, None, False)
        rig = Rig(cfg.robot, rig_bus, MESSAGES)
        yield HilLoop(build_firmware(cfg, MESSAGES, reference), rig, ctrl_bus)


def _cfg(boot: dict) -> object:
    from redpar_hil.config import deep_merge, packaged_toml

    return run_config_from_dict(deep_merge(packaged_toml("controllers.toml"), {"boot": boot}), "test")


def test_a_drive_that_refuses_a_write_stops_the_run_before_it_starts() -> None:
    cfg = _cfg({"write": [{"index": 0x1000, "value": 1, "size": 4}]})  # device type: read-only
    result = run(cfg, RunOptions(mode="lockstep", periods=100, bus=_virtual()))
    assert result.ended_by == (
        "firmware stop: boot-up: drive 1 (node 1) refused write 0x1000:00 (configured write) = 0x1: "
        "SDO abort 0x06010002 attempt to write a read-only object"
    )
    assert result.stats.running_periods == 0
    # the refused write is the last transfer; the first boot period waited for the boot-ups
    assert result.boot_periods == BootMaster(cfg_boot(cfg), MESSAGES).transfers + 1


def cfg_boot(cfg):
    from redpar_hil.runners.session import build_boot

    return build_boot(cfg)


def _virtual():
    from redpar_hil.wire.bus import BusSettings

    return BusSettings("virtual", f"refuse-{next(_channel)}")


def test_a_drive_that_never_boots_is_named_after_the_boot_timeout() -> None:
    cfg = _cfg({"boot_timeout": 0.1})  # 50 periods
    with controller_and_rig(cfg) as loop:
        loop.rig.set_drive_offline(2, True)  # drive 3 is not on the bus
        while loop.bus.recv(0.0) is not None:
            pass  # the power-on boot-ups went out before the controller listened
        for _ in range(60):
            loop.step()
        st = loop.firmware.status
        assert st.mode is Mode.FAULT
        assert (
            st.stop_reason
            == "boot-up: drive 3 (node 3) did not boot within 50 periods (no boot-up after NMT reset)"
        )
        assert st.boot_periods == 50 and all(
            d.state.nmt.name == "PRE_OPERATIONAL" for d in loop.rig.drives[:2]
        )


def test_a_drive_whose_heartbeat_stops_is_quick_stopped_within_the_consumer_time() -> None:
    cfg = _cfg({"heartbeat": 0.05, "heartbeat_timeout": 0.12})  # 25 periods / 60 periods
    with controller_and_rig(cfg) as loop:
        while loop.firmware.status.mode is not Mode.RUNNING:
            loop.step()
        hb = MESSAGES.frame("HEARTBEAT_DRIVE2").frame_id
        last = [loop.n]
        loop.rig.tx_filter = lambda frames: [f for f in frames if f[0] != hb]
        for _ in range(100):
            loop.step()
            if loop.stopped:
                break
        st = loop.firmware.status
        assert st.stop_reason.startswith(
            "drive 2: heartbeat lost (none for 61 periods; consumer time 60 periods)"
        )
        assert loop.n - last[0] <= 60 + 25 + 1  # the last heartbeat came at most 25 periods before the filter


def test_drives_fault_when_the_controllers_heartbeat_stops() -> None:
    cfg = _cfg({"controller_heartbeat_timeout": 1.2})
    with controller_and_rig(cfg) as loop:
        while loop.firmware.status.mode is not Mode.RUNNING:
            loop.step()
        while loop.n <= 500:  # the heartbeat of period 500 arms the drives' consumers (CiA 301)
            loop.step()
        hb = MESSAGES.frame("HEARTBEAT_CONTROLLER").frame_id
        send = loop._send
        loop._send = lambda frames, phase: send([f for f in frames if f[0] != hb], phase)  # type: ignore
        while not loop.stopped and loop.n < 1500:
            loop.step()
        assert loop.stopped
        assert "reported EMCY 0x8130" in loop.firmware.status.stop_reason
        drives = loop.rig.drives
        assert all(d.state.counters.heartbeat_losses == 1 for d in drives)
        assert all(d.state.fault_code == 0x8130 and d.state.fault_data == 0x10 for d in drives)
        # the last heartbeat went out in period 500, before its SYNC: the drives stamp it with the
        # SYNC before (t = 0.998 s) and trip at the first SYNC more than 1.2 s later (period 1100);
        # the firmware stops on their EMCY in that period
        assert loop.n - 1 == 1100


def test_the_command_line_ends_with_firmware_stop_when_the_boot_up_fails(tmp_path: Path, capsys) -> None:
    from redpar_hil import exit_codes
    from redpar_hil.cli import main

    config = tmp_path / "refuse.toml"
    config.write_text("[[boot.write]]\nindex = 0x6060\nvalue = 8\nsize = 1\n")  # CSP: not simulated
    args = ["run", "--mode", "lockstep", "--no-dashboard", "--interface", "virtual", "--config", str(config)]
    assert main(args) == exit_codes.FIRMWARE_STOP
    out = " ".join(capsys.readouterr().out.split())
    assert "refused write 0x6060:00 (configured write) = 0x8: SDO abort 0x06090030 invalid value" in out


def test_without_a_boot_up_the_controller_enables_drives_configured_elsewhere() -> None:
    """[boot] enabled = false: NMT start broadcast, no SDO; the cyclic phase begins 39 periods earlier
    (38 SDO transfers per drive, the quick stop's 0x605A and 0x6085 among them, and the boot-up wait)."""
    starts = {}
    for enabled in (True, False):
        with controller_and_rig(_cfg({"enabled": enabled})) as loop:
            while loop.firmware.status.mode is not Mode.RUNNING:
                loop.step()
            starts[enabled] = loop.n - 1
            assert loop.firmware.status.boot_periods == (39 if enabled else 0)
            assert sum(d.state.counters.sdo_requests for d in loop.rig.drives) == (4 * 38 if enabled else 0)
    assert starts == {True: 42, False: 3}
