"""A CAN bus shared between processes on one machine without SocketCAN: python-can-remote's bus
server (a python-can ``virtual`` bus behind a WebSocket server), and what its clients raise.

The server is always bound to 127.0.0.1: it otherwise listens on 0.0.0.0, has no authentication,
and its built-in web page serves any file the server can read (the request path is joined to its
web folder unchecked) - on a network address anyone who can reach the port reads the machine's
files and sends frames onto the bus.  Clients open it with python-can's ``remote`` interface and
channel ``ws://127.0.0.1:PORT/`` (``--interface remote --channel ws://127.0.0.1:PORT/``, or
python-can's configuration), so no code changes between it and SocketCAN.

It is a functional bus, not a real-time one (docs/HARDWARE.md): frames are delivered once and in
order per sender, a few hundred µs late; a dead server shows in the clients as ``WebsocketClosed``,
``BrokenPipeError`` or ``ConnectionResetError`` - none of them a ``can.CanError`` - which
:data:`BUS_ERRORS` collects, and sends right after it died can be lost silently.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import IO

import can

LOOPBACK = "127.0.0.1"


def _plugin_errors() -> tuple[type[BaseException], ...]:
    try:
        from can_remote.websocket import WebsocketClosed
    except ImportError:  # the plugin is not installed: only python-can's own errors
        return ()
    return (WebsocketClosed,)


BUS_ERRORS: tuple[type[BaseException], ...] = (can.CanError, OSError, *_plugin_errors())
"""What any interface raises when the bus goes away under a party: python-can's errors, the
operating system's (SocketCAN interface down, BrokenPipeError, ConnectionResetError, ...) and the
remote plugin's closed-WebSocket error."""


def describe_bus_error(exc: BaseException) -> str:
    """One line for a bus error: its type and message (WebsocketClosed prints a status code)."""
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def shutdown_quietly(bus: can.BusABC) -> None:
    """Shut a bus down even if it already went away (the remote client's shutdown talks to the
    server and raises when the server is gone)."""
    try:
        bus.shutdown()
    except BUS_ERRORS:
        can.BusABC.shutdown(bus)  # mark it shut down (no "not properly shut down" warning later)


def remote_available() -> bool:
    """Whether python-can-remote (the ``remote`` interface and its server) is installed."""
    try:
        import can_remote  # noqa: F401
    except ImportError:
        return False
    return True


def free_loopback_port() -> int:
    """A TCP port free on 127.0.0.1 now (the kernel's pick)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


def die_with_parent() -> None:
    """preexec_fn for child processes: SIGTERM when the parent dies, even by SIGKILL (Linux
    PR_SET_PDEATHSIG), so no party outlives the command that started it.  Elsewhere a no-op."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG = 1


class BusServerError(RuntimeError):
    """The bus server did not come up."""


class BusServer:
    """``python -m can_remote --interface=virtual --channel=0 --host 127.0.0.1 --port P`` as a child
    process in its own process group, on a free port; :meth:`stop` ends it (SIGTERM, then SIGKILL)."""

    def __init__(self, log: Path | None = None, port: int | None = None) -> None:
        self.port = port or free_loopback_port()
        self.log = log
        self.process: subprocess.Popen[bytes] | None = None
        self._log_file: IO[bytes] | None = None

    @property
    def channel(self) -> str:
        """The python-can ``remote`` channel of this server."""
        return f"ws://{LOOPBACK}:{self.port}/"

    def start(self, timeout: float = 20.0) -> BusServer:
        """Start the server and wait until it accepts connections (BusServerError otherwise)."""
        if not remote_available():
            raise BusServerError(
                "no SocketCAN here and python-can-remote is not installed: `pip install "
                "python-can-remote` (the project's 'remote' extra; `make` installs it)"
            )
        out: IO[bytes] | int = subprocess.DEVNULL
        if self.log is not None:
            self._log_file = out = open(self.log, "wb")  # noqa: SIM115 - closed in stop()
        cmd = [
            sys.executable,
            "-m",
            "can_remote",
            "--interface=virtual",
            "--channel=0",
            f"--host={LOOPBACK}",  # never 0.0.0.0: see the module docstring
            f"--port={self.port}",
        ]
        self.process = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=out,
            start_new_session=True,
            preexec_fn=die_with_parent,
        )
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                self.stop()
                raise BusServerError(
                    f"the CAN bus server exited at start (code {self.process.returncode}); "
                    f"port {self.port} on {LOOPBACK} may be taken"
                )
            try:
                with socket.create_connection((LOOPBACK, self.port), timeout=0.2):
                    return self
            except OSError:
                time.sleep(0.05)
        self.stop()
        raise BusServerError(
            f"the CAN bus server did not accept connections on {self.channel} in {timeout:g} s"
        )

    @property
    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def stop(self, timeout: float = 5.0) -> None:
        """End the server and wait for it; idempotent."""
        p = self.process
        if p is not None and p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGTERM)
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None

    def __enter__(self) -> BusServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
