"""Corrections ("that's not X", issue 22) through the HTTP API: a corrected name does not come back for
that face, on this app or another one sharing the gallery; the genuine person is still named; roles,
bad input, listing, undoing, and deletion with the person."""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from service.auth import generate_key, hash_key_line
from service.config import Settings
from service.vision.pipeline import VisionPipeline
from tests.conftest import app_client, fixture_image

X_ENROLLED = "person01146+0+0.jpg"
# Person01 too, so the one enrolled person names it: the stand-in for a look-alike an operator says is
# someone else (the fixtures hold no real look-alike pair).
LOOKALIKE = "person01147+0+15.jpg"
GENUINE = ("person01145+0-15.jpg", "person01246+0+0.jpg")
STRANGER = "person03146+0+0.jpg"


def _image(name: str) -> dict[str, Any]:
    return {"image": (name, fixture_image(name).read_bytes(), "image/jpeg")}


def enrol(client: TestClient, name: str, photo: str, headers: dict[str, str] | None = None) -> str:
    person = client.post("/v1/persons", json={"name": name}, headers=headers)
    assert person.status_code == 201, person.text
    pid: str = person.json()["id"]
    face = client.post(f"/v1/persons/{pid}/faces", files=_image(photo), headers=headers)
    assert face.status_code == 201, face.text
    return pid


def face_of(client: TestClient, photo: str, headers: dict[str, str] | None = None) -> dict[str, Any]:
    answer = client.post("/v1/recognize", files=_image(photo), data={"k": "5"}, headers=headers)
    assert answer.status_code == 200, answer.text
    faces: list[dict[str, Any]] = answer.json()["faces"]
    assert faces, photo
    return faces[0]


def named(client: TestClient, photo: str, headers: dict[str, str] | None = None) -> str | None:
    identity = face_of(client, photo, headers)["identity"]
    return None if identity is None else str(identity["person_id"])


def candidates(client: TestClient, photo: str) -> set[str]:
    return {c["person_id"] for c in face_of(client, photo)["candidates"]}


def correct_image(client: TestClient, photo: str, person_id: str, **headers: str) -> Any:
    return client.post("/v1/corrections", files=_image(photo), data={"person_id": person_id}, headers=headers)


def session(client: TestClient, photo: str, headers: dict[str, str] | None = None) -> dict[str, Any]:
    answer = client.post("/v1/next-move", files=_image(photo), data={"seq": "1"}, headers=headers)
    assert answer.status_code == 200, answer.text
    body: dict[str, Any] = answer.json()
    return body


def test_an_image_correction_stops_the_name_and_spares_the_genuine_person(client: TestClient) -> None:
    x = enrol(client, "x", X_ENROLLED)
    assert named(client, LOOKALIKE) == x
    assert all(named(client, photo) == x for photo in GENUINE)

    made = correct_image(client, LOOKALIKE, x)
    assert made.status_code == 201, made.text
    body = made.json()
    assert (body["person_id"], body["person_name"], body["origin"], body["faces"]) == (x, "x", "image", 1)
    assert body["created_by"] == "anonymous"  # an open service: every caller is the same
    # X is no candidate at all for that face, so the posterior renormalises over nobody.
    assert named(client, LOOKALIKE) is None
    assert x not in candidates(client, LOOKALIKE)

    # Undone: the name is back.
    assert client.delete(f"/v1/corrections/{body['id']}").status_code == 204
    assert named(client, LOOKALIKE) == x


def test_a_stranger_correction_does_not_block_the_genuine_person(client: TestClient) -> None:
    x = enrol(client, "x", X_ENROLLED)
    enrol(client, "y", "person02146+0+0.jpg")
    before = {photo: named(client, photo) for photo in (LOOKALIKE, *GENUINE)}
    assert set(before.values()) == {x}
    assert correct_image(client, STRANGER, x).status_code == 201
    assert x not in candidates(client, STRANGER)
    assert {photo: named(client, photo) for photo in before} == before


def test_a_session_correction_stops_the_name_for_that_face(client: TestClient) -> None:
    x = enrol(client, "x", X_ENROLLED)
    first = session(client, LOOKALIKE)
    assert first["identity"]["person_id"] == x
    sid = first["session_id"]

    made = client.post(f"/v1/sessions/{sid}/correction")
    assert made.status_code == 201, made.text
    assert (made.json()["origin"], made.json()["source"], made.json()["faces"]) == ("session", sid, 1)
    again = client.post(f"/v1/sessions/{sid}/correction")
    assert again.status_code == 409 and again.json()["error"]["code"] == "correction_exists"
    assert again.json()["error"]["detail"]["existing_correction"] == made.json()["id"]

    assert session(client, LOOKALIKE)["identity"] is None
    assert named(client, LOOKALIKE) is None


def test_bad_input(client: TestClient) -> None:
    x = enrol(client, "x", X_ENROLLED)
    unknown = client.post("/v1/sessions/nope/correction")
    assert unknown.status_code == 404 and unknown.json()["error"]["code"] == "session_expired"

    nobody = session(client, STRANGER)
    assert nobody["identity"] is None
    refused = client.post(f"/v1/sessions/{nobody['session_id']}/correction")
    assert refused.status_code == 409 and refused.json()["error"]["code"] == "nothing_named"

    ghost = correct_image(client, LOOKALIKE, "no-such-person")
    assert ghost.status_code == 404 and ghost.json()["error"]["code"] == "identity_not_found"
    blank = client.post(
        "/v1/corrections", files={"image": ("b.png", _blank_png(), "image/png")}, data={"person_id": x}
    )
    assert blank.status_code == 422 and blank.json()["error"]["code"] == "no_face"
    far = client.post("/v1/corrections", files=_image(LOOKALIKE), data={"person_id": x, "face_index": "3"})
    assert far.status_code == 422 and far.json()["error"]["code"] == "unprocessable"
    missing = client.post("/v1/corrections", files=_image(LOOKALIKE))
    assert missing.status_code == 422

    assert correct_image(client, LOOKALIKE, x).status_code == 201
    twice = correct_image(client, LOOKALIKE, x)
    assert twice.status_code == 409 and twice.json()["error"]["code"] == "correction_exists"
    gone = client.delete("/v1/corrections/nope")
    assert gone.status_code == 404 and gone.json()["error"]["code"] == "correction_not_found"


def _blank_png() -> bytes:
    import cv2
    import numpy as np

    ok, data = cv2.imencode(".png", np.full((64, 64, 3), 127, np.uint8))
    assert ok
    return bytes(data)


def test_list_and_delete_with_the_person(client: TestClient) -> None:
    x = enrol(client, "x", X_ENROLLED)
    y = enrol(client, "y", "person02146+0+0.jpg")
    for person in (x, y):
        assert correct_image(client, STRANGER, person).status_code == 201
    listed = client.get("/v1/corrections").json()
    assert listed["total"] == 2 and [c["person_id"] for c in listed["items"]] == [x, y]
    only_y = client.get("/v1/corrections", params={"person_id": y}).json()
    assert [c["person_id"] for c in only_y["items"]] == [y]
    assert (
        client.get("/v1/corrections", params={"limit": 1, "offset": 1}).json()["items"][0]["person_id"] == y
    )

    assert client.delete(f"/v1/persons/{x}").status_code == 204
    left = client.get("/v1/corrections").json()
    assert left["total"] == 1 and left["items"][0]["person_id"] == y


# --- roles --------------------------------------------------------------------------------------------

KEYS = {role: generate_key() for role in ("robot", "operator")}
OTHER_ROBOT = generate_key()
LINES = [
    *(hash_key_line(key_id=f"{role}-1", role=role, key=key) for role, key in KEYS.items()),
    hash_key_line(key_id="robot-2", role="robot", key=OTHER_ROBOT),
]


def _h(key: str) -> dict[str, str]:
    return {"X-API-Key": key}


def test_roles(tmp_path: Path, model_cache: Path, pipeline: VisionPipeline) -> None:
    settings = Settings(
        data_dir=tmp_path / "d", model_cache_dir=model_cache, threads=1, api_keys=LINES, host="0.0.0.0"
    )
    robot, operator = _h(KEYS["robot"]), _h(KEYS["operator"])
    with app_client(settings, pipeline) as (client, _):
        x = enrol(client, "x", X_ENROLLED, headers=operator)
        # A robot corrects its own session, never another robot's (404, as for an unknown id).
        mine = session(client, LOOKALIKE, headers=robot)["session_id"]
        theirs = session(client, LOOKALIKE, headers=_h(OTHER_ROBOT))["session_id"]
        other = client.post(f"/v1/sessions/{theirs}/correction", headers=robot)
        assert other.status_code == 404 and other.json()["error"]["code"] == "session_expired"
        own = client.post(f"/v1/sessions/{mine}/correction", headers=robot)
        assert own.status_code == 201 and own.json()["created_by"] == "robot-1"
        # An operator corrects any session.
        assert client.post(f"/v1/sessions/{theirs}/correction", headers=operator).status_code == 201
        # Images, listing and undoing are the operator's.
        for method, path, kwargs in (
            ("POST", "/v1/corrections", {"files": _image(LOOKALIKE), "data": {"person_id": x}}),
            ("GET", "/v1/corrections", {}),
            ("DELETE", f"/v1/corrections/{own.json()['id']}", {}),
        ):
            refused = client.request(method, path, headers=robot, **kwargs)  # type: ignore[arg-type]
            assert refused.status_code == 403 and refused.json()["error"]["code"] == "forbidden"
            assert client.request(method, path, **kwargs).status_code == 401  # type: ignore[arg-type]
        made = correct_image(client, STRANGER, x, **operator)
        assert made.status_code == 201 and made.json()["created_by"] == "operator-1"
        assert client.get("/v1/corrections", headers=operator).json()["total"] == 3


# --- a second replica sharing the gallery ---------------------------------------------------------------


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def shared_gallery(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str | None]:
    """The gallery two apps share: one SQLite file (None: each app's data_dir points at the same one) or
    one PostgreSQL schema (dropped afterwards)."""
    if request.param == "sqlite":
        yield None
        return
    url: str = request.getfixturevalue("needs_postgres")
    schema = f"activeface_test_{uuid.uuid4().hex[:16]}"
    yield f"{url}?schema={schema}"
    import psycopg
    from psycopg import sql

    with psycopg.connect(url, autocommit=True) as conn:
        conn.execute(sql.SQL("DROP SCHEMA IF EXISTS {} CASCADE").format(sql.Identifier(schema)))


def _eventually(check: Any, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if check():
            return True
        time.sleep(0.1)
    return bool(check())


def test_a_correction_applies_on_another_app_sharing_the_gallery(
    shared_gallery: str | None, tmp_path: Path, model_cache: Path, pipeline: VisionPipeline
) -> None:
    def settings(name: str) -> Settings:
        # SQLite: both apps on one data dir's gallery.db; snapshots apart so they never share a file.
        return Settings(
            data_dir=tmp_path / "shared",
            model_cache_dir=model_cache,
            threads=1,
            gallery_url=shared_gallery,
            index_snapshot_dir=tmp_path / f"index-{name}",
        )

    with app_client(settings("a"), pipeline) as (a, _):
        x = enrol(a, "x", X_ENROLLED)
        with app_client(settings("b"), pipeline) as (b, _):
            assert named(b, LOOKALIKE) == x
            made = correct_image(a, LOOKALIKE, x)
            assert made.status_code == 201
            assert _eventually(lambda: named(b, LOOKALIKE) is None)
            # Undone on b: a names it again.
            assert b.delete(f"/v1/corrections/{made.json()['id']}").status_code == 204
            assert _eventually(lambda: named(a, LOOKALIKE) == x)
