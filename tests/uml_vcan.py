"""Run a command inside User-Mode Linux with a virtual CAN interface vcan0: a real kernel CAN stack
(SocketCAN) on a host whose own kernel has none.

Debian's ``user-mode-linux`` package is a Linux kernel (6.1, with the ``can``, ``can-raw``,
``can-dev`` and ``vcan`` modules) that runs as an ordinary process.  It boots with the host's root
directory as its file system (hostfs), so the command sees the same files - the checkout, its
``.venv``, /tmp - and runs as root inside; ``kmod`` loads the modules, iproute2 creates vcan0.
UML has one CPU and slow system calls (0.1-0.2 ms per CAN frame): for functional tests, never
for timing.

    python tests/uml_vcan.py [--timeout S] [--keep DIR] -- COMMAND [ARG ...]

runs COMMAND in the current directory with this environment and exits with its exit code (124 if
it did not end within the timeout: the machine is killed).  Its output comes here; the kernel's
console is kept in the work directory (printed on failure).  tests/test_uml.py uses it to run
the suite's SocketCAN tests.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import os
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

KERNEL = "linux.uml"
MODULES = Path("/usr/lib/uml/modules")
# in load order: the CAN core, raw sockets, the CAN device layer vcan needs, vcan
CAN_MODULES = ("net/can/can", "net/can/can-raw", "drivers/net/can/dev/can-dev", "drivers/net/can/vcan")
MEMORY = "2G"  # backed by a sparse host file: only what the command touches is used
INSTALL_HINT = "apt-get install user-mode-linux kmod can-utils (as root)"
EXIT_TIMEOUT = 124  # as timeout(1)
REAP_TIMEOUT = 10.0  # s for the host to reap the machine's processes once they are killed
_SBIN = ("/usr/sbin", "/sbin")

_INIT = """\
#!/bin/sh
# init (PID 1) of a User-Mode Linux machine booted by tests/uml_vcan.py: vcan0 up, the command, halt
PATH=/usr/sbin:/usr/bin:/sbin:/bin
fail() {{ echo "uml_vcan: $*" >&2; echo 125 > {rc}; halt -f; }}
exec >>{out} 2>&1
mount -t proc proc /proc && mount -t sysfs sysfs /sys && mkdir -p /dev/shm && mount -t tmpfs tmpfs /dev/shm \\
  || fail "cannot mount /proc, /sys, /dev/shm"
mods={modules}/$(uname -r)/kernel
for m in {can_modules}; do insmod "$mods/$m.ko" || fail "cannot load $mods/$m.ko"; done
ip link set lo up && ip link add dev vcan0 type vcan && ip link set up vcan0 || fail "cannot create vcan0"
. {env}
cd {cwd} || fail "cannot cd to {cwd}"
{command}
echo $? > {rc}
halt -f >/dev/null 2>&1
"""


@dataclass(frozen=True)
class UmlRun:
    """How a command inside UML ended."""

    returncode: int  # the command's; EXIT_TIMEOUT if the machine was killed at the timeout
    timed_out: bool
    seconds: float  # wall time from boot to halt
    output: Path  # the command's stdout and stderr
    console: Path  # the UML kernel's console (boot messages, panics)


def missing() -> str | None:
    """Why UML with vcan cannot run here (one line with the fix), or None if it can."""
    if not sys.platform.startswith("linux"):
        return f"User-Mode Linux runs on Linux hosts only (this is {sys.platform})"
    kernel = shutil.which(KERNEL)
    if kernel is None:
        return f"User-Mode Linux is not installed (no {KERNEL}): {INSTALL_HINT}"
    releases = sorted(p.name for p in MODULES.iterdir()) if MODULES.is_dir() else []
    if not releases:
        return f"User-Mode Linux has no modules under {MODULES}: {INSTALL_HINT}"
    absent = [m for m in CAN_MODULES if not (MODULES / releases[-1] / "kernel" / f"{m}.ko").exists()]
    if absent:
        return f"User-Mode Linux {releases[-1]} lacks the CAN modules {', '.join(absent)}"
    for tool, package in (("insmod", "kmod"), ("ip", "iproute2")):
        if _which(tool) is None:
            return f"{tool} is missing (it loads the CAN modules, creates vcan0): apt-get install {package}"
    return None


def _which(tool: str) -> str | None:
    return shutil.which(tool) or shutil.which(tool, path=os.pathsep.join(_SBIN))


def run(
    command: list[str],
    work: Path,
    *,
    cwd: Path | None = None,
    timeout: float = 600.0,
    env: dict[str, str] | None = None,
) -> UmlRun:
    """Boot UML, run ``command`` in ``cwd`` with ``env`` (default: this process's) inside, halt.

    ``work`` (a new or empty host directory) holds the init script, the command's output, its
    exit code and the kernel's console; the caller removes it.  The machine - a guard, the UML
    kernel and the host processes it forks - is one process group, killed on the timeout, on any
    exception here and when this process dies; nothing of it outlives this call.
    """
    reason = missing()
    if reason is not None:
        raise RuntimeError(reason)
    work = work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    out, rc, console = work / "output.txt", work / "exit-code", work / "console.txt"
    envfile, init = work / "env.sh", work / "init.sh"
    environment = dict(os.environ if env is None else env)
    envfile.write_text(
        "".join(f"export {k}={shlex.quote(v)}\n" for k, v in environment.items() if k.isidentifier())
    )
    q = shlex.quote
    init.write_text(
        _INIT.format(
            rc=q(str(rc)),
            out=q(str(out)),
            env=q(str(envfile)),
            cwd=q(str((cwd or Path.cwd()).resolve())),
            modules=q(str(MODULES)),
            can_modules=" ".join(CAN_MODULES),
            command=shlex.join(command),
        )
    )
    init.chmod(0o755)
    out.touch()
    kernel_args = [
        shutil.which(KERNEL) or KERNEL,
        f"mem={MEMORY}",
        "root=/dev/root",
        "rootfstype=hostfs",
        "rootflags=/",
        "rw",
        f"init={init}",
        "con=null",
        "con0=null,fd:1",  # the console's output to our stdout (the file), no input
        f"umid=redpar-{os.getpid()}-{time.monotonic_ns()}",
        f"uml_dir={work}",  # its pid file and management socket, not ~/.uml
        "quiet",
    ]
    t0 = time.monotonic()
    with console.open("wb") as log:
        proc = subprocess.Popen(
            [sys.executable, __file__, "--guard", *kernel_args],
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            cwd=work,
            env={"PATH": os.environ.get("PATH", "")},  # no TMPDIR: its RAM file goes to /dev/shm (tmpfs)
            start_new_session=True,  # Ctrl-C here reaches this process only; it ends the machine
            preexec_fn=functools.partial(_guard_dies_with_parent, os.getpid()),
        )
        timed_out = False
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            timed_out = True
        finally:
            _end_guard(proc)
    seconds = time.monotonic() - t0
    if timed_out:
        return UmlRun(EXIT_TIMEOUT, True, seconds, out, console)
    try:
        code = int(rc.read_text())
    except (OSError, ValueError):
        code = 125  # the machine halted (or crashed) before the command's exit code was written
    return UmlRun(code, False, seconds, out, console)


def _guard_dies_with_parent(parent: int) -> None:
    """In the guard, before it starts: SIGTERM when the process that started it dies (Linux prctl),
    or at once if that already happened."""
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    if os.getppid() != parent:
        os.kill(os.getpid(), signal.SIGTERM)


def _end_guard(proc: subprocess.Popen[bytes]) -> None:
    """End the machine through its guard (it kills and reaps the kernel's group); the guard itself
    is killed if it does not end in time."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(REAP_TIMEOUT + 5)
        except subprocess.TimeoutExpired:
            proc.kill()
    proc.wait()


def _guard(kernel_args: list[str]) -> int:
    """The guard between run() and the UML kernel (``uml_vcan.py --guard KERNEL ARGS``): the kernel
    makes itself a session leader (its own process group), and a killed kernel leaves the host
    processes it forked behind (its I/O helpers, the machine's processes).  So the guard starts the
    kernel and, once it ends or on SIGTERM (from run() on a timeout or an error, or from Linux when
    the process that started the guard dies: PR_SET_PDEATHSIG), kills its whole group and waits until
    the host has reaped it; its exit code is the kernel's."""
    kernel: subprocess.Popen[bytes] | None = None

    def end(*_: object) -> None:
        if kernel is not None:
            _reap(kernel)
        sys.exit(128 + signal.SIGTERM)

    signal.signal(signal.SIGTERM, end)
    kernel = subprocess.Popen(kernel_args)
    kernel.wait()
    _reap(kernel)
    return kernel.returncode


def _reap(kernel: subprocess.Popen[bytes]) -> None:
    """SIGKILL every process of the kernel's group; wait (at most REAP_TIMEOUT) until none is left."""
    deadline = time.monotonic() + REAP_TIMEOUT
    while time.monotonic() < deadline:
        try:
            os.killpg(kernel.pid, signal.SIGKILL)
        except ProcessLookupError:  # no such group: not yet set up by the kernel, or all gone
            if kernel.poll() is None:
                kernel.kill()
        if kernel.poll() is not None and not _group_alive(kernel.pid):
            return
        time.sleep(0.05)


def _group_alive(pgid: int) -> bool:
    """Whether any process of the group is still there (zombies included: not yet reaped)."""
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError, IndexError, ValueError):
            if int(stat.read_text().rsplit(")", 1)[1].split()[2]) == pgid:
                return True
    return False


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--guard"]:
        return _guard(argv[1:])
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds before the machine is killed")
    parser.add_argument(
        "--keep", type=Path, help="work directory to keep (default: a temporary one, removed)"
    )
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- COMMAND [ARG ...]")
    args = parser.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("give the command after --")
    reason = missing()
    if reason is not None:
        print(f"uml_vcan: {reason}", file=sys.stderr)
        return 2
    work = args.keep or Path(tempfile.mkdtemp(prefix="uml-vcan-"))
    try:
        result = run(command, work, timeout=args.timeout)
        sys.stdout.write(result.output.read_text(errors="replace"))
        if result.returncode != 0:
            why = f"killed after {args.timeout:g} s" if result.timed_out else f"exit code {result.returncode}"
            print(f"uml_vcan: {why}; the kernel's console:", file=sys.stderr)
            sys.stderr.write(result.console.read_text(errors="replace"))
        return result.returncode
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
