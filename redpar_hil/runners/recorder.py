"""The run recording: one row per control period, written as a .npz that numpy reads back.

Rows accumulate in plain Python lists (cheap per period); `save()` writes the file atomically
(temporary file, then rename), so an interrupted save never leaves half a file.  The runners call
`save()` on every exit path - normal end, Ctrl-C, a fault stop, an exception in the loop.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from firmware_model.cycle import Mode

# name -> (per-row width or 0 for a scalar, dtype)
COLUMNS: dict[str, tuple[int, Any]] = {
    "t": (0, np.float64),  # s, simulated time of the period's SYNC
    "x_des": (2, np.float64),  # m, desired tool point
    "x_true": (2, np.float64),  # m, the plant's tool point
    "x_est": (2, np.float64),  # m, the controller's view: GPC its estimator, PSD the measured point
    "q_enc": (4, np.float64),  # rad at the arm, as the controller decoded it
    "torque_cmd": (4, np.float64),  # N·m at the arm, as sent
    "s_channel": (4, np.float64),  # N·m, S-channels (zeros for laws without)
    "s_unproductive": (0, np.float64),  # N·m, norm of their unproductive part
    "internal_torque": (0, np.float64),  # N·m, from the true mechanism
    "late": (0, np.bool_),  # real time only: the period started late
    "mode": (0, np.int8),  # controller mode (firmware_model.cycle.Mode)
}


class RecorderError(OSError):
    """The recording cannot be written where it was asked for."""


CAN_LOG_SUFFIXES = (".asc", ".blf", ".csv", ".db", ".log", ".trc")
"""CAN log formats python-can writes and reads back (can.Logger / can.LogReader)."""


def check_writable(path: str | Path, what: str = "record to") -> Path:
    """Fail before the run, not after it, if the file cannot be written."""
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if p.is_dir():
        raise RecorderError(f"cannot {what} {p}: it is a directory")
    if not parent.is_dir():
        raise RecorderError(f"cannot {what} {p}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise RecorderError(f"cannot {what} {p}: directory {parent} is not writable")
    if p.exists() and not os.access(p, os.W_OK):
        raise RecorderError(f"cannot {what} {p}: the file exists and is not writable")
    return p


def check_outputs(record: Path | None, can_log: Path | None) -> None:
    """The run's output files, refused before anything runs (RecorderError, one line): the one check
    of every role (`all`, controller, rig, split)."""
    if record is not None:
        check_writable(record, "record to")
    if can_log is not None:
        check_writable(can_log, "log CAN frames to")
        if can_log.suffix.lower() not in CAN_LOG_SUFFIXES:
            raise RecorderError(
                f"cannot log CAN frames to {can_log}: unknown format {can_log.suffix!r}; "
                f"use one of {', '.join(CAN_LOG_SUFFIXES)}"
            )


class Recorder:
    """Collects rows; `save()` writes them with the run's metadata."""

    def __init__(self, path: str | Path, meta: dict[str, Any]):
        self.path = check_writable(path)
        self.meta = meta
        self.rows: dict[str, list[Any]] = {name: [] for name in COLUMNS}

    def add(self, **values: Any) -> None:
        """One period's row; every column must be given."""
        rows = self.rows
        for name in COLUMNS:
            rows[name].append(values[name])

    def __len__(self) -> int:
        return len(self.rows["t"])

    def arrays(self) -> dict[str, np.ndarray]:
        out = {}
        for name, (width, dtype) in COLUMNS.items():
            data = self.rows[name]
            shape = (len(data), width) if width else (len(data),)
            out[name] = np.asarray(data, dtype=dtype).reshape(shape)
        return out

    def save(self, **extra_meta: Any) -> Path:
        """Write the .npz (atomically). Safe to call more than once; the last call wins."""
        meta = {**self.meta, **extra_meta}
        arrays = self.arrays()
        fd, tmp = tempfile.mkstemp(suffix=".npz", dir=self.path.parent or ".")
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, meta=np.array(json.dumps(meta, default=str)), **arrays)
            os.chmod(tmp, _new_file_mode())  # mkstemp makes it 0600; the other outputs get the umask's
            os.replace(tmp, self.path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return self.path


def _new_file_mode() -> int:
    """The permissions a newly created file gets here (0666 less the umask), as open() gives them."""
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


def running_rows(arrays: dict[str, np.ndarray]) -> np.ndarray:
    """The rows of a recording in which the firmware ran its law (mode RUNNING)."""
    return arrays["mode"] == int(Mode.RUNNING)


# columns renamed since: a recording made before reads back under today's names
_RENAMED = {"i_channel": "s_channel", "i_unproductive": "s_unproductive"}


def load_recording(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read a recording back: (columns, meta)."""
    with np.load(path, allow_pickle=False) as data:
        arrays = {_RENAMED.get(k, k): data[k] for k in data.files if k != "meta"}
        meta = json.loads(str(data["meta"]))
    return arrays, meta
