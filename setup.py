"""Build hook: the repository's run-time data directories (firmware_model.resources.DATA_DIRS,
e.g. dbc/) are copied into the wheel as firmware_model/_data/<dir>/, so that an installed package
finds them while the checkout keeps the one source. Everything else is in pyproject.toml."""

from __future__ import annotations

import ast
import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent


def _data_dirs() -> tuple[tuple[str, ...], str]:
    """DATA_DIRS and PACKAGED as firmware_model/resources.py defines them (read, not imported)."""
    tree = ast.parse((ROOT / "firmware_model" / "resources.py").read_text(encoding="utf-8"))
    values = {}
    for node in tree.body:
        if isinstance(node, ast.AnnAssign | ast.Assign):
            target = node.target if isinstance(node, ast.AnnAssign) else node.targets[0]
            if isinstance(target, ast.Name) and target.id in ("DATA_DIRS", "PACKAGED"):
                values[target.id] = ast.literal_eval(node.value)
    return values["DATA_DIRS"], values["PACKAGED"]


class BuildPyWithData(build_py):
    """build_py, plus a copy of each data directory into the built firmware_model package."""

    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):  # an editable install reads the checkout itself
            return
        dirs, packaged = _data_dirs()
        for name in dirs:
            src = ROOT / name
            if not src.is_dir():
                raise FileNotFoundError(f"data directory {src} (in resources.DATA_DIRS) is missing")
            dst = Path(self.build_lib) / "firmware_model" / packaged / name
            if dst.exists():
                shutil.rmtree(dst)
            shutil.copytree(src, dst, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))


setup(cmdclass={"build_py": BuildPyWithData})
