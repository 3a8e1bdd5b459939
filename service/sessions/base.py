"""The session record and the store protocol every backend implements."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

__all__ = ["SessionRecord", "SessionStore"]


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
    last_decision: dict[str, Any] | None = None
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
