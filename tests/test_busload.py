"""Worst-case bus load of the DBC message set (DESIGN.md §4)."""

from __future__ import annotations

import pytest

from firmware_model.codec import MessageSet
from redpar_hil.wire.busload import BusLoadError, bus_load, frame_bits

# hand-computed: 47 + 8s + floor((34 + 8s - 1) / 4)
SYNC_BITS = 47 + 8 + 41 // 4  # 65
TPDO_BITS = 47 + 48 + 81 // 4  # 115 (TPDO1, TPDO2: 6 bytes)
RPDO_BITS = 47 + 32 + 65 // 4  # 95
TELEMETRY_BITS = 47 + 64 + 97 // 4  # 135
HEARTBEAT_BITS = SYNC_BITS


@pytest.mark.parametrize(
    ("s", "bits"),
    [(0, 55), (1, 65), (2, 75), (4, 95), (6, 115), (8, 135)],
)
def test_frame_bits_formula(s: int, bits: int) -> None:
    assert frame_bits(s) == bits


def test_frame_bits_extended_and_limits() -> None:
    assert frame_bits(8, extended=True) == 67 + 64 + (54 + 64 - 1) // 4  # 160
    with pytest.raises(ValueError, match=r"0\.\.8 data bytes"):
        frame_bits(9)


def test_default_set_at_1_mbit_and_2_ms(message_set: MessageSet) -> None:
    report = bus_load(message_set, period_s=0.002, bitrate=1_000_000)
    per_period = (SYNC_BITS + 4 * TPDO_BITS + 4 * RPDO_BITS) / 0.002  # 452.5 kbit/s
    every_20th = (4 * TPDO_BITS + 5 * TELEMETRY_BITS) / (20 * 0.002)
    heartbeats = 6 * HEARTBEAT_BITS  # 1 Hz
    assert report.bits_per_s == pytest.approx(per_period + every_20th + heartbeats)
    assert report.bits_per_s == pytest.approx(481_265)
    assert per_period / 1e6 == pytest.approx(0.4525)  # DESIGN.md: "about 45 %"
    assert report.load <= 0.50
    assert report.warning is None
    assert report.check() is None
    assert len(report.rows) == 1 + 4 + 4 + 4 + 3 + 2 + 6
    assert set(report.event_frames) == {"NMT", "EMCY_DRIVE1", "EMCY_DRIVE2", "EMCY_DRIVE3", "EMCY_DRIVE4"}


def test_rates_per_frame(message_set: MessageSet) -> None:
    rows = {
        r.name: r for r in bus_load(message_set, 0.004, 1_000_000, telemetry_divider=10, tpdo2_divider=5).rows
    }
    assert rows["SYNC"].frames_per_s == pytest.approx(250)
    assert rows["RPDO1_DRIVE3"].frames_per_s == pytest.approx(250)
    assert rows["TPDO2_DRIVE1"].frames_per_s == pytest.approx(50)
    assert rows["CTRL_STATUS"].frames_per_s == pytest.approx(25)
    assert rows["RIG_POSITION"].frames_per_s == pytest.approx(25)
    assert rows["HEARTBEAT_RIG"].frames_per_s == pytest.approx(1.0)  # wall clock, independent of Ts
    assert rows["TPDO1_DRIVE4"].bits_per_s == pytest.approx(250 * TPDO_BITS)


def test_warning_above_80_percent_at_125_kbit(message_set: MessageSet) -> None:
    report = bus_load(message_set, period_s=0.008, bitrate=125_000)
    assert 0.80 < report.load <= 1.0  # 96.5 %
    assert report.warning is not None and "125 kbit/s" in report.warning and "80%" in report.warning
    assert report.check() == report.warning  # warns, does not refuse
    assert "WARNING" in report.format_table()


def test_refuses_above_100_percent_unless_forced(message_set: MessageSet) -> None:
    report = bus_load(message_set, period_s=0.002, bitrate=125_000)
    assert report.load > 1.0  # 385 %
    with pytest.raises(BusLoadError, match=r"exceeds 100 %"):
        report.check()
    assert report.check(force=True) == report.warning


def test_format_table_lists_families_and_total(message_set: MessageSet) -> None:
    report = bus_load(message_set, period_s=0.002, bitrate=1_000_000)
    table = report.format_table()
    assert "TPDO1_DRIVEn" in table and "0x181-0x184" in table
    total = next(line for line in table.splitlines() if line.startswith("total"))
    assert total.endswith("481.26  48.1%")
    per_frame = report.format_table(per_frame=True)
    assert "TPDO1_DRIVE3" in per_frame and "TPDO1_DRIVEn" not in per_frame


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"period_s": 0.0}, "control period"),
        ({"bitrate": 0}, "bitrate"),
        ({"telemetry_divider": 0}, "telemetry_divider"),
        ({"tpdo2_divider": 1.5}, "tpdo2_divider"),
    ],
)
def test_bad_arguments(message_set: MessageSet, kwargs: dict[str, float], match: str) -> None:
    args = {"period_s": 0.002, "bitrate": 1_000_000} | kwargs
    with pytest.raises(ValueError, match=match):
        bus_load(message_set, **args)
