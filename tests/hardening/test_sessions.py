"""Robot sessions under hostile and unlucky clients: another key's session, retried and skipped frames.

Sessions belong to the key that started them (another key gets 404, as for an unknown id, so it cannot
even learn the session exists). A frame carrying ``seq`` is applied once: a retry whose first attempt
landed (its answer lost to a timeout, a dropped connection or a 503 after the write) is answered again
from the session record with ``Idempotent-Replay: true``; a seq that skips frames is 409. Each runs on
the in-process store and on Redis, where the replay must work from another replica.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from common.errors import BackendUnavailable
from service.app import create_app
from service.auth import generate_key, hash_key_line
from service.config import Settings
from service.core import Core, build_core
from service.sessions import SessionRecord, SessionStore
from service.vision.pipeline import VisionPipeline
from tests.conftest import fixture_image
from tests.hardening.conftest import SESSION_BACKENDS

FRAMES = ("person02143+0-45.jpg", "person02144+0-30.jpg", "person02145+0-15.jpg")
KEYS = {name: generate_key() for name in ("robot-a", "robot-b", "operator", "admin")}


def _frame(name: str) -> dict[str, tuple[str, bytes, str]]:
    return {"image": (name, fixture_image(name).read_bytes(), "image/jpeg")}


def auth(key_id: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {KEYS[key_id]}"}


@pytest.fixture
def settings(tmp_path: Path, model_cache: Path, sessions_url: tuple[str | None, str]) -> Settings:
    url, prefix = sessions_url
    lines = [
        hash_key_line(key_id=k, role=k if k in ("operator", "admin") else "robot", key=v)
        for k, v in KEYS.items()
    ]
    return Settings(
        data_dir=tmp_path / "data",
        model_cache_dir=model_cache,
        threads=1,
        api_keys=lines,
        sessions_url=url,
        sessions_key_prefix=prefix,
        max_steps=4,
    )


@pytest.fixture
def keyed(client: TestClient) -> TestClient:
    """tests/conftest.py's app on these keyed settings, with person02 enrolled."""
    person = client.post("/v1/persons", json={"name": "person02"}, headers=auth("operator"))
    assert person.status_code == 201, person.text
    face = client.post(
        f"/v1/persons/{person.json()['id']}/faces",
        files=_frame("person02146+0+0.jpg"),
        headers=auth("operator"),
    )
    assert face.status_code == 201, face.text
    return client


# A session that does not settle on its first frame (the calibrated stop rule would answer a frontal
# enrolled face at once): these tests need a second frame to apply, retry and skip.
KEEP_GOING = {"stop": "paper", "threshold_t": 0.99}


def _move(client: TestClient, key: str, frame: str, **fields: Any) -> Any:
    if "session_id" not in fields:
        fields = {**KEEP_GOING, **fields}
    data = {k: str(v) for k, v in fields.items()}
    return client.post("/v1/next-move", files=_frame(frame), data=data, headers=auth(key))


@pytest.mark.parametrize("sessions_url", SESSION_BACKENDS, indirect=True)
def test_another_key_can_neither_read_drive_nor_delete_a_session(keyed: TestClient) -> None:
    started = _move(keyed, "robot-a", FRAMES[0], seq=1)
    assert started.status_code == 200, started.text
    sid = started.json()["session_id"]

    for response in (
        keyed.get(f"/v1/sessions/{sid}", headers=auth("robot-b")),
        _move(keyed, "robot-b", FRAMES[1], session_id=sid, moved_deg=15),
        keyed.delete(f"/v1/sessions/{sid}", headers=auth("robot-b")),
    ):
        assert response.status_code == 404, response.text
        assert response.json()["error"]["code"] == "session_expired"
        assert "person02" not in response.text
    # Exactly the answer for an id that never existed: nothing tells B the session is there.
    unknown = keyed.get("/v1/sessions/" + "0" * 32, headers=auth("robot-b"))
    assert unknown.status_code == 404 and unknown.json()["error"]["code"] == "session_expired"

    mine = keyed.get(f"/v1/sessions/{sid}", headers=auth("robot-a"))
    assert mine.status_code == 200 and mine.json()["frames"] == 1 and mine.json()["seq"] == 1


@pytest.mark.parametrize("sessions_url", SESSION_BACKENDS, indirect=True)
@pytest.mark.parametrize("watcher", ["operator", "admin"])
def test_an_operator_reads_any_live_session_but_never_drives_it(keyed: TestClient, watcher: str) -> None:
    # The console's Watch button: an id from GET /v1/sessions, read with the operator's key.
    started = _move(keyed, "robot-a", FRAMES[0], seq=1)
    assert started.status_code == 200, started.text
    sid = started.json()["session_id"]
    listed = keyed.get("/v1/sessions", headers=auth(watcher))
    assert sid in [item["session_id"] for item in listed.json()["items"]], listed.text

    watched = keyed.get(f"/v1/sessions/{sid}", headers=auth(watcher))
    assert watched.status_code == 200, watched.text
    assert watched.json()["frames"] == 1 and watched.json()["session_id"] == sid

    for response in (
        _move(keyed, watcher, FRAMES[1], session_id=sid, seq=2, moved_deg=15),
        keyed.delete(f"/v1/sessions/{sid}", headers=auth(watcher)),
    ):
        assert response.status_code == 404, response.text
        assert response.json()["error"]["code"] == "session_expired"
    mine = keyed.get(f"/v1/sessions/{sid}", headers=auth("robot-a"))
    assert mine.status_code == 200 and mine.json()["frames"] == 1, mine.text


@pytest.mark.parametrize("sessions_url", SESSION_BACKENDS, indirect=True)
def test_a_retried_frame_is_answered_again_and_applied_once(keyed: TestClient) -> None:
    first = _move(keyed, "robot-a", FRAMES[0], seq=1)
    assert first.status_code == 200 and first.json()["seq"] == 1
    assert "idempotent-replay" not in first.headers
    sid = first.json()["session_id"]
    second = _move(keyed, "robot-a", FRAMES[1], session_id=sid, seq=2, moved_deg=15)
    assert second.status_code == 200 and second.json()["seq"] == 2, second.text

    again = _move(keyed, "robot-a", FRAMES[1], session_id=sid, seq=2, moved_deg=15)
    assert again.status_code == 200 and again.headers["idempotent-replay"] == "true"
    assert again.json() == second.json()
    older = _move(keyed, "robot-a", FRAMES[0], session_id=sid, seq=1)
    assert older.status_code == 200 and older.json() == first.json()

    state = keyed.get(f"/v1/sessions/{sid}", headers=auth("robot-a")).json()
    assert state["frames"] == 2 and state["seq"] == 2


@pytest.mark.parametrize("sessions_url", SESSION_BACKENDS, indirect=True)
def test_a_frame_that_skips_frames_is_409_and_changes_nothing(keyed: TestClient) -> None:
    early = _move(keyed, "robot-a", FRAMES[0], seq=2)
    assert early.status_code == 409 and early.json()["error"]["code"] == "frame_out_of_order"
    sid = _move(keyed, "robot-a", FRAMES[0], seq=1).json()["session_id"]
    skipped = _move(keyed, "robot-a", FRAMES[1], session_id=sid, seq=3, moved_deg=15)
    assert skipped.status_code == 409, skipped.text
    assert skipped.json()["error"] == {
        "code": "frame_out_of_order",
        "message": skipped.json()["error"]["message"],
        "detail": {"applied": 1},
    }
    assert keyed.get(f"/v1/sessions/{sid}", headers=auth("robot-a")).json()["frames"] == 1
    # Without seq a frame is applied as before.
    plain = _move(keyed, "robot-a", FRAMES[1], session_id=sid, moved_deg=15)
    assert plain.status_code == 200 and plain.json()["seq"] == 2


class _LosesAnswers:
    """A session store whose updates land but whose answers are lost (a Redis stall after the write)."""

    def __init__(self, inner: SessionStore) -> None:
        self.inner = inner
        self.ttl_s = inner.ttl_s
        self.lose_next = False

    def create(self, *, record: SessionRecord) -> SessionRecord:
        return self.inner.create(record=record)

    def get(self, *, session_id: str) -> SessionRecord:
        return self.inner.get(session_id=session_id)

    def update(self, *, record: SessionRecord, expected_version: int) -> SessionRecord:
        stored = self.inner.update(record=record, expected_version=expected_version)
        if self.lose_next:
            self.lose_next = False
            raise BackendUnavailable("session store timed out (the write landed)")
        return stored

    def delete(self, *, session_id: str) -> None:
        self.inner.delete(session_id=session_id)

    def count(self) -> int:
        return self.inner.count()

    def close(self) -> None:
        self.inner.close()


@pytest.mark.parametrize("sessions_url", SESSION_BACKENDS, indirect=True)
def test_a_frame_whose_answer_was_lost_to_a_503_is_not_counted_twice(keyed: TestClient, core: Core) -> None:
    flaky = _LosesAnswers(core.sessions)
    core.sessions = flaky
    sid = _move(keyed, "robot-a", FRAMES[0], seq=1).json()["session_id"]
    flaky.lose_next = True
    lost = _move(keyed, "robot-a", FRAMES[1], session_id=sid, seq=2, moved_deg=15)
    assert lost.status_code == 503, lost.text
    retried = _move(keyed, "robot-a", FRAMES[1], session_id=sid, seq=2, moved_deg=15)
    assert retried.status_code == 200 and retried.headers["idempotent-replay"] == "true", retried.text
    state = keyed.get(f"/v1/sessions/{sid}", headers=auth("robot-a")).json()
    assert state["frames"] == 2 and state["seq"] == 2


@pytest.mark.redis
@pytest.mark.parametrize("sessions_url", ["redis"], indirect=True)
def test_another_replica_sharing_redis_replays_the_frame(
    keyed: TestClient, settings: Settings, pipeline: VisionPipeline
) -> None:
    first = _move(keyed, "robot-a", FRAMES[0], seq=1)
    sid = first.json()["session_id"]
    other_core = build_core(
        settings.model_copy(update={"data_dir": settings.data_dir / "b"}), pipeline=pipeline
    )
    try:
        with TestClient(create_app(settings, core=other_core)) as other:
            again = _move(other, "robot-a", FRAMES[0], session_id=sid, seq=1)
            assert again.status_code == 200 and again.headers["idempotent-replay"] == "true"
            assert again.json() == first.json()
            assert _move(other, "robot-b", FRAMES[0], session_id=sid, seq=1).status_code == 404
    finally:
        other_core.close()
