"""Data files the code reads at run time, from one source: a top-level directory of the repository
(``dbc/``; an ``eds/`` may follow), found wherever the code runs.

- From an installed wheel: ``setup.py`` copies each directory of :data:`DATA_DIRS` into the
  package as ``firmware_model/_data/<dir>/`` when it builds the wheel, so the files travel with
  the code (no copy is kept in the repository: ``_data`` exists only inside a built package).
- From a checkout (or an editable install, which runs the checkout's code): ``<repo>/<dir>/``.

To ship another directory, add its name to :data:`DATA_DIRS` and a ``graft`` line to MANIFEST.in
(for the sdist); read its files with :func:`data_file`.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["DATA_DIRS", "PACKAGED", "data_file"]

#: The repository's top-level directories that are read at run time and packaged into the wheel.
DATA_DIRS: tuple[str, ...] = ("dbc",)
#: Where inside this package a built wheel carries them.
PACKAGED = "_data"

_HERE = Path(__file__).resolve().parent


def data_file(directory: str, name: str) -> Path:
    """``<directory>/<name>``: the packaged copy in an installed wheel, else the checkout's file."""
    if directory not in DATA_DIRS:
        raise ValueError(f"{directory!r} is not a packaged data directory ({', '.join(DATA_DIRS)})")
    packaged = _HERE / PACKAGED / directory / name
    if packaged.is_file():
        return packaged
    return _HERE.parent / directory / name
