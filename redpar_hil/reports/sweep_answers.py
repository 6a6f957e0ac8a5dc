"""Answers from the rows of a sweep: the distribution of the max tracking error per law and tolerance,
the tolerance a target error needs for a fraction of the robots, the figure, the Markdown page.

Quantiles are order statistics, not interpolations: the p95 of n seeds is the error that at least 95 %
of them stay within (the 95th smallest of 100), so "p95 <= target" says exactly "at least 95 % of the
robots met the target".  A run the firmware stopped (ended_by is not "completed") met no target: it
counts as an infinite error.  The tolerance needed is interpolated linearly between the two tested
tolerances where the p-quantile crosses the target (the error grows about linearly with the
tolerance, docs/TOLERANCE.md); the table says which two they were.
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rich.console import Console

from .compare import _markdown, _rich
from .plots import save_figure

if TYPE_CHECKING:
    from .sweep import SweepDefinition, SweepOutcome

CONFIDENCE = 0.90  # of the interval given for each p-quantile
FIGURE = "tolerance_mc.png"


def quantile(values: Sequence[float], q: float) -> float:
    """The smallest value that at least a fraction ``q`` of ``values`` do not exceed."""
    v = sorted(values)
    k = max(1, math.ceil(q * len(v) - 1e-9))
    return v[k - 1]


def quantile_interval(
    values: Sequence[float], q: float, confidence: float = CONFIDENCE
) -> tuple[float, float]:
    """Order statistics (x_(r), x_(s)) that bracket the true q-quantile with at least ``confidence``
    (distribution-free: the count of seeds below the quantile is Binomial(n, q)); ±inf where n seeds
    cannot bound it on that side."""
    from scipy.stats import binom

    v = sorted(values)
    n = len(v)
    tail = 0.5 * (1 - confidence)
    r = 0  # 1-based order statistic, 0: no lower bound
    while r + 1 <= n and binom.cdf(r, n, q) <= tail:  # P(X_(r+1) > ξ) = P(B <= r)
        r += 1
    s = n + 1  # n + 1: no upper bound
    while s - 1 >= 1 and binom.cdf(s - 2, n, q) >= 1 - tail:  # P(X_(s-1) < ξ) = 1 - P(B <= s-2)
        s -= 1
    lo = v[r - 1] if r >= 1 else -math.inf
    hi = v[s - 1] if s <= n else math.inf
    return lo, hi


def _median(values: Sequence[float]) -> float:
    v = sorted(x for x in values if x is not None and not math.isnan(x))
    if not v:
        return math.nan
    m = len(v) // 2
    return v[m] if len(v) % 2 else 0.5 * (v[m - 1] + v[m])


@dataclass(frozen=True)
class Cell:
    """The runs of one group (law and the other factors that vary) at one tolerance."""

    group: tuple[Any, ...]
    tolerance: float
    n: int
    median: float  # of max error (m); inf where more than half stopped
    p: float  # the fraction-quantile
    p_interval: tuple[float, float]
    max: float
    rms_median: float
    growth_median: float
    internal_median: float
    not_completed: int


def group_columns(rows: Sequence[dict[str, Any]], defn: SweepDefinition) -> list[str]:
    """law, and every other factor that takes more than one value in these rows."""
    others = ["arithmetic", "requested_periods", "faults", *defn.factor_columns()]
    return ["law"] + [c for c in others if len({repr(r.get(c)) for r in rows}) > 1]


def cells(rows: Sequence[dict[str, Any]], columns: Sequence[str], fraction: float) -> list[Cell]:
    """One Cell per group and tolerance, groups in the order the rows come, tolerances ascending."""
    groups: dict[tuple[Any, ...], dict[float, list[dict[str, Any]]]] = {}
    for r in rows:
        groups.setdefault(tuple(r.get(c) for c in columns), {}).setdefault(r["tolerance"], []).append(r)
    out = []
    for g, by_tol in groups.items():
        for tol in sorted(by_tol):
            rs = by_tol[tol]
            err = [r["max_error"] if r["ended_by"] == "completed" else math.inf for r in rs]
            out.append(
                Cell(
                    group=g,
                    tolerance=tol,
                    n=len(rs),
                    median=quantile(err, 0.5),
                    p=quantile(err, fraction),
                    p_interval=quantile_interval(err, fraction),
                    max=max(err),
                    rms_median=_median([r.get("rms_error", math.nan) for r in rs]),
                    growth_median=_median([r.get("unproductive_growth", math.nan) for r in rs]),
                    internal_median=_median([r.get("peak_internal", math.nan) for r in rs]),
                    not_completed=sum(r["ended_by"] != "completed" for r in rs),
                )
            )
    return out


@dataclass(frozen=True)
class Needed:
    """The largest tolerance at which ``fraction`` of the robots of a group meet ``target``."""

    group: tuple[Any, ...]
    target: float
    tolerance: float | None  # interpolated; None: not met even at the smallest tolerance tested
    bracket: tuple[float, float] | None  # the tested tolerances around it; None: met at all tested
    p_at_smallest: float

    def text(self) -> str:
        if self.tolerance is None:
            at = self.bracket[0] if self.bracket else 0.0
            return f"not met (already {_um(self.p_at_smallest)} µm at {_mm(at)} mm)"
        if self.bracket is None:
            return f"≥ {_mm(self.tolerance)} mm (met at every tolerance tested)"
        lo, hi = self.bracket
        return f"{_mm(self.tolerance)} mm (between {_mm(lo)} and {_mm(hi)} mm)"


def needed(group_cells: Sequence[Cell], target: float) -> Needed:
    """Where the p-quantile of a group first exceeds ``target``, interpolated linearly."""
    cs = sorted(group_cells, key=lambda c: c.tolerance)
    g = cs[0].group
    if cs[0].p > target:
        return Needed(g, target, None, (cs[0].tolerance, cs[0].tolerance), cs[0].p)
    for a, b in itertools.pairwise(cs):
        if b.p > target:
            frac = 0.0 if math.isinf(b.p) else (target - a.p) / (b.p - a.p)
            return Needed(
                g,
                target,
                a.tolerance + frac * (b.tolerance - a.tolerance),
                (a.tolerance, b.tolerance),
                cs[0].p,
            )
    return Needed(g, target, cs[-1].tolerance, None, cs[0].p)


def _um(v: float) -> str:
    if math.isinf(v):
        return "stop"
    return f"{v * 1e6:.1f}"


def _mm(v: float) -> str:
    return f"{v * 1e3:.3g}"


def _num(v: float, fmt: str) -> str:
    return "–" if v is None or math.isnan(v) else format(v, fmt)


def _pct(fraction: float) -> str:
    return f"{fraction * 100:g} %"


def distribution_table(
    rows: Sequence[dict[str, Any]], defn: SweepDefinition
) -> tuple[list[str], list[tuple[str, ...]]]:
    columns = group_columns(rows, defn)
    p = f"p{defn.fraction * 100:g}"
    headers = [
        *columns,
        "tolerance [mm]",
        "seeds",
        "median max err [µm]",
        f"{p} [µm]",
        f"{p} {CONFIDENCE * 100:g} % CI [µm]",
        "max [µm]",
        "median RMS err [µm]",
        "median unprod. I growth [N·m/s]",
        "median peak internal [N·m]",
        "stopped",
    ]
    out = []
    for c in cells(rows, columns, defn.fraction):
        lo, hi = c.p_interval
        ci = (
            "–" if c.n < 2 else f"{_um(lo) if lo > -math.inf else '-∞'} – {_um(hi) if hi < math.inf else '∞'}"
        )
        out.append(
            (
                *(str(v) for v in c.group),
                _mm(c.tolerance),
                str(c.n),
                _um(c.median),
                _um(c.p),
                ci,
                _um(c.max),
                _um(c.rms_median) if not math.isnan(c.rms_median) else "–",
                _num(c.growth_median, ".3g"),
                _num(c.internal_median, ".2f"),
                str(c.not_completed),
            )
        )
    return headers, out


def needed_table(
    rows: Sequence[dict[str, Any]], defn: SweepDefinition
) -> tuple[list[str], list[tuple[str, ...]]]:
    columns = group_columns(rows, defn)
    cs = cells(rows, columns, defn.fraction)
    groups: dict[tuple[Any, ...], list[Cell]] = {}
    for c in cs:
        groups.setdefault(c.group, []).append(c)
    p = f"p{defn.fraction * 100:g}"
    headers = [*columns] + [f"{t * 1e6:g} µm at {_pct(defn.fraction)}" for t in defn.targets]
    headers.append(f"{p} growth [µm per 0.1 mm]")
    out = [
        (
            *(str(v) for v in g),
            *(needed(group, t).text() for t in defn.targets),
            _num(growth(group) * 1e-4 * 1e6, ".0f"),
        )
        for g, group in groups.items()
    ]
    return headers, out


def growth(group_cells: Sequence[Cell]) -> float:
    """Least-squares slope of the p-quantile against the tolerance (m per m) over the tested
    tolerances, ideal robot included: how fast the error grows with the tolerance."""
    pts = [(c.tolerance, c.p) for c in group_cells if math.isfinite(c.p)]
    if len(pts) < 2:
        return math.nan
    mx = sum(x for x, _ in pts) / len(pts)
    my = sum(y for _, y in pts) / len(pts)
    sxx = sum((x - mx) ** 2 for x, _ in pts)
    return sum((x - mx) * (y - my) for x, y in pts) / sxx if sxx > 0 else math.nan


def print_answers(rows: Sequence[dict[str, Any]], defn: SweepDefinition, console: Console) -> None:
    wide = console if console.is_terminal else Console(width=220)
    h, r = distribution_table(rows, defn)
    wide.print(_rich("max tracking error over the seeds (random robots)", h, r, left=h[:1]))
    h, r = needed_table(rows, defn)
    wide.print(
        _rich(
            f"tolerance needed for a max error target at {_pct(defn.fraction)} of the robots",
            h,
            r,
            left=h[:1],
        )
    )


def write_figure(rows: Sequence[dict[str, Any]], defn: SweepDefinition, out_dir: Path) -> Path:
    """Max error against tolerance, one colour per law (group): every seed as a dot, the median, the
    p-quantile, the min-max band; the targets as horizontal lines, the tolerance needed marked on them."""
    import matplotlib.pyplot as plt
    import numpy as np

    out_dir.mkdir(parents=True, exist_ok=True)
    columns = group_columns(rows, defn)
    cs = cells(rows, columns, defn.fraction)
    groups: dict[tuple[Any, ...], list[Cell]] = {}
    for c in cs:
        groups.setdefault(c.group, []).append(c)
    fig, ax = plt.subplots(figsize=(9, 5.5))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    p = f"p{defn.fraction * 100:g}"
    n_groups = len(groups)
    for gi, (g, group) in enumerate(groups.items()):
        colour = colours[gi % len(colours)]
        label = " ".join(str(v) for v in g)
        group_rows = [r for r in rows if tuple(r.get(c) for c in columns) == g]
        span = max(c.tolerance for c in group) or 1e-3
        dx = (gi - (n_groups - 1) / 2) * 0.012 * span  # side by side, not on top of each other
        xs = [(r["tolerance"] + dx) * 1e3 for r in group_rows if r["ended_by"] == "completed"]
        ys = [r["max_error"] * 1e6 for r in group_rows if r["ended_by"] == "completed"]
        ax.scatter(xs, ys, s=7, alpha=0.35, color=colour, linewidths=0)
        tol = [c.tolerance * 1e3 for c in group]
        finite = [c for c in group if math.isfinite(c.max)]
        if finite:
            ft = [c.tolerance * 1e3 for c in finite]
            lo = [
                min(r["max_error"] for r in group_rows if r["tolerance"] == c.tolerance) * 1e6 for c in finite
            ]
            band = np.linspace(min(ft), max(ft), 200)
            ax.fill_between(
                band,
                np.interp(band, ft, lo),
                np.interp(band, ft, [c.max * 1e6 for c in finite]),
                color=colour,
                alpha=0.08,
            )
        # the curves as the answers interpolate them (linear in the error), not straight on the log axis
        fine = np.linspace(min(tol), max(tol), 200)
        for values, style, what in (
            ([c.median for c in group], "-", "median"),
            ([c.p for c in group], "--", p),
        ):
            ok = [(x, v * 1e6) for x, v in zip(tol, values, strict=True) if math.isfinite(v)]
            if ok:
                xs_, vs_ = zip(*ok, strict=True)
                ax.plot(
                    fine, np.interp(fine, xs_, vs_), style, color=colour, lw=1.3, label=f"{label}: {what}"
                )
                if what == p:
                    ax.plot(xs_, vs_, "o", color=colour, ms=3)
        for t in defn.targets:
            need = needed(group, t)
            if need.tolerance is not None and need.bracket is not None:
                ax.plot([need.tolerance * 1e3], [t * 1e6], "v", color=colour, ms=8, mec="black", mew=0.5)
    for t in defn.targets:
        ax.axhline(t * 1e6, color="black", lw=0.8, ls=":")
        ax.annotate(
            f"target {t * 1e6:g} µm",
            (0, t * 1e6),
            xytext=(4, 3),
            textcoords="offset points",
            fontsize=8,
            xycoords=("axes fraction", "data"),
        )
    ax.set(
        xlabel="manufacturing tolerance [mm] (uniform ± on every base coordinate and link length)",
        ylabel="max tracking error [µm]",
        yscale="log",
        title=f"max error of random robots: dots = seeds, band = min–max; ▼ = tolerance needed at {p}",
    )
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="lower right")
    return save_figure(fig, out_dir / FIGURE)


def write_markdown(
    rows: Sequence[dict[str, Any]],
    defn: SweepDefinition,
    path: Path,
    figure: Path | None,
    command: str,
    outcome: SweepOutcome | None = None,
) -> None:
    """The answers as a page (docs/TOLERANCE.md)."""
    seeds = sorted({r["seed"] for r in rows if r["seed"] is not None})
    wall = sum(r["wall_time"] for r in rows)
    h1, r1 = distribution_table(rows, defn)
    h2, r2 = needed_table(rows, defn)
    p = f"p{defn.fraction * 100:g}"
    seed_text = f"{seeds[0]} … {seeds[-1]}" if seeds else "none"
    text = (
        "# Tolerance study: Monte Carlo over random robots (lockstep, full CAN path)\n\n"
        f"Regenerate with `{command}`\n"
        "(the results file holds one row per run; runs already in it are not run again).\n\n"
        "Each run is `tools/hil_sim.py --mode lockstep` on the reference trajectory: the fixed-point\n"
        "firmware, CAN frames over python-can's virtual bus, encoder and torque quantisation, the\n"
        "one-period delay. Each seed is one robot: a uniform ±tolerance draw on every base coordinate\n"
        "and link length (the same seed draws the same relative deviations at every tolerance);\n"
        "tolerance 0 is the ideal robot, run once. The controller knows only the nominal geometry.\n\n"
        f"{len(rows)} runs, seeds {seed_text}; the runs took {wall / 60:.1f} CPU-minutes.\n\n"
        "## Max tracking error over the robots\n\n"
        f"{p} is the error at least {_pct(defn.fraction)} of the robots stay within (an order statistic,\n"
        f"no interpolation); its {CONFIDENCE * 100:g} % confidence interval is distribution-free (binomial\n"
        "order statistics). A run the firmware stopped counts as missing every target (`stopped`).\n\n"
        + _markdown(h1, r1)
        + f"\n## Tolerance needed for a max error at {_pct(defn.fraction)} of the robots\n\n"
        f"Interpolated linearly between the two tested tolerances where the {p} crosses the target.\n\n"
        + _markdown(h2, r2)
    )
    if figure:
        text += f"\n![max error against tolerance]({os.path.relpath(figure, path.parent)})\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


__all__ = [
    "Cell",
    "Needed",
    "cells",
    "needed",
    "quantile",
    "quantile_interval",
    "write_figure",
    "write_markdown",
]
