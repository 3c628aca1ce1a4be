"""Where the fixed cost of a ``POST /localize`` goes, layer by layer, over loopback.

Five servers, each in its own process, answer the same POST bodies (a 13-byte body and a
``--kib`` body of random bytes, like a 25 ms window of packed events) on one kept-alive
``http.client`` connection each. Requests go round-robin over the servers, so that the noise
of a shared machine falls on every row alike:

- ``raw``: a uvloop protocol that reads ``Content-Length`` bytes and answers: the socket floor.
- ``asgi``: uvicorn (httptools, uvloop, as ``evpr serve`` runs) and a bare ASGI app that
  receives the whole body.
- ``fastapi, 5 async deps``: a FastAPI route reading ``request.body()`` with five ``async def``
  dependencies, the shape of ``/localize`` (key, settings, holder, resources, metrics).
- ``fastapi, 5 sync deps``: the same with plain ``def`` dependencies, which FastAPI runs one
  by one in its thread pool.
- ``evpr serve``: the service itself (``--demo`` models and index), the body sent with an
  unknown content type: read, admitted, handed to a worker thread, refused with a 415.

    .venv/bin/python benchmarks/bench_http_floor.py [--demo demo] [--kib 370] [--requests 300]
"""

from __future__ import annotations

import argparse
import http.client
import os
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

_RAW = r"""
import asyncio, sys, uvloop

class Echo(asyncio.Protocol):
    def connection_made(self, transport):
        self.transport, self.buf, self.need = transport, bytearray(), None

    def data_received(self, data):
        self.buf += data
        while True:
            if self.need is None:
                end = self.buf.find(b"\r\n\r\n")
                if end < 0:
                    return
                head, self.need = bytes(self.buf[:end]).lower(), 0
                del self.buf[: end + 4]
                for line in head.split(b"\r\n"):
                    if line.startswith(b"content-length:"):
                        self.need = int(line.split(b":")[1])
            if len(self.buf) < self.need:
                return
            del self.buf[: self.need]
            self.need = None
            self.transport.write(b"HTTP/1.1 200 OK\r\ncontent-length: 2\r\n\r\nok")

async def main():
    server = await asyncio.get_running_loop().create_server(Echo, "127.0.0.1", int(sys.argv[1]))
    await server.serve_forever()

uvloop.run(main())
"""

_ASGI = r"""
import sys, uvicorn

async def app(scope, receive, send):
    if scope["type"] == "lifespan":
        while True:
            m = await receive()
            await send({"type": m["type"] + ".complete"})
            if m["type"] == "lifespan.shutdown":
                return
    more = True
    while more:
        more = (await receive()).get("more_body", False)
    await send({"type": "http.response.start", "status": 200,
                "headers": [(b"content-length", b"2")]})
    await send({"type": "http.response.body", "body": b"ok"})

uvicorn.run(app, host="127.0.0.1", port=int(sys.argv[1]), http="httptools", loop="uvloop",
            log_level="warning")
"""

_FASTAPI = r"""
import sys
from typing import Annotated
import uvicorn
from fastapi import Depends, FastAPI, Request

SYNC = sys.argv[2] == "sync"

def make(i):  # five distinct dependencies, as /localize has
    if SYNC:
        def d(request: Request) -> int:
            return i
    else:
        async def d(request: Request) -> int:
            return i
    return Annotated[int, Depends(d)]

D1, D2, D3, D4, D5 = (make(i) for i in range(5))
app = FastAPI()

@app.post("/x")
async def x(request: Request, a: D1, b: D2, c: D3, d: D4, e: D5) -> dict:
    return {"n": len(await request.body())}

uvicorn.run(app, host="127.0.0.1", port=int(sys.argv[1]), http="httptools", loop="uvloop",
            log_level="warning")
"""


def _wait(port: int, proc: subprocess.Popen, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"a server exited with {proc.returncode}")
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return
        except OSError:
            time.sleep(0.1)
    raise SystemExit(f"no server on port {port} after {timeout_s:.0f} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--demo", type=Path, default=Path("demo"))
    ap.add_argument("--kib", type=int, default=370)
    ap.add_argument("--requests", type=int, default=300)
    args = ap.parse_args()

    from service.runner import free_port, start_server

    procs: list[subprocess.Popen] = []
    targets: dict[str, tuple[int, str, str]] = {}  # name -> (port, path, content type)
    evpr = None
    try:
        for name, code, extra in (
            ("raw uvloop protocol", _RAW, []),
            ("uvicorn + bare ASGI app", _ASGI, []),
            ("FastAPI, 5 async deps", _FASTAPI, ["async"]),
            ("FastAPI, 5 sync deps", _FASTAPI, ["sync"]),
        ):
            port = free_port()
            proc = subprocess.Popen([sys.executable, "-c", code, str(port), *extra])
            procs.append(proc)
            _wait(port, proc)
            targets[name] = (port, "/x", "application/octet-stream")
        if (args.demo / "models").is_dir():
            evpr = start_server(args.demo / "index", args.demo / "models")
            targets["evpr serve (415, not decoded)"] = (
                int(evpr.url.rsplit(":", 1)[1]),
                "/localize",
                "application/x-unknown",
            )
        else:
            print(f"(no {args.demo}/models: the evpr row is left out; run `make demo` first)")

        conns = {n: http.client.HTTPConnection("127.0.0.1", p) for n, (p, _, _) in targets.items()}
        bodies = {"13 B": b"\0" * 13, f"{args.kib} KiB": os.urandom(args.kib * 1024)}
        ms = {(n, b): [] for n in targets for b in bodies}
        for i in range(args.requests + 20):
            for bname, body in bodies.items():
                for name, conn in conns.items():
                    _, path, ctype = targets[name]
                    t = time.perf_counter()
                    conn.request("POST", path, body=body, headers={"content-type": ctype})
                    conn.getresponse().read()
                    if i >= 20:  # the first 20 rounds warm up
                        ms[(name, bname)].append((time.perf_counter() - t) * 1e3)
        for conn in conns.values():
            conn.close()
    finally:
        for proc in procs:
            proc.kill()
            proc.wait()
        if evpr is not None:
            evpr.stop()

    print(f"{args.requests} requests a cell, round-robin over the servers, loopback\n")
    print("| server | " + " | ".join(f"{b} body, p50 ms" for b in bodies) + " |")
    print("|---|" + "---:|" * len(bodies))
    for name in targets:
        cells = " | ".join(f"{statistics.median(ms[(name, b)]):.2f}" for b in bodies)
        print(f"| {name} | {cells} |")


if __name__ == "__main__":
    main()
