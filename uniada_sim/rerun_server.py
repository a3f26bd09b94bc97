"""The rerun server behind ``--serve``: rerun's own gRPC + web-viewer binary, started on free ports bound to
``--bind``, under a watchdog that stops it when the run dies, with rerun's telemetry off, and stopped after
the run (at once, after ``--serve-for`` seconds or on Ctrl-C).

Plain values in, a process out: nothing here reads the command line (:mod:`uniada_sim.cli_options` checks
the flags, :mod:`uniada_sim.viz` logs to the server). No torch or rerun import at the top: the rerun binary
is found (``rerun_cli``) only when a server starts.
"""
from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

from uniada_sim.errors import UserError

GRPC_PORT, WEB_PORT = 9876, 9090  # rerun's data (gRPC) and web-viewer ports; read when a server starts


class ServeError(RuntimeError, UserError):
    """--serve cannot serve: --bind is no IP address or none of this machine, a port is taken, the server did
    not start."""


def check_ports(bind: str, grpc_port: int | None = None, web_port: int | None = None) -> None:
    """Refuse to serve on a port something already listens on: rerun's server would fail to bind, but the
    check that it is up (a connection to the port) would reach the other server, and the run would log into
    that one's viewer. Raises :class:`ServeError`, one line naming the port and what to do."""
    import errno

    for port, what in ((grpc_port or GRPC_PORT, "data"), (web_port or WEB_PORT, "web viewer")):
        err = _bind_error(bind, port)
        if err is None:
            continue
        if err.errno == errno.EADDRINUSE:
            raise ServeError(f"--serve: port {port} (rerun's {what} port) on {bind} is in use (another rerun "
                             "viewer or --serve run?); stop it, or log with --save FILE.rrd / --spawn instead")
        raise ServeError(f"--bind {bind}: cannot listen on port {port} there ({err.strerror or err})")


def _bind_error(bind: str, port: int) -> OSError | None:
    """The error binding ``bind:port`` gives now, None when it is free. SO_REUSEADDR as rerun's server (Rust)
    binds: a port left in TIME_WAIT by a previous run is free, one that something listens on is not."""
    import socket

    with socket.socket(socket.AF_INET6 if ":" in bind else socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((bind, port))
        except OSError as err:
            return err
    return None


def quiet_rerun_vars(environ=None) -> dict[str, str]:
    """The variables rerun 0.41 reads to keep its telemetry and its files off, for those ``environ`` (default:
    this process's) does not set: a user who sets one (or FORCE_RERUN_ANALYTICS, rerun's own opt-in) keeps theirs.

    ``TELEMETRY_ENABLED=false``: its OpenTelemetry traces (the SDK's ``rerun._tracing``, the binary's
    perf telemetry). ``CI=1``: the switch its usage analytics (PostHog, tel.rerun.io, crash reports included)
    reads at run time, besides the config that ``rerun analytics disable`` writes; with it the server and
    viewer also write no ``analytics.json`` or pending-event files under ~/.config/rerun, ~/.local/share/rerun."""
    import os

    env = os.environ if environ is None else environ
    out = {}
    if "TELEMETRY_ENABLED" not in env:
        out["TELEMETRY_ENABLED"] = "false"
    if "CI" not in env and "FORCE_RERUN_ANALYTICS" not in env:
        out["CI"] = "1"
    return out


@contextmanager
def _environ(extra: dict[str, str]):
    """``with _environ(vars):`` those variables set in this process's environment, and removed after: for a
    child the SDK starts itself (the --spawn viewer), without CI=1 staying on for everything else."""
    import os

    os.environ.update(extra)
    try:
        yield
    finally:
        for key in extra:
            os.environ.pop(key, None)


#: Run by ``python -I -S -c`` between the run and rerun's server, so the server dies with the run however the
#: run dies (SIGKILL included, which no handler of the run sees): argv[1] is the run's PID, argv[2:] the server.
#: The server gets PR_SET_PDEATHSIG (SIGKILL when this watchdog dies, however it dies); this watchdog polls its
#: parent and, when the run is gone, stops its own process group (the server's), itself last. On SIGTERM
#: (:func:`stop_server`) it waits for the server, so the ports are free when it has exited.
_WATCHDOG = r"""
import ctypes, os, signal, subprocess, sys, time
run, me = int(sys.argv[1]), os.getpid()
def die_with_watchdog():
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if os.getppid() != me:
        os._exit(1)
server = subprocess.Popen(sys.argv[2:], preexec_fn=die_with_watchdog)
signal.signal(signal.SIGTERM, lambda *_: server.terminate())
while server.poll() is None and os.getppid() == run:
    time.sleep(0.1)
if server.poll() is None and os.getpgrp() == me:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    os.killpg(0, signal.SIGTERM)
    try:
        server.wait(2)
    except subprocess.TimeoutExpired:
        pass
    os.killpg(0, signal.SIGKILL)
sys.exit(1 if server.poll() else 0)
"""


def _rerun_cli() -> list[str]:
    """The command of rerun's binary. Run directly (as ``python -m rerun_cli`` finds it) on Linux, so the
    watchdog's own child is the server and its PR_SET_PDEATHSIG reaches it; elsewhere, or with
    RERUN_CLI_PATH, through ``python -m rerun_cli`` (the watchdog stops its whole group either way)."""
    import os
    import sys

    import rerun_cli

    exe = Path(rerun_cli.__file__).parent / "rerun"
    if sys.platform.startswith("linux") and "RERUN_CLI_PATH" not in os.environ and exe.is_file():
        return [str(exe)]
    return [sys.executable, "-m", "rerun_cli"]


def serve(bind: str = "127.0.0.1", grpc_port: int | None = None, web_port: int | None = None):
    """Start rerun's own gRPC + web-viewer server bound to ``bind`` (the SDK's ``serve_grpc`` binds every
    interface), on free ports only (:func:`check_ports`), under a watchdog that stops it when this process
    dies (:data:`_WATCHDOG`), with rerun's telemetry off (:func:`quiet_rerun_vars`). Returns (the watchdog's
    process, the gRPC URL to log to); :func:`stop_server` stops both."""
    import ipaddress
    import os
    import socket
    import subprocess
    import sys
    import time

    grpc_port, web_port = grpc_port or GRPC_PORT, web_port or WEB_PORT
    try:
        loopback = ipaddress.ip_address(bind).is_loopback
    except ValueError:
        raise ServeError(f"--bind {bind!r}: expected an IP address such as 127.0.0.1") from None
    check_ports(bind, grpc_port, web_port)
    if not loopback:
        print(f"warning: --bind {bind}: the rerun viewer and its data (camera frames, perturbations) are served to "
              "the network, not only this machine", file=sys.stderr)
    server = [*_rerun_cli(), "--serve-web", "--bind", bind, "--port", str(grpc_port), "--web-viewer-port",
              str(web_port), "--server-memory-limit", "1GiB"]
    proc = subprocess.Popen([sys.executable, "-I", "-S", "-c", _WATCHDOG, str(os.getpid()), *server],
                            env={**os.environ, **quiet_rerun_vars()}, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    host = "127.0.0.1" if bind in ("0.0.0.0", "::") else bind
    deadline = time.monotonic() + 20
    while True:
        try:
            socket.create_connection((host, grpc_port), timeout=0.5).close()
            break
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                stop_server(proc)
                raise ServeError(f"--serve: the rerun server did not start on {bind}:{grpc_port} "
                                 "(is the port taken by another viewer?)") from None
            time.sleep(0.2)
    print(f"rerun web viewer on http://{host}:{web_port}/?url=rerun%2Bhttp%3A%2F%2F{host}%3A{grpc_port}%2Fproxy "
          f"(bound to {bind})")
    return proc, f"rerun+http://{host}:{grpc_port}/proxy"


def keep_serving(proc, serve_for: float | None) -> None:
    """After the run: keep the server ``proc`` (of :func:`serve`) up until Ctrl-C or ``serve_for`` seconds
    (None: until Ctrl-C), then stop it."""
    import subprocess

    print("serving the rerun viewer " + (f"for {serve_for:g} s" if serve_for is not None else "until Ctrl-C"),
          flush=True)
    try:
        proc.wait(timeout=serve_for)
    except (subprocess.TimeoutExpired, KeyboardInterrupt):
        pass
    finally:
        stop_server(proc)


def stop_server(proc) -> None:
    """Stop the server's whole process group: the watchdog and the server binary, its child.
    SIGTERM first; whatever of the group is left after 5 s gets SIGKILL."""
    import os
    import signal
    import subprocess

    try:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pass
        os.killpg(proc.pid, signal.SIGKILL)  # raises when the whole group is already gone
    except ProcessLookupError:
        pass
    proc.wait()
