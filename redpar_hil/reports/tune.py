"""`redpar-hil tune`: the grid search behind the shipped PSD gains (docs/TUNING.md).

Every gain set is one lockstep run of the full loop (fixed-point firmware, CAN, quantisation, the
one-period delay) on the reference trajectory with the *ideal* geometry, so the search sees the
controller and not the geometric error.  The table is sorted by the maximum tracking error; a gain
set that fails (unstable, or the firmware stops) sorts last.  GPC has no search: its two
parameters (N, λ) are set by the rules in docs/TUNING.md.
"""

from __future__ import annotations

import argparse
import itertools
import os
import threading
from dataclasses import replace

from rich.console import Console
from rich.table import Table

from firmware_model.laws.centralized import AxisGains

from ..argtypes import at_least
from ..engine import add_engine_options, engine_from_args, map_ordered

GRIDS = {
    "decentralized": {
        "kp": (1200.0, 2000.0, 3000.0, 5000.0, 8000.0),
        "ki": (2000.0, 8000.0, 20000.0),
        "kd": (15.0, 25.0, 40.0, 60.0, 90.0),
    },
    "centralized": {
        "kp": (26000.0, 50000.0, 90000.0, 150000.0),
        "ki": (1.0e5, 4.0e5, 1.0e6),
        "kd": (600.0, 1000.0, 1600.0, 2500.0),
    },
}


def tune_case(law: str, kp: float, ki: float, kd: float) -> tuple[str, float, float, float, float, str]:
    """Max tracking error (m) of one gain set; runs in a worker process."""
    from ..runners.run import RunOptions, run
    from ..settings import load_run_config
    from ..wire.bus import BusSettings

    cfg = load_run_config().with_law(law)
    if law == "decentralized":
        cfg = replace(cfg, decentralized=replace(cfg.decentralized, kp=kp, ki=ki, kd=kd))
    else:
        g = AxisGains(kp, ki, kd)
        cfg = replace(cfg, centralized=replace(cfg.centralized, x=g, y=g))
    cfg = replace(cfg, robot=cfg.robot.ideal())
    result = run(
        cfg,
        RunOptions(
            mode="lockstep", bus=BusSettings("virtual", f"tune-{os.getpid()}-{threading.get_ident()}")
        ),
    )
    return kp, ki, kd, result.stats.max_error, result.ended_by


def cmd_tune(args: argparse.Namespace, console: Console) -> int:
    grid = GRIDS[args.law]
    cases = [(args.law, *gains) for gains in itertools.product(grid["kp"], grid["ki"], grid["kd"])]
    results = map_ordered(tune_case, cases, engine_from_args(args), f"tuning {args.law}", console)
    results.sort(key=lambda r: (r[4] != "completed", r[3]))
    console.print(tune_table(args.law, results, args.top))
    return 0


def tune_table(law: str, results: list[tuple[float, float, float, float, str]], top: int) -> Table:
    """The sorted search results as a table: the best ``top`` rows and the shipped one, marked."""
    units = ("N·m/rad", "N·m/(rad·s)", "N·m·s/rad") if law == "decentralized" else ("N/m", "N/(m·s)", "N·s/m")
    shipped = shipped_gains(law)
    t = Table(
        title=f"{law} PSD gain search (ideal geometry, lockstep, reference trajectory)",
        caption="◀ shipped: the defaults of redpar_hil/data/controllers.toml, chosen one grid step inside "
        "the stability edge rather than the smallest error (docs/TUNING.md)",
        caption_justify="left",
    )
    for h in (f"Kp [{units[0]}]", f"Ki [{units[1]}]", f"Kd [{units[2]}]", "max err [µm]", "ended by", ""):
        t.add_column(h, justify="right" if h else "left")
    shown = results[:top]
    rank = {r[:3]: i for i, r in enumerate(results)}
    if shipped in rank and rank[shipped] >= top:
        shown = [*shown, results[rank[shipped]]]  # the shipped row is always shown
    for i, (kp, ki, kd, err, ended) in enumerate(shown):
        mark = "◀ shipped" if (kp, ki, kd) == shipped else ""
        if i == top:
            t.add_section()
        t.add_row(
            f"{kp:g}", f"{ki:g}", f"{kd:g}", f"{err * 1e6:.1f}", ended, mark, style="bold" if mark else ""
        )
    return t


def shipped_gains(law: str) -> tuple[float, float, float]:
    """(Kp, Ki, Kd) of the shipped configuration (the x axis for the centralized law)."""
    from ..settings import load_run_config

    cfg = load_run_config()
    if law == "decentralized":
        d = cfg.decentralized
        return d.kp, d.ki, d.kd
    x = cfg.centralized.x
    return x.kp, x.ki, x.kd


def register(sub: argparse._SubParsersAction, name: str) -> None:
    p = sub.add_parser(
        name,
        help="grid search of the PSD gains on the ideal robot, best first; marks the shipped set, which "
        "is one grid step inside the stability edge, not the best row (docs/TUNING.md)",
    )
    p.add_argument("--law", choices=tuple(GRIDS), default="decentralized", help="the PSD law to tune")
    p.add_argument(
        "--top",
        type=at_least(1),
        default=15,
        help="rows to show, best first (default 15; the shipped row is shown in any case)",
    )
    add_engine_options(p)
    p.set_defaults(func=cmd_tune)
