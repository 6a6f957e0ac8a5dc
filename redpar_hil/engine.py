"""One engine for many independent lockstep runs: a ``concurrent.futures`` executor, local or on Dask.

`compare`, `tolerance`, `tune` and `sweep` hand their runs to :func:`imap_unordered` (results as
they finish) or :func:`map_ordered` (all results, in the order asked).  Three back-ends, one
interface (``Executor.submit`` → ``Future``):

- **serial** (``workers=1``): in this process, no pool (the reference for "the same bits").
- **local** (the default): a ``ProcessPoolExecutor`` of ``workers`` processes, one per core by
  default; embedded, nothing to start.
- **dask** (``scheduler="tcp://HOST:PORT"``): ``distributed.Client(...).get_executor()`` on a
  running cluster (`dask scheduler`, and `dask worker` on every machine with the same install of
  redpar-hil; docs/SWEEP.md).  Needs the ``cluster`` extra.

A worker that dies costs only the runs it held.  A local pool breaks as a whole when one of its
processes dies (``BrokenProcessPool``): the runs not finished yet go to a new pool.  A Dask scheduler
reschedules a dead worker's tasks itself and gives a task up after
``distributed.scheduler.allowed-failures`` deaths (``KilledWorker``); such a run is submitted again
here.  Either way, after ``Engine.retries`` such losses in a row without a run finishing the engine
stops (``WorkersDied``): something kills every worker.  A run that *raises* is that run's outcome
(``Outcome.error``) and is not retried: it would raise again.
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Executor, Future, ProcessPoolExecutor, as_completed, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    Task,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.text import Text

from .argtypes import at_least
from .config import ConfigError

R = TypeVar("R")

CLUSTER_EXTRA = "pip install 'redpar-hil[cluster]'"
CONNECT_TIMEOUT = 10.0  # s to reach a Dask scheduler
WORKER_WAIT = 30.0  # s to wait for the first worker of a Dask cluster


class EngineSetupError(ConfigError):
    """The engine cannot start as asked (Dask missing, scheduler unreachable, no workers, another
    install on the workers): one line, exit code 2."""


class WorkersDied(RuntimeError):
    """The workers keep dying (``Engine.retries`` losses in a row with no run finished)."""


@dataclass(frozen=True)
class Engine:
    """Where runs go: ``workers`` local processes (1: this process), or the Dask cluster at
    ``scheduler``."""

    workers: int | None = None  # None: one per core
    scheduler: str | None = None  # tcp://HOST:PORT of a running `dask scheduler`
    retries: int = 3  # worker losses in a row (no run finished in between) before giving up
    connect_timeout: float = CONNECT_TIMEOUT  # s to reach the scheduler and find a worker there

    def __post_init__(self) -> None:
        if self.workers is not None and self.workers < 1:
            raise EngineSetupError(f"workers must be >= 1, got {self.workers}")
        if self.scheduler is not None and self.workers is not None:
            raise EngineSetupError(
                "give either the local worker count or a Dask scheduler, not both (the cluster's "
                "workers are started with `dask worker`)"
            )

    @property
    def local_workers(self) -> int:
        return self.workers or os.cpu_count() or 1

    @property
    def kind(self) -> str:
        if self.scheduler:
            return "dask"
        return "serial" if self.local_workers == 1 else "local"

    def describe(self) -> str:
        if self.scheduler:
            return f"the Dask cluster at {self.scheduler}"
        n = self.local_workers
        return "this process (serial)" if n == 1 else f"a local pool of {n} processes"


@dataclass(frozen=True)
class Outcome(Generic[R]):
    """One finished run: its index in the arguments, and its value or the exception it raised."""

    index: int
    value: R | None = None
    error: BaseException | None = None


@dataclass
class EngineStats:
    """What the engine had to do besides running (for reports and tests)."""

    submitted: int = 0
    lost: int = 0  # runs resubmitted because the worker holding them died
    pool_restarts: int = 0  # local pools replaced after one of their processes died
    workers: int = 0  # workers the back-end had at the start
    notes: list[str] = field(default_factory=list)


def imap_unordered(
    fn: Callable[..., R],
    arguments: Sequence[tuple[Any, ...]],
    engine: Engine | None = None,
    stats: EngineStats | None = None,
) -> Iterator[Outcome[R]]:
    """``fn(*a)`` for every ``a`` of ``arguments`` on the engine, each outcome as it finishes.

    ``fn`` and the arguments must be picklable (a module-level function) for the pools.  Closing the
    iterator early (an exception or Ctrl-C in the caller) cancels what has not run and stops the
    local worker processes."""
    engine = engine or Engine()
    stats = stats if stats is not None else EngineStats()
    if not arguments:
        return
    if engine.kind == "serial":
        stats.workers = 1
        for i, a in enumerate(arguments):
            stats.submitted += 1
            try:
                value = fn(*a)
            except Exception as exc:
                yield Outcome(i, error=exc)
            else:
                yield Outcome(i, value)
    elif engine.kind == "local":
        yield from _local(fn, arguments, engine, stats)
    else:
        yield from _dask(fn, arguments, engine, stats)


def map_ordered(
    fn: Callable[..., R],
    arguments: Sequence[tuple[Any, ...]],
    engine: Engine | None = None,
    label: str = "runs",
    console: Console | None = None,
) -> list[R]:
    """All results of ``fn(*a)`` in the order of ``arguments``, with a progress bar; the first
    exception a run raised is raised here."""
    results: dict[int, R] = {}
    with run_progress(console) as progress:
        task = progress.add_task(label, total=len(arguments))
        for out in imap_unordered(fn, arguments, engine):
            if out.error is not None:
                raise out.error
            results[out.index] = out.value  # type: ignore[assignment]
            progress.advance(task)
    return [results[i] for i in range(len(arguments))]


# ---------------------------------------------------------------------------- local pool
def _ignore_sigint() -> None:
    """Pool workers leave Ctrl-C to the parent, which cancels the sweep and stops them."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _local(
    fn: Callable[..., R], arguments: Sequence[tuple[Any, ...]], engine: Engine, stats: EngineStats
) -> Iterator[Outcome[R]]:
    pending = set(range(len(arguments)))
    losses = 0
    stats.workers = engine.local_workers
    while pending:
        pool = ProcessPoolExecutor(
            max_workers=min(engine.local_workers, len(pending)), initializer=_ignore_sigint
        )
        finished = False
        try:
            futures: dict[Future[R], int] = {}
            broken = 0
            try:
                for i in sorted(pending):
                    futures[pool.submit(fn, *arguments[i])] = i
            except BrokenProcessPool:  # a worker died while the runs were being handed out
                broken += 1
            stats.submitted += len(futures)
            for fut in as_completed(futures):
                i = futures[fut]
                exc = fut.exception()
                if isinstance(exc, BrokenProcessPool):
                    broken += 1  # a worker died: this run and every other unfinished one is lost
                    continue
                pending.discard(i)
                losses = 0
                yield Outcome(i, fut.result() if exc is None else None, exc)
            finished = True
        finally:
            _stop_pool(pool, wait_for_workers=finished)
        if broken:
            stats.lost += len(pending)
            stats.pool_restarts += 1
            losses += 1
            stats.notes.append(
                f"a worker process died: its pool's {len(pending)} unfinished runs resubmitted"
            )
            if losses > engine.retries:
                raise WorkersDied(
                    f"the local worker processes died {losses} times in a row with no run finishing "
                    "(out of memory? killed?)"
                )


def _stop_pool(pool: ProcessPoolExecutor, wait_for_workers: bool) -> None:
    """Shut a pool down; when the caller stopped early, cancel what is queued and end the workers
    (a run in flight would otherwise hold the interrupted command until it is done)."""
    if wait_for_workers:
        pool.shutdown(wait=True)
        return
    processes = list((getattr(pool, "_processes", None) or {}).values())  # CPython's executor keeps them
    pool.shutdown(wait=False, cancel_futures=True)
    for p in processes:
        if p.is_alive():
            p.kill()  # not SIGTERM: a run takes that as "stop at the next period" and would finish
    for p in processes:
        p.join(timeout=5)


# ---------------------------------------------------------------------------- Dask
def _probe() -> tuple[str, str]:
    """Which redpar-hil a Dask worker runs (it must be this one)."""
    from . import __version__

    return __version__, os.path.dirname(os.path.abspath(__file__))


@contextmanager
def dask_client(scheduler: str, timeout: float = CONNECT_TIMEOUT) -> Iterator[Any]:
    """A client of the cluster at ``scheduler``, checked: reachable, with workers, and every worker
    running this version of redpar-hil (the runs are this code; another install gives other bits)."""
    try:
        from distributed import Client
    except ImportError:
        raise EngineSetupError(f"--scheduler needs Dask: {CLUSTER_EXTRA}") from None
    from . import __version__

    try:
        client = Client(scheduler, timeout=timeout, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise EngineSetupError(
            f"cannot reach the Dask scheduler at {scheduler}: {exc}; start one with `dask scheduler` "
            "(docs/SWEEP.md)"
        ) from None
    try:
        try:
            client.wait_for_workers(1, timeout=WORKER_WAIT)
        except TimeoutError:
            raise EngineSetupError(
                f"the Dask scheduler at {scheduler} has no workers after {WORKER_WAIT:g} s; start "
                f"some with `dask worker {scheduler} --nthreads 1`"
            ) from None
        try:
            versions = client.run(_probe)
        except Exception as exc:
            raise EngineSetupError(
                f"the Dask workers at {scheduler} cannot run redpar-hil ({type(exc).__name__}: {exc}); "
                "install the same redpar-hil on every worker machine"
            ) from None
        other = {w: v for w, v in versions.items() if v[0] != __version__}
        if other:
            worker, (version, where) = next(iter(other.items()))
            raise EngineSetupError(
                f"Dask worker {worker} runs redpar-hil {version} ({where}), this client {__version__}: "
                "install the same redpar-hil on every worker machine"
            )
        yield client
    finally:
        client.close()


def _dask(
    fn: Callable[..., R], arguments: Sequence[tuple[Any, ...]], engine: Engine, stats: EngineStats
) -> Iterator[Outcome[R]]:
    from distributed.scheduler import KilledWorker

    assert engine.scheduler is not None
    with dask_client(engine.scheduler, engine.connect_timeout) as client:
        stats.workers = len(client.scheduler_info().get("workers", {}))
        executor: Executor = client.get_executor(pure=False)  # pure=False: a resubmission is a new task
        futures: dict[Future[R], int] = {}
        losses = 0
        try:
            for i, a in enumerate(arguments):
                futures[executor.submit(fn, *a)] = i
            stats.submitted += len(futures)
            while futures:
                done, _ = wait(futures, return_when=FIRST_COMPLETED)
                for fut in done:
                    i = futures.pop(fut)
                    if fut.cancelled():  # the client lost the scheduler (or it cancelled our tasks)
                        raise WorkersDied(f"lost the Dask scheduler at {engine.scheduler}: runs cancelled")
                    exc = fut.exception()
                    if isinstance(exc, KilledWorker):
                        stats.lost += 1
                        losses += 1
                        stats.notes.append(f"run {i}: its workers died {exc}; resubmitted")
                        if losses > engine.retries:
                            raise WorkersDied(
                                f"Dask workers died under {losses} runs in a row ({exc}); see the worker logs"
                            )
                        futures[executor.submit(fn, *arguments[i])] = i
                        stats.submitted += 1
                        continue
                    losses = 0
                    yield Outcome(i, fut.result() if exc is None else None, exc)
        finally:
            if futures:  # stopped early: nothing more runs on the cluster for us
                client.cancel([f for f in futures if not f.done()], force=True)
                for f in futures:
                    f.cancel()
                time.sleep(0)  # let the cancellations go out before the client closes


# ---------------------------------------------------------------------------- progress
class RateColumn(ProgressColumn):
    """Runs per second (rich's own estimate over the last 30 s)."""

    def render(self, task: Task) -> Text:
        speed = task.finished_speed or task.speed
        return Text("-- runs/s" if speed is None else f"{speed:.2f} runs/s", style="progress.data.speed")


def run_progress(console: Console | None = None, transient: bool = True) -> Progress:
    """A progress bar for runs: count, runs/s, elapsed and ETA."""
    return Progress(
        TextColumn("[progress.description]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        RateColumn(),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
        console=console,
        transient=transient,
    )


# ---------------------------------------------------------------------------- CLI
def add_engine_options(p: Any) -> None:
    """--workers N | --scheduler tcp://HOST:PORT, for every command that runs many runs."""
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--workers",
        type=_positive_int,
        metavar="N",
        help="local worker processes (default: one per core; 1 runs in this process)",
    )
    g.add_argument(
        "--scheduler",
        metavar="tcp://HOST:PORT",
        help=f"run on the Dask cluster of this scheduler instead (the 'cluster' extra: {CLUSTER_EXTRA}; "
        "docs/SWEEP.md)",
    )


def engine_from_args(args: Any) -> Engine:
    return Engine(workers=getattr(args, "workers", None), scheduler=getattr(args, "scheduler", None))


_positive_int = at_least(1)


__all__ = [
    "Engine",
    "EngineSetupError",
    "EngineStats",
    "Outcome",
    "WorkersDied",
    "add_engine_options",
    "engine_from_args",
    "imap_unordered",
    "map_ordered",
    "run_progress",
]
