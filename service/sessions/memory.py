"""In-process session store with TTL: the embedded default (sessions do not survive a restart)."""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable

from common.errors import BackendUnavailable, SessionConflict, SessionNotFound
from service.sessions.base import SessionRecord

__all__ = ["MemorySessionStore"]


class MemorySessionStore:
    """Sessions in a dict guarded by a lock; expired entries are dropped lazily and on every write.

    Usage::

        store = MemorySessionStore(ttl_s=300)
        record = store.create(record=SessionRecord(id="abc", policy="synthesis", config={}, state={}))
        store.update(record=dataclasses.replace(record, state=new_state), expected_version=record.version)
    """

    def __init__(
        self, *, ttl_s: float, clock: Callable[[], float] = time.time, max_sessions: int = 100_000
    ) -> None:
        if ttl_s <= 0:
            raise ValueError("ttl_s must be positive")
        self.ttl_s = ttl_s
        self._clock = clock
        self._max = max_sessions
        self._records: dict[str, SessionRecord] = {}
        self._lock = threading.Lock()

    def _purge(self, now: float) -> None:
        expired = [k for k, r in self._records.items() if r.expires_at <= now]
        for key in expired:
            del self._records[key]

    def _live(self, session_id: str, now: float) -> SessionRecord:
        record = self._records.get(session_id)
        if record is None or record.expires_at <= now:
            self._records.pop(session_id, None)
            raise SessionNotFound(f"session {session_id!r} does not exist or has expired")
        return record

    def create(self, *, record: SessionRecord) -> SessionRecord:
        with self._lock:
            now = self._clock()
            self._purge(now)
            if len(self._records) >= self._max:
                # Bounded memory: refuse rather than grow without limit under a flood of new sessions.
                raise BackendUnavailable("too many live sessions; retry later")
            if record.id in self._records:
                raise SessionConflict(f"session {record.id!r} already exists")
            stored = dataclasses.replace(record, version=1, created_at=now, expires_at=now + self.ttl_s)
            self._records[record.id] = stored
            return stored

    def get(self, *, session_id: str) -> SessionRecord:
        with self._lock:
            return self._live(session_id, self._clock())

    def update(self, *, record: SessionRecord, expected_version: int) -> SessionRecord:
        with self._lock:
            now = self._clock()
            current = self._live(record.id, now)
            if current.version != expected_version:
                raise SessionConflict(
                    f"session {record.id!r} was updated concurrently (version {current.version}, "
                    f"expected {expected_version}); resend the frame",
                    detail={"version": current.version},
                )
            stored = dataclasses.replace(
                record,
                version=current.version + 1,
                created_at=current.created_at,
                expires_at=now + self.ttl_s,
            )
            self._records[record.id] = stored
            return stored

    def delete(self, *, session_id: str) -> None:
        with self._lock:
            self._live(session_id, self._clock())
            del self._records[session_id]

    def count(self) -> int:
        with self._lock:
            self._purge(self._clock())
            return len(self._records)

    def close(self) -> None:
        with self._lock:
            self._records.clear()
