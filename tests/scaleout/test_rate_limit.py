"""Three replicas sharing Redis enforce one rate budget per key, not one per replica; with Redis down or
stalled a replica keeps limiting with a bucket of its own, and requests are not slowed by the wait."""

from __future__ import annotations

import shutil
import statistics
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from evaluation.datasets import Dataset
from tests.scaleout.fleet import GALLERY_IMAGES
from tests.scaleout.harness import RedisPrefix, RedisServer, Replica

pytestmark = pytest.mark.redis

RATE = 20.0
BURST = 20
SECONDS = 4.0


@pytest.fixture
def replicas(tmp_path: Path, scaleout_models: Path, needs_redis: str) -> Iterator[list[Replica]]:
    with RedisPrefix(needs_redis) as prefix:
        env = {
            "ACTIVEFACE_GALLERY_URL": "memory://",
            "ACTIVEFACE_SESSIONS_URL": needs_redis,
            "ACTIVEFACE_SESSIONS_KEY_PREFIX": prefix.prefix + "session:",
            "ACTIVEFACE_RATE_LIMIT_KEY_PREFIX": prefix.prefix + "ratelimit:",
            "ACTIVEFACE_RATE_LIMIT_PER_S": str(RATE),
            "ACTIVEFACE_RATE_LIMIT_BURST": str(BURST),
        }
        fleet = [Replica(f"r{i}", run_dir=tmp_path, models_dir=scaleout_models, env=env) for i in range(3)]
        try:
            for replica in fleet:
                replica.start()
            for replica in fleet:
                replica.wait_ready()
            yield fleet
        finally:
            for replica in fleet:
                replica.stop()


def test_one_budget_per_key_across_three_replicas(replicas: list[Replica]) -> None:
    # Every replica is asked as fast as it answers, for SECONDS; an anonymous (loopback) caller is one key.
    # Per-replica buckets would grant about 3 × (BURST + RATE × SECONDS); one shared bucket grants one.
    counts = {"allowed": 0, "limited": 0}
    sent: list[float] = []
    lock = threading.Lock()
    deadline = time.monotonic() + SECONDS

    def hammer(url: str) -> None:
        with httpx.Client(base_url=url, timeout=5.0) as client:
            while time.monotonic() < deadline:
                at = time.monotonic()
                status = client.get("/v1/persons", params={"limit": 1}).status_code
                with lock:
                    sent.append(at)
                    counts["limited" if status == 429 else "allowed"] += 1

    threads = [threading.Thread(target=hammer, args=(r.url,)) for r in replicas for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    # The bucket starts full at the first request and refills until the last one.
    budget = BURST + RATE * (max(sent) - min(sent))
    print(f"allowed {counts['allowed']} of {sum(counts.values())}, one-bucket budget {budget:.0f}")
    assert counts["limited"] > 0, counts
    assert abs(counts["allowed"] - budget) <= 0.1 * budget, (counts, budget)


# --- Redis down or stalled (issue 25.3) ---------------------------------------------------------------------

FALLBACK_RATE = 10.0
FALLBACK_BURST = 10


@pytest.fixture
def lone_replica(tmp_path: Path, scaleout_models: Path) -> Iterator[tuple[Replica, RedisServer]]:
    if shutil.which("redis-server") is None:
        pytest.skip("redis-server is not installed (needed for a private Redis that can be stopped)")
    redis_server = RedisServer(run_dir=tmp_path)
    redis_server.start()
    env = {
        "ACTIVEFACE_GALLERY_URL": "memory://",
        "ACTIVEFACE_SESSIONS_URL": redis_server.url,
        "ACTIVEFACE_RATE_LIMIT_PER_S": str(FALLBACK_RATE),
        "ACTIVEFACE_RATE_LIMIT_BURST": str(FALLBACK_BURST),
    }
    replica = Replica("lone", run_dir=tmp_path, models_dir=scaleout_models, env=env)
    try:
        replica.start()
        replica.wait_ready()
        yield replica, redis_server
    finally:
        redis_server.resume()
        replica.stop()
        redis_server.kill()


def _latencies(client: httpx.Client, image: bytes, count: int, *, every_s: float) -> list[float]:
    """``count`` recognize calls, one every ``every_s`` (inside the rate limit), each one's seconds."""
    out = []
    for _ in range(count):
        started = time.perf_counter()
        answer = client.post("/v1/recognize", files={"image": ("f.jpg", image, "image/jpeg")})
        out.append(time.perf_counter() - started)
        assert answer.status_code == 200, answer.text
        time.sleep(max(0.0, every_s - out[-1]))
    return out


def _hammer(url: str, seconds: float) -> tuple[int, int]:
    """(allowed, limited) for cheap requests sent as fast as they are answered, on two threads."""
    counts = [0, 0]
    lock = threading.Lock()
    deadline = time.monotonic() + seconds

    def run() -> None:
        with httpx.Client(base_url=url, timeout=5.0) as client:
            while time.monotonic() < deadline:
                status = client.get("/v1/persons", params={"limit": 1}).status_code
                with lock:
                    counts[status == 429] += 1

    threads = [threading.Thread(target=run) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return counts[0], counts[1]


def test_redis_stalled_or_down_keeps_the_limit_and_adds_a_bounded_delay(
    lone_replica: tuple[Replica, RedisServer], fixture_dataset: Dataset
) -> None:
    replica, redis_server = lone_replica
    image = (fixture_dataset.root / GALLERY_IMAGES["person01"]).read_bytes()
    with httpx.Client(base_url=replica.url, timeout=10.0) as client:
        _latencies(client, image, 2, every_s=0.25)  # warm-up
        healthy = _latencies(client, image, 12, every_s=0.25)
        redis_server.pause()
        # Over 6 s: the first call waits for Redis (0.1 s), then Redis is left alone for 5 s, then one
        # call probes it again (another 0.1 s wait) — every other call is as fast as with Redis healthy.
        stalled = _latencies(client, image, 24, every_s=0.25)
        stalled_limit = _hammer(replica.url, 2.0)
        redis_server.resume()
    redis_server.kill()
    down_limit = _hammer(replica.url, 2.0)

    added = [s - statistics.median(healthy) for s in stalled]
    print(
        f"recognize median {statistics.median(healthy) * 1e3:.0f} ms healthy, "
        f"{statistics.median(stalled) * 1e3:.0f} ms with Redis stalled (max {max(stalled) * 1e3:.0f} ms, "
        f"{sum(a > 0.08 for a in added)} of {len(stalled)} calls slower by > 80 ms); "
        f"limit with Redis stalled {stalled_limit}, down {down_limit} (allowed, limited)"
    )
    assert statistics.median(stalled) < statistics.median(healthy) + 0.05
    assert sum(a > 0.08 for a in added) <= 3  # the first call and one probe per 5 s
    assert max(stalled) < max(healthy) + 0.5
    # The local bucket: burst + rate x 2 s per replica, never unlimited (before: 496 through in 3 s).
    budget = FALLBACK_BURST + FALLBACK_RATE * 2.0
    for allowed, limited in (stalled_limit, down_limit):
        assert limited > 0 and allowed <= budget * 1.2 + 2, (allowed, limited)
