"""The per-key token bucket of :class:`service.auth.RateLimiter`, kept in Redis so replicas share it.

With sessions in Redis a robot's frames go to any replica; a bucket per process would give each key
``replicas × rate``. Here every replica takes its tokens from one Redis hash per key, in one Lua script
(read, refill, take, write: atomic on the server), timed by the Redis server's clock (``TIME``), so the
replicas' clocks never disagree about how many tokens have refilled.

When Redis cannot be reached, is stalled or fails, the limit does not disappear (the issue-25 probe got
496 requests through in 3 s against a budget of 25) and requests that need nothing from Redis are not
slowed (a stalled Redis made every ``/v1/recognize`` wait the full timeout):

* each call waits at most ``socket_timeout`` (default 0.1 s: the script answers in well under 1 ms);
* after a failure the key is limited by a bucket in this process (:class:`service.auth.RateLimiter`,
  same rate and burst: during the outage a key gets up to ``replicas × rate`` across the fleet, never
  unlimited), and Redis is not asked again for ``retry_after_failure_s`` (a circuit breaker);
* then one request tries Redis again (the others stay local until it answered); success closes the
  breaker, another failure opens it for another interval. So a stalled Redis delays one request per
  interval by at most ``socket_timeout``.

A warning is logged when the breaker opens (at most every 10 s) and when Redis answers again. Nothing
here imports FastAPI.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable

import redis

from common.errors import RateLimited
from service.auth import RateLimiter
from service.sessions.redis import redis_client

__all__ = ["DEFAULT_KEY_PREFIX", "DEFAULT_RETRY_AFTER_FAILURE_S", "DEFAULT_TIMEOUT_S", "RedisRateLimiter"]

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
#: Default wait for one Redis call, and how long Redis is left alone after a failure.
DEFAULT_TIMEOUT_S = 0.1
DEFAULT_RETRY_AFTER_FAILURE_S = 5.0


class RedisRateLimiter:
    """Token bucket per key id in Redis: ``rate`` requests/s sustained, ``burst`` at once, fleet-wide.

    Usage (``create_app`` picks it when ``sessions_url`` is a Redis URL)::

        limiter = RedisRateLimiter("redis://redis:6379/0", rate=5.0, burst=20)
        limiter.check("robot-7")        # raises RateLimited (429, Retry-After) when the key's bucket is empty

    Same surface as :class:`service.auth.RateLimiter`: ``rate <= 0`` disables limiting, and ``now``
    (seconds, any epoch) replaces the Redis server's clock, for tests. A bucket expires once it would be
    full again (``burst / rate`` seconds idle), so idle keys leave nothing behind. ``socket_timeout`` and
    ``retry_after_failure_s`` shape the fallback (module docstring); ``clock`` (monotonic seconds) times
    the breaker, for tests. :attr:`local` says whether the breaker is open (limiting in this process).
    """

    def __init__(
        self,
        url: str,
        *,
        rate: float,
        burst: int,
        key_prefix: str = DEFAULT_KEY_PREFIX,
        socket_timeout: float = DEFAULT_TIMEOUT_S,
        retry_after_failure_s: float = DEFAULT_RETRY_AFTER_FAILURE_S,
        clock: Callable[[], float] = time.monotonic,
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
        self._fallback = RateLimiter(rate=rate, burst=burst)
        self._retry_s = retry_after_failure_s
        self._clock = clock
        # The breaker: Redis is asked only when the clock has passed _skip_until (-inf: closed).
        self._skip_until = -math.inf
        self._breaker = threading.Lock()

    def __repr__(self) -> str:
        return (
            f"RedisRateLimiter({self._where}, prefix={self._prefix!r}, rate={self.rate:g}, "
            f"burst={self.burst})"
        )

    def check(self, key_id: str, *, now: float | None = None) -> None:
        """Take one token for ``key_id``; raises :class:`RateLimited` with ``retry_after`` when empty."""
        if self.rate <= 0:
            return
        if not self._ask_redis():
            self._fallback.check(key_id, now=now)
            return
        try:
            taken, tokens = self._take(
                keys=[self._prefix + key_id],
                args=[repr(self.rate), self.burst, "" if now is None else repr(now), self._ttl_ms],
            )
        except redis.exceptions.RedisError as exc:
            self._open(exc)
            self._fallback.check(key_id, now=now)
            return
        self._close()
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

    @property
    def local(self) -> bool:
        """Whether requests are limited in this process now (Redis failed within the last interval)."""
        return self._clock() < self._skip_until

    def _ask_redis(self) -> bool:
        """Whether this call should ask Redis: always while it answers; after a failure, one call per
        ``retry_after_failure_s`` (the others keep to the local bucket while it is in flight)."""
        with self._breaker:
            now = self._clock()
            if self._skip_until == -math.inf:
                return True
            if now < self._skip_until:
                return False
            self._skip_until = now + self._retry_s  # this call is the probe; the rest wait for it
            return True

    def _open(self, exc: Exception) -> None:
        with self._breaker:
            self._skip_until = self._clock() + self._retry_s
        now = time.monotonic()
        if now - self._last_warning >= _WARN_EVERY_S:
            self._last_warning = now
            logger.warning(
                "rate limit store %s failed (%s): limiting in this process, asking again in %.0f s",
                self._where,
                type(exc).__name__,
                self._retry_s,
            )

    def _close(self) -> None:
        if self._skip_until == -math.inf:  # the common case, without the lock
            return
        with self._breaker:
            self._skip_until = -math.inf
        logger.warning("rate limit store %s answers again: the fleet-wide limit is back", self._where)
