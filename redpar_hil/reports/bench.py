"""`redpar-hil bench`: how fast the loop runs, where a period's time goes, and whether memory stays flat.

Sections (``--only`` picks some; every figure is a median over ``--repeats`` runs unless said otherwise):

- **lockstep**: simulated seconds per wall second of each controller on the reference trajectory, the
  full CAN path over python-can's ``virtual`` bus, fixed and float arithmetic, with the firmware model
  and, side by side in the same interleaved runs, the C firmware (``[firmware] implementation = "c"``,
  fixed arithmetic: the same recording, bit for bit, tests/test_firmware_c.py).  Also the speed on the
  process's CPU time (less sensitive to other programs on a shared machine), the median period, and a
  fixed pure-Python workload timed before each run (how fast the machine was at that moment).
- **breakdown**: one instrumented lockstep run per controller: every piece of a period is timed where it
  is called (bus transfer, codec, plant step, control law, state estimate, kinematics, drives,
  recording, ...) by wrappers installed on the run's own objects - they only read the clock, so the run
  computes exactly what an uninstrumented run computes.  Times are exclusive (a piece's callees that are
  pieces themselves are counted there), so the columns add up to the instrumented period.
- **gpc**: the GPC's cost per period against the horizon N (10, 20, 40), unconstrained and constrained,
  measured the same way inside the loop; plus ``benchmarks/bench_gpc.py``'s isolated figures when that
  file is there (source tree).
- **realtime**: late periods (> Ts/2) and lateness percentiles at Ts = 2 ms and 1 ms, with and without
  the live dashboard, for each pacer of ``--busy-wait`` (spin, or sleep until S before the boundary),
  and the pacer alone with no loop behind it (the machine's own wake-up and pause latency).
- **memory**: peak RSS (``resource.getrusage``) and current RSS early in and at the end of a long
  lockstep run (``--long-seconds`` simulated, trajectory looped, nothing recorded), in a fresh process.

Results are printed as rich tables and written as JSON (``--json``).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import math
import os
import platform
import resource
import statistics
import tempfile
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from ..argtypes import at_least, bounded
from ..runners.pacer import fifo_priority
from ..settings import ARITHMETICS, LAWS

SECTIONS = ("lockstep", "breakdown", "gpc", "realtime", "memory")
CONTROLLERS = LAWS
GPC_HORIZONS = (10, 20, 40)
DEFAULT_JSON = Path("runs/bench.json")  # runs/ is git-ignored: figures of one machine

# breakdown categories, in display order
PARTS = (
    ("bus", "bus transfer (python-can virtual: send + recv)"),
    ("codec", "codec (DBC encode_raw / decode_raw)"),
    ("plant", "plant step (RK4 on the true mechanism)"),
    ("law", "control law"),
    ("estimate", "state estimate (estimator.update)"),
    ("kinematics", "firmware kinematics (FK + IK)"),
    ("drives", "drives (CiA 402 on SYNC)"),
    ("monitor", "internal torque (loop + rig telemetry)"),
    ("recording", "recording (Recorder.add)"),
    ("other", "rest (cycle, rig dispatch, frames, loop)"),
)


# ---------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class BenchSettings:
    """What to run and how long (``quick()`` for a smoke test)."""

    repeats: int = 5
    periods: int | None = None  # None: the reference trajectory with its hold
    controllers: tuple[str, ...] = CONTROLLERS
    arithmetics: tuple[str, ...] = ARITHMETICS
    horizons: tuple[int, ...] = GPC_HORIZONS
    realtime_seconds: float = 60.0
    realtime_periods_s: tuple[float, ...] = (0.002, 0.001)
    realtime_controller: str = "decentralized"
    dashboard: bool = True
    long_seconds: float = 600.0
    rt_priority: int | None = None  # SCHED_FIFO priority for the real-time runs (Linux, privileged)
    busy_waits: tuple[float | None, ...] = (None,)  # real-time pacers: None spins the whole period
    firmwares: tuple[str, ...] = ("model", "c")  # lockstep: the firmware model and the C firmware

    @classmethod
    def quick(cls, **changes: Any) -> BenchSettings:
        """Tiny sizes: every section runs, nothing takes long (figures are not meaningful)."""
        base = cls(
            repeats=1,
            periods=100,  # cyclic periods; the boot-up of the drives (~40) comes first
            horizons=(10,),
            realtime_seconds=0.1,
            long_seconds=0.5,
        )
        return replace(base, **changes)


def _cfg(law: str, arithmetic: str = "fixed", period: float | None = None, firmware: str = "model") -> Any:
    from ..settings import load_run_config

    cfg = load_run_config().with_law(law)
    cfg = replace(cfg, arithmetic=arithmetic, firmware=replace(cfg.firmware, implementation=firmware))
    if period is not None:
        cfg = replace(cfg, robot=replace(cfg.robot, period=period))
    return cfg


_channel_counter = 0


def _bus() -> Any:
    """A virtual bus channel of its own for each run (no cross-talk between runs)."""
    from ..wire.bus import BusSettings

    global _channel_counter
    _channel_counter += 1
    return BusSettings("virtual", f"bench-{os.getpid()}-{_channel_counter}")


class _Observer:
    """A loop observer for RunOptions.dashboard (the runner calls it each period and closes it)."""

    def __init__(self, fn: Callable[[Any, int], None] | None = None) -> None:
        self.fn = fn

    def __call__(self, loop: Any, n: int) -> None:
        if self.fn is not None:
            self.fn(loop, n)

    def close(self) -> None:
        """Nothing to release."""


def machine_info() -> dict[str, Any]:
    """nproc, CPU model, Python, platform, load average."""
    model = "unknown"
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    info: dict[str, Any] = {
        "nproc": os.cpu_count(),
        "cpu": model,
        "python": platform.python_version(),
        "implementation": platform.python_implementation(),
        "platform": platform.platform(),
    }
    with contextlib.suppress(OSError):
        info["loadavg"] = [round(v, 2) for v in os.getloadavg()]
    return info


def _median(values: Sequence[float]) -> float:
    return statistics.median(values) if values else math.nan


def _percentile(sorted_values: Sequence[float], q: float) -> float:
    if not sorted_values:
        return math.nan
    return sorted_values[min(len(sorted_values) - 1, int(q * len(sorted_values)))]


# ---------------------------------------------------------------------------- lockstep speed
def lockstep_once(
    law: str, arithmetic: str, periods: int | None = None, cfg: Any = None, firmware: str = "model"
) -> dict[str, float]:
    """One lockstep run: speed on wall and CPU time, and the per-period wall time distribution."""
    from ..runners.run import RunOptions, run

    cfg = cfg if cfg is not None else _cfg(law, arithmetic, firmware=firmware)
    step_times: list[float] = []
    cpu0: list[float] = []

    def hook(loop: Any) -> _Observer:
        step = loop.step
        clock = time.perf_counter
        append = step_times.append

        def timed_step() -> None:
            t0 = clock()
            step()
            append(clock() - t0)

        loop.step = timed_step  # the runner looks the method up on the instance each period
        cpu0.append(time.process_time())
        return _Observer()

    result = run(cfg, RunOptions(mode="lockstep", periods=periods, bus=_bus(), dashboard=hook))
    cpu = time.process_time() - cpu0[0]
    if not result.ended_by == "completed":
        raise RuntimeError(f"{law}/{arithmetic}: the benchmark run ended by {result.ended_by}")
    step_times.sort()
    return {
        "speed": result.speed,
        "cpu_speed": result.sim_time / cpu if cpu > 0 else math.inf,
        "sim_time": result.sim_time,
        "wall_time": result.wall_time,
        "periods": result.stats.periods,
        "period_us_median": _median(step_times) * 1e6,
        "period_us_p99": _percentile(step_times, 0.99) * 1e6,
        "max_error": result.stats.max_error,  # the run's outcome: timing must not change it
        "rms_error": result.stats.rms_error,
    }


def reference_work_ms(repeats: int = 3) -> float:
    """Wall time of a fixed pure-Python workload (float math, calls, small tuples), best of `repeats`, ms.

    A yardstick of how fast the machine runs Python at the moment: on a shared VM it moved by 2×
    within minutes, so lockstep speeds are only comparable next to it (or side by side, bench_ab.py)."""

    def work() -> float:
        acc = 0.0
        for i in range(20000):
            acc += math.sqrt(i * 0.5) * 1.0001
            pair = (acc, i)
            acc = max(pair[0], 0.0)
        return acc

    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        work()
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


def lockstep_speeds(settings: BenchSettings, progress: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """Median lockstep figures of every controller × arithmetic (runs interleaved across cases, so a
    slow spell of the machine spreads over all of them), each run next to `reference_work_ms`."""
    from firmware_model import native

    firmwares = list(settings.firmwares)
    if "c" in firmwares and native.available() is not None:
        progress(f"lockstep: no C firmware here ({native.available()})")
        firmwares.remove("c")
    cases = [
        (law, a, fw)
        for law in settings.controllers
        for a in settings.arithmetics
        for fw in firmwares
        if fw == "model" or a == "fixed"  # the C firmware runs the fixed-point datapath only
    ]
    runs: dict[tuple[str, str, str], list[dict[str, float]]] = defaultdict(list)
    for r in range(settings.repeats):
        for law, a, fw in cases:
            progress(f"lockstep {law}/{a}/{fw} run {r + 1}/{settings.repeats}")
            reference = reference_work_ms()
            figures = lockstep_once(law, a, settings.periods, firmware=fw)
            runs[(law, a, fw)].append(figures | {"reference_ms": reference})
    out = []
    for law, a, fw in cases:
        rs = runs[(law, a, fw)]
        out.append(
            {
                "controller": law,
                "arithmetic": a,
                "firmware": fw,
                "repeats": len(rs),
                "periods": rs[0]["periods"],
                "speed_median": _median([x["speed"] for x in rs]),
                "speed_runs": [round(x["speed"], 3) for x in rs],
                "cpu_speed_median": _median([x["cpu_speed"] for x in rs]),
                "period_us_median": _median([x["period_us_median"] for x in rs]),
                "period_us_p99": _median([x["period_us_p99"] for x in rs]),
                "reference_ms_median": _median([x["reference_ms"] for x in rs]),
            }
        )
    return out


# ---------------------------------------------------------------------------- per-period breakdown
class PieceTimers:
    """Exclusive wall time per category of wrapped callables (nested pieces are subtracted).

    A wrapper costs time itself: part of it falls inside the wrapped call's own window (``inside``
    s per call, charged to the call's category) and part around it (``outside``, charged to the
    caller).  `calibrate()` measures both on no-op calls; the wrappers then subtract them, so the
    categories add up to about what an uninstrumented period costs."""

    def __init__(self, inside: float = 0.0, outside: float = 0.0) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: Counter[str] = Counter()
        self.inside = inside
        self.outside = outside
        self._stack: list[float] = []

    @classmethod
    def calibrated(cls, n: int = 20000) -> PieceTimers:
        """Timers with the wrapper's own cost measured on this machine, now."""
        inside, outside = cls.calibrate(n)
        return cls(inside, outside)

    @staticmethod
    def calibrate(n: int = 20000) -> tuple[float, float]:
        """(inside, outside) wrapper cost per call (s): medians of 7 trials on nested no-ops."""
        bare: Callable[[], None] = lambda: None  # noqa: E731
        insides, outsides = [], []
        for _ in range(7):
            probe = PieceTimers()
            child = probe.wrap("child", bare)

            def parent(child: Callable[[], None] = child) -> None:
                for _ in range(n):
                    child()

            def parent_bare() -> None:
                for _ in range(n):
                    bare()

            t0 = time.perf_counter()
            parent_bare()
            loop_and_call = (time.perf_counter() - t0) / n  # the loop and a bare call
            probe.wrap("parent", parent)()
            insides.append(probe.seconds["child"] / n)
            outsides.append(probe.seconds["parent"] / n - loop_and_call)
        return max(0.0, statistics.median(insides)), max(0.0, statistics.median(outsides))

    def wrap(self, category: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        """``fn`` timed into ``category``; it returns and raises exactly what ``fn`` does."""
        clock = time.perf_counter
        seconds, calls, stack = self.seconds, self.calls, self._stack
        inside, outside = self.inside, self.outside

        def timed(*args: Any, **kwargs: Any) -> Any:
            stack.append(0.0)
            t0 = clock()
            try:
                return fn(*args, **kwargs)
            finally:
                dt = clock() - t0
                inner = stack.pop()
                seconds[category] += dt - inner - inside
                calls[category] += 1
                if stack:
                    stack[-1] += dt + outside

        return timed

    @property
    def overhead_per_call(self) -> float:
        """What one wrapped call adds in all (s): the part the correction removes."""
        return self.inside + self.outside


@contextlib.contextmanager
def _codec_timed(timers: PieceTimers) -> Iterator[None]:
    """Time every FrameCodec raw encode/decode of the process (class level, restored on exit)."""
    from firmware_model.codec import FrameCodec

    enc, dec = FrameCodec.encode_raw, FrameCodec.decode_raw
    FrameCodec.encode_raw = timers.wrap("codec", enc)  # type: ignore[method-assign]
    FrameCodec.decode_raw = timers.wrap("codec", dec)  # type: ignore[method-assign]
    try:
        yield
    finally:
        FrameCodec.encode_raw = enc  # type: ignore[method-assign]
        FrameCodec.decode_raw = dec  # type: ignore[method-assign]


def _instrument(loop: Any, timers: PieceTimers) -> None:
    """Install the timers on the loop's own objects (instance attributes shadow the methods)."""
    w = timers.wrap
    fw, rig = loop.firmware, loop.rig
    rig.plant.step = w("plant", rig.plant.step)
    rig.plant.internal_torque_norm = w("monitor", rig.plant.internal_torque_norm)
    for d in rig.drives:
        d.on_sync = w("drives", d.on_sync)
    fw.law.step = w("law", fw.law.step)
    fw.estimator.update = w("estimate", fw.estimator.update)
    fw.mechanism.forward = w("kinematics", fw.mechanism.forward)
    fw.mechanism.inverse = w("kinematics", fw.mechanism.inverse)
    loop.observers[:] = [w("recording", obs) for obs in loop.observers]
    step = loop.step

    def first_step() -> None:  # the buses are opened after the hook: wrap them now
        for bus in (loop.bus, rig.bus):
            bus.send = w("bus", bus.send)
            bus.recv = w("bus", bus.recv)
            if hasattr(bus, "send_data"):  # the path of frame_sender on the virtual bus
                bus.send_data = w("bus", bus.send_data)
        loop.step = timed_step
        timed_step()

    timed_step = w("other", step)
    loop.step = first_step


def breakdown_once(cfg: Any, periods: int | None) -> dict[str, Any]:
    """One instrumented lockstep run (recording on): µs per period of each piece."""
    from ..runners.run import RunOptions, run

    timers = PieceTimers.calibrated()

    def hook(loop: Any) -> _Observer:
        _instrument(loop, timers)
        return _Observer()

    with tempfile.TemporaryDirectory() as tmp, _codec_timed(timers):
        result = run(
            cfg,
            RunOptions(
                mode="lockstep", periods=periods, bus=_bus(), record=Path(tmp) / "bench.npz", dashboard=hook
            ),
        )
    n = max(1, result.stats.periods)
    parts = {
        key: {
            "us_per_period": timers.seconds.get(key, 0.0) / n * 1e6,
            "calls_per_period": timers.calls.get(key, 0) / n,
        }
        for key, _label in PARTS
    }
    return {
        "periods": result.stats.periods,
        "max_error": result.stats.max_error,
        "rms_error": result.stats.rms_error,
        "parts": parts,
        "instrumented_us_per_period": sum(timers.seconds.values()) / n * 1e6,
        "wrapped_calls_per_period": sum(timers.calls.values()) / n,
        "wrapper_overhead_us_per_call": timers.overhead_per_call * 1e6,
    }


def _median_breakdown(runs: list[dict[str, Any]]) -> dict[str, Any]:
    parts = {
        key: {
            "us_per_period": _median([r["parts"][key]["us_per_period"] for r in runs]),
            "calls_per_period": runs[0]["parts"][key]["calls_per_period"],
        }
        for key, _label in PARTS
    }
    return {
        "periods": runs[0]["periods"],
        "repeats": len(runs),
        "parts": parts,
        "instrumented_us_per_period": _median([r["instrumented_us_per_period"] for r in runs]),
        "wrapped_calls_per_period": runs[0]["wrapped_calls_per_period"],
        "wrapper_overhead_us_per_call": _median([r["wrapper_overhead_us_per_call"] for r in runs]),
    }


def breakdowns(settings: BenchSettings, progress: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """The per-period breakdown of every controller (fixed arithmetic), medians over the repeats."""
    out = []
    for law in settings.controllers:
        runs = []
        for r in range(settings.repeats):
            progress(f"breakdown {law} run {r + 1}/{settings.repeats}")
            runs.append(breakdown_once(_cfg(law, "fixed"), settings.periods))
        out.append({"controller": law, "arithmetic": "fixed", **_median_breakdown(runs)})
    return out


# ---------------------------------------------------------------------------- GPC against N
def _bench_gpc_module() -> Any | None:
    """benchmarks/bench_gpc.py of the source tree, if there (it is not part of the package)."""
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_gpc.py"
    if not path.is_file():
        return None
    spec = importlib.util.spec_from_file_location("_redpar_bench_gpc", path)
    if spec is None or spec.loader is None:
        return None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def gpc_costs(settings: BenchSettings, progress: Callable[[str], None] = print) -> dict[str, Any]:
    """GPC law time per period (inside the loop) for each N, unconstrained and constrained."""
    rows = []
    for constrained in (False, True):
        for n in settings.horizons:
            base = _cfg("gpc", "fixed")
            cfg = replace(base, gpc=replace(base.gpc, horizon=n, constrained=constrained))
            runs = []
            for r in range(settings.repeats):
                progress(f"gpc N={n} {'constrained' if constrained else 'unconstrained'} {r + 1}")
                runs.append(breakdown_once(cfg, settings.periods))
            m = _median_breakdown(runs)
            law_us = m["parts"]["law"]["us_per_period"]
            rows.append(
                {
                    "horizon": n,
                    "constrained": constrained,
                    "law_us_per_period": law_us,
                    "period_us_instrumented": m["instrumented_us_per_period"],
                    "speed_bound": cfg.robot.period / (m["instrumented_us_per_period"] * 1e-6),
                }
            )
    out: dict[str, Any] = {"in_loop": rows}
    module = _bench_gpc_module()
    out["bench_gpc_py"] = None if module is None else _isolated_gpc(module, settings)
    return out


GPC_MODES: dict[str, dict[str, Any]] = {
    "unconstrained": {},
    "limit 40 N·m (not binding)": {"constrained": True},
    "limit 1.5 N·m (binding)": {"constrained": True, "torque_limit": 1.5},
}


def _isolated_gpc(module: Any, settings: BenchSettings) -> Any:
    """GPC.step alone per N and mode, float32 as the fixed firmware, on inputs replayed from a
    recorded closed loop - with benchmarks/bench_gpc.py's `record_inputs` and `time_steps`."""
    try:
        from firmware_model.laws.gpc import GPC, GPCSettings

        from ..config import load_robot
        from ..trajectory import reference_trajectory

        robot = load_robot()
        mech, ts = robot.nominal_mechanism(), robot.period
        traj = reference_trajectory(ts)
        n_records = min(settings.periods or 600, traj.n_samples)
        records = module.record_inputs(traj, n_records)
        rows = []
        for n in settings.horizons:
            previews = [traj.preview(k, n + 1) for k in range(len(records))]
            for mode, extra in GPC_MODES.items():
                gpc = GPC(mech, GPCSettings(horizon=n, precision="float32", **extra), ts)

                def step(rec: Any, gpc: Any = gpc, previews: list[Any] = previews) -> None:
                    x, v, up, k, bias = rec
                    gpc.step(x, v, up, previews[k], accel_bias=bias)

                times = module.time_steps(step, records, max(1, settings.repeats // 2))
                rows.append(
                    {
                        "horizon": n,
                        "mode": mode,
                        "us_median": _median(times),
                        "us_p90": float(module.pct(times, 90)),
                        "records": len(records),
                    }
                )
        return rows
    except Exception as exc:  # another engineer's script: report, don't fail the bench
        return f"benchmarks/bench_gpc.py could not be used: {type(exc).__name__}: {exc}"


# ---------------------------------------------------------------------------- real time
def _lateness_figures(lateness: Any) -> dict[str, Any]:
    """Figures of a runners.pacer.LatenessHistogram."""
    n = len(lateness)
    return {
        "periods": n,
        "late_periods": lateness.late,
        "late_fraction": lateness.late / n if n else math.nan,
        "lateness_us": {k: v * 1e6 for k, v in lateness.percentiles().items()},
    }


def realtime_once(
    law: str, period: float, seconds: float, dashboard: bool, busy_wait: float | None = None
) -> dict[str, Any]:
    """One real-time run: lateness percentiles and late periods (> Ts/2)."""
    from ..runners.run import RunOptions, run

    cfg = _cfg(law, "fixed", period)
    periods = max(1, round(seconds / period))
    bus = _bus()
    factory = None
    head = {"period": period, "dashboard": dashboard, "busy_wait": busy_wait, "controller": law}
    if dashboard:
        try:
            from ..ui.live import dashboard_observer
        except ImportError as exc:
            return head | {"skipped": f"no dashboard: {exc}"}
        factory = dashboard_observer(cfg, bus)  # the runner closes it
    opts = RunOptions(
        mode="realtime", periods=periods, repeat=True, bus=bus, dashboard=factory, busy_wait=busy_wait
    )
    result = run(cfg, opts)
    note = result.ended_by if result.ended_by != "completed" else ""
    return head | _lateness_figures(result.lateness) | {"speed": result.speed, "note": note}


def pacer_alone(period: float, seconds: float, busy_wait: float | None) -> dict[str, Any]:
    """The real-time pacer with no loop behind it: the machine's own wake-up and pause latency."""
    from ..runners.pacer import LatenessHistogram, Pacer

    pacer = Pacer(period, busy_wait)
    lateness = LatenessHistogram(late_threshold=0.5 * period)
    for n in range(max(1, round(seconds / period))):
        lateness.add(pacer.wait(n))
    head = {"period": period, "dashboard": False, "busy_wait": busy_wait, "controller": "pacer alone"}
    return head | _lateness_figures(lateness) | {"note": ""}


def realtime_runs(settings: BenchSettings, progress: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """Every real-time case (period × pacer × dashboard, plus the pacer alone), optionally under
    SCHED_FIFO."""
    if settings.rt_priority is not None and None in settings.busy_waits:
        progress(
            "note: SCHED_FIFO with a pacer that spins the whole period: the kernel's RT throttling "
            "(sched_rt_runtime_us) stops it for tens of ms a second; --busy-wait 0.0003 avoids that"
        )
    out = []
    for period in settings.realtime_periods_s:
        for busy_wait in settings.busy_waits:
            pacer = _pacer_name(busy_wait)
            with fifo_priority(settings.rt_priority):
                progress(f"real time Ts={period * 1e3:g} ms, {pacer}, pacer alone")
                cases = [pacer_alone(period, min(10.0, settings.realtime_seconds), busy_wait)]
                for dash in (False, True) if settings.dashboard else (False,):
                    progress(f"real time Ts={period * 1e3:g} ms, {pacer}, dashboard {('off', 'on')[dash]}")
                    law = settings.realtime_controller
                    cases.append(realtime_once(law, period, settings.realtime_seconds, dash, busy_wait))
            for r in cases:
                r["rt_priority"] = settings.rt_priority
            out.extend(cases)
    return out


def _pacer_name(busy_wait: float | None) -> str:
    return "spin" if busy_wait is None else f"sleep to {busy_wait * 1e3:g} ms"


# ---------------------------------------------------------------------------- memory
def _rss_kib() -> int | None:
    """Current resident set size (KiB), Linux /proc; None elsewhere."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return pages * os.sysconf("SC_PAGE_SIZE") // 1024


def memory_run(long_seconds: float, law: str = "decentralized", checkpoints: int = 10) -> dict[str, Any]:
    """A long lockstep run (trajectory looped, nothing recorded): peak and current RSS at checkpoints.

    Runs in the calling process: call it in a fresh one (``memory_in_subprocess``) for a clean peak."""
    from ..runners.run import RunOptions, run

    cfg = _cfg(law, "fixed")
    periods = max(2, round(long_seconds / cfg.robot.period))
    warm = max(1, min(periods // 10, round(10.0 / cfg.robot.period)))  # first sample: 10 s or 10 %
    marks = sorted({warm, *(round(periods * (i + 1) / checkpoints) - 1 for i in range(checkpoints))})
    samples: list[dict[str, float]] = []

    def hook(loop: Any) -> _Observer:
        targets = set(marks)

        def observe(_loop: Any, n: int) -> None:
            if n in targets:
                samples.append(
                    {
                        "sim_time": (n + 1) * cfg.robot.period,
                        "maxrss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                        "rss_kib": _rss_kib() or 0,
                    }
                )

        return _Observer(observe)

    result = run(cfg, RunOptions(mode="lockstep", periods=periods, repeat=True, bus=_bus(), dashboard=hook))
    first, last = samples[0], samples[-1]
    return {
        "controller": law,
        "sim_time": result.sim_time,
        "periods": result.stats.periods,
        "speed": result.speed,
        "samples": samples,
        "maxrss_start_kib": first["maxrss_kib"],
        "maxrss_end_kib": last["maxrss_kib"],
        "rss_start_kib": first["rss_kib"],
        "rss_end_kib": last["rss_kib"],
        "growth_kib": last["maxrss_kib"] - first["maxrss_kib"],
        "ended_by": result.ended_by,
    }


def memory_in_subprocess(long_seconds: float) -> dict[str, Any]:
    """`memory_run` in a freshly spawned process, so earlier sections don't set its peak."""
    with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn")) as pool:
        return pool.submit(memory_run, long_seconds).result()


# ---------------------------------------------------------------------------- everything
def run_bench(
    settings: BenchSettings, sections: Sequence[str] = SECTIONS, progress: Callable[[str], None] = print
) -> dict[str, Any]:
    """Run the chosen sections; the JSON-ready results."""
    results: dict[str, Any] = {"machine": machine_info(), "settings": _settings_dict(settings)}
    t0 = time.perf_counter()
    if "memory" in sections:  # first: a quiet machine, nothing else of ours running
        progress(f"memory: {settings.long_seconds:g} s simulated in a fresh process")
        results["memory"] = memory_in_subprocess(settings.long_seconds)
    if "lockstep" in sections:
        results["lockstep"] = lockstep_speeds(settings, progress)
    if "breakdown" in sections:
        results["breakdown"] = breakdowns(settings, progress)
    if "gpc" in sections:
        results["gpc"] = gpc_costs(settings, progress)
    if "realtime" in sections:
        results["realtime"] = realtime_runs(settings, progress)
    results["bench_wall_s"] = time.perf_counter() - t0
    with contextlib.suppress(OSError):
        results["machine"]["loadavg_end"] = [round(v, 2) for v in os.getloadavg()]
    return results


def _settings_dict(s: BenchSettings) -> dict[str, Any]:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in s.__dict__.items()}


# ---------------------------------------------------------------------------- tables
def tables(results: dict[str, Any]) -> list[Table]:
    """One rich table per section present in ``results``."""
    out = []
    m = results["machine"]
    if "lockstep" in results:
        t = Table(title="lockstep speed: reference trajectory, full CAN path (virtual bus)")
        for h in (
            "controller",
            "arith",
            "firmware",
            "periods",
            "speed ×",
            "CPU speed ×",
            "period µs",
            "p99 µs",
            "runs ×",
            "ref. work ms",
        ):
            t.add_column(h, justify="right")
        t.caption = "ref. work: a fixed pure-Python workload timed before each run (lower = faster machine)"
        for r in results["lockstep"]:
            t.add_row(
                r["controller"],
                r["arithmetic"],
                r.get("firmware", "model"),
                str(r["periods"]),
                f"{r['speed_median']:.2f}",
                f"{r['cpu_speed_median']:.2f}",
                f"{r['period_us_median']:.0f}",
                f"{r['period_us_p99']:.0f}",
                " ".join(f"{v:.2f}" for v in r["speed_runs"]),
                f"{r['reference_ms_median']:.2f}",
            )
        out.append(t)
    if "breakdown" in results:
        bds = results["breakdown"]
        t = Table(title="per-period breakdown (µs, instrumented lockstep run, fixed arithmetic)")
        t.add_column("piece")
        for b in bds:
            t.add_column(b["controller"], justify="right")
            t.add_column("calls", justify="right")
        for key, label in PARTS:
            row = [label]
            for b in bds:
                p = b["parts"][key]
                row += [f"{p['us_per_period']:.1f}", f"{p['calls_per_period']:.1f}"]
            t.add_row(*row)
        row = ["total (wrapper cost removed)"]
        for b in bds:
            row += [f"{b['instrumented_us_per_period']:.1f}", f"{b['wrapped_calls_per_period']:.0f}"]
        t.add_row(*row, style="bold")
        if bds:
            t.caption = (
                f"each wrapped call costs ≈ {bds[0]['wrapper_overhead_us_per_call']:.2f} µs, measured "
                "and removed; compare the total with the lockstep period"
            )
        out.append(t)
    if "gpc" in results:
        t = Table(title="GPC cost against the horizon (law µs per period, inside the loop, fixed)")
        for h in ("N", "constrained", "law µs", "period µs (instr.)", "speed bound ×"):
            t.add_column(h, justify="right")
        for r in results["gpc"]["in_loop"]:
            t.add_row(
                str(r["horizon"]),
                "yes" if r["constrained"] else "no",
                f"{r['law_us_per_period']:.1f}",
                f"{r['period_us_instrumented']:.1f}",
                f"{r['speed_bound']:.2f}",
            )
        iso = results["gpc"].get("bench_gpc_py")
        if iso is None:
            t.caption = "benchmarks/bench_gpc.py not found: isolated GPC figures not included"
        out.append(t)
        if isinstance(iso, str):
            t.caption = iso
        elif iso:
            t2 = Table(title="GPC.step alone (float32, replayed closed-loop inputs; bench_gpc.py)")
            for h in ("N", "mode", "median µs", "p90 µs"):
                t2.add_column(h, justify="right")
            for r in iso:
                t2.add_row(str(r["horizon"]), r["mode"], f"{r['us_median']:.1f}", f"{r['us_p90']:.1f}")
            out.append(t2)
    if "realtime" in results:
        prio = results["realtime"][0].get("rt_priority") if results["realtime"] else None
        sched = f"SCHED_FIFO {prio}" if prio is not None else "normal scheduling"
        t = Table(title=f"real time: lateness of the period start ({sched})")
        for h in (
            "Ts ms",
            "pacer",
            "loop",
            "dashboard",
            "periods",
            "late > Ts/2",
            "late %",
            "p50 µs",
            "p99 µs",
            "p99.9 µs",
            "max µs",
        ):
            t.add_column(h, justify="right")
        for r in results["realtime"]:
            ts, pacer = f"{r['period'] * 1e3:g}", _pacer_name(r.get("busy_wait"))
            if "skipped" in r:
                t.add_row(ts, pacer, r["controller"], "on", r["skipped"], "", "", "", "", "", "")
                continue
            lat = r["lateness_us"]
            t.add_row(
                ts,
                pacer,
                r["controller"],
                "on" if r["dashboard"] else "off",
                str(r["periods"]),
                str(r["late_periods"]),
                f"{100 * r['late_fraction']:.3f}",
                *(f"{lat.get(k, math.nan):.0f}" for k in ("p50", "p99", "p99.9", "max")),
            )
        out.append(t)
    if "memory" in results:
        r = results["memory"]
        t = Table(title=f"memory: {r['sim_time']:g} s simulated lockstep ({r['controller']}, no recording)")
        for h in ("simulated s", "peak RSS KiB", "RSS KiB"):
            t.add_column(h, justify="right")
        for s in r["samples"]:
            t.add_row(f"{s['sim_time']:.1f}", str(s["maxrss_kib"]), str(s["rss_kib"]))
        t.caption = f"peak RSS growth from the first to the last sample: {r['growth_kib']} KiB"
        out.append(t)
    if out:
        out[0].caption = (out[0].caption + "\n" if out[0].caption else "") + (
            f"{m['cpu']}, {m['nproc']} CPUs, Python {m['python']}, load {m.get('loadavg')}"
        )
    return out


# ---------------------------------------------------------------------------- CLI
def _sections(text: str) -> tuple[str, ...]:
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in names if s not in SECTIONS]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown section {', '.join(bad)}; valid: {', '.join(SECTIONS)}")
    return names


def _busy_waits(text: str) -> tuple[float | None, ...]:
    out: list[float | None] = []
    for item in (s.strip() for s in text.split(",")):
        try:
            value = None if item == "spin" else float(item)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected spin or seconds, got {item!r}") from None
        if value is not None and not 0 <= value <= 1:
            raise argparse.ArgumentTypeError(f"busy-wait must be between 0 and 1 s, got {item}")
        out.append(value)
    return tuple(out)


def _names(valid: tuple[str, ...]) -> Callable[[str], tuple[str, ...]]:
    def parse(text: str) -> tuple[str, ...]:
        names = tuple(s.strip() for s in text.split(",") if s.strip())
        bad = [s for s in names if s not in valid]
        if bad or not names:
            raise argparse.ArgumentTypeError(
                f"unknown {', '.join(bad) or 'empty'}; valid: {', '.join(valid)}"
            )
        return names

    return parse


def settings_from_args(args: argparse.Namespace) -> BenchSettings:
    """BenchSettings from the command line (``--quick`` first, explicit options over it)."""
    s = BenchSettings.quick() if args.quick else BenchSettings()
    changes: dict[str, Any] = {}
    for name in (
        "repeats",
        "periods",
        "realtime_seconds",
        "long_seconds",
        "controllers",
        "horizons",
        "firmwares",
    ):
        v = getattr(args, name)
        if v is not None:
            changes[name] = v
    if args.no_dashboard:
        changes["dashboard"] = False
    if args.rt_priority is not None:
        changes["rt_priority"] = args.rt_priority
    if args.busy_wait is not None:
        changes["busy_waits"] = args.busy_wait
    return replace(s, **changes)


def cmd_bench(args: argparse.Namespace, console: Console) -> int:
    settings = settings_from_args(args)
    sections = args.only or SECTIONS
    results = run_bench(settings, sections, progress=lambda text: console.print(f"[dim]{text}[/]"))
    wide = console if console.is_terminal else Console(width=180)
    for t in tables(results):
        wide.print(t)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2) + "\n")
        console.print(f"wrote {args.json}")
    return 0


_seconds = bounded(
    float, "a number of seconds", lambda v: 0 < v <= 86400, "must be in (0, 86400] s, got {text}"
)
_horizon = at_least(1)


def _horizons(text: str) -> tuple[int, ...]:
    return tuple(_horizon(v) for v in text.split(","))


def register(sub: argparse._SubParsersAction, name: str) -> None:
    """Add the `bench` subcommand."""
    p = sub.add_parser(name, help="benchmarks: lockstep speed, per-period breakdown, GPC, real time, memory")
    p.add_argument("--quick", action="store_true", help="tiny sizes (a smoke test; figures not meaningful)")
    p.add_argument(
        "--only", type=_sections, metavar="SECTIONS", help=f"comma-separated of {', '.join(SECTIONS)}"
    )
    p.add_argument("--repeats", type=at_least(1), help="runs per figure, medians reported (default 5)")
    p.add_argument(
        "--periods",
        type=at_least(1),
        help="cyclic periods per lockstep run, after the boot-up (default: the reference trajectory)",
    )
    p.add_argument("--controllers", type=_names(CONTROLLERS), help="comma-separated (default: all three)")
    p.add_argument(
        "--firmware",
        dest="firmwares",
        type=_names(("model", "c")),
        help="lockstep: the firmware model and/or the C firmware, comma-separated (default: model,c)",
    )
    p.add_argument(
        "--horizons",
        type=_horizons,
        metavar="N,N,...",
        help="GPC horizons N to time, comma-separated (default 10,20,40)",
    )
    p.add_argument(
        "--realtime-seconds",
        type=_seconds,
        metavar="S",
        help="length of each real-time run (default 60 s)",
    )
    p.add_argument(
        "--long-seconds",
        type=_seconds,
        metavar="S",
        help="simulated length of the memory run (default 600 s)",
    )
    p.add_argument("--no-dashboard", action="store_true", help="real-time runs without the dashboard only")
    p.add_argument(
        "--rt-priority",
        type=int,
        metavar="N",
        help="run the real-time cases under SCHED_FIFO priority N (Linux; needs CAP_SYS_NICE); use a "
        "sleeping pacer with it (--busy-wait 0.0003): the kernel throttles a FIFO task that spins 100 %%",
    )
    p.add_argument(
        "--busy-wait",
        type=_busy_waits,
        metavar="LIST",
        help="real-time pacers to compare, comma-separated: spin (the default: spin the whole period) "
        "or seconds to sleep until before each boundary, e.g. spin,0.0003",
    )
    p.add_argument(
        "--json",
        type=Path,
        default=DEFAULT_JSON,
        metavar="FILE",
        help=f"results as JSON (default {DEFAULT_JSON})",
    )
    p.set_defaults(func=cmd_bench)


__all__ = [
    "BenchSettings",
    "PieceTimers",
    "breakdown_once",
    "lockstep_once",
    "memory_run",
    "register",
    "run_bench",
    "tables",
]
