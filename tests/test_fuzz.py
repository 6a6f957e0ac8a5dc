"""Fuzz: 100 000 random garbage frames from a third party on the bus of a running lockstep loop.

The generator (seeded ``random.Random``) mixes random IDs, lengths and payloads with valid COB-IDs
carrying garbage: wrong DLCs, invalid SYNC counters and NMT commands, SDO requests and heartbeats of
the wrong length, extended-ID twins of valid IDs, remote and error frames. An RPDO of the wrong
length is left out: the drive answers it with EMCY 0x8210 and the firmware stops on that, by design
(tests/test_faults.py); so is any target torque, since every INTEGER16 one is accepted (and limited).
Frames a receiver would *accept* (a valid frame with a valid ID: on a real bus an ID conflict,
indistinguishable from the genuine one) are left out of the main test and have a test of their own
below.

Checks: no exception; every frame counted by each receiver exactly where an independent oracle
(written from the DBC) says it must be; and the run is bit-identical to a clean run - the same
command in every period, the same active torques, the same plant trajectory - so no command was
derived from a rejected frame.
"""

from __future__ import annotations

import itertools
import random
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import can
import pytest

from firmware_model.cia402 import NmtCommand, PowerState
from firmware_model.codec import MessageSet
from firmware_model.cycle import Mode
from redpar_hil.rig.drive import DriveConfig
from redpar_hil.rig.rig import Rig
from redpar_hil.runners.loop import HilLoop
from redpar_hil.runners.session import build_firmware, build_reference
from redpar_hil.settings import load_run_config

MESSAGES = MessageSet.load()
CFG = load_run_config().resolved()
PERIODS = 2000
PER_PERIOD = 50
START = 60  # fuzzing begins once the drives are booted, operational and enabled (periods 0..~40)
_channel = itertools.count()

CTRL_IDS = {  # what the firmware decodes: COB-ID -> DLC
    MESSAGES.frame(f"{k}_DRIVE{i}").frame_id: MESSAGES.frame(f"{k}_DRIVE{i}").length
    for k in ("TPDO1", "TPDO2", "EMCY", "HEARTBEAT")
    for i in range(1, 5)
}
NMT, SYNC = MESSAGES.frame("NMT"), MESSAGES.frame("SYNC")
RPDO = {MESSAGES.frame(f"RPDO1_DRIVE{i}").frame_id: MESSAGES.frame(f"RPDO1_DRIVE{i}") for i in range(1, 5)}
SDO_REQUEST = {0x600 + n: 8 for n in range(1, 5)}  # the drives' SDO servers (CiA 301 predefined set)
CONTROLLER_HEARTBEAT = MESSAGES.frame("HEARTBEAT_CONTROLLER")  # consumed by the drives once booted
RIG_IDS = {
    NMT.frame_id: NMT.length,
    SYNC.frame_id: SYNC.length,
    **{i: c.length for i, c in RPDO.items()},
    **SDO_REQUEST,
    CONTROLLER_HEARTBEAT.frame_id: CONTROLLER_HEARTBEAT.length,
}
VALID_NMT = {int(c) for c in NmtCommand}
DRIVE_NODES = {1, 2, 3, 4}


def oracle(msg: can.Message) -> tuple[str, str]:
    """(what the controller does, what the rig does) with a frame, from the DBC alone.

    Controller: "filtered" (its CAN driver drops extended/remote/error frames), "rejected" (a
    dispatch ID with the wrong DLC), "foreign" (any other ID), "accepted".
    Rig: "ignored", "accepted" or the rejection reason."""
    fid, n = msg.arbitration_id, len(msg.data)
    if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
        ctrl = "filtered"
    elif fid in CTRL_IDS:
        ctrl = "accepted" if n == CTRL_IDS[fid] else "rejected"
    else:
        ctrl = "foreign"
    if msg.is_extended_id or msg.is_error_frame or fid not in RIG_IDS:
        return ctrl, "ignored"
    if msg.is_remote_frame:
        return ctrl, "remote_frame"
    if fid == SYNC.frame_id:
        if n == 0:
            return ctrl, "accepted"  # CiA 301: a SYNC without counter
        if n != 1:
            return ctrl, "dlc"
        return ctrl, "accepted" if 1 <= msg.data[0] <= 240 else "sync_counter"
    if n != RIG_IDS[fid]:
        return ctrl, "rpdo_dlc" if fid in RPDO else "dlc"  # rpdo_dlc: answered with EMCY 0x8210
    if fid == NMT.frame_id:
        command, node = msg.data[0], msg.data[1]
        if node not in DRIVE_NODES | {0}:
            return ctrl, "ignored"  # another node's NMT
        return ctrl, "accepted" if command in VALID_NMT else "nmt_command"
    return ctrl, "accepted"  # an RPDO, SDO request or heartbeat of the right length


def garbage(rng: random.Random) -> can.Message:
    """One random frame that neither party may accept (regenerated until it is so)."""
    known = [*CTRL_IDS, *RIG_IDS]
    while True:
        r = rng.random()
        ext, rtr, err = False, False, False
        if r < 0.30:  # anything
            fid = rng.randrange(0x800)
            data = rng.randbytes(rng.randrange(9))
        elif r < 0.55:  # a valid ID with the wrong length
            fid = rng.choice(known)
            length = rng.choice([k for k in range(9) if k != RIG_IDS.get(fid, CTRL_IDS.get(fid))])
            data = rng.randbytes(length)
        elif r < 0.70:  # SYNC with a counter outside 1..240
            fid, data = SYNC.frame_id, bytes([rng.choice([0, *range(241, 256)])])
        elif r < 0.75:  # NMT with an unknown command
            fid = NMT.frame_id
            data = bytes([rng.choice([c for c in range(256) if c not in VALID_NMT]), rng.randrange(5)])
        elif r < 0.87:  # an extended-ID twin of a valid ID, or any extended ID
            ext = True
            fid = rng.choice([rng.choice(known), rng.randrange(1 << 29)])
            data = rng.randbytes(rng.randrange(9))
        elif r < 0.97:  # a remote frame
            rtr = True
            fid = rng.choice([rng.choice(known), rng.randrange(0x800)])
            data = b""
        else:
            err = True
            fid, data = 0, b""
        msg = can.Message(
            arbitration_id=fid,
            data=data,
            is_extended_id=ext,
            is_remote_frame=rtr,
            is_error_frame=err,
            dlc=len(data) if not rtr else rng.randrange(9),
            check=False,
        )
        ctrl, rig = oracle(msg)
        if ctrl != "accepted" and rig not in ("accepted", "rpdo_dlc"):
            return msg


@contextmanager
def loop_with_a_third_party() -> Iterator[tuple[HilLoop, can.BusABC]]:
    name = f"fuzz-{next(_channel)}"
    with (
        can.Bus(interface="virtual", channel=name) as rig_bus,
        can.Bus(interface="virtual", channel=name) as ctrl_bus,
        can.Bus(interface="virtual", channel=name) as other,
    ):
        _, reference = build_reference(CFG, PERIODS + START, False)
        dc = DriveConfig(rpdo_timeout_periods=CFG.rig.rpdo_timeout, sync_timeout_periods=CFG.rig.sync_timeout)
        rig = Rig(CFG.robot, rig_bus, MESSAGES, drive_config=dc)
        yield HilLoop(build_firmware(CFG, MESSAGES, reference), rig, ctrl_bus), other


Record = tuple[tuple[int, ...], tuple[int, ...], tuple[float, float], tuple[PowerState, ...]]


def run(
    fuzz: Callable[[int], list[can.Message]] | None, after_rig: bool = False
) -> tuple[list[Record], HilLoop, Counter[str]]:
    """Run START + PERIODS periods; the frames `fuzz(n)` go out on the third handle before period
    n (or, with `after_rig`, right after the rig has answered SYNC n: behind the genuine TPDO1s)."""
    records: list[Record] = []
    sent: Counter[str] = Counter()
    with loop_with_a_third_party() as (loop, other):

        def send(n: int) -> None:
            for msg in fuzz(n) if fuzz is not None else ():
                other.send(msg)
                ctrl, rig = oracle(msg)
                sent[f"ctrl:{ctrl}"] += 1
                sent[f"rig:{rig}"] += 1
                sent["total"] += 1

        if after_rig:
            poll = loop.rig.poll
            loop.rig.poll = lambda timeout=0.0: (poll(timeout), send(loop.n))[0]  # type: ignore[method-assign]
        for n in range(START + PERIODS):
            if not after_rig:
                send(n)
            loop.step()
            records.append(
                (
                    loop.firmware.status.command,
                    tuple(d.state.active_torque for d in loop.rig.drives),
                    loop.x_true,
                    tuple(d.state.power for d in loop.rig.drives),
                )
            )
        return records, loop, sent


def test_oracle_agrees_with_the_dbc_on_known_frames() -> None:
    ok = RPDO[0x201].encode_raw(0x0F, 100)
    assert oracle(can.Message(arbitration_id=0x201, data=ok, is_extended_id=False)) == ("foreign", "accepted")
    assert oracle(can.Message(arbitration_id=0x201, data=ok[:3], is_extended_id=False)) == (
        "foreign",
        "rpdo_dlc",
    )
    assert oracle(can.Message(arbitration_id=0x181, data=bytes(6), is_extended_id=False)) == (
        "accepted",
        "ignored",
    )
    assert oracle(can.Message(arbitration_id=0x181, data=bytes(5), is_extended_id=True)) == (
        "filtered",
        "ignored",
    )
    assert oracle(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)) == (
        "foreign",
        "accepted",
    )
    assert oracle(can.Message(arbitration_id=0x000, data=b"\x33\x02", is_extended_id=False)) == (
        "foreign",
        "nmt_command",
    )


def test_100k_garbage_frames_are_counted_and_change_no_command() -> None:
    rng = random.Random(20260607)

    def fuzz(n: int) -> list[can.Message]:
        return [garbage(rng) for _ in range(PER_PERIOD)] if n >= START else []

    t0 = time.perf_counter()
    clean, clean_loop, _ = run(None)
    fuzzed, loop, sent = run(fuzz)
    elapsed = time.perf_counter() - t0
    assert sent["total"] == PERIODS * PER_PERIOD >= 100_000

    # the run never noticed: every period's command, every active torque, the plant - bit for bit
    assert loop.firmware.status.mode is Mode.RUNNING
    assert fuzzed == clean

    # every frame counted, by each receiver, where the oracle says
    fw, fw0 = loop.firmware.status, clean_loop.firmware.status
    assert fw.rejected_frames - fw0.rejected_frames == sent["ctrl:rejected"] > 10_000
    assert fw.foreign_frames - fw0.foreign_frames == sent["ctrl:foreign"] > 10_000
    assert loop.stats.filtered_frames - clean_loop.stats.filtered_frames == sent["ctrl:filtered"] > 10_000
    rig, rig0 = loop.rig.stats, clean_loop.rig.stats
    assert rig.ignored - rig0.ignored == sent["rig:ignored"]
    expected = Counter({k[4:]: v for k, v in sent.items() if k.startswith("rig:") and k != "rig:ignored"})
    assert rig.rejected - rig0.rejected == expected
    assert set(expected) == {"dlc", "sync_counter", "nmt_command", "remote_frame"}
    assert len(rig.rejection_log) == 100  # the last hundred, with their reasons
    assert rig.received - rig0.received == sent["total"]
    print(
        f"\n{sent['total']} garbage frames in {elapsed:.1f} s (with the clean run): controller "
        f"rejected {sent['ctrl:rejected']}, foreign {sent['ctrl:foreign']}, filtered "
        f"{sent['ctrl:filtered']}; rig {dict(expected)}, ignored {sent['rig:ignored']}"
    )


@pytest.mark.parametrize("name", ["TPDO1", "EMCY"])
def test_garbage_with_a_valid_id_and_length_stops_the_firmware_safely(name: str) -> None:
    """A third party babbling with a drive's own COB-ID and DLC (an ID conflict): its frames are
    indistinguishable from the drive's, so the firmware cannot reject them - it stops safely at the
    first one that is implausible (statusword, encoder jump, EMCY) and never raises."""
    rng = random.Random(7)
    at = START + 200
    codec = MESSAGES.frame(f"{name}_DRIVE2")

    def fuzz(n: int) -> list[can.Message]:
        if n < at:
            return []
        data = rng.randbytes(codec.length)
        if name == "EMCY" and data[:2] == b"\x00\x00":
            data = b"\x01" + data[1:]
        return [can.Message(arbitration_id=codec.frame_id, data=data, is_extended_id=False)]

    records, loop, _ = run(fuzz, after_rig=True)
    st = loop.firmware.status
    assert st.mode is Mode.FAULT
    assert "drive 2" in st.stop_reason
    stop = next(i for i, r in enumerate(records) if r[0] == (0, 0, 0, 0) and i >= at)
    assert stop == at  # in the period of the first such frame
    # after it every drive is safe: at zero torque, or braking its axis on its own (quick stop active)
    qsa = PowerState.QUICK_STOP_ACTIVE
    assert all(t == 0 or p is qsa for r in records[at + 1 :] for t, p in zip(r[1], r[3], strict=True))
