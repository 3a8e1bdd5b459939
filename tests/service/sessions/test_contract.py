"""The SessionStore contract, run against every backend (``make_store`` in this folder's conftest)."""

from __future__ import annotations

import dataclasses
import threading
import time

import pytest

from common.errors import SessionConflict, SessionNotFound
from service.sessions import SessionRecord, SessionStore
from tests.service.sessions.conftest import MakeStore


def record(session_id: str = "s1", **changes: object) -> SessionRecord:
    base = SessionRecord(
        id=session_id,
        policy="synthesis",
        config={"theta_deg": 15.0, "max_steps": 2},
        state={"step": 0, "history": [], "done": False},
        target_embedding=[0.1 + 0.2, -1e-300, 1 / 3, 12345.678901234567],
        target_box=[10.0, 20.5, 64.0, 64.0],
        last_decision={"action": "move", "yaw_deg": -15.0, "label": "ünïcødé ✓"},
        extra={"nested": {"list": [1, 2.5, None, True]}},
    )
    return dataclasses.replace(base, **changes)  # type: ignore[arg-type]


def test_implements_the_protocol(store: SessionStore) -> None:
    assert isinstance(store, SessionStore)


def test_create_then_get_round_trips_every_field(store: SessionStore) -> None:
    before = time.time()
    created = store.create(record=record())

    assert created.version == 1
    assert before - 1 <= created.created_at <= time.time() + 1
    assert created.expires_at == pytest.approx(created.created_at + store.ttl_s)
    got = store.get(session_id="s1")
    assert got == created  # floats bit-exact, unicode and nesting intact
    assert got.target_embedding == record().target_embedding


def test_unknown_session_is_not_found(store: SessionStore) -> None:
    with pytest.raises(SessionNotFound):
        store.get(session_id="nope")
    with pytest.raises(SessionNotFound):
        store.update(record=record("nope"), expected_version=1)
    with pytest.raises(SessionNotFound):
        store.delete(session_id="nope")


def test_update_bumps_version_keeps_created_at(store: SessionStore) -> None:
    created = store.create(record=record())
    # A writer builds a fresh record (no created_at), as NextMoveService does.
    new = record(state={"step": 1, "history": [0.5], "done": False}, last_decision=None)

    updated = store.update(record=new, expected_version=created.version)

    assert updated.version == 2
    assert updated.created_at == created.created_at
    assert updated.expires_at >= created.expires_at
    assert (updated.state, updated.last_decision) == (new.state, None)
    assert store.get(session_id="s1") == updated


def test_stale_update_is_a_conflict_and_changes_nothing(store: SessionStore) -> None:
    created = store.create(record=record())
    current = store.update(record=record(state={"step": 1}), expected_version=1)

    with pytest.raises(SessionConflict) as err:
        store.update(record=record(state={"step": 99}), expected_version=created.version)

    assert err.value.status_code == 409 and err.value.detail == {"version": 2}
    assert store.get(session_id="s1") == current


def test_delete_and_count(store: SessionStore) -> None:
    for i in range(3):
        store.create(record=record(f"s{i}"))
    assert store.count() == 3

    store.delete(session_id="s1")

    assert store.count() == 2
    with pytest.raises(SessionNotFound):
        store.get(session_id="s1")
    with pytest.raises(SessionNotFound):
        store.delete(session_id="s1")


def test_sessions_expire_after_ttl(make_store: MakeStore) -> None:
    store = make_store(0.2)
    store.create(record=record())
    assert store.count() == 1

    time.sleep(0.35)

    with pytest.raises(SessionNotFound):
        store.get(session_id="s1")
    with pytest.raises(SessionNotFound):
        store.update(record=record(), expected_version=1)
    assert store.count() == 0


def test_update_refreshes_the_ttl(make_store: MakeStore) -> None:
    store = make_store(0.5)
    store.create(record=record())
    time.sleep(0.3)
    store.update(record=record(), expected_version=1)  # now expires 0.5 s from here

    time.sleep(0.3)  # past the first expiry
    assert store.get(session_id="s1").version == 2

    time.sleep(0.4)  # past the refreshed one
    with pytest.raises(SessionNotFound):
        store.get(session_id="s1")


def race_two_updates(store: SessionStore, version: int) -> list[str]:
    """Two threads, released together, each update with ``version``; what each got, in finish order."""
    barrier = threading.Barrier(2)
    outcomes: list[str] = []

    def write(worker: int) -> None:
        barrier.wait()
        try:
            store.update(record=record(state={"by": worker}), expected_version=version)
            outcomes.append(f"won:{worker}")
        except SessionConflict:
            outcomes.append("conflict")

    threads = [threading.Thread(target=write, args=(w,)) for w in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    return outcomes


def test_two_writers_same_version_exactly_one_wins(store: SessionStore) -> None:
    current = store.create(record=record())
    for round_ in range(15):  # repeated: one lucky interleaving proves little
        outcomes = race_two_updates(store, current.version)

        assert sorted(o.split(":")[0] for o in outcomes) == ["conflict", "won"], outcomes
        current = store.get(session_id="s1")
        assert current.version == round_ + 2
        [winner] = [o for o in outcomes if o != "conflict"]
        assert winner == f"won:{current.state['by']}"  # the stored state is the winner's


def test_concurrent_read_modify_write_loses_no_update(store: SessionStore) -> None:
    store.create(record=record(state={"n": 0}))
    workers, increments = 6, 10
    errors: list[BaseException] = []

    def work() -> None:
        try:
            for _ in range(increments):
                while True:  # what a robot does on 409: read again and resend
                    seen = store.get(session_id="s1")
                    try:
                        store.update(
                            record=record(state={"n": seen.state["n"] + 1}), expected_version=seen.version
                        )
                        break
                    except SessionConflict:
                        continue
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=work) for _ in range(workers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)

    assert not errors
    final = store.get(session_id="s1")
    assert final.state["n"] == workers * increments
    assert final.version == 1 + workers * increments
