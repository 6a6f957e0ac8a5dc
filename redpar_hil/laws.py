"""A user's own control law, found by name: ``law = "package.module:ClassName"`` in the run file, or
an entry point of the group ``redpar_hil.laws`` (``name = "package.module:ClassName"``) of an
installed package (docs/LAWS.md).

The class is checked before anything runs: a ``name`` (an identifier, not a shipped law's, which
names its TOML table ``[controller.NAME]`` and its row in `compare`), a ``Settings`` dataclass whose
typed fields are the table's keys, ``n_tuning_parameters``, ``uses_estimate``, ``reset`` and
``step``.  The table is validated like the shipped ones: unknown keys refused naming the valid
ones, each value checked against its field's type, then the dataclass's own ``__post_init__``.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
import importlib.util
import math
import re
import sys
import typing
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from types import ModuleType
from typing import Any

from .config import ConfigError, Table

ENTRY_POINT_GROUP = "redpar_hil.laws"
SHIPPED = ("decentralized", "centralized", "gpc")
_RESERVED = (*SHIPPED, "decentralized_no_projection")


@dataclass(frozen=True)
class CustomLaw:
    """A user law resolved from the configuration: the spec it was named by, its class, its settings."""

    spec: str  # as the run file gave it: "pkg.mod:Class" or an entry-point name
    name: str  # the class's `name`: its TOML table and its label in tables and recordings
    factory: type  # called as factory(LawContext, settings)
    settings: Any  # an instance of factory.Settings
    n_tuning_parameters: int


def entry_point_laws() -> dict[str, metadata.EntryPoint]:
    """The laws installed packages register under the ``redpar_hil.laws`` group, by name."""
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def law_class(spec: str, where: str, base_dir: Path | None = None) -> type:
    """The class a law spec names; ConfigError (one line, with the valid choices) if none.

    ``file.py:Class`` loads a file (relative to ``base_dir``, the run file's folder), ``pkg.mod:Class``
    imports a module, a bare name is an entry point of ``redpar_hil.laws``."""
    module_name, _, attr = spec.partition(":")
    if attr and module_name.endswith(".py"):
        path = Path(module_name)
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        return _checked_class(_attribute(_load_file(path, spec, where), attr, spec, where), spec, where)
    if ":" in spec:
        module_name, _, attr = spec.partition(":")
        try:
            module = importlib.import_module(module_name)
        except ImportError as exc:
            raise ConfigError(
                f"{where}: law {spec!r}: cannot import module {module_name!r} ({exc}); is its package "
                "installed or on PYTHONPATH?"
            ) from None
        return _checked_class(_attribute(module, attr, spec, where), spec, where)
    found = entry_point_laws()
    if spec in found:
        try:
            obj = found[spec].load()
        except Exception as exc:  # a broken plug-in is the user's input, not our internal error
            raise ConfigError(
                f"{where}: law {spec!r}: loading entry point {found[spec].value!r}: {exc}"
            ) from None
        return _checked_class(obj, spec, where)
    choices = [*SHIPPED, *sorted(found)]
    close = difflib.get_close_matches(spec, choices, n=1)
    hint = f"did you mean {close[0]!r}? " if close else ""
    raise ConfigError(
        f"{where}: law {spec!r} is not known; {hint}valid: {', '.join(map(repr, choices))}, or "
        '"package.module:ClassName" (docs/LAWS.md)'
    )


def _load_file(path: Path, spec: str, where: str) -> ModuleType:
    """A law module loaded from its file, registered in sys.modules under a name of its own (the
    dataclass machinery and pickling look classes up there)."""
    if not path.is_file():
        raise ConfigError(f"{where}: law {spec!r}: no such file {str(path)!r}")
    resolved = path.resolve()
    name = "redpar_hil_user_law_" + re.sub(r"\W", "_", str(resolved.with_suffix("")))
    if name in sys.modules:
        return sys.modules[name]
    loader_spec = importlib.util.spec_from_file_location(name, resolved)
    assert loader_spec is not None and loader_spec.loader is not None
    module = importlib.util.module_from_spec(loader_spec)
    sys.modules[name] = module
    try:
        loader_spec.loader.exec_module(module)
    except Exception as exc:  # the user's file: report it as their input
        del sys.modules[name]
        raise ConfigError(
            f"{where}: law {spec!r}: {path} failed to load: {type(exc).__name__}: {exc}"
        ) from None
    return module


def _attribute(module: ModuleType, attr: str, spec: str, where: str) -> Any:
    obj: Any = module
    for part in attr.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            raise ConfigError(f"{where}: law {spec!r}: {module.__name__!r} has no {attr!r}")
    return obj


def _checked_class(obj: Any, spec: str, where: str) -> type:
    if not isinstance(obj, type):
        raise ConfigError(f"{where}: law {spec!r} is not a class (got {type(obj).__name__})")
    missing = [
        a
        for a in ("name", "Settings", "n_tuning_parameters", "uses_estimate", "reset", "step")
        if not hasattr(obj, a)
    ]
    if missing:
        raise ConfigError(
            f"{where}: law {spec!r} lacks {', '.join(missing)} (a ControlLaw class: docs/LAWS.md)"
        )
    name = obj.name
    if not isinstance(name, str) or not name.isidentifier():
        raise ConfigError(f"{where}: law {spec!r}: name must be an identifier string, got {name!r}")
    if name in _RESERVED:
        raise ConfigError(f"{where}: law {spec!r}: name {name!r} is a shipped law's; choose another")
    if not dataclasses.is_dataclass(obj.Settings):
        raise ConfigError(f"{where}: law {spec!r}: Settings must be a dataclass")
    return obj


def settings_from_table(settings_class: type, t: Table) -> Any:
    """The ``Settings`` dataclass filled from a TOML table: typed, unknown keys refused."""
    hints = typing.get_type_hints(settings_class)
    values: dict[str, Any] = {}
    for f in dataclasses.fields(settings_class):
        if not f.init:
            continue
        has_default = f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        if not t.has(f.name):
            if not has_default:
                t.value(f.name)  # raises "missing (required)"
            t.value(f.name, None)  # counted as a valid key
            continue
        values[f.name] = _typed(t, f.name, hints.get(f.name, Any))
    t.finish()
    try:
        return settings_class(**values)
    except (ValueError, TypeError) as exc:  # the dataclass's own checks (__post_init__)
        raise ConfigError(f"{t._source}: [{t._path}]: {exc}") from None


def _typed(t: Table, key: str, hint: Any) -> Any:
    if hint is bool:
        return t.boolean(key)
    if hint is int:
        return t.number(key, integer=True)
    if hint is float:
        v = t.number(key)
        if not math.isfinite(v):
            raise t.error(key, f"expected a finite number, got {v!r}")
        return v
    if hint is str:
        v = t.value(key)
        if not isinstance(v, str):
            raise t.error(key, f"expected a string, got {v!r}")
        return v
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (tuple, list) and args and args[0] in (float, int):
        v = t.value(key)
        if not isinstance(v, list) or not all(
            isinstance(e, int | float) and not isinstance(e, bool) for e in v
        ):
            raise t.error(key, f"expected a list of numbers, got {v!r}")
        if origin is tuple and len(args) > 1 and args[1] is not Ellipsis and len(v) != len(args):
            raise t.error(key, f"expected a list of {len(args)} numbers, got {v!r}")
        return origin(args[0](e) for e in v)
    return t.value(key)  # any other annotation: the TOML value as it is


def custom_law(spec: str, controller: Table, base_dir: Path | None = None) -> CustomLaw:
    """Resolve ``spec`` and read its ``[controller.NAME]`` table (absent: the Settings' defaults)."""
    where = controller.error("law", "").args[0].rstrip(": ")
    cls = law_class(spec, where, base_dir)
    table = controller.table(cls.name, required=False)
    settings = settings_from_table(cls.Settings, table)
    n = cls.n_tuning_parameters
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ConfigError(f"{where}: law {spec!r}: n_tuning_parameters must be an int >= 0, got {n!r}")
    return CustomLaw(spec, cls.name, cls, settings, n)
