"""What only the Redis session store promises: layout and TTL in Redis, prefixes, errors, no secrets."""

from __future__ import annotations

import json
import math

import pytest
import redis

from common.errors import BackendUnavailable, SessionConflict
from service.sessions import MemorySessionStore, SessionRecord, open_session_store
from service.sessions.redis import DEFAULT_KEY_PREFIX, RedisSessionStore

# Loopback port 1: nothing listens there, so connecting fails at once.
DEAD_URL = "redis://:hunter2@127.0.0.1:1/0"


def new(session_id: str = "s1") -> SessionRecord:
    return SessionRecord(id=session_id, policy="synthesis", config={}, state={"step": 0})


@pytest.fixture
def client(redis_url: str) -> redis.Redis:
    return redis.Redis.from_url(redis_url, decode_responses=True)


@pytest.fixture
def store(redis_url: str, redis_prefix: str) -> RedisSessionStore:
    return RedisSessionStore(redis_url, ttl_s=30.0, key_prefix=redis_prefix)


@pytest.mark.redis
def test_layout_and_ttl_in_redis(store: RedisSessionStore, client: redis.Redis, redis_prefix: str) -> None:
    created = store.create(record=new())

    key = redis_prefix + "s1"
    stored = client.hgetall(key)
    assert stored["v"] == "1" and float(stored["c"]) == created.created_at
    assert json.loads(stored["d"])["state"] == {"step": 0}
    assert "version" not in json.loads(stored["d"])  # the version lives outside the JSON only
    assert 29_000 < client.pttl(key) <= 30_000


@pytest.mark.redis
def test_create_refuses_a_live_id(store: RedisSessionStore) -> None:
    store.create(record=new())
    with pytest.raises(SessionConflict):
        store.create(record=new())
    assert store.get(session_id="s1").version == 1


@pytest.mark.redis
def test_unknown_json_fields_are_ignored(
    store: RedisSessionStore, client: redis.Redis, redis_prefix: str
) -> None:
    # A newer release wrote a field this one does not know (rolling deploy).
    data = {"policy": "synthesis", "config": {}, "state": {}, "added_later": 1}
    client.hset(redis_prefix + "s1", mapping={"v": "3", "c": "1.5", "e": "9.5", "d": json.dumps(data)})

    got = store.get(session_id="s1")

    assert (got.version, got.created_at, got.policy, got.extra) == (3, 1.5, "synthesis", {})


@pytest.mark.redis
def test_prefixes_separate_deployments(redis_url: str, redis_prefix: str) -> None:
    one = RedisSessionStore(redis_url, ttl_s=30, key_prefix=redis_prefix + "a[*]:")
    two = RedisSessionStore(redis_url, ttl_s=30, key_prefix=redis_prefix + "ab:")
    try:
        one.create(record=new())
        two.create(record=new())
        two.create(record=new("s2"))
        assert (one.count(), two.count()) == (1, 2)  # glob characters in a prefix match only themselves
        assert one.get(session_id="s1").id == "s1"
    finally:
        one.close()
        two.close()


@pytest.mark.redis
def test_connection_closed_by_the_server_is_replaced(store: RedisSessionStore, client: redis.Redis) -> None:
    store.create(record=new())
    assert int(client.client_kill_filter(skipme=True)) >= 1  # as a Redis restart would

    assert store.get(session_id="s1").version == 1  # no error: the pool reconnected


def test_unreachable_redis_is_backend_unavailable_without_the_password() -> None:
    store = RedisSessionStore(DEAD_URL, ttl_s=30, socket_timeout=0.5)
    try:
        for call in (
            lambda: store.create(record=new()),
            lambda: store.get(session_id="s1"),
            lambda: store.update(record=new(), expected_version=1),
            lambda: store.delete(session_id="s1"),
            store.count,
            store.ping,
        ):
            with pytest.raises(BackendUnavailable) as err:
                call()
            assert err.value.status_code == 503
            assert "hunter2" not in str(err.value)
            assert isinstance(err.value.__cause__, redis.exceptions.ConnectionError)
        assert "hunter2" not in repr(store) and "127.0.0.1:1/0" in repr(store)
    finally:
        store.close()


def test_closed_store_refuses_use() -> None:
    store = RedisSessionStore(DEAD_URL, ttl_s=30)
    store.close()
    store.close()
    with pytest.raises(RuntimeError, match="closed"):
        store.get(session_id="s1")


def test_ttl_is_rounded_up_to_whole_milliseconds() -> None:
    store = RedisSessionStore(DEAD_URL, ttl_s=0.0004)
    assert store._ttl_ms == 1 == math.ceil(0.0004 * 1000)
    store.close()
    with pytest.raises(ValueError):
        RedisSessionStore(DEAD_URL, ttl_s=0)


def test_open_session_store_urls() -> None:
    assert isinstance(open_session_store(None, ttl_s=5), MemorySessionStore)
    assert isinstance(open_session_store("memory://", ttl_s=5), MemorySessionStore)

    opened = open_session_store(DEAD_URL, ttl_s=5)  # connects lazily: no server needed to open
    assert isinstance(opened, RedisSessionStore) and opened.key_prefix == DEFAULT_KEY_PREFIX
    opened.close()
    custom = open_session_store("rediss://127.0.0.1:1/2", ttl_s=5, key_prefix="fleet-7:")
    assert isinstance(custom, RedisSessionStore) and custom.key_prefix == "fleet-7:"
    custom.close()

    with pytest.raises(ValueError) as err:
        open_session_store("memcached://admin:hunter2@cache", ttl_s=5)
    assert "memcached" in str(err.value) and "hunter2" not in str(err.value)
