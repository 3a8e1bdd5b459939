"""The sync SDK against the real app in-process (fastapi TestClient as the SDK's httpx client)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from clients.sdk import (
    ActiveFaceClient,
    APIError,
    Conflict,
    Forbidden,
    InvalidInput,
    NotFound,
    RateLimited,
    RetryPolicy,
    Unauthorized,
)
from clients.sdk._client import AuthScheme
from service.app import create_app
from service.auth import generate_key, hash_key_line
from service.config import Settings
from service.core import Core
from tests.conftest import fixture_image

FRONT = fixture_image("person01146+0+0.jpg")
FRONT_2 = fixture_image("person01246+0+0.jpg")


@pytest.fixture
def sdk(client: TestClient) -> Iterator[ActiveFaceClient]:
    with ActiveFaceClient("http://testserver", http_client=client) as sdk_client:
        yield sdk_client


def test_health_and_ready(sdk: ActiveFaceClient) -> None:
    assert sdk.health().status == "ok"
    ready = sdk.ready()
    assert (
        ready.status == "ready" and ready.checks["models"] == "ok" and ready.checks["gallery_store"] == "ok"
    )


def test_person_crud_and_paging(sdk: ActiveFaceClient) -> None:
    created = [sdk.create_person(f"p{i}", metadata={"i": i}) for i in range(5)]
    assert created[0].name == "p0" and created[0].metadata == {"i": 0} and created[0].face_count == 0
    page = sdk.list_persons(offset=1, limit=2)
    assert page.total == 5 and [p.id for p in page.items] == [p.id for p in created[1:3]]
    assert [p.id for p in sdk.iter_persons(page_size=2)] == [p.id for p in created]
    assert sdk.get_person(created[0].id) == created[0]
    renamed = sdk.update_person(created[0].id, name="renamed")
    assert renamed.name == "renamed" and renamed.metadata == {"i": 0}
    assert sdk.update_person(created[0].id, metadata={}).metadata == {}
    sdk.delete_person(created[0].id)
    with pytest.raises(NotFound) as caught:
        sdk.get_person(created[0].id)
    err = caught.value
    assert (err.status, err.code) == (404, "identity_not_found")
    assert created[0].id in err.message and err.request_id
    with pytest.raises(NotFound):
        sdk.delete_person(created[0].id)


def test_faces_with_every_image_input(sdk: ActiveFaceClient) -> None:
    alice = sdk.create_person("alice")
    from_path = sdk.add_face(alice.id, FRONT)
    from_bytes = sdk.add_face(alice.id, fixture_image("person01145+0-15.jpg").read_bytes())
    bgr = cv2.imread(str(fixture_image("person01147+0+15.jpg")))
    assert bgr is not None
    from_array = sdk.add_face(alice.id, bgr)
    from_grey = sdk.add_face(alice.id, cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
    assert {f.person_id for f in (from_path, from_bytes, from_array, from_grey)} == {alice.id}
    assert from_path.box is not None and len(from_path.box) == 4 and from_path.score
    faces = sdk.list_faces(alice.id)
    assert faces.total == 4 and {f.id for f in faces.items} == {
        from_path.id,
        from_bytes.id,
        from_array.id,
        from_grey.id,
    }

    top = sdk.recognize(FRONT_2).faces[0]
    assert top.identity is not None and top.identity.person_id == alice.id and top.frc > 0

    sdk.delete_face(alice.id, from_path.id)
    assert sdk.list_faces(alice.id).total == 3
    with pytest.raises(NotFound) as caught:
        sdk.delete_face(alice.id, from_path.id)
    assert caught.value.code == "face_not_found"


def test_image_input_misuse_is_a_type_error(sdk: ActiveFaceClient) -> None:
    with pytest.raises(TypeError, match=r"pathlib\.Path"):
        sdk.recognize(str(FRONT))  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="uint8"):
        sdk.recognize(np.zeros((8, 8, 3), np.float32))
    with pytest.raises(TypeError, match="unsupported image type"):
        sdk.recognize([1, 2, 3])  # type: ignore[arg-type]


def test_error_mapping(sdk: ActiveFaceClient, tmp_path: Path) -> None:
    with pytest.raises(InvalidInput) as caught:
        sdk.create_person("")
    assert caught.value.status == 422 and caught.value.code == "validation_error"
    assert isinstance(caught.value.detail, list) and caught.value.detail[0]["loc"][-1] == "name"
    with pytest.raises(InvalidInput):
        sdk.list_persons(limit=0)

    person = sdk.create_person("x")
    blank = cv2.imencode(".png", np.full((200, 200, 3), 90, np.uint8))[1].tobytes()
    with pytest.raises(InvalidInput) as caught:
        sdk.add_face(person.id, blank)
    assert (caught.value.status, caught.value.code, caught.value.detail) == (
        422,
        "no_face",
        {"faces_found": 0},
    )

    with pytest.raises(InvalidInput) as caught:
        sdk.recognize(b"\x01\x02" * 100)
    assert (caught.value.status, caught.value.code) == (400, "invalid_image")

    pdf = tmp_path / "doc.pdf"
    pdf.write_bytes(b"%PDF-1.4")
    with pytest.raises(InvalidInput) as caught:
        sdk.recognize(pdf)  # the path's media type (application/pdf) is declared, and refused
    assert (caught.value.status, caught.value.code) == (415, "unsupported_media_type")

    with pytest.raises(NotFound) as missing:
        sdk.add_face("nope", FRONT)
    assert missing.value.code == "identity_not_found"
    # APIError subclasses are APIErrors; Conflict is there for 409s (covered with a mock in test_sdk_retries).
    assert issubclass(NotFound, APIError) and issubclass(Conflict, APIError)


def test_ids_are_path_segments(sdk: ActiveFaceClient) -> None:
    # "a/faces" must not turn GET /v1/persons/{id} into GET /v1/persons/a/faces.
    with pytest.raises(NotFound) as caught:
        sdk.get_person("a/faces")
    assert caught.value.code == "identity_not_found"
    with pytest.raises(ValueError, match="person_id"):
        sdk.delete_person("")


def test_synthesize_next_move_and_sessions(sdk: ActiveFaceClient) -> None:
    person = sdk.create_person("person01")
    sdk.add_face(person.id, FRONT)
    synth = sdk.synthesize(fixture_image("person01145+0-15.jpg"), yaw_deltas=[-15, 15], recognize=True)
    assert [v.yaw_delta for v in synth.views] == [-15.0, 15.0]
    assert all(v.ok and v.image_base64 and v.frc is not None for v in synth.views)
    jpeg = sdk.synthesize(FRONT, yaw_deltas=[10], image_format="jpeg")
    assert jpeg.views[0].media_type == "image/jpeg"

    answer = sdk.next_move(fixture_image("person01144+0-30.jpg"), max_steps=2, theta_deg=15)
    assert answer.session_id and answer.action in ("stay", "left", "right") and answer.faces_in_frame == 1
    session = sdk.get_session(answer.session_id)
    assert session.session_id == answer.session_id and session.frames == 1
    if not answer.done:
        follow = sdk.next_move(FRONT, session_id=answer.session_id, moved_deg=answer.yaw_change_deg)
        assert follow.session_id == answer.session_id
    sdk.delete_session(answer.session_id)
    with pytest.raises(NotFound) as caught:
        sdk.get_session(answer.session_id)
    assert caught.value.code == "session_expired"
    with pytest.raises(InvalidInput):
        sdk.next_move(FRONT, policy="no-such-policy")


def test_correct_a_session(sdk: ActiveFaceClient) -> None:
    person = sdk.create_person("person01")
    sdk.add_face(person.id, FRONT)
    answer = sdk.next_move(FRONT_2)
    assert answer.identity is not None and answer.identity.person_id == person.id
    made = sdk.correct_session(answer.session_id)
    assert (made.person_id, made.person_name, made.origin, made.source) == (
        person.id, "person01", "session", answer.session_id,
    )  # fmt: skip
    with pytest.raises(Conflict) as caught:
        sdk.correct_session(answer.session_id)
    assert caught.value.code == "correction_exists"
    assert sdk.next_move(FRONT_2).identity is None


def test_verify_against_an_image_or_a_person(sdk: ActiveFaceClient) -> None:
    same = sdk.verify(FRONT, image2=FRONT_2)
    assert same.same_person and same.reference.kind == "image" and 0 < same.frc <= 1
    other = sdk.verify(FRONT, image2=fixture_image("person02146+0+0.jpg"))
    assert not other.same_person and other.frc == 0.0
    person = sdk.create_person("person01")
    sdk.add_face(person.id, FRONT)
    known = sdk.verify(FRONT_2, person_id=person.id)
    assert known.same_person and known.reference.person_id == person.id
    with pytest.raises(ValueError, match="exactly one"):
        sdk.verify(FRONT)
    # The same photo twice is refused with the sample it duplicates.
    with pytest.raises(Conflict) as duplicate:
        sdk.add_face(person.id, FRONT)
    assert duplicate.value.code == "duplicate_face"


def test_closed_client_refuses(client: TestClient) -> None:
    sdk = ActiveFaceClient("http://testserver", http_client=client)
    sdk.close()
    with pytest.raises(RuntimeError, match="closed"):
        sdk.health()
    # The caller's client was not closed with it.
    assert client.get("/healthz").status_code == 200


def test_api_keys_roles_and_rate_limit(settings: Settings, core: Core) -> None:
    robot_key, operator_key = generate_key(), generate_key()
    keyed = settings.model_copy(
        update={
            "api_keys": [
                hash_key_line(key_id="robot-1", role="robot", key=robot_key),
                hash_key_line(key_id="op-1", role="operator", key=operator_key),
            ],
            "rate_limit_per_s": 0.01,
            "rate_limit_burst": 3,
        }
    )
    with TestClient(create_app(keyed, core=core)) as app_client:

        def sdk_with(key: str | None, scheme: AuthScheme = "api-key") -> ActiveFaceClient:
            no_retry = RetryPolicy(attempts=1)
            return ActiveFaceClient(
                "http://testserver", api_key=key, auth_scheme=scheme, http_client=app_client, retry=no_retry
            )

        with pytest.raises(Unauthorized) as caught:
            sdk_with(None).recognize(FRONT)
        assert caught.value.code == "unauthorized"
        with pytest.raises(Unauthorized):
            sdk_with("wrong").recognize(FRONT)
        robot = sdk_with(robot_key, "bearer")
        assert robot.recognize(FRONT).image_size
        with pytest.raises(Forbidden) as forbidden:
            robot.create_person("nope")
        assert forbidden.value.detail == {"role": "robot", "required": "operator"}
        operator = sdk_with(operator_key)
        for _ in range(3):
            operator.list_persons()
        with pytest.raises(RateLimited) as limited:
            operator.list_persons()
        assert limited.value.code == "rate_limited" and limited.value.retry_after
