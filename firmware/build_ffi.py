"""cffi's build of the C firmware for the host: the sources of this directory, unchanged, as the
extension module ``firmware_model._firmware_c`` (API mode: the compiler checks the declarations).

The declarations cffi needs are the two public headers themselves, with the preprocessor lines the
cffi parser does not take turned into its forms (a numeric ``#define`` into ``#define NAME ...`` and
its value into the array sizes).  The C is compiled as the target compiles it: C99, no fused
multiply-add (``-ffp-contract=off``), no fast math, x86-64's SSE2 (never x87), so that the host
build computes what the model and the Cortex-M4 build compute.

Used by setup.py (the ordinary install builds it where a C compiler exists) and by
``python firmware/build_ffi.py`` (the Makefile's ``make firmware``: a rebuild in place).
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

from cffi import FFI

HERE = Path(__file__).resolve().parent
MODULE = "firmware_model._firmware_c"
HEADERS = ("fw_math.h", "fw_config.h", "fw_firmware.h", "fw_internal.h")  # the stages too: tests
# the flags that make the host's floating point the target's (see the module docstring)
CFLAGS = ["-std=c99", "-O2", "-ffp-contract=off", "-fno-fast-math", "-fexcess-precision=standard"]


def sources() -> list[Path]:
    """The firmware's C sources (every .c here)."""
    return sorted(HERE.glob("*.c"))


def source_hash() -> str:
    """SHA-256 of the firmware's sources and headers: the binding refuses a build of other sources."""
    digest = hashlib.sha256()
    for path in sorted([*HERE.glob("*.c"), *HERE.glob("*.h")]):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def cdef_text() -> str:
    """The public headers as cffi declarations."""
    text = "\n".join((HERE / h).read_text(encoding="utf-8") for h in HEADERS)
    text = re.sub(r"/\*.*?\*/", " ", text, flags=re.S)
    values: dict[str, str] = {}
    lines = []
    for line in text.splitlines():
        m = re.match(r"\s*#\s*define\s+(\w+)\s+(0x[0-9A-Fa-f]+|\d+)u?\s*$", line)
        if m:
            values[m.group(1)] = m.group(2)
            lines.append(f"#define {m.group(1)} ...")
        elif not line.lstrip().startswith("#"):
            lines.append(line)
    body = "\n".join(lines)

    def size(match: re.Match[str]) -> str:  # an array size: the values themselves, multiplied out
        expr = re.sub(r"\b[A-Z_][A-Z0-9_]*\b", lambda m: str(int(values[m.group(0)], 0)), match.group(1))
        product = 1
        for factor in expr.split("*"):
            product *= int(factor)
        return f"[{product}]"

    body = re.sub(r"\[([A-Z0-9_ *]+)\]", size, body)
    return body + "\nextern const char fw_source_hash[];\n"


def builder(absolute: bool = False) -> FFI:
    """The cffi build; paths relative to the checkout (setup.py's rule), or absolute (ffi.compile)."""
    ffi = FFI()
    ffi.cdef(cdef_text())
    where = str(HERE) if absolute else "firmware"
    ffi.set_source(
        MODULE,
        f'#include "fw_internal.h"\n#include "fw_math.h"\nconst char fw_source_hash[] = "{source_hash()}";\n',
        sources=[f"{where}/{p.name}" for p in sources()],
        include_dirs=[where],
        extra_compile_args=CFLAGS,
        libraries=["m"],
    )
    return ffi


if __name__ == "__main__":  # `make firmware`: build in build/cffi, then next to the package's sources
    import shutil

    built = Path(builder(absolute=True).compile(tmpdir=str(HERE.parent / "build" / "cffi")))
    target = HERE.parent / "firmware_model" / built.name
    partial = target.with_name(target.name + ".partial")
    shutil.copy2(built, partial)
    partial.replace(target)  # a new file, not rewritten in place: a run that has the old one loaded goes on
    print(f"built {target}")
