"""Three replicas sharing Redis enforce one rate budget per key, not one per replica."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.scaleout.harness import RedisPrefix, Replica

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
