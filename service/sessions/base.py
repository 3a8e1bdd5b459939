"""The session record and the store protocol every backend implements."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from common.errors import SessionNotFound

__all__ = ["REPLAY_WINDOW", "SessionRecord", "SessionStore", "owned"]

#: Answers kept per session for replay: a retry is of the last frame or two; keep a few more.
REPLAY_WINDOW = 8


@dataclass(frozen=True, slots=True, kw_only=True)
class SessionRecord:
    """One robot session as stored: the policy's JSON state plus what the service tracks around it.

    ``version`` increases on every update; a writer passes the version it read, so two frames of one
    session processed at once cannot silently overwrite each other (the loser gets a 409).
    """

    id: str
    policy: str
    config: dict[str, Any]
    state: dict[str, Any]
    version: int = 0
    # The target face of the previous frame, so the next frame can find the same person among several.
    target_embedding: list[float] | None = None
    target_box: list[float] | None = None
    # The target face's embedding of every real frame so far: what a correction of the session's answer
    # ("that's not X", service.corrections) links to the person (a record from before: none).
    frame_embeddings: list[list[float]] = field(default_factory=list)
    last_decision: dict[str, Any] | None = None
    # The key id that started the session: only it may read, drive or delete it (None: a record
    # written before sessions had owners, or by an open service where every caller is the same).
    owner: str | None = None
    # Frames applied so far, and the answers to the last REPLAY_WINDOW of them keyed by their seq, so a
    # retried frame (its answer lost, e.g. to a timeout after the write landed) is answered again
    # instead of being applied twice. They live in the record so every replica can replay them.
    seq: int = 0
    replies: dict[str, dict[str, Any]] = field(default_factory=dict)
    created_at: float = 0.0
    expires_at: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class SessionStore(Protocol):
    """Keyword-only CRUD with TTL and optimistic concurrency."""

    ttl_s: float

    def create(self, *, record: SessionRecord) -> SessionRecord:
        """Store a new session (version 1, fresh expiry) and return it as stored."""
        ...

    def get(self, *, session_id: str) -> SessionRecord:
        """The live session; raises ``SessionNotFound`` when unknown or expired."""
        ...

    def update(self, *, record: SessionRecord, expected_version: int) -> SessionRecord:
        """Replace the session if its stored version is ``expected_version``; refreshes the expiry.

        Raises ``SessionNotFound`` (gone or expired) or ``Conflict`` (stale version).
        """
        ...

    def delete(self, *, session_id: str) -> None:
        """Remove the session; raises ``SessionNotFound`` when unknown."""
        ...

    def count(self) -> int:
        """Live sessions (expired ones are not counted)."""
        ...

    def ids(self, *, limit: int) -> list[str]:
        """Up to ``limit`` live session ids (for the console's list; the order is the backend's)."""
        ...

    def close(self) -> None: ...


def owned(record: SessionRecord, *, key_id: str) -> SessionRecord:
    """``record`` if ``key_id`` may use it; otherwise ``SessionNotFound``, exactly as for an unknown id,
    so one robot can neither use another's session nor learn that it exists."""
    if record.owner is not None and record.owner != key_id:
        raise SessionNotFound(f"session {record.id!r} does not exist or has expired")
    return record
