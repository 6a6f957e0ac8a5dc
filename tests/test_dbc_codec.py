"""The DBC message set and its codec: the fast struct path must agree bit for bit with cantools."""

from __future__ import annotations

import ast
import math
import subprocess
import sys
from pathlib import Path

import cantools
import pytest
from cantools.database.can import Database
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_model import codec
from firmware_model.codec import FrameCodec, FrameError, MessageSet, UnknownFrameError, default_dbc_path

DBC = default_dbc_path()
REPO = Path(__file__).resolve().parents[1]

# DESIGN.md §4 / ARCHITECTURE.md: the frame names other code relies on, with their COB-IDs and DLCs.
EXPECTED: dict[str, tuple[int, int]] = {"NMT": (0x000, 2), "SYNC": (0x080, 1)}
for _i in range(1, 5):
    EXPECTED |= {
        f"EMCY_DRIVE{_i}": (0x080 + _i, 8),
        f"TPDO1_DRIVE{_i}": (0x180 + _i, 6),
        f"TPDO2_DRIVE{_i}": (0x280 + _i, 6),
        f"RPDO1_DRIVE{_i}": (0x200 + _i, 4),
        f"HEARTBEAT_DRIVE{_i}": (0x700 + _i, 1),
    }
EXPECTED |= {
    "HEARTBEAT_CONTROLLER": (0x710, 1),
    "HEARTBEAT_RIG": (0x720, 1),
    "CTRL_SCHANNEL": (0x190, 8),
    "CTRL_TRACKING": (0x290, 8),
    "CTRL_STATUS": (0x390, 8),
    "RIG_POSITION": (0x1A0, 8),
    "RIG_INTERNAL": (0x2A0, 8),
}

# ODD: a layout struct cannot express (odd widths, unaligned, a 40-bit field) -> the bit-packing path.
# GAPPED: byte-aligned with unused bytes between and after the signals -> struct with pad bytes.
ODD_DBC = """VERSION ""
NS_ :
BS_:
BU_: A B
BO_ 292 GAPPED: 8 A
 SG_ first : 0|8@1+ (1,0) [0|255] "" B
 SG_ middle : 16|16@1- (1,0) [-32768|32767] "" B
 SG_ last : 48|8@1- (1,0) [-128|127] "" B
BO_ 291 ODD: 8 A
 SG_ small : 0|4@1+ (1,0) [0|15] "" B
 SG_ signed12 : 4|12@1- (0.5,-1) [-1025|1022.5] "N.m" B
 SG_ wide40 : 16|40@1+ (1,0) [0|1099511627775] "" B
 SG_ three : 56|3@1- (1,0) [-4|3] "" B
 SG_ rest : 59|5@1+ (1,0) [0|31] "" B
"""

OVERLAPPING_DBC = """VERSION ""
NS_ :
BS_:
BU_: A
BO_ 1 BAD: 2 A
 SG_ a : 0|12@1+ (1,0) [0|4095] "" Vector__XXX
 SG_ b : 8|8@1+ (1,0) [0|255] "" Vector__XXX
"""


@pytest.fixture(scope="module")
def reference() -> Database:
    """The same DBC loaded independently by cantools (the reference implementation)."""
    return cantools.database.load_file(DBC, strict=True)


@pytest.fixture(scope="module")
def odd_set(tmp_path_factory: pytest.TempPathFactory) -> MessageSet:
    path = tmp_path_factory.mktemp("dbc") / "odd.dbc"
    path.write_text(ODD_DBC)
    return MessageSet.load(path)


def raw_values(frame: FrameCodec) -> st.SearchStrategy[tuple[int, ...]]:
    """Random raw values inside every signal's DBC range."""
    return st.tuples(*(st.integers(*s.raw_range) for s in frame.signals))


def assert_matches_cantools(frame: FrameCodec, db: Database, raw: tuple[int, ...]) -> None:
    values = dict(zip(frame.signal_names, raw, strict=True))
    expected = db.encode_message(frame.frame_id, values, scaling=False, strict=True)
    data = frame.encode_raw(*raw)
    assert data == expected, f"{frame.name}: {data.hex()} != cantools {expected.hex()}"
    assert frame.decode_raw(data) == raw
    decoded = db.decode_message(frame.frame_id, data, scaling=False, decode_choices=False)
    assert dict(zip(frame.signal_names, frame.decode_raw(data), strict=True)) == decoded


# -- the database itself -----------------------------------------------------------------------------


def test_loads_strict_with_the_expected_frames(message_set: MessageSet) -> None:
    assert message_set.database.messages  # loaded through cantools
    got = {f.name: (f.frame_id, f.length) for f in message_set.frames}
    assert got == EXPECTED


def test_strict_loading_rejects_overlapping_signals(tmp_path: Path) -> None:
    path = tmp_path / "bad.dbc"
    path.write_text(OVERLAPPING_DBC)
    with pytest.raises(FrameError, match=r"cannot load DBC .*bad\.dbc"):
        MessageSet.load(path)


def test_cantools_dump_is_clean() -> None:
    result = subprocess.run(
        [sys.executable, "-W", "error", "-m", "cantools", "dump", str(DBC)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert result.stderr == ""
    assert "TPDO1_DRIVE1" in result.stdout and "RIG_INTERNAL" in result.stdout


def test_every_signal_is_documented_and_ranged(message_set: MessageSet) -> None:
    for message in message_set.database.messages:
        assert message.comment, message.name
        for sig in message.signals:
            where = f"{message.name}.{sig.name}"
            assert sig.minimum is not None and sig.maximum is not None, where
            assert sig.comment, where
            assert sig.byte_order == "little_endian" and sig.start % 8 == 0, where
            if sig.scale != 1:
                assert sig.unit, where


def test_cycle_times_senders_and_node_ids(message_set: MessageSet) -> None:
    for f in message_set.frames:
        if f.name in ("SYNC",) or f.name.startswith(("TPDO1_", "RPDO1_")):
            assert f.cycle_time == pytest.approx(0.002), f.name
        elif f.name.startswith(("TPDO2_", "CTRL_", "RIG_")):
            assert f.cycle_time == pytest.approx(0.040), f.name
        elif f.name.startswith("HEARTBEAT_"):
            assert f.cycle_time == pytest.approx(1.0), f.name
        else:
            assert f.cycle_time is None, f.name  # NMT, EMCY: event-driven
    assert message_set.frame("RPDO1_DRIVE3").senders == ("CONTROLLER",)
    assert message_set.frame("TPDO1_DRIVE3").senders == ("DRIVE3",)
    assert message_set.frame("RIG_POSITION").senders == ("RIG",)
    drives = {f"DRIVE{i}": i for i in range(1, 5)}
    assert message_set.node_ids == {"CONTROLLER": 0x10, **drives, "RIG": 0x20}


ULPS = 4 * sys.float_info.epsilon


def test_physical_scaling_from_the_dbc(message_set: MessageSet) -> None:
    pos = message_set.frame("TPDO1_DRIVE1").signal("position_actual")
    # an identity of constants (the DBC's decimal scale vs 2π/16384): equal to the last few ulps
    assert math.isclose(pos.scale, 2 * math.pi / 16384, rel_tol=ULPS) and pos.unit == "rad"
    torque = message_set.frame("RPDO1_DRIVE1").signal("target_torque")
    assert torque.scale == 0.0005 and torque.unit == "N.m"
    assert torque.raw_range == (-2000, 2000)
    assert message_set.frame("TPDO2_DRIVE1").signal("torque_actual").raw_range == (-2000, 2000)
    assert message_set.frame("CTRL_TRACKING").signal("err_x").scale == pytest.approx(1e-7)
    assert message_set.frame("RIG_POSITION").signal("x_true").raw_range == (-(2**31), 2**31 - 1)


# -- fast raw path == cantools ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_fast_path_matches_cantools(message_set: MessageSet, reference: Database, name: str) -> None:
    frame = message_set.frame(name)
    assert frame.struct_format is not None  # the project's DBC is all byte-aligned: struct path

    @settings(max_examples=40, deadline=None)
    @given(raw=raw_values(frame))
    def check(raw: tuple[int, ...]) -> None:
        assert_matches_cantools(frame, reference, raw)

    check()
    # the extremes of every signal's range, too
    assert_matches_cantools(frame, reference, tuple(s.raw_range[0] for s in frame.signals))
    assert_matches_cantools(frame, reference, tuple(s.raw_range[1] for s in frame.signals))


@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_fast_decode_of_arbitrary_payloads_matches_cantools(
    message_set: MessageSet, reference: Database, data: st.DataObject
) -> None:
    frame = data.draw(st.sampled_from(message_set.frames))
    payload = data.draw(st.binary(min_size=frame.length, max_size=frame.length))
    decoded = reference.decode_message(frame.frame_id, payload, scaling=False, decode_choices=False)
    assert dict(zip(frame.signal_names, frame.decode_raw(payload), strict=True)) == decoded
    assert frame.encode_raw(*frame.decode_raw(payload)) == payload  # every bit of this set is mapped


@pytest.mark.parametrize("name", ["ODD", "GAPPED"])
def test_other_layouts_match_cantools(odd_set: MessageSet, name: str) -> None:
    frame = odd_set.frame(name)
    assert frame.struct_format == (None if name == "ODD" else "<Bxhxxbx")

    @settings(max_examples=100, deadline=None)
    @given(data=st.data())
    def check(data: st.DataObject) -> None:
        check_layout(frame, odd_set.database, data)

    check()


def check_layout(frame: FrameCodec, db: Database, data: st.DataObject) -> None:
    raw = data.draw(raw_values(frame))
    assert_matches_cantools(frame, db, raw)
    payload = data.draw(st.binary(min_size=8, max_size=8))
    decoded = db.decode_message(frame.frame_id, payload, scaling=False, decode_choices=False)
    assert dict(zip(frame.signal_names, frame.decode_raw(payload), strict=True)) == decoded


def test_bit_packing_fallback_checks_widths(odd_set: MessageSet) -> None:
    frame = odd_set.frame("ODD")
    with pytest.raises(FrameError, match="signal signed12: raw value 2048 outside the 12-bit signed"):
        frame.encode_raw(0, 2048, 0, 0, 0)
    with pytest.raises(FrameError, match="expected DLC 8, received 7"):
        frame.decode_raw(bytes(7))


# -- physical path ---------------------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_physical_round_trip_within_half_an_lsb(
    message_set: MessageSet, reference: Database, data: st.DataObject
) -> None:
    frame = data.draw(st.sampled_from(message_set.frames))
    values = {}
    for s in frame.signals:
        lo, hi = (s.raw_to_phys(r) for r in s.raw_range)
        values[s.name] = data.draw(st.floats(lo, hi, allow_nan=False))
    payload = frame.encode(values)
    assert payload == reference.encode_message(frame.frame_id, values, scaling=True, strict=True)
    decoded = frame.decode(payload)
    assert decoded.keys() == values.keys()
    for s in frame.signals:
        assert abs(decoded[s.name] - values[s.name]) <= abs(s.scale) * (0.5 + 1e-9), s.name


def test_physical_encode_accepts_value_table_names(message_set: MessageSet) -> None:
    nmt = message_set.frame("NMT")
    assert nmt.encode({"command": "start_remote_node", "node_id": "all_nodes"}) == bytes([1, 0])
    with pytest.raises(FrameError, match=r"unknown value name 'start'.*start_remote_node"):
        nmt.encode({"command": "start", "node_id": 0})


# -- known bytes ----------------------------------------------------------------------------------------


def test_tpdo1_known_bytes(message_set: MessageSet) -> None:
    tpdo1 = message_set.frame("TPDO1_DRIVE2")
    assert tpdo1.signal_names == ("statusword", "position_actual")
    assert tpdo1.encode_raw(0x0637, -2) == bytes.fromhex("3706 feffffff")
    assert tpdo1.encode_raw(0x1234, 0x01020304) == bytes.fromhex("3412 04030201")
    assert tpdo1.decode_raw(bytes.fromhex("2700 00000080")) == (0x0027, -(2**31))
    # one arm turn = 655360 increments = 40 motor turns = 80π rad at the motor
    phys = tpdo1.decode(tpdo1.encode_raw(0x27, 655360))
    assert phys["position_actual"] == pytest.approx(80 * math.pi)
    minus_two = -2 * 2 * math.pi / 16384
    assert tpdo1.encode({"statusword": 0x27, "position_actual": minus_two})[2:] == bytes.fromhex("feffffff")


def test_rpdo1_known_bytes(message_set: MessageSet) -> None:
    rpdo1 = message_set.frame("RPDO1_DRIVE4")
    assert rpdo1.signal_names == ("controlword", "target_torque")
    assert rpdo1.encode_raw(0x000F, -1000) == bytes.fromhex("0f00 18fc")
    assert rpdo1.encode({"controlword": 0x0F, "target_torque": -0.5}) == bytes.fromhex("0f00 18fc")
    assert rpdo1.encode({"controlword": 0x0F, "target_torque": 1.0}) == bytes.fromhex("0f00 d007")
    assert rpdo1.decode(bytes.fromhex("0600 f401")) == {
        "controlword": 6,
        "target_torque": pytest.approx(0.25),
    }


def test_tpdo2_known_bytes(message_set: MessageSet) -> None:
    tpdo2 = message_set.frame("TPDO2_DRIVE1")
    assert tpdo2.signal_names == ("velocity_actual", "torque_actual")
    # one motor turn per second, 0.25 N·m
    assert tpdo2.encode_raw(16384, 500) == bytes.fromhex("00400000 f401")
    phys = tpdo2.decode(bytes.fromhex("00c0ffff 0cfe"))
    assert phys["velocity_actual"] == pytest.approx(-2 * math.pi)
    assert phys["torque_actual"] == pytest.approx(-0.25)


# -- errors ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("size", [0, 5, 7, 8])
def test_dlc_mismatch_is_rejected(message_set: MessageSet, size: int) -> None:
    with pytest.raises(FrameError, match=f"frame TPDO1_DRIVE1: expected DLC 6, received {size}"):
        message_set.frame("TPDO1_DRIVE1").decode_raw(bytes(size))
    with pytest.raises(FrameError, match="expected DLC 6"):
        message_set.frame("TPDO1_DRIVE1").decode(bytes(size))


def test_unknown_frame_lists_the_valid_names(message_set: MessageSet) -> None:
    with pytest.raises(UnknownFrameError) as info:
        message_set.frame("TPDO3_DRIVE1")
    assert isinstance(info.value, KeyError) and isinstance(info.value, ValueError)
    text = str(info.value)
    assert text.startswith("no frame 'TPDO3_DRIVE1'")
    assert all(name in text for name in EXPECTED)


def test_by_id(message_set: MessageSet) -> None:
    assert message_set.by_id(0x181).name == "TPDO1_DRIVE1"
    assert message_set.by_id(0x080).name == "SYNC"
    assert message_set.by_id(0x7FF) is None
    assert "RPDO1_DRIVE1" in message_set and "RPDO9" not in message_set


def test_encode_raw_range_checks_name_the_signal(message_set: MessageSet) -> None:
    rpdo1 = message_set.frame("RPDO1_DRIVE1")
    assert rpdo1.encode_raw(0, 32767) == bytes.fromhex("0000 ff7f")  # the bit width, not the DBC range
    with pytest.raises(FrameError, match=r"signal target_torque: raw value 32768 outside the 16-bit signed"):
        rpdo1.encode_raw(0, 32768)
    with pytest.raises(FrameError, match=r"signal controlword: raw value -1 outside the 16-bit unsigned"):
        rpdo1.encode_raw(-1, 0)
    with pytest.raises(FrameError, match=r"expected 2 raw values"):
        rpdo1.encode_raw(1)
    with pytest.raises(FrameError, match=r"signal target_torque: raw value must be an int"):
        rpdo1.encode_raw(0, 1.5)


def test_physical_encode_errors_name_the_signals(message_set: MessageSet) -> None:
    rpdo1 = message_set.frame("RPDO1_DRIVE1")
    with pytest.raises(FrameError, match=r"target_torque: 1.01 N.m outside the DBC range \[-1, 1\]"):
        rpdo1.encode({"controlword": 0, "target_torque": 1.01})
    with pytest.raises(FrameError, match=r"missing target_torque; valid signals: controlword, target_torque"):
        rpdo1.encode({"controlword": 0})
    with pytest.raises(FrameError, match=r"unknown torque; valid signals: controlword, target_torque"):
        rpdo1.encode({"controlword": 0, "target_torque": 0.0, "torque": 1.0})
    with pytest.raises(FrameError, match="not finite"):
        rpdo1.encode({"controlword": 0, "target_torque": math.nan})
    with pytest.raises(FrameError, match=r"has no signal 'torque'; valid: controlword, target_torque"):
        rpdo1.phys_to_raw("torque", 0.0)


# -- location and boundaries ---------------------------------------------------------------------------


def test_default_path_and_env_override(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv(codec.DBC_ENV_VAR, raising=False)
    assert default_dbc_path() == REPO / "dbc" / "redpar_hil.dbc"
    odd = tmp_path / "odd.dbc"
    odd.write_text(ODD_DBC)
    monkeypatch.setenv(codec.DBC_ENV_VAR, str(odd))
    assert default_dbc_path() == odd
    assert MessageSet.load().names == ("GAPPED", "ODD")


def test_codec_source_imports_neither_python_can_nor_redpar_hil() -> None:
    tree = ast.parse(Path(codec.__file__).read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            imported.add(node.module.split(".")[0])
    assert "cantools" in imported  # the walk sees imports at all
    assert not imported & {"can", "redpar_hil"}


_X_DES = MessageSet.load().frame("CTRL_TRACKING").signal("x_des")


@given(st.floats(allow_nan=True, allow_infinity=True, width=64))
@settings(max_examples=300)
def test_saturated_telemetry_value_one_rule_for_range_nan_and_inf(value: float) -> None:
    """codec.Saturator is the one phys -> raw rule of the informative signals (the firmware's
    telemetry and the rig's): the DBC's nearest raw value within range, the range end beyond it and
    for ±inf, the raw value of 0 for NaN - compared with the strict physical path, range-clamped."""
    spec = _X_DES  # int16, 1e-5 m per LSB
    lo, hi = spec.raw_range
    raw = spec.saturator().raw(value)
    assert lo <= raw <= hi and isinstance(raw, int)
    if math.isnan(value):
        assert raw == spec.phys_to_raw(0.0)
    elif math.isinf(value):
        assert raw == (hi if value > 0 else lo)
    elif math.isfinite((value - spec.offset) / spec.scale):
        assert raw == max(lo, min(hi, spec.phys_to_raw(value)))
    else:  # finite, but beyond float64 once scaled: beyond the range
        assert raw == (hi if value > 0 else lo)


def test_status_value_tables_come_from_the_dbc(message_set: MessageSet, tmp_path: Path) -> None:
    """The controller's modes and the law IDs are the DBC's value tables; a DBC that numbers them
    otherwise is refused when the firmware is built on it, naming the signal."""
    from firmware_model.cycle import LAW_IDS, OTHER_LAW_ID, Mode
    from redpar_hil.runners.session import build_firmware, build_reference
    from redpar_hil.settings import load_run_config

    status = message_set.frame("CTRL_STATUS")
    assert {m.name.lower(): int(m) for m in Mode} == status.signal("state").values
    assert status.signal("law").values == {**LAW_IDS, "other": OTHER_LAW_ID}
    assert status.signal("state").maximum == max(Mode)  # the range ends at the last state
    text = DBC.read_text().replace(
        'VAL_ 912 state 4 "fault" 3 "quick_stop"', 'VAL_ 912 state 3 "fault" 4 "quick_stop"'
    )
    assert text != DBC.read_text()
    other = tmp_path / "renumbered.dbc"
    other.write_text(text)
    cfg = load_run_config()
    _, reference = build_reference(cfg, None, False)
    with pytest.raises(FrameError, match=r"CTRL_STATUS\.state"):
        build_firmware(cfg, MessageSet.load(other), reference)
