"""The Redis token bucket: same behaviour as the in-process one, one budget per key for every client."""

from __future__ import annotations

import socket
import threading
import time
import uuid
from collections.abc import Iterator

import pytest
import redis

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


def test_unreachable_redis_limits_in_this_process() -> None:
    # Issue 25 (3): with Redis down the limit used to vanish (496 requests through in 3 s against a budget
    # of 25). Port 1 on loopback refuses connections: the key is limited by the local bucket instead.
    limiter = RedisRateLimiter("redis://127.0.0.1:1/0", rate=1.0, burst=2, key_prefix=uuid.uuid4().hex)
    limiter.check("robot", now=50.0)
    limiter.check("robot", now=50.0)
    with pytest.raises(RateLimited):
        limiter.check("robot", now=50.0)
    assert limiter.local
    limiter.check("robot", now=51.0)  # refilled at the same rate


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_after_a_failure_redis_is_left_alone_then_probed_once(prefix: str) -> None:
    clock = _Clock()
    limiter = RedisRateLimiter(
        REDIS_URL, rate=100.0, burst=100, key_prefix=prefix, retry_after_failure_s=5.0, clock=clock
    )
    real = limiter._take
    calls: list[bool] = []

    def failing(**kwargs: object) -> object:
        calls.append(True)
        raise redis.exceptions.TimeoutError("stalled")

    limiter._take = failing  # type: ignore[assignment]
    for _ in range(20):
        limiter.check("robot")
    assert len(calls) == 1 and limiter.local  # one wait for Redis, then the local bucket
    clock.t = 5.1
    for _ in range(20):
        limiter.check("robot")
    assert len(calls) == 2  # one probe per interval
    clock.t = 10.2
    limiter._take = real  # type: ignore[method-assign]
    limiter.check("robot")  # the probe succeeds: the breaker closes
    assert not limiter.local
    limiter.check("robot")
    limiter.close()


def test_a_stalled_redis_delays_one_request_per_interval_by_at_most_the_timeout() -> None:
    # A listener that never answers: connections are accepted by the kernel, commands never answered.
    with socket.socket() as stalled:
        stalled.bind(("127.0.0.1", 0))
        stalled.listen(16)
        port = stalled.getsockname()[1]
        limiter = RedisRateLimiter(
            f"redis://127.0.0.1:{port}/0", rate=1000.0, burst=1000, key_prefix="x:", socket_timeout=0.1
        )
        waits = []
        for _ in range(50):
            started = time.perf_counter()
            limiter.check("robot")
            waits.append(time.perf_counter() - started)
        limiter.close()
    slow = [w for w in waits if w > 0.05]
    assert len(slow) == 1 and slow[0] < 0.3, waits  # the first call waited the timeout; none after it
    assert sum(waits) < 0.5
