"""Service sessions: each keeps a robot's recent shortlists for sequence matching.

Memory is bounded three ways (``EVPR_`` settings): at most ``max_sessions`` sessions (the least
recently used is evicted to admit a new one), at most ``history`` shortlists per session (the
oldest is dropped), and a session idle for ``ttl_s`` seconds expires. State is in memory only:
a restart (or a reload to another index) starts every session afresh.

An unknown or expired session id is a fresh start, not an error: a robot that restarts, or
comes back after the TTL, simply localises again from one query (the answer says ``new``).
Requests to one session are serialised by its lock; a query older than the session's last one
is refused (409), since the filter needs time order.
"""

from __future__ import annotations

import re
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

from evpr.sequence import Observation

#: Session ids: 1-64 characters of letters, digits, ``.``, ``_``, ``-``.
SESSION_ID = re.compile(r"^[A-Za-z0-9._-]{1,64}$")


@dataclass
class Session:
    """One robot's state. ``lock`` serialises its requests; fields are read under it."""

    id: str
    history: deque[Observation]
    index_id: str | None = None
    created: float = 0.0
    last_used: float = 0.0
    queries: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    #: the sequence estimates of the last queries (``t_end_us, lat, lon, confidence``), oldest
    #: first, as long as the history: what the viewer draws when it follows the session
    trail: deque[tuple[int, float, float, float]] = field(default_factory=deque, repr=False)

    def nbytes(self) -> int:
        """Memory of the kept shortlists, bytes."""
        return sum(o.nbytes for o in list(self.history))

    def info(self, now: float, ttl_s: float) -> dict:
        last = self.history[-1].t_s if self.history else None
        return {
            "id": self.id,
            "queries": self.queries,
            "history": len(self.history),
            "last_t_us": None if last is None else int(round(last * 1e6)),
            "idle_s": round(now - self.last_used, 3),
            "expires_in_s": round(max(0.0, ttl_s - (now - self.last_used)), 3),
            "history_bytes": self.nbytes(),
            "index": self.index_id,
            "trail": [
                {"t_end_us": t, "lat": la, "lon": lo, "confidence": c}
                for t, la, lo, c in list(self.trail)
            ],
        }


class SessionStore:
    """Bounded, thread-safe sessions (LRU + TTL).

    Args:
        max_sessions: sessions kept at once (>= 1).
        history: shortlists kept per session (>= 1).
        ttl_s: seconds of idleness after which a session expires.
        clock: monotonic seconds (tests pass a fake one).
    """

    def __init__(
        self,
        max_sessions: int,
        history: int,
        ttl_s: float,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if max_sessions < 1 or history < 1 or not ttl_s > 0:
            raise ValueError("max_sessions and history must be >= 1 and ttl_s > 0")
        self.max_sessions = int(max_sessions)
        self.history = int(history)
        self.ttl_s = float(ttl_s)
        self._clock = clock
        self._lock = threading.Lock()
        self._sessions: OrderedDict[str, Session] = OrderedDict()
        self.created = 0
        self.evicted = 0
        self.expired = 0

    def _expire(self, now: float) -> None:
        """Drop idle sessions (the LRU end first); caller holds ``_lock``."""
        while self._sessions:
            sid, s = next(iter(self._sessions.items()))
            if now - s.last_used <= self.ttl_s:
                break
            del self._sessions[sid]
            self.expired += 1

    def acquire(self, session_id: str) -> tuple[Session, bool]:
        """The session (created if unknown or expired), marked used: ``(session, new)``.

        The caller then takes ``session.lock`` for its work on the history.
        """
        if not SESSION_ID.match(session_id):
            raise ValueError(f"bad session id {session_id!r}")
        now = self._clock()
        with self._lock:
            self._expire(now)
            s = self._sessions.get(session_id)
            new = s is None
            if new:
                while len(self._sessions) >= self.max_sessions:
                    self._sessions.popitem(last=False)
                    self.evicted += 1
                s = Session(session_id, deque(maxlen=self.history), created=now)
                self._sessions[session_id] = s
                self.created += 1
            else:
                self._sessions.move_to_end(session_id)
            s.last_used = now
            return s, new

    @contextmanager
    def hold(self, session_id: str) -> Iterator[tuple[Session, bool]]:
        """``(session, new)`` with the session's lock held: what a request does to it is
        atomic (:class:`service.shared_sessions.SharedSessionStore` has the same method)."""
        session, new = self.acquire(session_id)
        with session.lock:
            yield session, new

    def get(self, session_id: str) -> Session | None:
        """The live session, or None (unknown or expired); does not mark it used."""
        now = self._clock()
        with self._lock:
            self._expire(now)
            return self._sessions.get(session_id)

    def reset(self, session_id: str) -> bool:
        """Forget a session's history (it is removed); False if it did not exist."""
        with self._lock:
            return self._sessions.pop(session_id, None) is not None

    def clear(self) -> int:
        """Forget every session (a reload to another index); returns how many there were."""
        with self._lock:
            n = len(self._sessions)
            self._sessions.clear()
            return n

    def __len__(self) -> int:
        now = self._clock()
        with self._lock:
            self._expire(now)
            return len(self._sessions)

    def infos(self) -> list[dict]:
        now = self._clock()
        with self._lock:
            self._expire(now)
            sessions = list(self._sessions.values())
        return [s.info(now, self.ttl_s) for s in sessions]

    def now(self) -> float:
        return self._clock()
