"""Robot session storage behind one :class:`SessionStore` protocol: in-memory (default) or Redis (replicas).

Usage::

    sessions = open_session_store(None, ttl_s=300)                          # in-process
    sessions = open_session_store("redis://redis:6379/0", ttl_s=300)        # shared by every replica
"""

from service.sessions.base import REPLAY_WINDOW, SessionRecord, SessionStore, owned
from service.sessions.memory import MemorySessionStore

__all__ = [
    "REPLAY_WINDOW",
    "MemorySessionStore",
    "SessionRecord",
    "SessionStore",
    "open_session_store",
    "owned",
]


def open_session_store(
    url: str | None, *, ttl_s: float, key_prefix: str | None = None, timeout_s: float = 2.0
) -> SessionStore:
    """``None`` or ``memory://``: in-process store; ``redis://`` or ``rediss://``: ``RedisSessionStore``.

    ``key_prefix`` and ``timeout_s`` (connect and per-command) apply to Redis only (default prefix
    ``activeface:session:``). Other schemes are refused
    with a clear error that names the scheme only (a URL may carry a password).
    """
    if url is None or url == "memory://":
        return MemorySessionStore(ttl_s=ttl_s)
    scheme = url.split(":", 1)[0].lower()
    if scheme in ("redis", "rediss"):
        # Imported here: redis-py is an optional dependency (the "scale" extra).
        from service.sessions.redis import DEFAULT_KEY_PREFIX, RedisSessionStore

        return RedisSessionStore(
            url, ttl_s=ttl_s, key_prefix=key_prefix or DEFAULT_KEY_PREFIX, socket_timeout=timeout_s
        )
    raise ValueError(f"session store scheme {scheme!r} is not supported (use memory:// or redis://)")
