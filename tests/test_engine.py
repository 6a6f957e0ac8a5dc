"""The run engine (redpar_hil.engine): serial, local pool and the worker that dies (issue 16).

The Dask back-end is exercised with real sweeps in tests/test_sweep.py; here the functions are small
stand-ins for a run (they sleep rather than compute, so the machine's two cores stay free)."""

from __future__ import annotations

import os
import re
import signal
import time

import pytest

from redpar_hil.engine import (
    Engine,
    EngineSetupError,
    EngineStats,
    WorkersDied,
    imap_unordered,
    map_ordered,
)


def square_after(x: int, delay: float = 0.0) -> tuple[int, int]:
    time.sleep(delay)
    return x * x, os.getpid()


def fails_on_three(x: int) -> int:
    if x == 3:
        raise ValueError("three")
    return x


def dies(x: int) -> int:
    os.kill(os.getpid(), signal.SIGKILL)
    return x  # pragma: no cover


@pytest.mark.parametrize("workers", [1, 2])
def test_results_come_back_in_the_order_asked(workers: int) -> None:
    args = [(i,) for i in range(7)]
    out = map_ordered(square_after, args, Engine(workers=workers))
    assert [v for v, _ in out] == [i * i for i in range(7)]
    pids = {pid for _, pid in out}
    assert (pids == {os.getpid()}) == (workers == 1)  # serial: this process; a pool: others


def test_a_run_that_raises_is_its_outcome_and_the_others_still_run() -> None:
    outcomes = list(imap_unordered(fails_on_three, [(i,) for i in range(6)], Engine(workers=2)))
    assert sorted(o.index for o in outcomes) == list(range(6))
    errors = {o.index: o.error for o in outcomes if o.error is not None}
    assert list(errors) == [3] and isinstance(errors[3], ValueError)
    assert {o.index: o.value for o in outcomes if o.error is None} == {i: i for i in range(6) if i != 3}
    with pytest.raises(ValueError, match="three"):
        map_ordered(fails_on_three, [(i,) for i in range(6)], Engine(workers=1))


def test_a_local_worker_killed_mid_run_costs_only_the_unfinished_runs() -> None:
    stats = EngineStats()
    args = [(i, 0.15) for i in range(8)]
    got: dict[int, int] = {}
    killed = None
    for out in imap_unordered(square_after, args, Engine(workers=2), stats):
        assert out.error is None, out.error
        value, pid = out.value
        got[out.index] = value
        if killed is None:  # that worker is on its next run by now: kill it in the middle of it
            killed = pid
            os.kill(pid, signal.SIGKILL)
    assert got == {i: i * i for i in range(8)}
    assert stats.pool_restarts >= 1 and stats.lost >= 1
    assert stats.submitted == 8 + stats.lost
    with pytest.raises(ProcessLookupError):
        os.kill(killed, 0)


def test_workers_that_always_die_stop_the_engine() -> None:
    stats = EngineStats()
    with pytest.raises(WorkersDied, match="died 3 times in a row"):
        list(imap_unordered(dies, [(i,) for i in range(3)], Engine(workers=2, retries=2), stats))
    assert stats.pool_restarts == 3


def test_engine_settings_are_checked() -> None:
    with pytest.raises(EngineSetupError, match="workers must be >= 1"):
        Engine(workers=0)
    with pytest.raises(EngineSetupError, match="not both"):
        Engine(workers=2, scheduler="tcp://127.0.0.1:8786")
    assert Engine(workers=1).kind == "serial" and Engine(workers=3).kind == "local"
    assert Engine(scheduler="tcp://127.0.0.1:8786").kind == "dask"


def test_an_unreachable_scheduler_is_one_clear_error() -> None:
    pytest.importorskip("distributed")
    engine = Engine(scheduler="tcp://127.0.0.1:9", connect_timeout=1.0)  # port 9 (discard): nobody
    with pytest.raises(
        EngineSetupError, match=re.escape("cannot reach the Dask scheduler at tcp://127.0.0.1:9")
    ):
        list(imap_unordered(square_after, [(1,)], engine))
