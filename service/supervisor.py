"""The parent of ``evpr serve --processes N``: N uvicorn servers, one listening socket each.

uvicorn's own ``--workers`` shares one listening socket between its processes; whichever process
is awake accepts the next connection, and a burst of connections often all land on one process.
With kept-alive connections (a robot, the Python client) that imbalance lasts: in the benchmark,
8 client connections gave 1.5-1.7x the requests of one process when they happened to spread and
0.9x when they all went to one. Here each process binds its own socket to the port with
``SO_REUSEPORT``, and the kernel spreads new connections over the sockets by a hash of their
addresses.

The parent starts the processes (``spawn``), replaces one that dies (a process whose server
did not start, exit status :data:`STARTUP_FAILURE`, stops the service instead: a broken start
would fail the same way again; so do more than :data:`MAX_RESTARTS` replacements a minute), and
on SIGTERM / SIGINT passes SIGTERM on, so that each process finishes its requests in flight
(``EVPR_SHUTDOWN_TIMEOUT_S``), then kills what is left.
Where the platform lacks ``SO_REUSEPORT`` the CLI falls back to uvicorn's ``workers``.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import socket
import time
from typing import Any

log = logging.getLogger(__name__)

#: a child's exit status when its server did not start (uvicorn's own code for it)
STARTUP_FAILURE = 3
#: replacements within a minute beyond which the service stops (a crash loop)
MAX_RESTARTS = 10


def reuse_port_supported() -> bool:
    return hasattr(socket, "SO_REUSEPORT")


def listening_socket(host: str, port: int, backlog: int = 2048) -> socket.socket:
    """A socket bound to ``(host, port)`` with ``SO_REUSEPORT``, listening."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    sock.bind((host, port))
    sock.listen(backlog)
    sock.set_inheritable(True)
    return sock


def _serve(options: dict[str, Any]) -> None:  # pragma: no cover - runs in the child
    import sys

    import uvicorn

    try:
        sock = listening_socket(options["host"], options["port"])
    except OSError as exc:
        print(f"cannot listen on {options['host']}:{options['port']}: {exc}", file=sys.stderr)
        sys.exit(STARTUP_FAILURE)
    config = uvicorn.Config("service.worker:create", factory=True, **options)
    server = uvicorn.Server(config)
    server.run(sockets=[sock])
    if not server.started:
        sys.exit(STARTUP_FAILURE)


def run(processes: int, options: dict[str, Any]) -> int:
    """Serve with ``processes`` children until SIGTERM / SIGINT; the exit status.

    Args:
        options: :class:`uvicorn.Config` keyword arguments (``host``, ``port``, logging,
            ``timeout_graceful_shutdown``), the same for every child. ``port`` 0 is resolved
            here to one free port that all children share.
    """
    from evpr.core.errors import EvprError

    try:  # a port already taken is a CLI error before any process starts
        probe = listening_socket(options["host"], options["port"])
    except OSError as exc:
        raise EvprError(f"cannot listen on {options['host']}:{options['port']}: {exc}") from None
    options = {**options, "port": probe.getsockname()[1]}
    probe.close()
    ctx = multiprocessing.get_context("spawn")
    stopping = {"signal": None}

    def on_signal(signum, frame) -> None:
        stopping["signal"] = signum

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}

    def start() -> multiprocessing.Process:
        p = ctx.Process(target=_serve, args=(options,), name="evpr-serve")
        p.start()
        log.info("started serving process [%d] on port %d", p.pid, options["port"])
        return p

    children = [start() for _ in range(processes)]
    restarts: list[float] = []
    status = 0
    try:
        while stopping["signal"] is None:
            time.sleep(0.25)
            for i, p in enumerate(children):
                if p.exitcode is None:
                    continue
                now = time.monotonic()
                restarts = [t for t in restarts if now - t < 60] + [now]
                if p.exitcode == STARTUP_FAILURE or len(restarts) > MAX_RESTARTS:
                    why = "failed to start" if p.exitcode == STARTUP_FAILURE else "keeps dying"
                    log.error("serving process [%d] %s (exit %s); stopping", p.pid, why, p.exitcode)
                    stopping["signal"], status = signal.SIGTERM, 1
                    break
                log.warning("serving process [%d] died (exit %s); replacing it", p.pid, p.exitcode)
                children[i] = start()
    finally:
        for p in children:
            if p.exitcode is None:
                os.kill(p.pid, signal.SIGTERM)
        deadline = time.monotonic() + float(options.get("timeout_graceful_shutdown") or 10) + 5
        for p in children:
            p.join(max(0.0, deadline - time.monotonic()))
            if p.exitcode is None:
                log.warning("serving process [%d] did not stop in time; killing it", p.pid)
                p.kill()
                p.join()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return status
