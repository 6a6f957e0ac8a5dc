"""`redpar-hil sweep`: Monte Carlo of manufacturing tolerance (and any other factor) over many full runs.

A sweep is data: laws × tolerances × seeds (one random robot each) × any keys of the run
configuration (gains, GPC horizon and penalization, the rig's friction mismatch, ...) × fault sets,
from a TOML file (docs/SWEEP.md) or, for the common case, flags::

    redpar-hil sweep --law gpc --law decentralized --tolerance 0.0005 --tolerance 0.001 --seeds 100 \\
        --out runs.parquet [--workers N | --scheduler tcp://HOST:PORT]

Every run is `tools/hil_sim.py --mode lockstep` with the run's configuration: the same `run()` on
python-can's virtual bus, the same bits for the same configuration and seed (a run's configuration is
a TOML overlay, `RunSpec.overlay()`, that `--config` takes as it is).  Runs go to the engine
(redpar_hil.engine: a local process pool, or a Dask cluster); each finished run is one row of the
Parquet file (sweep_store: appended as runs finish, an interrupted sweep resumes with what is
missing).  The answers - the distribution of the max error per law and tolerance, the tolerance a
target error needs for a fraction of the robots, the figure - are in sweep_answers; the command
that ties the two together is sweep_command.
"""

from __future__ import annotations

import difflib
import hashlib
import itertools
import json
import math
import os
import socket
import tempfile
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from functools import cache
from pathlib import Path
from typing import Any

from rich.console import Console

from .. import __version__
from ..config import ConfigError, Table, deep_merge, packaged_toml, read_toml
from ..engine import Engine, EngineStats, imap_unordered, run_progress
from .compare import CONTROLLERS, growth_rate, unproductive_figures

DEFAULT_LAWS = ("decentralized", "centralized", "gpc")
DEFAULT_TOLERANCES = (0.0, 0.00025, 0.0005, 0.001, 0.002)  # m
DEFAULT_TARGETS = (100e-6, 500e-6)  # m
DEFAULT_OUT = Path("runs/sweep.parquet")  # runs/ is git-ignored
MAX_TOLERANCE = 0.01  # m, as [robot.inaccuracy] tolerance allows

# what a row holds besides the factors: name -> pyarrow type name (float64 unless said)
METRICS: dict[str, str] = {
    "max_error": "float64",  # m, max |x_true - x_des| over the running periods
    "rms_error": "float64",  # m
    "unproductive_growth": "float64",  # N·m/s, unproductive I part from a quarter of the run to its end
    "final_unproductive": "float64",  # N·m, at the end
    "max_unproductive": "float64",  # N·m
    "peak_internal": "float64",  # N·m, internal (antagonistic) torque of the true mechanism
    "final_internal": "float64",  # N·m
    "peak_torque_1": "float64",  # N·m, arm side, per drive
    "peak_torque_2": "float64",
    "peak_torque_3": "float64",
    "peak_torque_4": "float64",
    "rms_torque_1": "float64",
    "rms_torque_2": "float64",
    "rms_torque_3": "float64",
    "rms_torque_4": "float64",
}
CALIBRATION_METRICS = {  # the rows of a sweep with [calibration]: how well each robot was calibrated
    "cal_model_error": "float64",  # m, static tool-point error of the calibrated model over the workspace
    "cal_offset_error": "float64",  # rad, largest |identified − true| encoder zero offset
}
ALWAYS = {  # every row has these, whatever [record] metrics says
    "ended_by": "string",  # completed, or firmware stop: ...
    "stop_reason": "string",  # the firmware's (empty: it did not stop)
    "periods": "int64",  # running periods
    "wall_time": "float64",  # s, this run on its worker (set-up, loop, recording)
    "worker": "string",  # host:pid that ran it
    "version": "string",  # redpar-hil version
}
# run-configuration keys the sweep sets itself (its own factors name them)
RESERVED = {
    "controller.law": "laws",
    "controller.arithmetic": "arithmetic",
    "controller.decentralized.projection": 'laws ("decentralized_no_projection")',
    "robot.inaccuracy": "tolerances and seeds",
    "fault": "faults",
    "bus": "nothing: sweeps run on the virtual bus",
}
LAW_TABLES = {"decentralized": "decentralized", "decentralized_no_projection": "decentralized"}
CALIBRATION_LAWS = ("decentralized", "centralized", "gpc")  # what may move the robot through the stops


class SweepError(ConfigError):
    """A sweep that cannot be run as given: one line, exit code 2."""


# ---------------------------------------------------------------------------- one run
@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: everything that decides its result and nothing else."""

    law: str  # a compare.CONTROLLERS name, or a user law's `name` (its table and label)
    tolerance: float  # m; 0 = the ideal (nominal) geometry
    seed: int | None  # the geometry draw; None for tolerance 0
    arithmetic: str
    periods: int | None  # cyclic periods; None: the trajectory with its hold
    factors: tuple[tuple[str, Any], ...] = ()  # dotted run-config key -> value, sorted by key
    faults: tuple[str, ...] = ()  # fault specs (redpar_hil.faults grammar)
    base: str = "{}"  # the base configuration file's contents, as canonical JSON
    source: str = field(default="sweep", compare=False)  # where relative paths in it are from
    law_spec: str = ""  # a user's law as `run` names it (file.py:Class, module:Class, entry point)
    # a kinematic calibration of the robot before the run (CalibrationPlan fields and the law of the
    # calibration run, canonical JSON; "" = none): the run is on the calibrated model
    calibration: str = ""

    @property
    def run_id(self) -> str:
        """A hash of everything that decides the run (its row's key in the results file)."""
        ident = [self.law, self.tolerance, self.seed, self.arithmetic, self.periods]
        ident += [[list(kv) for kv in self.factors], list(self.faults), self.base]
        if self.law_spec:  # (the shipped laws' ids are those of the sweeps before user laws)
            ident.append(self.law_spec)
        if self.calibration:  # (not in the ident of the runs without: their ids stay as they were)
            ident.append(self.calibration)
        text = json.dumps(ident, sort_keys=True, separators=(",", ":"), default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:20]

    def overlay(self) -> dict[str, Any]:
        """The run's configuration as a `--config` file would hold it (over the shipped defaults)."""
        law = "decentralized" if self.law.startswith("decentralized") else self.law
        controller: dict[str, Any] = {"law": self.law_spec or law, "arithmetic": self.arithmetic}
        if law == "decentralized":
            controller["decentralized"] = {"projection": self.law == "decentralized"}
        inaccuracy: dict[str, Any] = (
            {"mode": "ideal"}
            if self.seed is None
            else {"mode": "random", "tolerance": self.tolerance, "seed": self.seed}
        )
        own: dict[str, Any] = {"controller": controller, "robot": {"inaccuracy": inaccuracy}}
        for key, value in self.factors:
            own = deep_merge(own, _nested(key, value))
        return deep_merge(json.loads(self.base), own)

    def config(self) -> Any:
        """The validated RunConfig of this run (ConfigError naming the key if it is bad)."""
        from ..settings import run_config_from_dict

        return run_config_from_dict(deep_merge(_shipped_defaults(), self.overlay()), self.source)

    def cells(self) -> dict[str, Any]:
        """The factor columns of this run's row."""
        row: dict[str, Any] = {
            "run_id": self.run_id,
            "law": self.law,
            "tolerance": self.tolerance,
            "seed": self.seed,
            "arithmetic": self.arithmetic,
            "requested_periods": self.periods,
            "faults": "; ".join(self.faults),
        }
        row.update({key: _cell(value) for key, value in self.factors})
        return row


@cache
def _shipped_defaults() -> dict[str, Any]:
    return packaged_toml("controllers.toml")


def _nested(key: str, value: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    node = out
    *tables, last = key.split(".")
    for t in tables:
        node = node.setdefault(t, {})
    node[last] = value
    return out


def _cell(value: Any) -> Any:
    """A factor value as a Parquet cell: scalars as they are, lists (vectors) as JSON text."""
    return json.dumps(value) if isinstance(value, list | tuple | dict) else value


class RunInterrupted(RuntimeError):
    """The run was stopped before its end (its worker was asked to stop): not a result."""


def run_one(spec: RunSpec, recordings: str | None = None, metrics: Sequence[str] = tuple(METRICS)) -> dict:
    """One sweep run - `tools/hil_sim.py --mode lockstep --config <spec.overlay()>` - as a row
    (picklable: runs in a worker process or on a Dask worker)."""
    from ..faults import parse_fault
    from ..runners.recorder import load_recording, running_rows
    from ..runners.run import RunOptions, run
    from ..wire.bus import BusSettings

    t0 = time.perf_counter()
    cfg = spec.config()
    calibration: dict[str, float] = {}
    if spec.calibration:
        cfg, calibration = _calibrated(cfg, spec.calibration)
    faults = tuple(parse_fault(s, cfg.robot.period) for s in spec.faults)
    with tempfile.TemporaryDirectory() as tmp:
        record = Path(recordings) / f"{spec.run_id}.npz" if recordings else Path(tmp) / "run.npz"
        opts = RunOptions(
            mode="lockstep",
            periods=spec.periods,
            record=record,
            bus=BusSettings("virtual", f"sweep-{uuid.uuid4().hex}"),  # one bus per run, even in threads
            faults=faults,
        )
        result = run(cfg, opts)
        if result.ended_by == "interrupted":
            raise RunInterrupted(f"run {spec.run_id} was interrupted")
        arrays, _ = load_recording(record)
    final, quarter, peak = unproductive_figures(arrays["s_unproductive"][running_rows(arrays)])
    st = result.stats
    values = {
        "max_error": st.max_error,
        "rms_error": st.rms_error,
        "unproductive_growth": growth_rate(final, quarter, st.running_periods, cfg.robot.period),
        "final_unproductive": final,
        "max_unproductive": peak,
        "peak_internal": st.peak_internal,
        "final_internal": result.final_internal_torque,
        **{f"peak_torque_{i + 1}": v for i, v in enumerate(st.peak_torque)},
        **{f"rms_torque_{i + 1}": v for i, v in enumerate(st.rms_torque())},
    }
    row = spec.cells()
    row.update({m: float(values[m]) for m in metrics})
    row.update(calibration)
    row.update(
        ended_by=result.ended_by,
        stop_reason=result.stop_reason,
        periods=st.running_periods,
        wall_time=time.perf_counter() - t0,
        worker=f"{socket.gethostname()}:{os.getpid()}",
        version=__version__,
    )
    return row


def _calibrated(cfg: Any, calibration: str) -> tuple[Any, dict[str, float]]:
    """The run configuration on its robot's calibrated model (redpar_hil.calibration.calibrate) and
    the calibration's figures for the row."""
    from ..calibration import CalibrationPlan, calibrate, model_error

    plan = dict(json.loads(calibration))
    law = plan.pop("law")
    cfg, ident = calibrate(cfg, CalibrationPlan(**plan), law)
    static = model_error(ident, cfg.robot.workspace_half_width)
    offsets = ident.offsets is not None and ident.true_offsets is not None
    return cfg, {
        "cal_model_error": static[0] if static else math.nan,
        "cal_offset_error": float(abs(ident.offsets - ident.true_offsets).max()) if offsets else math.nan,
    }


def calibration_spec(plan: Any, law: str = "decentralized") -> str:
    """A CalibrationPlan (and the law of its calibration run) as a RunSpec's `calibration`."""
    from dataclasses import asdict

    return json.dumps({**asdict(plan), "law": law}, sort_keys=True, separators=(",", ":"))


# ---------------------------------------------------------------------------- the sweep as data
@dataclass(frozen=True)
class SweepDefinition:
    """What to run and what to answer (SI units)."""

    laws: tuple[str, ...] = DEFAULT_LAWS
    tolerances: tuple[float, ...] = DEFAULT_TOLERANCES
    seeds: int = 100
    first_seed: int = 0
    arithmetics: tuple[str, ...] = ("fixed",)
    duration: float | None = None  # s of simulated time; None: the trajectory with its hold
    config: Path | None = None  # the run configuration the runs start from
    factors: tuple[tuple[str, tuple[Any, ...]], ...] = ()  # dotted key -> values
    fault_sets: tuple[tuple[str, ...], ...] = ((),)
    metrics: tuple[str, ...] = tuple(METRICS)
    recordings: Path | None = None  # keep every run's .npz there (named by run id)
    targets: tuple[float, ...] = DEFAULT_TARGETS
    fraction: float = 0.95
    out: Path = DEFAULT_OUT
    source: str = "command line"
    calibration: str = ""  # `calibration_spec` of the plan every run calibrates its robot with ("": none)

    def factor_columns(self) -> list[str]:
        return [key for key, _ in self.factors]


def load_definition(path: Path) -> SweepDefinition:
    """A sweep file (docs/SWEEP.md); unknown keys are refused naming the valid ones."""
    from ..settings import ARITHMETICS

    data = read_toml(path)
    src = str(path)
    here = path.parent
    top = Table(data, "", src)
    s = top.table("sweep", required=False)
    defn = SweepDefinition(source=src)
    kw: dict[str, Any] = {}
    if s.has("laws"):
        value = s.value("laws")
        if not isinstance(value, list) or not value or not all(isinstance(v, str) and v for v in value):
            raise s.error("laws", f"expected a non-empty list of law names, got {value!r}")
        kw["laws"] = tuple(dict.fromkeys(law_spec(v, here) for v in value))
    if s.has("tolerances"):
        kw["tolerances"] = _number_list(s, "tolerances", 0.0, MAX_TOLERANCE)
    kw["seeds"] = s.number("seeds", defn.seeds, integer=True, low=1, high=1_000_000)
    kw["first_seed"] = s.number("first_seed", defn.first_seed, integer=True, low=0)
    if s.has("arithmetic"):
        value = s.value("arithmetic")
        kw["arithmetics"] = (
            (s.choice("arithmetic", ARITHMETICS),)
            if isinstance(value, str)
            else _str_list(s, "arithmetic", ARITHMETICS)
        )
    if s.has("duration"):
        kw["duration"] = s.number("duration", low=0.0, low_open=True, high=3600.0)
    if s.has("config"):
        kw["config"] = here / _string(s, "config")
    if s.has("out"):
        kw["out"] = here / _string(s, "out")
    if s.has("faults"):
        kw["fault_sets"] = _fault_sets(s, "faults")
    s.finish()
    kw["factors"] = _factors(top.table("factors", required=False), src)
    r = top.table("record", required=False)
    if r.has("metrics"):
        kw["metrics"] = _str_list(r, "metrics", tuple(METRICS))
        if "max_error" not in kw["metrics"]:
            raise r.error("metrics", "max_error is what the answers are about: keep it in the list")
    if r.has("recordings"):
        kw["recordings"] = here / _string(r, "recordings")
    r.finish()
    if top.has("calibration"):  # every robot calibrated first, each run on its calibrated model
        from ..calibration import CalibrationError, CalibrationPlan

        c = top.table("calibration")
        try:
            plan = CalibrationPlan(
                grid=c.number("grid", CalibrationPlan.grid, integer=True, low=2, high=30),
                extent=c.number("extent", CalibrationPlan.extent, low=0.0, low_open=True, high=1.0),
                external=c.number("external", CalibrationPlan.external, integer=True, low=0, high=1000),
                tracker_sigma=c.number("tracker_sigma", CalibrationPlan.tracker_sigma, low=0.0, high=1e-3),
            )
        except CalibrationError as exc:
            raise SweepError(f"{src}: [calibration]: {exc}") from None
        kw["calibration"] = calibration_spec(plan, c.choice("law", CALIBRATION_LAWS, "decentralized"))
        c.finish()
    a = top.table("answers", required=False)
    if a.has("targets"):
        kw["targets"] = _number_list(a, "targets", 0.0, 1.0, low_open=True)
    kw["fraction"] = a.number("fraction", defn.fraction, low=0.0, low_open=True, high=1.0)
    a.finish()
    top.finish()
    return replace(defn, **kw)


def _string(t: Table, key: str) -> str:
    value = t.value(key)
    if not isinstance(value, str) or not value:
        raise t.error(key, f"expected a file name, got {value!r}")
    return value


def _str_list(t: Table, key: str, choices: tuple[str, ...]) -> tuple[str, ...]:
    value = t.value(key)
    if not isinstance(value, list) or not value or not all(v in choices for v in value):
        raise t.error(key, f"expected a non-empty list of {', '.join(map(repr, choices))}, got {value!r}")
    return tuple(dict.fromkeys(value))


def _number_list(t: Table, key: str, low: float, high: float, low_open: bool = False) -> tuple[float, ...]:
    value = t.value(key)
    ok = isinstance(value, list) and value
    ok = ok and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
    ok = ok and all((v > low if low_open else v >= low) and v <= high for v in value)
    if not ok:
        raise t.error(key, f"expected a non-empty list of numbers in [{low:g}, {high:g}], got {value!r}")
    return tuple(dict.fromkeys(float(v) for v in value))


def _fault_sets(t: Table, key: str) -> tuple[tuple[str, ...], ...]:
    value = t.value(key)
    ok = isinstance(value, list) and value and all(isinstance(v, list) for v in value)
    ok = ok and all(isinstance(spec, str) for v in value for spec in v)
    if not ok:
        raise t.error(key, f'expected a list of fault sets, e.g. [[], ["drop:TPDO1,p=0.01"]], got {value!r}')
    return tuple(dict.fromkeys(tuple(v) for v in value))


def _factors(t: Table, source: str) -> tuple[tuple[str, tuple[Any, ...]], ...]:
    """[factors]: run-configuration keys (dotted, or as nested tables), each a list of values."""
    flat: dict[str, Any] = {}

    def walk(prefix: str, table: dict[str, Any]) -> None:
        for key, value in table.items():
            dotted = f"{prefix}.{key}" if prefix else key
            if isinstance(value, dict):
                walk(dotted, value)
            else:
                flat[dotted] = value

    walk("", t.take_all())
    out = []
    for key, values in flat.items():
        where = f"{source}: factors.{key}"
        for reserved, instead in RESERVED.items():
            if key == reserved or key.startswith(reserved + "."):
                raise SweepError(f"{where}: the sweep sets this itself; use [sweep] {instead}")
        if "." not in key:
            raise SweepError(f"{where}: name a key of a table of the run configuration, e.g. rig.{key}")
        if not isinstance(values, list) or not values:
            raise SweepError(f"{where}: expected a non-empty list of values, got {values!r}")
        kinds = {_kind(v) for v in values}
        if len(kinds) > 1:
            raise SweepError(f"{where}: values of one kind, please (numbers, or text, ...), got {values!r}")
        uniq = []
        for v in values:
            if v not in uniq:
                uniq.append(v)
        out.append((key, tuple(uniq)))
    return tuple(sorted(out))


def _kind(value: Any) -> str:
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, int | float):
        return "number"
    return type(value).__name__


def applies(key: str, law: str) -> bool:
    """A factor of a law's own table (controller.gpc.horizon) varies only that law's runs."""
    parts = key.split(".")
    if len(parts) >= 3 and parts[0] == "controller":
        return parts[1] == LAW_TABLES.get(law, law)
    return True


def law_spec(text: str, base: Path) -> str:
    """A law of the sweep as given: a shipped name as it is, a user's ``FILE.py:Class`` with its file
    made absolute against ``base`` (the sweep file's folder, or the working directory for --law), so
    that a worker in another directory finds it."""
    module, sep, attr = text.partition(":")
    if sep and module.endswith(".py") and not Path(module).is_absolute():
        return f"{(base / module).resolve()}:{attr}"
    return text


def law_name(spec: str, where: str) -> str:
    """The name a law's rows carry: a shipped one's, or a user law's ``name`` (its own table, as in
    `run`); SweepError (one line, the valid names) if there is no such law."""
    from ..laws import entry_point_laws, law_class

    if spec in CONTROLLERS:
        return spec
    if ":" not in spec and spec not in entry_point_laws():
        choices = [*CONTROLLERS, *sorted(entry_point_laws())]
        close = difflib.get_close_matches(spec, choices, n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise SweepError(
            f"{where} {spec!r} is not known; {hint}valid: {', '.join(choices)}, or your own as "
            "FILE.py:Class or module:Class (docs/LAWS.md)"
        )
    return law_class(spec, where).name


def expand(defn: SweepDefinition) -> list[RunSpec]:
    """Every run of the sweep, in table order (law, factors, arithmetic, faults, tolerance, seed),
    each distinct configuration checked first (bad keys and values end here, not on a worker)."""
    from ..runners.session import build_trajectory

    base: dict[str, Any] = read_toml(defn.config) if defn.config else {}
    base_json = json.dumps(base, sort_keys=True, separators=(",", ":"), default=str)
    source = str(defn.config) if defn.config else defn.source
    specs: dict[str, RunSpec] = {}
    for spec_text in defn.laws:
        law = law_name(spec_text, f"{defn.source}: law")
        user_spec = "" if spec_text in CONTROLLERS else spec_text
        keys = [k for k, _ in defn.factors if applies(k, law)]
        grids = [v for k, v in defn.factors if applies(k, law)]
        for combo in itertools.product(*grids):
            factors = tuple(zip(keys, combo, strict=True))
            for arith, faults, tol in itertools.product(defn.arithmetics, defn.fault_sets, defn.tolerances):
                seeds: Sequence[int | None] = (
                    [None] if tol == 0 else range(defn.first_seed, defn.first_seed + defn.seeds)
                )
                probe = RunSpec(
                    law,
                    tol,
                    seeds[0],
                    arith,
                    None,
                    factors,
                    faults,
                    base_json,
                    source,
                    user_spec,
                    calibration=defn.calibration,
                )
                cfg = _checked(probe)
                build_trajectory(cfg)  # TrajectoryError here, once, not on every worker
                periods = max(1, round(defn.duration / cfg.robot.period)) if defn.duration else None
                for seed in seeds:
                    spec = replace(probe, seed=seed, periods=periods)
                    specs.setdefault(spec.run_id, spec)
    return list(specs.values())


def _checked(spec: RunSpec) -> Any:
    from ..faults import parse_fault

    cfg = spec.config()
    for f in spec.faults:
        parse_fault(f, cfg.robot.period)
    return cfg


def row_schema(defn: SweepDefinition) -> Any:
    """The Parquet schema of the sweep's rows: factors, the chosen metrics, the always-kept columns."""
    from .sweep_store import _pyarrow

    pa = _pyarrow()
    types = {"float64": pa.float64(), "int64": pa.int64(), "string": pa.string(), "bool": pa.bool_()}
    fields = [
        ("run_id", pa.string()),
        ("law", pa.string()),
        ("tolerance", pa.float64()),
        ("seed", pa.int64()),
        ("arithmetic", pa.string()),
        ("requested_periods", pa.int64()),
        ("faults", pa.string()),
    ]
    for key, values in defn.factors:
        v = values[0]
        if isinstance(v, bool):
            t = pa.bool_()
        elif isinstance(v, int | float):
            t = pa.int64() if all(isinstance(x, int) for x in values) else pa.float64()
        else:
            t = pa.string()
        fields.append((key, t))
    fields += [(m, types[METRICS[m]]) for m in defn.metrics]
    if defn.calibration:
        fields += [(name, types[kind]) for name, kind in CALIBRATION_METRICS.items()]
    fields += [(name, types[kind]) for name, kind in ALWAYS.items()]
    return pa.schema(fields)


# ---------------------------------------------------------------------------- running it
@dataclass
class SweepOutcome:
    """What a sweep did; ``rows`` are this sweep's rows (in `expand` order) once it ended."""

    specs: list[RunSpec]
    rows: list[dict[str, Any]]
    ran: int
    skipped: int
    errors: list[tuple[RunSpec, BaseException]]
    interrupted: bool
    engine: EngineStats
    wall: float


def run_sweep(
    defn: SweepDefinition,
    engine: Engine | None = None,
    console: Console | None = None,
    on_row: Callable[[dict[str, Any]], None] | None = None,
) -> SweepOutcome:
    """Run what is missing from ``defn.out`` on the engine, a row appended as each run finishes.

    Ctrl-C (KeyboardInterrupt, also from ``on_row``) stops it: the rows that came in are kept and
    ``interrupted`` is set; the same call later runs only the rest."""
    from .sweep_store import ResultStore, rows_of

    engine = engine or Engine()
    console = console or Console()
    specs = expand(defn)
    if defn.recordings is not None:
        defn.recordings.mkdir(parents=True, exist_ok=True)
    recordings = str(defn.recordings.resolve()) if defn.recordings else None
    stats = EngineStats()
    errors: list[tuple[RunSpec, BaseException]] = []
    ran = 0
    stopped = False
    t0 = time.perf_counter()
    with ResultStore(defn.out, row_schema(defn)) as store:
        done = store.done_ids()
        todo = [s for s in specs if s.run_id not in done]
        console.print(
            f"sweep: {len(specs)} runs, {len(specs) - len(todo)} already in {defn.out}, "
            f"{len(todo)} to run on {engine.describe()}",
            highlight=False,
        )
        try:
            with run_progress(console, transient=False) as progress:
                task = progress.add_task("sweep", total=len(todo))
                arguments = [(s, recordings, defn.metrics) for s in todo]
                for out in imap_unordered(run_one, arguments, engine, stats):
                    progress.advance(task)
                    if out.error is not None:
                        errors.append((todo[out.index], out.error))
                        continue
                    store.add(out.value)  # type: ignore[arg-type]
                    ran += 1
                    if on_row is not None:
                        on_row(out.value)  # type: ignore[arg-type]
        except KeyboardInterrupt:
            stopped = True
        table = store.consolidate([s.run_id for s in specs])
    rows = rows_of(table, (s.run_id for s in specs))
    return SweepOutcome(
        specs, rows, ran, len(specs) - len(todo), errors, stopped, stats, time.perf_counter() - t0
    )


__all__ = [
    "METRICS",
    "RunSpec",
    "SweepDefinition",
    "SweepOutcome",
    "expand",
    "load_definition",
    "run_one",
    "run_sweep",
]
