"""Sessions shared by the service's processes (``evpr serve --processes N``): one SQLite file.

Each process of a multi-process service answers whichever requests the kernel hands it, so a
robot's consecutive queries land on different processes; their sessions must be one store.
:class:`SharedSessionStore` has :class:`service.sessions.SessionStore`'s interface and bounds
(``max_sessions`` with LRU eviction, ``history``, ``ttl_s``) over a SQLite database in the
service's private run directory (WAL journal):

- ``hold(id)`` is one ``BEGIN IMMEDIATE`` transaction: expire, evict or create, read the
  session, let the request update it, write it back, commit. Writers wait for each other
  (``busy_timeout``), so requests to a session, from any process, are serialised, and a
  process killed mid-request leaves the last committed state (the transaction rolls back).
- A session is stored as a pickle of its history (the :class:`~evpr.sequence.Observation`
  shortlists, with the matching caches), trail, index id and count. The file is written only
  by the service, in a directory only its user can read (``mkdtemp``).

Costs: one transaction per session request (a few hundred µs: ``benchmarks/bench_sessions.py``)
and, since all session writes share the database lock, session requests are serialised across
the service (the filter itself runs in well under a millisecond).
"""

from __future__ import annotations

import pickle
import sqlite3
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from service.sessions import SESSION_ID, Session

_SCHEMA = """
CREATE TABLE IF NOT EXISTS sessions (
    id TEXT PRIMARY KEY, created REAL, last_used REAL, queries INTEGER, index_id TEXT,
    state BLOB
);
CREATE INDEX IF NOT EXISTS sessions_lru ON sessions (last_used);
CREATE TABLE IF NOT EXISTS counters (name TEXT PRIMARY KEY, value INTEGER);
INSERT OR IGNORE INTO counters VALUES ('created', 0), ('evicted', 0), ('expired', 0);
"""


class SharedSessionStore:
    """Bounded sessions in the SQLite file ``path``, shared by processes (LRU + TTL).

    Args:
        path: the database file (created with its tables if missing).
        max_sessions, history, ttl_s: as for :class:`service.sessions.SessionStore`.
        clock: wall-clock seconds, the same in every process (tests pass a fake one).
    """

    def __init__(
        self,
        path: Path,
        max_sessions: int,
        history: int,
        ttl_s: float,
        clock: Callable[[], float] = time.time,
    ) -> None:
        if max_sessions < 1 or history < 1 or not ttl_s > 0:
            raise ValueError("max_sessions and history must be >= 1 and ttl_s > 0")
        self.path = Path(path)
        self.max_sessions, self.history, self.ttl_s = int(max_sessions), int(history), float(ttl_s)
        self._clock = clock
        self._local = threading.local()
        with self._connection() as db:
            db.executescript(_SCHEMA)

    def _connection(self) -> sqlite3.Connection:
        db = getattr(self._local, "db", None)
        if db is None:
            db = sqlite3.connect(self.path, timeout=30.0, isolation_level=None)
            db.execute("PRAGMA journal_mode=WAL")
            db.execute("PRAGMA synchronous=NORMAL")
            self._local.db = db
        return db

    # --- the session of a request -------------------------------------------------------
    def _expire(self, db: sqlite3.Connection, now: float) -> None:
        n = db.execute("DELETE FROM sessions WHERE last_used < ?", (now - self.ttl_s,)).rowcount
        if n:
            db.execute("UPDATE counters SET value = value + ? WHERE name = 'expired'", (n,))

    def _decode(self, row) -> Session:
        sid, created, last_used, queries, index_id, state = row
        history, trail = pickle.loads(state)
        s = Session(sid, deque(history, maxlen=self.history), index_id, created, last_used)
        s.queries = queries
        s.trail = deque(trail, maxlen=self.history)
        return s

    @contextmanager
    def hold(self, session_id: str) -> Iterator[tuple[Session, bool]]:
        """``(session, new)`` inside one write transaction; what the caller changes is written
        back when the block ends (rolled back if it raises)."""
        if not SESSION_ID.match(session_id):
            raise ValueError(f"bad session id {session_id!r}")
        db = self._connection()
        db.execute("BEGIN IMMEDIATE")
        try:
            now = self._clock()
            self._expire(db, now)
            row = db.execute("SELECT * FROM sessions WHERE id = ?", (session_id,)).fetchone()
            new = row is None
            if new:
                (count,) = db.execute("SELECT COUNT(*) FROM sessions").fetchone()
                excess = count - self.max_sessions + 1
                if excess > 0:
                    db.execute(
                        "DELETE FROM sessions WHERE id IN "
                        "(SELECT id FROM sessions ORDER BY last_used LIMIT ?)",
                        (excess,),
                    )
                    db.execute(
                        "UPDATE counters SET value = value + ? WHERE name = 'evicted'", (excess,)
                    )
                db.execute("UPDATE counters SET value = value + 1 WHERE name = 'created'")
                session = Session(session_id, deque(maxlen=self.history), created=now)
            else:
                session = self._decode(row)
            session.last_used = now
            yield session, new
            state = pickle.dumps(
                (list(session.history), list(session.trail)), protocol=pickle.HIGHEST_PROTOCOL
            )
            db.execute(
                "INSERT OR REPLACE INTO sessions VALUES (?, ?, ?, ?, ?, ?)",
                (session.id, session.created, now, session.queries, session.index_id, state),
            )
            db.execute("COMMIT")
        except BaseException:
            db.execute("ROLLBACK")
            raise

    # --- inspection (the /sessions routes, metrics) -----------------------------------------
    def _live(self, where: str = "", args: tuple = ()) -> list[Session]:
        db = self._connection()
        cutoff = self._clock() - self.ttl_s
        rows = db.execute(
            f"SELECT * FROM sessions WHERE last_used >= ? {where} ORDER BY last_used",
            (cutoff, *args),
        ).fetchall()
        return [self._decode(r) for r in rows]

    def get(self, session_id: str) -> Session | None:
        """The live session, or None (unknown or expired); does not mark it used."""
        found = self._live("AND id = ?", (session_id,))
        return found[0] if found else None

    def reset(self, session_id: str) -> bool:
        """Forget a live session; False if there was none."""
        db = self._connection()
        cutoff = self._clock() - self.ttl_s
        sql = "DELETE FROM sessions WHERE id = ? AND last_used >= ?"
        return db.execute(sql, (session_id, cutoff)).rowcount > 0

    def clear(self) -> int:
        return self._connection().execute("DELETE FROM sessions").rowcount

    def __len__(self) -> int:
        cutoff = self._clock() - self.ttl_s
        sql = "SELECT COUNT(*) FROM sessions WHERE last_used >= ?"
        return int(self._connection().execute(sql, (cutoff,)).fetchone()[0])

    def infos(self) -> list[dict]:
        now = self._clock()
        return [s.info(now, self.ttl_s) for s in self._live()]

    def now(self) -> float:
        return self._clock()

    def _counter(self, name: str) -> int:
        sql = "SELECT value FROM counters WHERE name = ?"
        return int(self._connection().execute(sql, (name,)).fetchone()[0])

    @property
    def created(self) -> int:
        return self._counter("created")

    @property
    def evicted(self) -> int:
        return self._counter("evicted")

    @property
    def expired(self) -> int:
        return self._counter("expired")
