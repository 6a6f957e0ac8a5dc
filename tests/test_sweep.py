"""`redpar-hil sweep` (issue 16): runs are hil_sim's runs, rows survive, and a Dask cluster of 2 worker
processes (started here, loopback only, no dashboard) gives the same rows as the serial engine - also
when one of its workers is killed mid-sweep, and when the sweep is interrupted and resumed.

The runs are short (0.1 s of simulated time: the start-up and 50 cyclic periods) and few, so the suite
stays fast on a shared 2-core machine; they are still the full loop on the virtual bus."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from redpar_hil.cli import main
from redpar_hil.config import ConfigError
from redpar_hil.engine import Engine
from redpar_hil.reports.sweep import SweepDefinition, expand, load_definition, run_sweep
from redpar_hil.reports.sweep_answers import cells, growth, needed, quantile, quantile_interval
from redpar_hil.runners.recorder import running_rows

pytest.importorskip("pyarrow")

ROOT = Path(__file__).resolve().parents[1]
# what differs between two runs of the same configuration: where and how long they ran
WHERE_AND_WHEN = {"wall_time", "worker"}
SMALL = SweepDefinition(laws=("decentralized", "gpc"), tolerances=(0.0, 0.001), seeds=3, duration=0.1)
N_SMALL = 2 * (1 + 3)  # laws × (the ideal robot + 3 seeds)


def _same_rows(a: list[dict], b: list[dict]) -> None:
    strip = [{k: v for k, v in r.items() if k not in WHERE_AND_WHEN} for r in a]
    other = [{k: v for k, v in r.items() if k not in WHERE_AND_WHEN} for r in b]
    assert len(strip) == len(other)
    for x, y in zip(strip, other, strict=True):
        assert x == y  # every field, floats bit for bit (same machine, same install)


@pytest.fixture(scope="module")
def serial(tmp_path_factory) -> list[dict]:
    """The reference: the small sweep in this process."""
    out = tmp_path_factory.mktemp("serial") / "runs.parquet"
    outcome = run_sweep(replace(SMALL, out=out), Engine(workers=1))
    assert outcome.ran == len(outcome.specs) == N_SMALL and not outcome.errors
    return outcome.rows


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
        silence_logs=logging.CRITICAL,
    ) as c:
        yield c


# ---------------------------------------------------------------------------- the sweep as data
def test_the_small_sweep_is_the_expected_runs(serial) -> None:
    keys = [(r["law"], r["tolerance"], r["seed"]) for r in serial]
    assert keys == [
        (law, tol, seed)
        for law in ("decentralized", "gpc")
        for tol, seeds in ((0.0, [None]), (0.001, [0, 1, 2]))
        for seed in seeds
    ]
    assert all(r["ended_by"] == "completed" and r["periods"] == 50 for r in serial)
    assert len({r["run_id"] for r in serial}) == N_SMALL
    # three robots, three errors; the ideal robot's error below the ±1 mm ones
    for law in ("decentralized", "gpc"):
        errs = [r["max_error"] for r in serial if r["law"] == law and r["tolerance"] > 0]
        ideal = next(r["max_error"] for r in serial if r["law"] == law and r["tolerance"] == 0)
        assert len(set(errs)) == 3 and ideal < min(errs)


def test_a_sweep_file_names_factors_of_the_run_configuration(tmp_path: Path) -> None:
    f = tmp_path / "sweep.toml"
    f.write_text(
        """
[sweep]
laws = ["decentralized", "centralized", "gpc"]
tolerances = [0.0, 0.0005]
seeds = 3
duration = 0.2
faults = [[], ["drop:TPDO1,p=0.01,seed=7"]]

[factors]
"controller.gpc.horizon" = [10, 20]
rig.friction_scale = [1.0, 1.5]

[factors.controller.decentralized]
kp = [2000.0, 3000.0]

[answers]
targets = [2e-4]
fraction = 0.9
"""
    )
    defn = load_definition(f)
    specs = expand(defn)
    per_law = {law: sum(s.law == law for s in specs) for law in defn.laws}
    cell = 2 * 2 * (1 + 3)  # friction × fault sets × (ideal + 3 seeds)
    assert per_law == {"decentralized": 2 * cell, "centralized": cell, "gpc": 2 * cell}  # own table: own law
    assert all(s.periods == 100 for s in specs) and len({s.run_id for s in specs}) == len(specs)
    gpc = next(s for s in specs if s.law == "gpc" and s.seed == 2 and s.faults)
    cfg = gpc.config()
    assert cfg.robot.inaccuracy.seed == 2 and cfg.robot.inaccuracy.tolerance == 0.0005
    assert cfg.gpc.horizon in (10, 20) and cfg.rig.friction_scale in (1.0, 1.5)
    assert defn.targets == (2e-4,) and defn.fraction == 0.9


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('[sweep]\nlaw = ["gpc"]', "unknown key(s) 'law' in [sweep]; valid keys: "),
        ('[factors]\n"controller.gpc.horizn" = [10]', "unknown key(s) 'horizn' in [controller.gpc]"),
        ('[factors]\n"controller.gpc.horizon" = [0]', "controller.gpc.horizon: 0 is outside"),
        ('[factors]\n"robot.inaccuracy.seed" = [1, 2]', "use [sweep] tolerances and seeds"),
        ('[factors]\n"controller.law" = ["gpc"]', "use [sweep] laws"),
        ('[factors]\n"rig.friction_scale" = 1.5', "expected a non-empty list of values"),
        ("[sweep]\ntolerances = [0.05]", "tolerances: expected a non-empty list of numbers in [0, 0.01]"),
        ('[sweep]\nfaults = [["drop:NOPE"]]', "NOPE"),
    ],
)
def test_a_bad_sweep_file_is_refused_naming_the_key(tmp_path: Path, text: str, message: str) -> None:
    f = tmp_path / "sweep.toml"
    f.write_text(text + "\n")
    with pytest.raises(ConfigError, match=None) as err:
        expand(load_definition(f))
    assert message in str(err.value)


def test_bad_sweep_input_on_the_command_line_is_one_line_and_exit_2(tmp_path: Path, capsys) -> None:
    assert main(["sweep", "--tolerance", "0.05", "--out", str(tmp_path / "r.parquet")]) == 2
    assert "outside 0 .. 0.01 m" in capsys.readouterr().err
    f = tmp_path / "sweep.toml"
    f.write_text('[factors]\n"controller.gpc.horizn" = [10]\n')
    assert main(["sweep", str(f), "--out", str(tmp_path / "r.parquet")]) == 2
    err = capsys.readouterr().err
    assert "horizn" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert main(["sweep", "--workers", "2", "--scheduler", "tcp://127.0.0.1:9"]) == 2
    assert "not allowed with argument" in capsys.readouterr().err


def test_friction_scale_changes_the_plant_not_the_firmware_model() -> None:
    from firmware_model.codec import MessageSet
    from redpar_hil.config import deep_merge, packaged_toml
    from redpar_hil.runners.session import build_rig, controller_friction
    from redpar_hil.settings import run_config_from_dict
    from redpar_hil.wire.bus import BusSettings, open_bus

    data = deep_merge(packaged_toml("controllers.toml"), {"rig": {"friction_scale": 1.5}})
    cfg = run_config_from_dict(data, "test").with_law("gpc")
    fr = cfg.robot.friction
    with (
        open_bus(BusSettings("virtual", "friction-scale-test")) as bus,
        build_rig(cfg, bus, MessageSet.load()) as rig,
    ):
        plant = rig.plant.friction
    assert plant.viscous == 1.5 * fr.viscous and plant.coulomb == 1.5 * fr.coulomb
    assert plant.velocity_band == fr.velocity_band
    model = controller_friction(cfg)
    assert (model.viscous, model.coulomb) == (fr.viscous, fr.coulomb)  # what the firmware knows


# ---------------------------------------------------------------------------- same bits as hil_sim
def test_a_sweep_run_is_the_hil_sim_run_bit_for_bit(tmp_path: Path) -> None:
    """The sweep's run of (gpc, ±1 mm, seed 3, 0.1 s) against `hil_sim.py --mode lockstep` with that
    configuration written by hand: every recorded array identical."""
    config = tmp_path / "run.toml"
    config.write_text('[robot.inaccuracy]\ntolerance = 0.001\nseed = 3\n\n[controller]\nlaw = "gpc"\n')
    hil = tmp_path / "hil.npz"
    run = ["run", "--config", str(config), "--mode", "lockstep", "--no-dashboard", "--duration", "0.1"]
    assert main([*run, "--record", str(hil)]) == 0
    keep = tmp_path / "recordings"
    defn = SweepDefinition(
        laws=("gpc",), tolerances=(0.001,), seeds=1, first_seed=3, duration=0.1, recordings=keep
    )
    outcome = run_sweep(replace(defn, out=tmp_path / "runs.parquet"), Engine(workers=1))
    (row,) = outcome.rows
    mine, theirs = np.load(keep / f"{row['run_id']}.npz"), np.load(hil)
    arrays = [k for k in theirs.files if k != "meta"]
    assert arrays and set(arrays) <= set(mine.files)
    for k in arrays:
        assert np.array_equal(mine[k], theirs[k], equal_nan=True), k
    arrays_hil = {k: theirs[k] for k in arrays}
    ends = (arrays_hil["x_true"] - arrays_hil["x_des"])[running_rows(arrays_hil)]
    assert row["max_error"] == pytest.approx(np.hypot(*ends.T).max(), rel=1e-12)  # the row is that run


# ---------------------------------------------------------------------------- a user's own law
PD_FILE = ROOT / "examples" / "laws" / "pd_feedforward.py"


def test_a_users_law_is_a_sweep_law_by_the_names_run_takes(tmp_path: Path, monkeypatch, capsys) -> None:
    """`sweep --law examples/laws/pd_feedforward.py:PDFeedforward` (relative to the working directory,
    as `run` takes it in a file relative to that file): one row per seed, labelled with the law's
    `name`, each the `run` of that configuration (its max error, bit for bit)."""
    monkeypatch.chdir(ROOT)
    out = tmp_path / "F.parquet"
    args = ["sweep", "--law", "examples/laws/pd_feedforward.py:PDFeedforward", "--tolerance", "0.0005"]
    assert main([*args, "--seeds", "2", "--duration", "0.2", "--workers", "1", "--out", str(out)]) == 0
    assert "pd_feedforward" in capsys.readouterr().out
    import pyarrow.parquet as pq

    rows = sorted(pq.read_table(out).to_pylist(), key=lambda r: r["seed"])
    assert [(r["law"], r["tolerance"], r["seed"], r["ended_by"]) for r in rows] == [
        ("pd_feedforward", 0.0005, seed, "completed") for seed in (0, 1)
    ]
    from redpar_hil.runners.run import RunOptions, run
    from redpar_hil.settings import load_run_config

    config = tmp_path / "run.toml"
    config.write_text(
        f'[controller]\nlaw = "{PD_FILE}:PDFeedforward"\n'
        '[robot.inaccuracy]\nmode = "random"\ntolerance = 0.0005\nseed = 1\n'
    )
    cfg = load_run_config(config)
    alone = run(cfg, RunOptions(mode="lockstep", periods=round(0.2 / cfg.robot.period)))
    assert alone.stats.max_error == rows[1]["max_error"] and alone.stats.running_periods == rows[1]["periods"]


def test_a_users_law_by_module_or_in_a_sweep_file_and_its_own_factors(tmp_path: Path, monkeypatch) -> None:
    """module:Class works as in `run`; a sweep file's law file is relative to the sweep file; a
    factor of the law's own table varies only its runs; an unknown name is one line with the valid ones."""
    monkeypatch.syspath_prepend(str(PD_FILE.parent))
    (tmp_path / "laws").mkdir()
    (tmp_path / "laws" / "pd.py").write_text(PD_FILE.read_text())
    f = tmp_path / "sweep.toml"
    f.write_text(
        '[sweep]\nlaws = ["gpc", "laws/pd.py:PDFeedforward", "pd_feedforward:PDFeedforward"]\n'
        'tolerances = [0.0]\n[factors]\n"controller.pd_feedforward.kp" = [2000.0, 3000.0]\n'
    )
    defn = load_definition(f)
    assert defn.laws[1] == f"{tmp_path / 'laws' / 'pd.py'}:PDFeedforward"
    specs = expand(defn)
    assert [(s.law, dict(s.factors).get("controller.pd_feedforward.kp")) for s in specs] == [
        ("gpc", None),
        *[("pd_feedforward", kp) for kp in (2000.0, 3000.0)] * 2,
    ]
    assert len({s.run_id for s in specs}) == 5  # the two specs of one law are two sets of runs
    assert specs[1].config().custom_law.settings.kp == 2000.0
    with pytest.raises(
        ConfigError, match=r"law 'gcp' is not known; did you mean 'gpc'\? valid: decentralized"
    ):
        expand(replace(SMALL, laws=("gcp",)))


# ---------------------------------------------------------------------------- results that survive
def test_an_interrupted_sweep_resumes_without_rerunning_finished_runs(tmp_path: Path, serial) -> None:
    out = tmp_path / "runs.parquet"
    defn = replace(SMALL, out=out)
    seen: list[dict] = []

    def stop_after_three(row: dict) -> None:
        seen.append(row)
        if len(seen) == 3:
            raise KeyboardInterrupt  # what Ctrl-C does in the middle of the sweep

    first = run_sweep(defn, Engine(workers=1), on_row=stop_after_three)
    assert first.interrupted and first.ran == 3 and len(first.rows) == 3
    second = run_sweep(defn, Engine(workers=1))
    assert not second.interrupted and second.skipped == 3 and second.ran == N_SMALL - 3
    kept = {r["run_id"]: r for r in second.rows}
    for r in seen:  # not run again: the same row, down to where and how long it ran
        assert kept[r["run_id"]] == r
    _same_rows(second.rows, serial)
    third = run_sweep(defn, Engine(workers=1))
    assert third.ran == 0 and third.skipped == N_SMALL
    assert not out.with_name(out.name + ".parts").exists()


def test_a_killed_sweep_keeps_its_rows_and_resumes(tmp_path: Path, serial) -> None:
    """SIGKILL (no clean-up at all) in the middle of `redpar-hil sweep`: the parts written so far
    survive, and the next sweep runs only the rest.  The command kills itself once its journal holds
    three parts (each row its own part here): a point in the sweep the test chooses.  Waiting for the
    journal's first 2-s part from outside instead made the outcome the machine's - a fast one
    finished all 8 runs before it."""
    out = tmp_path / "runs.parquet"
    parts = out.with_name(out.name + ".parts")
    args = ["sweep", "--law", "decentralized", "--law", "gpc", "--tolerance", "0", "--tolerance", "0.001"]
    args += ["--seeds", "3", "--duration", "0.1", "--workers", "1", "--out", str(out)]
    command = f"""
import os, signal, sys
from redpar_hil.cli import main
from redpar_hil.reports import sweep_store

sweep_store.FLUSH_SECONDS = 0.0  # every row its own part
add = sweep_store.ResultStore.add

def add_then_die_at_three(self, row):
    add(self, row)
    if len(list(self.parts.glob("*.parquet"))) == 3:
        os.kill(os.getpid(), signal.SIGKILL)

sweep_store.ResultStore.add = add_then_die_at_three
sys.exit(main({args!r}))
"""
    proc = subprocess.run(
        [sys.executable, "-c", command], cwd=tmp_path, capture_output=True, text=True, timeout=300
    )
    import pyarrow.parquet as pq

    survived = [r for f in sorted(parts.glob("*.parquet")) for r in pq.read_table(f).to_pylist()]
    assert proc.returncode == -signal.SIGKILL, proc.stdout + proc.stderr
    assert len(survived) == 3 and not out.exists()
    resumed = run_sweep(replace(SMALL, out=out), Engine(workers=1))
    assert resumed.skipped == len(survived) and resumed.ran == N_SMALL - len(survived)
    kept = {r["run_id"]: r for r in resumed.rows}
    for r in survived:
        assert kept[r["run_id"]] == r
    _same_rows(resumed.rows, serial)


# ---------------------------------------------------------------------------- Dask
def test_a_dask_cluster_gives_the_serial_rows_field_for_field(tmp_path: Path, cluster, serial) -> None:
    outcome = run_sweep(
        replace(SMALL, out=tmp_path / "runs.parquet"), Engine(scheduler=cluster.scheduler_address)
    )
    assert outcome.engine.workers == 2 and not outcome.errors
    assert {r["worker"] for r in outcome.rows}.isdisjoint({r["worker"] for r in serial})  # ran elsewhere
    _same_rows(outcome.rows, serial)


def test_killing_a_dask_worker_mid_sweep_still_gives_every_row_unchanged(
    tmp_path: Path, cluster, serial
) -> None:
    from distributed import Client

    killed: list[int] = []
    with Client(cluster.scheduler_address, set_as_default=False) as watcher:

        def kill_a_busy_worker(row: dict) -> None:
            if killed:
                return
            busy = [w for w, keys in watcher.processing().items() if keys]
            if busy:
                pid = watcher.run(os.getpid, workers=[busy[0]])[busy[0]]
                os.kill(pid, signal.SIGKILL)  # its nanny starts a new one; the run it held is lost
                killed.append(pid)

        outcome = run_sweep(
            replace(SMALL, out=tmp_path / "runs.parquet"),
            Engine(scheduler=cluster.scheduler_address),
            on_row=kill_a_busy_worker,
        )
    assert killed, "no worker was busy after the first row (the sweep ended too soon to test)"
    with pytest.raises(ProcessLookupError):
        os.kill(killed[0], 0)
    assert not outcome.errors and outcome.ran == N_SMALL
    _same_rows(outcome.rows, serial)


# ---------------------------------------------------------------------------- answers
def test_quantiles_are_order_statistics_with_a_binomial_interval() -> None:
    values = [float(v) for v in range(1, 101)]  # 1 … 100
    assert quantile(values, 0.95) == 95.0 and quantile(values, 0.5) == 50.0 and quantile(values, 1.0) == 100.0
    assert quantile([7.0], 0.95) == 7.0
    lo, hi = quantile_interval(values, 0.95, 0.90)
    # independent check: the coverage of [x_(lo), x_(hi)] is P(lo <= B < hi), B ~ Binomial(100, 0.95)
    from scipy.stats import binom

    coverage = binom.cdf(hi - 1, 100, 0.95) - binom.cdf(lo - 1, 100, 0.95)
    assert coverage >= 0.90 and lo < 95 < hi <= 100


def test_the_tolerance_needed_is_where_the_quantile_crosses_the_target() -> None:
    rows = []
    for tol, scale in ((0.0, 0.0), (0.0005, 1.0), (0.001, 2.0)):
        for seed in range(20) if tol else [None]:
            err = 10e-6 + scale * (100e-6 + (seed or 0) * 10e-6)  # p95 = 19th of 20: seed 18
            rows.append(
                {"law": "gpc", "tolerance": tol, "seed": seed, "max_error": err, "ended_by": "completed"}
            )
    (c0, c1, c2) = cells(rows, ["law"], 0.95)
    assert (c0.p, c1.p, c2.p) == (rows[0]["max_error"], rows[1 + 18]["max_error"], rows[21 + 18]["max_error"])
    assert (c0.n, c1.n, c2.n) == (1, 20, 20) and c1.max == rows[20]["max_error"]
    n = needed([c0, c1, c2], 150e-6)
    assert n.bracket == (0.0, 0.0005) and n.tolerance == pytest.approx(0.0005 * 140 / 280, rel=1e-9)
    assert needed([c0, c1, c2], 1e-6).tolerance is None  # even the ideal robot misses it
    assert needed([c0, c1, c2], 1e-3).bracket is None  # met everywhere tested
    slope = np.polyfit([c.tolerance for c in (c0, c1, c2)], [c.p for c in (c0, c1, c2)], 1)[0]
    assert growth([c0, c1, c2]) == pytest.approx(slope, rel=1e-9)
    rows[5]["ended_by"] = "firmware stop: workspace"  # a stopped robot meets no target
    assert cells(rows, ["law"], 0.95)[1].not_completed == 1
