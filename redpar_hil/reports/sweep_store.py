"""The results of a sweep: one row per run in one Parquet file, appended as runs finish.

A Parquet file is complete only once its footer is written, so rows are appended through a journal
beside it, ``OUT.parts/``: every few seconds the rows that came in are written as one small Parquet
file there (to a temporary name, then renamed: a part is whole or absent).  An interrupted sweep -
Ctrl-C, a kill, a power cut - loses at most the rows of the last few seconds; the next sweep on the
same file reads ``OUT`` and its parts, and runs only what is missing.  When a sweep ends, ``OUT`` is
rewritten (temporary file, then rename) with every row, and the parts go.  A row is identified by its
``run_id`` (a hash of everything that decides the run); a row present twice (a crash between the
rename and the removal of the parts) is kept once.  One sweep at a time may write a file: a second
one is refused (an advisory lock on ``OUT.lock``, a file left beside it).
"""

from __future__ import annotations

import fcntl
import os
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from ..config import ConfigError
from ..engine import CLUSTER_EXTRA

FLUSH_SECONDS = 2.0  # a part at most every this long ...
FLUSH_ROWS = 500  # ... or when this many rows are waiting


class StoreError(ConfigError):
    """The results file cannot be used (not Parquet, not writable, in use): one line, exit code 2."""


def _pyarrow() -> Any:
    try:
        import pyarrow
        import pyarrow.parquet
    except ImportError:
        raise StoreError(f"sweep results are Parquet files, which need pyarrow: {CLUSTER_EXTRA}") from None
    return pyarrow


class ResultStore:
    """Rows of the sweep in ``path`` (Parquet) and its journal ``path.parts/``; use as a context
    manager (it holds the file's lock and writes the last rows on every exit)."""

    def __init__(self, path: Path, schema: Any):
        self.pa = _pyarrow()
        self.path = Path(path)
        self.parts = self.path.with_name(self.path.name + ".parts")
        self.schema = schema
        self._pending: list[dict[str, Any]] = []
        self._last_flush = time.monotonic()
        self._lock_fd: int | None = None
        self._seq = 0

    # -- lock
    def __enter__(self) -> ResultStore:
        if self.path.is_dir():
            raise StoreError(f"--out {self.path}: it is a directory; name a .parquet file")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path.with_name(self.path.name + ".lock"), os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise StoreError(f"--out {self.path}: cannot write there: {exc.strerror or exc}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise StoreError(f"--out {self.path}: another sweep is writing this file") from None
        self._lock_fd = fd
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self.flush()
        finally:
            if self._lock_fd is not None:
                os.close(self._lock_fd)  # the lock file stays: removing it would race a starting sweep
                self._lock_fd = None

    # -- reading
    def _files(self) -> list[Path]:
        files = [self.path] if self.path.exists() else []
        if self.parts.is_dir():
            files += sorted(self.parts.glob("*.parquet"))
        return files

    def read(self) -> Any:
        """Every row of the file and its journal (each run once), as a pyarrow Table."""
        import pyarrow.parquet as pq

        tables = []
        for f in self._files():
            try:
                tables.append(pq.read_table(f))
            except Exception as exc:  # pyarrow raises its own ArrowInvalid/OSError variety
                if f == self.path:
                    raise StoreError(f"--out {self.path}: not a readable Parquet file ({exc})") from None
                raise StoreError(f"{f}: a damaged part of the sweep journal ({exc}); delete it") from None
        if not tables:
            return self.schema.empty_table()
        table = self.pa.concat_tables(tables, promote_options="permissive")
        return _unique(table)

    def done_ids(self) -> set[str]:
        table = self.read()
        return set(table.column("run_id").to_pylist()) if "run_id" in table.column_names else set()

    # -- writing
    def add(self, row: dict[str, Any]) -> None:
        self._pending.append(row)
        if len(self._pending) >= FLUSH_ROWS or time.monotonic() - self._last_flush >= FLUSH_SECONDS:
            self.flush()

    def flush(self) -> None:
        """The waiting rows as one new part (whole or absent)."""
        self._last_flush = time.monotonic()
        if not self._pending:
            return
        import pyarrow.parquet as pq

        table = self.pa.Table.from_pylist(self._pending, schema=self.schema)
        self.parts.mkdir(parents=True, exist_ok=True)
        self._seq += 1
        name = f"part-{time.time_ns():020d}-{os.getpid()}-{self._seq:06d}"
        tmp = self.parts / f".{name}.tmp"
        pq.write_table(table, tmp)
        os.replace(tmp, self.parts / f"{name}.parquet")
        self._pending.clear()

    def consolidate(self, order: Sequence[str] = ()) -> Any:
        """Rewrite ``path`` with every row (those of ``order``'s run ids first, in that order; rows of
        other sweeps on the same file after them), remove the journal, return the table."""
        import pyarrow.parquet as pq

        self.flush()
        table = self.read()
        if order and table.num_rows:
            ids = table.column("run_id").to_pylist()
            rank = {rid: i for i, rid in enumerate(order)}
            idx = sorted(range(len(ids)), key=lambda i: (rank.get(ids[i], len(rank)), i))
            table = table.take(idx)
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        pq.write_table(table, tmp)
        os.replace(tmp, self.path)
        if self.parts.is_dir():
            for f in self.parts.iterdir():
                f.unlink()
            self.parts.rmdir()
        return table


def _unique(table: Any) -> Any:
    """Each run id once (the first row of it)."""
    if "run_id" not in table.column_names:
        return table
    seen: set[str] = set()
    keep = []
    for i, rid in enumerate(table.column("run_id").to_pylist()):
        if rid not in seen:
            seen.add(rid)
            keep.append(i)
    return table if len(keep) == table.num_rows else table.take(keep)


def rows_of(table: Any, run_ids: Iterable[str] | None = None) -> list[dict[str, Any]]:
    """The table's rows as dicts (only those of ``run_ids`` if given)."""
    rows = table.to_pylist()
    if run_ids is None:
        return rows
    wanted = set(run_ids)
    return [r for r in rows if r.get("run_id") in wanted]


__all__ = ["ResultStore", "StoreError", "rows_of"]
