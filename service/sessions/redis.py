"""Robot sessions in Redis, shared by every replica: one hash per session, expiring with its TTL.

Layout: ``<key_prefix><session id>`` is a hash with fields ``v`` (version), ``c`` (created_at), ``e``
(expires_at, informational) and ``d`` (the rest of the :class:`SessionRecord` as JSON). Redis enforces
the TTL (``PEXPIRE``), so an expired session is gone for every replica at the same moment.

Why these choices:

* **Version outside the JSON.** The atomic update is a Lua script that compares ``v`` with the expected
  version and writes ``d`` only on a match, all in one server step, so of two frames of one session
  processed at once exactly one wins and the other gets ``SessionConflict`` (409). The script never decodes
  the JSON: Redis's cjson would round floats (target embeddings) to 14 digits on the way back out.
* **No client-side retries.** redis-py retries failed commands by default; a retried update whose first
  attempt did reach the server would then report a conflict for its own write. A failure surfaces as
  ``BackendUnavailable`` (503 with Retry-After) and the robot resends the frame.
* **Tolerant reading.** Unknown JSON fields are ignored and missing ones take their defaults, so replicas
  of two releases can share sessions during a rolling deploy.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
import urllib.parse
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, NoReturn

import redis
from redis.backoff import NoBackoff
from redis.retry import Retry

from common.errors import BackendUnavailable, SessionConflict, SessionNotFound
from service.sessions.base import SessionRecord

__all__ = ["DEFAULT_KEY_PREFIX", "RedisSessionStore", "redis_client"]

#: Keys are ``<prefix><session id>``; a prefix per deployment lets several share one Redis database.
DEFAULT_KEY_PREFIX = "activeface:session:"

# Fields kept outside the JSON blob (see the module docstring).
_OUTSIDE_JSON = frozenset({"id", "version", "created_at", "expires_at"})
_FIELDS = {f.name for f in dataclasses.fields(SessionRecord)}

# KEYS[1] session; ARGV: version, created_at, expires_at, json, ttl_ms. Returns 1, or 0 if the id exists.
_CREATE = """
if redis.call('EXISTS', KEYS[1]) == 1 then return 0 end
redis.call('HSET', KEYS[1], 'v', ARGV[1], 'c', ARGV[2], 'e', ARGV[3], 'd', ARGV[4])
redis.call('PEXPIRE', KEYS[1], ARGV[5])
return 1
"""

# KEYS[1] session; ARGV: expected version, expires_at, json, ttl_ms.
# Returns {'missing'}, {'conflict', current version} or {'ok', new version, created_at}.
_UPDATE = """
local current = redis.call('HMGET', KEYS[1], 'v', 'c')
if not current[1] then return {'missing'} end
if tonumber(current[1]) ~= tonumber(ARGV[1]) then return {'conflict', current[1]} end
local version = tostring(tonumber(current[1]) + 1)
redis.call('HSET', KEYS[1], 'v', version, 'e', ARGV[2], 'd', ARGV[3])
redis.call('PEXPIRE', KEYS[1], ARGV[4])
return {'ok', version, current[2]}
"""

# Errors that mean "Redis cannot serve this now": unreachable, timed out, loading, read-only replica
# after a failover, out of memory. Other ResponseErrors (a script bug) stay visible.
_UNAVAILABLE: tuple[type[Exception], ...] = (
    redis.exceptions.ConnectionError,
    redis.exceptions.TimeoutError,
    redis.exceptions.ReadOnlyError,
    redis.exceptions.OutOfMemoryError,
    redis.exceptions.ClusterDownError,
)


def redis_client(url: str, *, socket_timeout: float) -> tuple[redis.Redis, str]:
    """A client for ``url`` (``redis://`` or ``rediss://``) that gives up after ``socket_timeout`` and
    never retries a command by itself (a retried write could apply twice), and the server's address
    for messages (no password). ``ValueError`` for any other URL."""
    parts = urllib.parse.urlsplit(url)
    if parts.scheme not in ("redis", "rediss"):
        raise ValueError(f"expected a redis:// or rediss:// URL, got scheme {parts.scheme!r}")
    db = parts.path.lstrip("/") or "0"
    where = f"{parts.scheme}://{parts.hostname or 'localhost'}:{parts.port or 6379}/{db}"
    try:
        client: redis.Redis = redis.Redis.from_url(
            url,
            decode_responses=True,
            socket_timeout=socket_timeout,
            socket_connect_timeout=socket_timeout,
            # No health_check_interval: the pool already replaces a connection the server closed
            # (restart, CLIENT KILL, idle timeout) before lending it; tests/service/sessions checks.
            retry=Retry(NoBackoff(), 0),
        )
    except ValueError as exc:
        # redis-py's message can quote the URL; keep the password out of logs.
        raise ValueError("malformed Redis URL (check host, port, database and options)") from exc
    return client, where


class RedisSessionStore:
    """A :class:`~service.sessions.base.SessionStore` in Redis: TTL, atomic versioned updates, shared.

    Usage::

        store = RedisSessionStore("redis://:password@redis:6379/0", ttl_s=300)
        # or open_session_store(settings.sessions_url, ttl_s=settings.session_ttl_s)
        record = store.create(record=SessionRecord(id=sid, policy="synthesis", config={}, state={}))
        store.update(record=dataclasses.replace(record, state=new), expected_version=record.version)

    Parameters:

    * ``url`` — ``redis://[[user]:password@]host[:port][/db]`` or ``rediss://`` (TLS).
    * ``ttl_s`` — idle lifetime: every create and update sets the expiry to now + ``ttl_s``.
    * ``key_prefix`` — prepended to every session id (:data:`DEFAULT_KEY_PREFIX`).
    * ``socket_timeout`` — seconds for connecting and for each command before ``BackendUnavailable``.

    ``create`` refuses an id that is already live (``SessionConflict``) instead of overwriting another
    robot's session. ``count`` walks the prefix with ``SCAN`` (O(keys in the database)): fine for health
    and metrics, not for a hot path. Using the store after :meth:`close` raises ``RuntimeError``.
    ``repr`` shows host, port, database and prefix, never the password.
    """

    def __init__(
        self,
        url: str,
        *,
        ttl_s: float,
        key_prefix: str = DEFAULT_KEY_PREFIX,
        socket_timeout: float = 2.0,
        clock: Callable[[], float] = time.time,
    ) -> None:
        if ttl_s <= 0:
            raise ValueError("ttl_s must be positive")
        self._client, self._where = redis_client(url, socket_timeout=socket_timeout)
        self.ttl_s = ttl_s
        self._ttl_ms = max(1, math.ceil(ttl_s * 1000))
        self._prefix = key_prefix
        self._clock = clock
        self._password = urllib.parse.unquote(urllib.parse.urlsplit(url).password or "")
        self._closed = False
        self._create = self._client.register_script(_CREATE)
        self._update = self._client.register_script(_UPDATE)

    def __enter__(self) -> RedisSessionStore:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"RedisSessionStore({self._where}, prefix={self._prefix!r}, ttl_s={self.ttl_s})"

    @property
    def key_prefix(self) -> str:
        return self._prefix

    def ping(self) -> None:
        """Raise ``BackendUnavailable`` unless Redis answers (for readiness checks)."""
        with self._translated():
            self._client.ping()

    def create(self, *, record: SessionRecord) -> SessionRecord:
        now = self._clock()
        stored = dataclasses.replace(record, version=1, created_at=now, expires_at=now + self.ttl_s)
        with self._translated():
            created = self._create(
                keys=[self._key(record.id)],
                args=[1, repr(now), repr(stored.expires_at), _dump(stored), self._ttl_ms],
            )
        if int(created) != 1:
            raise SessionConflict(
                f"session {record.id!r} already exists; start a new session", detail={"session_id": record.id}
            )
        return stored

    def get(self, *, session_id: str) -> SessionRecord:
        with self._translated():
            fields = self._client.hmget(self._key(session_id), ["v", "c", "e", "d"])
        # decode_responses=True: str at run time; redis-py's types cannot say so.
        version, created, expires, data = (None if f is None else str(f) for f in fields)
        if version is None or data is None:
            _not_found(session_id)
        return _load(
            session_id,
            data,
            version=int(version),
            created_at=float(created or 0.0),
            expires_at=float(expires or 0.0),
        )

    def update(self, *, record: SessionRecord, expected_version: int) -> SessionRecord:
        expires_at = self._clock() + self.ttl_s
        with self._translated():
            result: list[str] = self._update(
                keys=[self._key(record.id)],
                args=[expected_version, repr(expires_at), _dump(record), self._ttl_ms],
            )
        if result[0] == "missing":
            _not_found(record.id)
        if result[0] == "conflict":
            current = int(result[1])
            raise SessionConflict(
                f"session {record.id!r} was updated concurrently (version {current}, "
                f"expected {expected_version}); resend the frame",
                detail={"version": current},
            )
        return dataclasses.replace(
            record, version=int(result[1]), created_at=float(result[2]), expires_at=expires_at
        )

    def delete(self, *, session_id: str) -> None:
        with self._translated():
            deleted = int(self._client.delete(self._key(session_id)))
        if deleted == 0:
            _not_found(session_id)

    def count(self) -> int:
        # SCAN does not return keys whose TTL has passed, so this counts live sessions only.
        pattern = _glob_escape(self._prefix) + "*"
        with self._translated():
            return sum(1 for _ in self._client.scan_iter(match=pattern, count=1000))

    def ids(self, *, limit: int) -> list[str]:
        pattern = _glob_escape(self._prefix) + "*"
        found: list[str] = []
        with self._translated():
            for key in self._client.scan_iter(match=pattern, count=1000):
                found.append((key.decode() if isinstance(key, bytes) else str(key))[len(self._prefix) :])
                if len(found) >= limit:
                    break
        return found

    def close(self) -> None:
        """Close the connection pool. Idempotent."""
        if not self._closed:
            self._closed = True
            self._client.close()

    # --- internals ----------------------------------------------------------------------------------------
    def _key(self, session_id: str) -> str:
        return self._prefix + session_id

    @contextmanager
    def _translated(self) -> Iterator[None]:
        if self._closed:
            raise RuntimeError(f"{self!r} is closed")
        try:
            yield
        except _UNAVAILABLE as exc:
            reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            if self._password:  # redis-py does not echo passwords; scrub anyway, this reaches clients
                reason = reason.replace(self._password, "***")
            raise BackendUnavailable(f"session store {self._where} is unavailable: {reason}") from exc


def _dump(record: SessionRecord) -> str:
    data = {k: v for k, v in dataclasses.asdict(record).items() if k not in _OUTSIDE_JSON}
    return json.dumps(data, separators=(",", ":"))


def _load(session_id: str, data: str, *, version: int, created_at: float, expires_at: float) -> SessionRecord:
    fields: dict[str, Any] = {k: v for k, v in json.loads(data).items() if k in _FIELDS - _OUTSIDE_JSON}
    return SessionRecord(
        id=session_id, version=version, created_at=created_at, expires_at=expires_at, **fields
    )


def _not_found(session_id: str) -> NoReturn:
    raise SessionNotFound(f"session {session_id!r} does not exist or has expired")


def _glob_escape(text: str) -> str:
    # SCAN MATCH is a glob: a prefix containing * ? [ ] or \\ must match only itself.
    return "".join("\\" + ch if ch in "*?[]\\" else ch for ch in text)
