"""Start and stop a real ``evpr serve`` process from Python (for the demo, tests and benchmarks).

The server runs in a child process on 127.0.0.1 with a free port; :func:`start_server` returns
once ``/readyz`` answers 200 (or raises with the server's output if it exits or times out).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import httpx

from evpr.core.errors import EvprError


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


@dataclass
class ServerProcess:
    process: subprocess.Popen
    url: str
    log_path: Path

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM (uvicorn finishes the requests in flight), SIGKILL after ``timeout`` seconds.

        Returns the exit status: ``-signal.SIGTERM`` after a clean shutdown too, since uvicorn
        re-raises the signal it handled once it has shut down.
        """
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        return int(self.process.returncode)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def __enter__(self) -> ServerProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def start_server(
    index: Path,
    models: Path,
    *,
    host: str = "127.0.0.1",
    port: int | None = None,
    env: dict[str, str] | None = None,
    extra_args: list[str] | None = None,
    timeout_s: float = 60.0,
) -> ServerProcess:
    """Run ``evpr serve --index INDEX --models MODELS`` in a child process.

    Args:
        index, models: INDEX_DIR and MODEL_DIR.
        host, port: bind address (default loopback) and port (default: a free one).
        env: extra environment variables (e.g. ``{"EVPR_API_KEY": "..."}``).
        extra_args: more ``evpr serve`` arguments (``["--workers", "2"]``).
        timeout_s: how long to wait for ``/readyz`` to answer 200.

    Returns:
        A :class:`ServerProcess` (``.url``, ``.stop()``, ``.log()``; a context manager).

    Raises:
        EvprError: the server exited (its log attached) or was not ready in time.
    """
    port = port or free_port(host)
    fd, log_name = tempfile.mkstemp(prefix="evpr-serve-", suffix=".log")
    cmd = [
        sys.executable,
        "-m",
        "evpr.cli",
        "serve",
        "--index",
        str(index),
        "--models",
        str(models),
    ]
    cmd += ["--host", host, "--port", str(port), "--log-level", "warning", *(extra_args or [])]
    with os.fdopen(fd, "wb") as log_file:
        proc = subprocess.Popen(
            cmd, stdout=log_file, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})}
        )
    server = ServerProcess(proc, f"http://{host}:{port}", Path(log_name))
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise EvprError(f"evpr serve exited with {proc.returncode}:\n{server.log()[-2000:]}")
        try:
            resp = httpx.get(server.url + "/readyz", timeout=1.0, trust_env=False)
            if resp.status_code == 200:
                return server
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    server.stop()
    raise EvprError(
        f"evpr serve did not become ready within {timeout_s:.0f} s:\n{server.log()[-2000:]}"
    )
