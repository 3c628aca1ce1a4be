"""Several serving processes (#14): ``evpr serve --processes 2`` answers from both processes,
its metrics add up, a session's queries count across processes, an upload made in one process
is served by the other, and a reload reaches both. And the shared session store itself."""

from __future__ import annotations

import multiprocessing
import os
import re
import signal
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest
from svc_helpers import FakeClock, octet, tiny_observation

from service.runner import start_server
from service.shared_sessions import SharedSessionStore


def _metric(text: str, name: str, **labels) -> float:
    want = ",".join(f'{k}="{v}"' for k, v in labels.items())
    for line in text.splitlines():
        m = re.match(rf"{name}(?:{{(.*)}})? (\S+)$", line)
        if m and (m.group(1) or "") == want:
            return float(m.group(2))
    raise AssertionError(f"no {name}{{{want}}} in /metrics")


def test_two_processes(artifacts, windows, tmp_path):
    _, models_dir, index_dir = artifacts
    env = {"EVPR_ORT_THREADS": "1"}
    args = ["--processes", "2", "--workers", "1", "--log-format", "text"]
    with start_server(index_dir, models_dir, env=env, extra_args=args, timeout_s=120) as server:
        url = server.url

        def post(i: int) -> tuple[int, str]:
            s, w = windows[i % len(windows)]
            r = httpx.post(url + "/localize", **octet(w, t_end_us=s.t_us), trust_env=False)
            return r.status_code, r.headers["x-evpr-process"]

        sent, pids = 0, set()
        with ThreadPoolExecutor(8) as pool:
            while len(pids) < 2 and sent < 400:  # both processes answer under concurrency
                answers = list(pool.map(post, range(sent, sent + 16)))
                sent += 16
                assert {code for code, _ in answers} == {200}
                pids |= {pid for _, pid in answers}
        assert len(pids) == 2, server.log()[-3000:]

        # the metrics of both processes add up, whichever process answers /metrics
        for _ in range(4):
            text = httpx.get(url + "/metrics", trust_env=False).text
            assert _metric(text, "evpr_requests_total", route="/localize", status="200") == sent
            assert _metric(text, "evpr_stage_seconds_count", stage="total") == sent
            assert _metric(text, "evpr_requests_in_flight") == 0
            assert _metric(text, "evpr_ready") == 1

        # one session, new connections each time: its queries count across the processes
        seen = set()
        for k, (s, w) in enumerate(windows[:8], start=1):
            r = httpx.post(
                url + "/localize", **octet(w, t_end_us=s.t_us, session="robot-1"), trust_env=False
            )
            assert r.status_code == 200, r.text
            assert r.json()["sequence"]["queries"] == k
            seen.add(r.headers["x-evpr-process"])
        info = httpx.get(url + "/sessions/robot-1", trust_env=False).json()
        assert info["queries"] == 8 and len(info["trail"]) == 8

        # an upload to one process, read back from any
        path = tmp_path / "rec.npy"
        np.save(path, windows[0][1].events)
        w0 = windows[0][1]
        up = httpx.post(
            url + "/recordings",
            content=path.read_bytes(),
            params={"name": "rec.npy", "sensor": f"{w0.width}x{w0.height}"},
            trust_env=False,
        )
        assert up.status_code == 200, up.text
        rid = up.json()["id"]
        for _ in range(6):
            got = httpx.get(f"{url}/recordings/{rid}", trust_env=False)
            assert got.status_code == 200 and got.json()["events"] == len(w0)
            win = httpx.get(f"{url}/recordings/{rid}/window", trust_env=False)
            assert win.status_code == 200 and len(win.content) > 0

        # a reload answered by one process reaches the other
        assert httpx.post(url + "/admin/reload", trust_env=False).status_code == 200
        for _ in range(40):
            text = httpx.get(url + "/metrics", trust_env=False).text
            if _metric(text, "evpr_reloads_total", outcome="ok") == 2:
                break
            time.sleep(0.25)
        assert _metric(text, "evpr_reloads_total", outcome="ok") == 2

        # a process that dies is replaced, and the service keeps answering meanwhile. The
        # connections the kernel had already queued on the dead process's own SO_REUSEPORT
        # socket are reset with it (docs/service.md): those few may fail, no other may
        def post_or_reset(i: int) -> tuple[int, str] | None:
            try:
                return post(i)
            except httpx.TransportError:
                return None

        victim = int(sorted(pids)[0])
        os.kill(victim, signal.SIGKILL)
        replaced, resets, deadline = set(), 0, time.monotonic() + 60
        with ThreadPoolExecutor(4) as pool:
            while time.monotonic() < deadline and not replaced:
                answers = list(pool.map(post_or_reset, range(8)))
                resets += answers.count(None)
                answered = [a for a in answers if a is not None]
                assert answered and {code for code, _ in answered} == {200}
                replaced = {pid for _, pid in answered} - pids
            assert replaced, server.log()[-3000:]
            assert resets <= 16, resets
            # once replaced, every request is answered again
            answers = list(pool.map(post, range(16)))
        assert {code for code, _ in answers} == {200}
        text = httpx.get(url + "/metrics", trust_env=False).text
        assert _metric(text, "evpr_requests_in_flight") == 0  # the dead one's gauge is gone
    assert server.process.returncode in (0, -signal.SIGTERM), server.log()[-2000:]
    print(f"{sent} requests over {len(pids)} processes; the session's over {len(seen)}")


def test_shared_store_bounds_lru_ttl_and_two_handles(tmp_path):
    clock = FakeClock()
    db = tmp_path / "sessions.db"
    one = SharedSessionStore(db, max_sessions=2, history=3, ttl_s=10.0, clock=clock)
    two = SharedSessionStore(db, max_sessions=2, history=3, ttl_s=10.0, clock=clock)
    with one.hold("a") as (a, new):
        assert new
        for t in range(5):
            a.history.append(tiny_observation(float(t)))
        a.queries = 5
    with two.hold("a") as (a2, new):  # another handle (process) sees what the first wrote
        assert not new and [o.t_s for o in a2.history] == [2.0, 3.0, 4.0] and a2.queries == 5
    clock.t += 1
    with two.hold("b"):
        pass
    clock.t += 1
    with one.hold("a"):
        pass
    with one.hold("c"):  # full: the least recently used (b) is evicted
        pass
    assert two.get("b") is None and two.get("a") is not None and one.evicted == 1
    assert len(two) == 2 and {i["id"] for i in two.infos()} == {"a", "c"}
    clock.t += 10.5
    assert len(one) == 0
    with one.hold("a") as (again, new):
        assert new and len(again.history) == 0
    assert one.expired == 2 and one.created == 4
    assert two.reset("a") and not two.reset("a")
    with pytest.raises(ValueError, match="bad session id"), one.hold("../etc"):
        pass


def test_shared_store_rolls_back_a_failed_request(tmp_path):
    store = SharedSessionStore(tmp_path / "s.db", 10, 5, 60.0)
    with store.hold("r") as (s, _):
        s.history.append(tiny_observation(1.0))
        s.queries = 1
    with pytest.raises(RuntimeError), store.hold("r") as (s, _):
        s.history.append(tiny_observation(2.0))
        s.queries = 2
        raise RuntimeError("the request failed")
    kept = store.get("r")
    assert kept.queries == 1 and [o.t_s for o in kept.history] == [1.0]


def _hammer(path: str, n: int) -> None:
    store = SharedSessionStore(path, 10, 1000, 60.0)
    for _ in range(n):
        with store.hold("shared") as (s, _):
            s.queries += 1
            s.history.append(tiny_observation(float(s.queries)))


def test_shared_store_serialises_processes(tmp_path):
    """Two processes updating one session 60 times each: no update is lost."""
    path = str(tmp_path / "s.db")
    SharedSessionStore(path, 10, 1000, 60.0)
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_hammer, args=(path, 60)) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
        assert p.exitcode == 0
    s = SharedSessionStore(path, 10, 1000, 60.0).get("shared")
    assert s.queries == 120 and [o.t_s for o in s.history] == [float(i) for i in range(1, 121)]
