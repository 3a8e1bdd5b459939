"""The Redis token bucket: same behaviour as the in-process one, one budget per key for every client."""

from __future__ import annotations

import threading
import uuid
from collections.abc import Iterator

import pytest

from common.errors import RateLimited
from service.rate_limit_redis import RedisRateLimiter
from tests.scaleout.harness import REDIS_URL, RedisPrefix

pytestmark = pytest.mark.redis


@pytest.fixture
def prefix(needs_redis: str) -> Iterator[str]:
    with RedisPrefix(REDIS_URL) as p:
        yield p.prefix


def test_burst_then_refill_by_rate(prefix: str) -> None:
    limiter = RedisRateLimiter(REDIS_URL, rate=2.0, burst=3, key_prefix=prefix)
    for _ in range(3):
        limiter.check("robot", now=100.0)
    with pytest.raises(RateLimited) as caught:
        limiter.check("robot", now=100.0)
    assert caught.value.retry_after == pytest.approx(0.5, abs=1e-6)
    limiter.check("robot", now=100.5)  # one token refilled after 1 / rate seconds
    with pytest.raises(RateLimited):
        limiter.check("robot", now=100.5)
    limiter.check("other", now=100.5)  # every key has its own bucket
    limiter.close()


def test_two_limiters_share_one_budget(prefix: str) -> None:
    # Two replicas' limiters: tokens taken through one are gone for the other.
    a = RedisRateLimiter(REDIS_URL, rate=1.0, burst=4, key_prefix=prefix)
    b = RedisRateLimiter(REDIS_URL, rate=1.0, burst=4, key_prefix=prefix)
    a.check("robot", now=10.0)
    b.check("robot", now=10.0)
    a.check("robot", now=10.0)
    b.check("robot", now=10.0)
    with pytest.raises(RateLimited):
        a.check("robot", now=10.0)
    with pytest.raises(RateLimited):
        b.check("robot", now=10.0)


def test_concurrent_takes_never_overspend(prefix: str) -> None:
    limiter = RedisRateLimiter(REDIS_URL, rate=0.001, burst=50, key_prefix=prefix)
    granted = []
    lock = threading.Lock()

    def worker() -> None:
        for _ in range(20):
            try:
                limiter.check("robot")
            except RateLimited:
                continue
            with lock:
                granted.append(1)

    threads = [threading.Thread(target=worker) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(granted) == 50  # 160 attempts, exactly the burst granted: the script is atomic


def test_unreachable_redis_lets_requests_through() -> None:
    # Port 1 on loopback refuses connections: the limit is skipped, not turned into an error.
    limiter = RedisRateLimiter("redis://127.0.0.1:1/0", rate=1.0, burst=1, key_prefix=uuid.uuid4().hex)
    for _ in range(3):
        limiter.check("robot")


def test_disabled_when_rate_is_zero() -> None:
    limiter = RedisRateLimiter("redis://127.0.0.1:1/0", rate=0.0, burst=1)
    limiter.check("robot")
