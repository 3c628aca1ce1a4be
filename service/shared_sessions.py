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
- A session is a row (times, count, index id, trail) and one row per history entry: a pickle
  of the :class:`~evpr.sequence.Observation` shortlist with its matching caches (keyed by
  content, :attr:`~evpr.sequence.Observation.fingerprint`, so they stay valid in another
  process). A request writes only the entry it adds; entries never change once written, so
  each process keeps the ones it decoded (:data:`LOCAL_ENTRIES`) and reads only those another
  process added since. The file is written only by the service, in a directory only its user
  can read (``mkdtemp``).

Costs: one transaction per session request (``benchmarks/bench_sessions.py --shared``) and,
since all session writes share the database lock, session requests are serialised across the
service (the filter itself runs in well under a millisecond).
"""

from __future__ import annotations

import pickle
import sqlite3
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from evpr.sequence import Observation
from service.sessions import SESSION_ID, Session

_SCHEMA = """
CREATE TABLE IF NOT EXISTS sessions (
    id TEXT PRIMARY KEY, created REAL, last_used REAL, queries INTEGER, index_id TEXT,
    next_seq INTEGER, trail BLOB
);
CREATE INDEX IF NOT EXISTS sessions_lru ON sessions (last_used);
CREATE TABLE IF NOT EXISTS entries (
    session_id TEXT, seq INTEGER, obs BLOB, PRIMARY KEY (session_id, seq)
);
CREATE TABLE IF NOT EXISTS counters (name TEXT PRIMARY KEY, value INTEGER);
INSERT OR IGNORE INTO counters VALUES ('created', 0), ('evicted', 0), ('expired', 0);
"""
#: decoded history entries a process keeps (they never change once written)
LOCAL_ENTRIES = 4096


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
        self._entries: OrderedDict[tuple, Observation] = OrderedDict()
        self._entries_lock = threading.Lock()
        self._connection().executescript(_SCHEMA)

    def _connection(self) -> sqlite3.Connection:
        db = getattr(self._local, "db", None)
        if db is None:
            db = sqlite3.connect(self.path, timeout=30.0, isolation_level=None)
            db.execute("PRAGMA journal_mode=WAL")
            db.execute("PRAGMA synchronous=NORMAL")
            self._local.db = db
        return db

    # --- the session of a request -------------------------------------------------------
    def _drop(self, db: sqlite3.Connection, where: str, args: tuple, counter: str) -> None:
        """Delete the sessions ``where`` selects (and their entries), counted as ``counter``."""
        ids = [r[0] for r in db.execute(f"SELECT id FROM sessions WHERE {where}", args)]
        if ids:
            marks = ",".join("?" * len(ids))
            db.execute(f"DELETE FROM entries WHERE session_id IN ({marks})", ids)
            db.execute(f"DELETE FROM sessions WHERE id IN ({marks})", ids)
            sql = "UPDATE counters SET value = value + ? WHERE name = ?"
            db.execute(sql, (len(ids), counter))

    def _observations(self, db, sid: str, created: float) -> list[tuple[int, Observation]]:
        """``(seq, observation)`` of the session's kept entries, oldest first; decoded ones
        come from this process's cache."""
        seqs = [r[0] for r in db.execute(
            "SELECT seq FROM entries WHERE session_id = ? ORDER BY seq", (sid,)
        )]  # fmt: skip
        with self._entries_lock:
            have = {q: self._entries.get((sid, created, q)) for q in seqs}
        missing = [q for q, ob in have.items() if ob is None]
        if missing:
            marks = ",".join("?" * len(missing))
            rows = db.execute(
                f"SELECT seq, obs FROM entries WHERE session_id = ? AND seq IN ({marks})",
                (sid, *missing),
            )
            for q, blob in rows:
                have[q] = pickle.loads(blob)
        with self._entries_lock:
            for q in seqs:
                self._entries[(sid, created, q)] = have[q]
                self._entries.move_to_end((sid, created, q))
            while len(self._entries) > LOCAL_ENTRIES:
                self._entries.popitem(last=False)
        return [(q, have[q]) for q in seqs]

    def _session(self, db, row) -> tuple[Session, dict[int, int]]:
        """The session of a ``sessions`` row, and ``id(observation) -> seq`` of its entries."""
        sid, created, last_used, queries, index_id, _next, trail = row
        entries = self._observations(db, sid, created)
        s = Session(sid, deque((o for _, o in entries), maxlen=self.history), index_id, created)
        s.last_used, s.queries = last_used, queries
        s.trail = deque(pickle.loads(trail), maxlen=self.history)
        return s, {id(o): q for q, o in entries}

    @contextmanager
    def hold(self, session_id: str) -> Iterator[tuple[Session, bool]]:
        """``(session, new)`` inside one write transaction; what the caller changes is written
        back when the block ends (rolled back if it raises). Only history entries the request
        added are written; those it dropped are deleted."""
        if not SESSION_ID.match(session_id):
            raise ValueError(f"bad session id {session_id!r}")
        db = self._connection()
        db.execute("BEGIN IMMEDIATE")
        try:
            now = self._clock()
            self._drop(db, "last_used < ?", (now - self.ttl_s,), "expired")
            row = db.execute("SELECT * FROM sessions WHERE id = ?", (session_id,)).fetchone()
            new = row is None
            if new:
                (count,) = db.execute("SELECT COUNT(*) FROM sessions").fetchone()
                if count >= self.max_sessions:
                    lru = "id IN (SELECT id FROM sessions ORDER BY last_used LIMIT ?)"
                    self._drop(db, lru, (count - self.max_sessions + 1,), "evicted")
                db.execute("UPDATE counters SET value = value + 1 WHERE name = 'created'")
                session, stored, next_seq = Session(session_id, deque(maxlen=self.history)), {}, 0
                session.created = now
            else:
                session, stored = self._session(db, row)
                next_seq = row[5]
            session.last_used = now
            yield session, new
            kept = []
            for ob in session.history:
                q = stored.get(id(ob))
                if q is None:
                    q, next_seq = next_seq, next_seq + 1
                    blob = pickle.dumps(ob, protocol=pickle.HIGHEST_PROTOCOL)
                    db.execute("INSERT INTO entries VALUES (?, ?, ?)", (session.id, q, blob))
                    with self._entries_lock:
                        self._entries[(session.id, session.created, q)] = ob
                kept.append(q)
            gone = [q for q in stored.values() if q not in set(kept)]
            if gone:
                marks = ",".join("?" * len(gone))
                db.execute(
                    f"DELETE FROM entries WHERE session_id = ? AND seq IN ({marks})",
                    (session.id, *gone),
                )
            trail = pickle.dumps(list(session.trail), protocol=pickle.HIGHEST_PROTOCOL)
            db.execute(
                "INSERT OR REPLACE INTO sessions VALUES (?, ?, ?, ?, ?, ?, ?)",
                (session.id, session.created, now, session.queries, session.index_id,
                 next_seq, trail),
            )  # fmt: skip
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
        return [self._session(db, r)[0] for r in rows]

    def get(self, session_id: str) -> Session | None:
        """The live session, or None (unknown or expired); does not mark it used."""
        found = self._live("AND id = ?", (session_id,))
        return found[0] if found else None

    def reset(self, session_id: str) -> bool:
        """Forget a live session; False if there was none."""
        db = self._connection()
        cutoff = self._clock() - self.ttl_s
        db.execute("BEGIN IMMEDIATE")
        n = db.execute(
            "DELETE FROM sessions WHERE id = ? AND last_used >= ?", (session_id, cutoff)
        ).rowcount
        db.execute("DELETE FROM entries WHERE session_id = ?", (session_id,))
        db.execute("COMMIT")
        return n > 0

    def clear(self) -> int:
        db = self._connection()
        db.execute("BEGIN IMMEDIATE")
        n = db.execute("DELETE FROM sessions").rowcount
        db.execute("DELETE FROM entries")
        db.execute("COMMIT")
        return n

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
