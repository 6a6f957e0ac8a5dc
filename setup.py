"""Build hooks: the repository's run-time data directories (firmware_model.resources.DATA_DIRS,
e.g. dbc/) are copied into the wheel as firmware_model/_data/<dir>/, so that an installed package
finds them while the checkout keeps the one source; and the C firmware (firmware/, through cffi:
firmware/build_ffi.py) is built as the extension firmware_model._firmware_c where a C compiler
exists - an optional extension, so that an install without a compiler succeeds and
``[firmware] implementation = "c"`` is refused there in one line. Everything else is in
pyproject.toml."""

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


def _firmware_extension() -> list:
    """The C firmware's cffi extension (optional: a failed compile skips it), or none without cffi."""
    try:
        import importlib.util

        spec = importlib.util.spec_from_file_location("build_ffi", ROOT / "firmware" / "build_ffi.py")
        if spec is None or spec.loader is None:
            return []
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    except ImportError:  # no cffi: the model only
        return []
    ext = module.builder().distutils_extension(tmpdir="build/cffi")  # paths relative to the checkout
    ext.optional = True
    return [ext]


setup(cmdclass={"build_py": BuildPyWithData}, ext_modules=_firmware_extension())
