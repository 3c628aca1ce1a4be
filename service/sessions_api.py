"""``/sessions``: inspect and reset the service's sequence-matching sessions.

Sessions are created by ``POST /localize`` with a ``session`` id (an unknown or expired id
starts afresh); this router lists them, shows one, and resets (forgets) one.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Path, Request
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

from service.deps import AuthDep, SettingsDep
from service.schemas import ErrorOut
from service.sessions import SessionStore


async def get_sessions(request: Request) -> SessionStore:
    return request.app.state.sessions


SessionsDep = Annotated[SessionStore, Depends(get_sessions)]
SessionId = Annotated[str, Path(pattern=r"^[A-Za-z0-9._-]{1,64}$", description="session id")]

router = APIRouter(
    prefix="/sessions",
    tags=["sessions"],
    dependencies=[AuthDep],
    responses={s: {"model": ErrorOut} for s in (401, 404, 422)},
)


@router.get("")
def list_sessions(store: SessionsDep, s: SettingsDep) -> dict:
    """Live sessions and the store's bounds."""
    infos = store.infos()
    return {
        "count": len(infos),
        "limits": {
            "max_sessions": store.max_sessions,
            "history": store.history,
            "ttl_s": store.ttl_s,
            "sequence_length": s.sequence_length,
            "sequence_depth": s.sequence_depth,
        },
        "created": store.created,
        "evicted": store.evicted,
        "expired": store.expired,
        "sessions": infos,
    }


@router.get("/{session_id}")
def get_session(session_id: SessionId, store: SessionsDep) -> dict:
    """One session's state (404 when unknown or expired)."""
    session = store.get(session_id)
    if session is None:
        raise HTTPException(404, f"no session {session_id!r} (unknown, expired or reset)")
    return session.info(store.now(), store.ttl_s)


@router.delete("/{session_id}")
def reset_session(session_id: SessionId, store: SessionsDep) -> dict:
    """Forget a session: its next query starts afresh (404 when unknown or expired)."""
    if not store.reset(session_id):
        raise HTTPException(404, f"no session {session_id!r} (unknown, expired or reset)")
    return {"reset": True, "session": session_id}


class SessionCollector:
    """Prometheus collector of the store: ``evpr_sessions`` (live) and
    ``evpr_session_events_total{event=created|evicted|expired}``."""

    def __init__(self, store: SessionStore) -> None:
        self.store = store

    def describe(self):
        return []

    def collect(self):
        yield GaugeMetricFamily("evpr_sessions", "Live sequence sessions", value=len(self.store))
        c = CounterMetricFamily(
            "evpr_session_events", "Sessions created, evicted (LRU) and expired", labels=["event"]
        )
        for event in ("created", "evicted", "expired"):
            c.add_metric([event], getattr(self.store, event))
        yield c
