"""The per-key token bucket of :class:`service.auth.RateLimiter`, kept in Redis so replicas share it.

With sessions in Redis a robot's frames go to any replica; a bucket per process would give each key
``replicas × rate``. Here every replica takes its tokens from one Redis hash per key, in one Lua script
(read, refill, take, write: atomic on the server), timed by the Redis server's clock (``TIME``), so the
replicas' clocks never disagree about how many tokens have refilled.

When Redis cannot be reached the request is let through and a warning logged (at most every 10 s):
the limit protects the service from a runaway client, and turning a Redis outage into a refusal of
every request would be the larger outage. Nothing here imports FastAPI.
"""

from __future__ import annotations

import logging
import math
import time

import redis

from common.errors import RateLimited
from service.sessions.redis import redis_client

__all__ = ["DEFAULT_KEY_PREFIX", "RedisRateLimiter"]

logger = logging.getLogger(__name__)

#: Buckets are ``<prefix><key id>``.
DEFAULT_KEY_PREFIX = "activeface:ratelimit:"

# KEYS[1] bucket; ARGV: rate (tokens/s), burst, now (s; "" = the server's clock), ttl_ms.
# Returns {1, tokens left} when a token was taken, {0, tokens} when the bucket is empty. Numbers go in
# and out as strings: Lua numbers returned to redis are truncated to integers.
_TAKE = """
local rate = tonumber(ARGV[1])
local burst = tonumber(ARGV[2])
local now = tonumber(ARGV[3])
if not now then
  local t = redis.call('TIME')
  now = tonumber(t[1]) + tonumber(t[2]) / 1000000
end
local bucket = redis.call('HMGET', KEYS[1], 'tokens', 'at')
local tokens = tonumber(bucket[1])
local at = tonumber(bucket[2])
if not tokens then
  tokens = burst
  at = now
end
tokens = math.min(burst, tokens + math.max(0, now - at) * rate)
local taken = 0
if tokens >= 1 then
  tokens = tokens - 1
  taken = 1
end
redis.call('HSET', KEYS[1], 'tokens', tostring(tokens), 'at', tostring(now))
redis.call('PEXPIRE', KEYS[1], ARGV[4])
return {taken, tostring(tokens)}
"""

_WARN_EVERY_S = 10.0


class RedisRateLimiter:
    """Token bucket per key id in Redis: ``rate`` requests/s sustained, ``burst`` at once, fleet-wide.

    Usage (``create_app`` picks it when ``sessions_url`` is a Redis URL)::

        limiter = RedisRateLimiter("redis://redis:6379/0", rate=5.0, burst=20)
        limiter.check("robot-7")        # raises RateLimited (429, Retry-After) when the key's bucket is empty

    Same surface as :class:`service.auth.RateLimiter`: ``rate <= 0`` disables limiting, and ``now``
    (seconds, any epoch) replaces the Redis server's clock, for tests. A bucket expires once it would be
    full again (``burst / rate`` seconds idle), so idle keys leave nothing behind.
    """

    def __init__(
        self,
        url: str,
        *,
        rate: float,
        burst: int,
        key_prefix: str = DEFAULT_KEY_PREFIX,
        socket_timeout: float = 0.5,
    ) -> None:
        # Never retried by the client: a retried script could take two tokens for one request.
        self._client, self._where = redis_client(url, socket_timeout=socket_timeout)
        self.rate = rate
        self.burst = max(1, burst)
        self._prefix = key_prefix
        # Idle time after which the bucket is full again, so deleting it changes nothing; +1 s of slack.
        self._ttl_ms = math.ceil((self.burst / rate + 1.0) * 1000) if rate > 0 else 1000
        self._last_warning = -math.inf
        self._take = self._client.register_script(_TAKE)

    def __repr__(self) -> str:
        return (
            f"RedisRateLimiter({self._where}, prefix={self._prefix!r}, rate={self.rate:g}, "
            f"burst={self.burst})"
        )

    def check(self, key_id: str, *, now: float | None = None) -> None:
        """Take one token for ``key_id``; raises :class:`RateLimited` with ``retry_after`` when empty."""
        if self.rate <= 0:
            return
        try:
            taken, tokens = self._take(
                keys=[self._prefix + key_id],
                args=[repr(self.rate), self.burst, "" if now is None else repr(now), self._ttl_ms],
            )
        except redis.exceptions.RedisError as exc:
            self._warn_unavailable(exc)
            return
        if int(taken) == 1:
            return
        retry = (1.0 - float(tokens)) / self.rate
        raise RateLimited(
            f"rate limit of {self.rate:g} requests/s exceeded for key {key_id!r}",
            detail={"retry_after_s": round(retry, 3)},
            retry_after=retry,
        )

    def close(self) -> None:
        self._client.close()

    def _warn_unavailable(self, exc: Exception) -> None:
        now = time.monotonic()
        if now - self._last_warning >= _WARN_EVERY_S:
            self._last_warning = now
            logger.warning(
                "rate limit store %s unreachable (%s): requests are not rate limited meanwhile",
                self._where,
                type(exc).__name__,
            )
