"""The dashboard on a real terminal: 80×24 with what matters, scales on the sparklines, n/a for laws
without S-channels, NMT states from the first second, lockstep bus load per simulated second, the
final frame saying how the run ended, and q ending the run."""

from __future__ import annotations

import os
import re
from pathlib import Path

import can
import pytest
from rich.console import Console

from firmware_model.codec import MessageSet
from redpar_hil.runners.recorder import load_recording
from redpar_hil.runners.run import RunOptions, run
from redpar_hil.settings import load_run_config
from redpar_hil.ui.dashboard import render, trend_scale
from redpar_hil.ui.live import LiveDashboard, _Keys
from redpar_hil.ui.monitor import MonitorModel, MonitorSnapshot
from redpar_hil.wire.bus import BusSettings


class _Collect:
    """Where a LiveDashboard sends its snapshots in a test: kept instead of drawn in a child process."""

    def __init__(self) -> None:
        self.snapshots: list[MonitorSnapshot] = []
        self.final: MonitorSnapshot | None = None

    def start(self) -> _Collect:
        return self

    def due(self) -> bool:
        return True

    def update(self, snapshot: MonitorSnapshot) -> bool:
        self.snapshots.append(snapshot)
        return True

    def stop(self, final: MonitorSnapshot | None = None) -> None:
        self.final = final


def _run_with_dashboard(tmp_path: Path, law: str = "decentralized", periods: int = 600, keys=False):
    cfg = load_run_config().with_law(law)
    sink = _Collect()
    made: list[LiveDashboard] = []

    def factory(loop):
        made.append(
            LiveDashboard(cfg, 1_000_000, loop.rig.message_set, lockstep=True, keys=keys, process=sink)
        )
        return made[0]

    rec, log = tmp_path / "run.npz", tmp_path / "run.log"
    result = run(
        cfg,
        RunOptions(
            mode="lockstep",
            periods=periods,
            record=rec,
            can_log=log,
            bus=BusSettings("virtual", f"dash80-{law}-{periods}"),
            dashboard=factory,
        ),
    )
    return cfg, result, sink, rec, log


@pytest.fixture(scope="module")
def psd_run(tmp_path_factory: pytest.TempPathFactory):
    return _run_with_dashboard(tmp_path_factory.mktemp("psd"))


def _text(snapshot: MonitorSnapshot, width: int, height: int) -> str:
    console = Console(width=width, height=height, record=True, color_system=None)
    console.print(render(snapshot, console.size.width, console.size.height))
    return console.export_text()


def test_80x24_shows_torques_s_channels_unproductive_part_and_error(psd_run) -> None:
    _, _, sink, rec, _ = psd_run
    final = sink.final
    assert final is not None
    text = _text(final, 80, 24)
    lines = text.splitlines()
    assert len(lines) <= 24 and max(len(line) for line in lines) <= 80
    arrays, _ = load_recording(rec)
    for v in arrays["torque_cmd"][-1]:  # the last command of the run, N·m, as the table prints it
        assert f"{v:+.2f}" in text
    for d in final.drives:  # S-channel, its productive and its unproductive part, per drive
        for v in (d.s_channel, d.s_productive, d.s_unproductive):
            assert v is not None and f"{v:+.3f}" in text
    for head in ("τ cmd", "S prod", "S unprod", "‖S unprod‖", "error (µm)", "des−true", "op enabled"):
        assert head in text
    assert f"{final.err_true_um:.1f}" in text and f"{final.err_true_max_um:.1f}" in text
    assert "run completed" in text and "ctrl running" in text


def test_the_boot_ups_unanswered_syncs_are_not_missing_tpdo1(psd_run, message_set: MessageSet) -> None:
    """The in-process run's last 80×24 frame says ``missing TPDO1 0``: during the boot-up the drives
    are pre-operational and answer no SYNC (the controller's and the rig's nodes are operational then,
    which made it 37).  Independently, from the CAN log: SYNC periods before the drives' first TPDO1
    (there are some) and after it, each with its four TPDO1."""
    _, _, sink, _, log = psd_run
    tpdo1 = {message_set.frame(f"TPDO1_DRIVE{i}").frame_id for i in range(1, 5)}
    sync = message_set.frame("SYNC").frame_id
    answers: list[int] = []  # TPDO1 per SYNC period
    with can.LogReader(str(log)) as reader:
        for msg in reader:
            if msg.arbitration_id == sync:
                answers.append(0)
            elif msg.arbitration_id in tpdo1 and answers:
                answers[-1] += 1
    first = next(k for k, n in enumerate(answers) if n)
    assert first > 10 and not any(answers[:first])  # the boot-up: SYNCs nobody answers
    assert all(n == 4 for n in answers[first:])
    assert sink.final.missing_tpdo1 == 0
    assert "missing TPDO1 0" in _text(sink.final, 80, 24)


def test_the_full_layout_gives_every_sparkline_its_scale(psd_run) -> None:
    _, _, sink, _, _ = psd_run
    final = sink.final
    text = _text(final, 100, 30)
    assert max(len(line) for line in text.splitlines()) <= 100
    lo, hi = trend_scale(*(d.s_trend for d in final.drives))
    assert f"one scale {lo:+.3g}…{hi:+.3g} N·m" in text  # the four S trends share it
    assert "‖S unprod‖ " in text and re.search(r"internal τ [-\d.e]+…[-\d.e]+", text)
    assert "q arm" in text and "(rad)" in text


def test_lockstep_bus_load_is_per_simulated_second(psd_run) -> None:
    """Observed (worst-case bits of the frames seen in the last simulated second) against the DBC's
    worst case per period: equal to within what a one-second window adds at its edges (one period's
    frames, ~0.1 % of 1 Mbit/s, and a second round of the six 1 Hz heartbeats, 0.03 %), never the
    multiple of it that wall-clock stamps gave a lockstep run several times faster than real time."""
    _, _, sink, _, log = psd_run
    final = sink.final
    assert final.bus_load_configured is not None and final.bus_load_observed is not None
    assert final.bus_load_observed == pytest.approx(final.bus_load_configured, abs=0.005)
    # independent: the frames of the last simulated second from the CAN log, worst-case bits
    from redpar_hil.wire.busload import frame_bits_worst_case

    with can.LogReader(str(log)) as reader:
        msgs = list(reader)
    t_end = msgs[-1].timestamp
    bits = sum(frame_bits_worst_case(len(m.data), False) for m in msgs if m.timestamp > t_end - 1.0)
    assert final.bus_load_observed == pytest.approx(bits / 1e6, rel=0.02)
    assert final.frames_per_s == pytest.approx(sum(1 for m in msgs if m.timestamp > t_end - 1.0), rel=0.02)


def test_nmt_states_are_right_from_the_first_second(psd_run, message_set: MessageSet) -> None:
    _, _, _, _, log = psd_run
    model = MonitorModel(message_set, 0.002)
    with can.LogReader(str(log)) as reader:
        for msg in reader:
            if msg.timestamp > 0.1:  # the heartbeats say "operational" only at 1 s
                break
            model.feed(msg.timestamp, msg.arbitration_id, bytes(msg.data))
    nmt = dict(model.snapshot().nmt)
    assert all(nmt[f"DRIVE{i}"] == "operational" for i in range(1, 5)), nmt
    assert nmt["RIG"] == "operational"


def test_a_law_without_s_channels_shows_n_a(tmp_path: Path) -> None:
    _, _, sink, _, _ = _run_with_dashboard(tmp_path, "gpc", periods=60)
    final = sink.final
    assert final.s_channels is False
    for width, height in ((80, 24), (100, 30)):
        text = _text(final, width, height)
        rows = [line for line in text.splitlines() if re.match(r"[1-4] ", line)]
        assert len(rows) == 4
        assert all(row.count("n/a") == 3 for row in rows)  # S, S prod, S unprod of each drive


def test_q_ends_the_run_at_a_period_boundary(tmp_path: Path) -> None:
    master, slave = os.openpty()
    try:
        keys = _Keys(slave)
        assert keys.fd == slave
        os.write(master, b"q")
        _, result, sink, rec, _ = _run_with_dashboard(tmp_path, periods=20_000, keys=keys)
    finally:
        os.close(master)
        os.close(slave)
    assert result.ended_by == "quit"
    arrays, meta = load_recording(rec)
    assert meta["ended_by"] == "quit" and len(arrays["t"]) < 100  # q was read at the first snapshot
    assert sink.final.run_status == "quit"
    assert sink.snapshots[0].keys == "q quit · Ctrl-C stop"
