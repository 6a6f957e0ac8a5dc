"""The end-of-run summary table (rich), from a RunResult."""

from __future__ import annotations

import signal

from rich.table import Table

from ..runners.run import RunResult


def summary_table(result: RunResult, title: str = "run summary") -> Table:
    """Tracking, torques, windup, timing and bus figures of one run, SI units."""
    st = result.stats
    t = Table(title=title, show_header=True, header_style="bold")
    t.add_column("quantity")
    t.add_column("value", justify="right")
    t.add_column("unit")
    rows: list[tuple[str, str, str]] = [
        ("ended by", _ended_by(result), ""),
        ("simulated time", f"{result.sim_time:.3f}", "s"),
        ("wall time", f"{result.wall_time:.3f}", "s"),
        ("speed (simulated / wall)", f"{result.speed:.2f}", "×"),
        ("periods (cyclic)", f"{st.periods} ({st.running_periods})", ""),
        ("max true tracking error, running", f"{st.max_error * 1e6:.1f}", "µm"),
        ("RMS true tracking error, running", f"{st.rms_error * 1e6:.1f}", "µm"),
        *_stop_rows(result),
        ("peak torque per drive", " ".join(f"{v:.2f}" for v in st.peak_torque), "N·m"),
        ("RMS torque per drive", " ".join(f"{v:.2f}" for v in st.rms_torque()), "N·m"),
        ("final unproductive I norm", f"{result.final_unproductive:.4g}", "N·m"),
        (
            "internal torque final / peak",
            f"{result.final_internal_torque:.3g} / {st.peak_internal:.3g}",
            "N·m",
        ),
        ("frames controller sent / received", f"{st.frames_from_controller} / {st.frames_to_controller}", ""),
        (
            "frames rejected (controller / rig)",
            f"{result.rejected_by_controller} / {result.rejected_by_rig}",
            "",
        ),
        ("bus", result.bus, ""),
        ("bus load (worst case)", f"{result.bus_load * 100:.1f}", "%"),
        *((f"kernel losses: {who}", c.describe(), "") for who, c in result.bus_losses.items()),
    ]
    if result.lateness:
        p = result.lateness_percentiles()
        rows.append(("late periods (> Ts/2)", f"{result.late_periods} of {len(result.lateness)}", ""))
        rows.append(("lateness p50 / p99 / p99.9 / max", " / ".join(f"{p[k] * 1e6:.0f}" for k in p), "µs"))
    if result.stop_reason:
        rows.append(("stop reason", result.stop_reason, ""))
    if result.record:
        rows.append(("recording", str(result.record), ""))
    if result.can_log:
        rows.append(("CAN log", str(result.can_log), ""))
    for row in rows:
        t.add_row(*row)
    return t


def _ended_by(result: RunResult) -> str:
    """ended_by, with the signal that interrupted the run (interrupted (SIGTERM))."""
    if result.signal is None:
        return result.ended_by
    return f"{result.ended_by} ({signal.Signals(result.signal).name})"


def _stop_rows(result: RunResult) -> list[tuple[str, str, str]]:
    """The stop phase (the firmware stopped the drives), apart from the running phase; none if none."""
    st = result.stats
    if not st.stop_periods:
        return []
    period = result.sim_time / st.periods if st.periods else 0.0
    return [
        ("stop phase: periods", f"{st.stop_periods}", ""),
        ("stop phase: time", f"{st.stop_periods * period:.3f}", "s"),
        ("stop phase: tool moved (max)", f"{st.stop_max_drift * 1e6:.1f}", "µm"),
        ("stop phase: to last x_des (max)", f"{st.stop_max_error * 1e6:.1f}", "µm"),
        ("stop phase: internal torque peak", f"{st.stop_peak_internal:.3g}", "N·m"),
        ("tool speed at the end", f"{result.final_tool_speed * 1e3:.1f}", "mm/s"),
    ]
