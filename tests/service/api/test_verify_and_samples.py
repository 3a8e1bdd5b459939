"""``POST /v1/verify``, the stored-sample image route, and duplicate detection at enrollment."""

from __future__ import annotations

import base64
import threading

from fastapi.testclient import TestClient

from tests.conftest import app_client, fixture_image

P1 = fixture_image("person01146+0+0.jpg").read_bytes()
P1_TURNED = fixture_image("person01244+0-30.jpg").read_bytes()
P2 = fixture_image("person02146+0+0.jpg").read_bytes()


def _person(client: TestClient, name: str, image: bytes) -> str:
    person_id: str = client.post("/v1/persons", json={"name": name}).json()["id"]
    assert (
        client.post(
            f"/v1/persons/{person_id}/faces", files={"image": ("a.jpg", image, "image/jpeg")}
        ).status_code
        == 201
    )
    return person_id


def test_verify_two_images_agrees_with_recognize_threshold(client: TestClient) -> None:
    same = client.post(
        "/v1/verify",
        files={"image": ("a.jpg", P1, "image/jpeg"), "image2": ("b.jpg", P1_TURNED, "image/jpeg")},
    )
    assert same.status_code == 200, same.text
    body = same.json()
    assert body["same_person"] is True and body["reference"]["kind"] == "image"
    assert 0 < body["distance"] < body["threshold"] and 0 < body["frc"] <= 1
    assert (
        body["frc"] == 1 - body["distance"] / body["threshold"]
        or abs(body["frc"] - (1 - body["distance"] / body["threshold"])) < 1e-9
    )
    other = client.post(
        "/v1/verify",
        json={"image_base64": base64.b64encode(P1).decode(), "image2_base64": base64.b64encode(P2).decode()},
    ).json()
    assert other["same_person"] is False and other["frc"] == 0.0 and other["distance"] >= other["threshold"]


def test_verify_against_a_person_uses_its_nearest_sample(client: TestClient) -> None:
    p1 = _person(client, "person01", P1)
    p2 = _person(client, "person02", P2)
    faces = client.get(f"/v1/persons/{p1}/faces").json()["items"]
    hit = client.post(
        "/v1/verify", files={"image": ("q.jpg", P1_TURNED, "image/jpeg")}, data={"person_id": p1}
    )
    assert hit.status_code == 200, hit.text
    body = hit.json()
    assert body["same_person"] is True
    assert body["reference"] == {
        "kind": "person",
        "box": None,
        "person_id": p1,
        "name": "person01",
        "face_id": faces[0]["id"],
    }
    assert body["face"]["identity"] == {"person_id": p1, "name": "person01"}
    # The same distance /v1/recognize reports for this probe.
    recognized = client.post("/v1/recognize", files={"image": ("q.jpg", P1_TURNED, "image/jpeg")}).json()
    assert abs(recognized["faces"][0]["distance"] - body["distance"]) < 1e-5
    miss = client.post(
        "/v1/verify", files={"image": ("q.jpg", P1_TURNED, "image/jpeg")}, data={"person_id": p2}
    )
    assert miss.json()["same_person"] is False and miss.json()["face"]["identity"] is None


def test_verify_errors(client: TestClient) -> None:
    image = {"image": ("q.jpg", P1, "image/jpeg")}
    neither = client.post("/v1/verify", files=image)
    assert (neither.status_code, neither.json()["error"]["code"]) == (422, "unprocessable")
    both = client.post(
        "/v1/verify", files={**image, "image2": ("r.jpg", P2, "image/jpeg")}, data={"person_id": "x"}
    )
    assert both.status_code == 422
    unknown = client.post("/v1/verify", files=image, data={"person_id": "nobody"})
    assert (unknown.status_code, unknown.json()["error"]["code"]) == (404, "identity_not_found")
    empty = client.post("/v1/persons", json={"name": "empty"}).json()["id"]
    # The request is sound; the gallery is what lacks a face (409, as other state conflicts): the live
    # fuzz's links create a person and verify against it at once, and called the 422 a valid request refused.
    no_samples = client.post("/v1/verify", files=image, data={"person_id": empty})
    assert (no_samples.status_code, no_samples.json()["error"]["code"]) == (409, "no_enrolled_face")
    assert no_samples.json()["error"]["detail"] == {"person_id": empty, "faces_enrolled": 0}
    blank = client.post("/v1/verify", files={**image, "image2": ("b.txt", b"just some text\n", "text/plain")})
    assert (blank.status_code, blank.json()["error"]["code"]) == (415, "unsupported_media_type")


def test_sample_image_is_served_as_enrolled(client: TestClient) -> None:
    person = _person(client, "person01", P1)
    face = client.get(f"/v1/persons/{person}/faces").json()["items"][0]
    image = client.get(f"/v1/persons/{person}/faces/{face['id']}/image")
    assert image.status_code == 200 and image.content == P1
    assert image.headers["content-type"] == "image/jpeg" and "private" in image.headers["cache-control"]
    other = _person(client, "person02", P2)
    wrong_owner = client.get(f"/v1/persons/{other}/faces/{face['id']}/image")
    assert (wrong_owner.status_code, wrong_owner.json()["error"]["code"]) == (404, "face_not_found")


def test_sample_image_absent_when_images_are_not_kept(settings, pipeline) -> None:  # type: ignore[no-untyped-def]
    lean = settings.model_copy(update={"store_face_images": False})
    with app_client(lean, pipeline) as (client, _):
        person = _person(client, "person01", P1)
        face = client.get(f"/v1/persons/{person}/faces").json()["items"][0]
        response = client.get(f"/v1/persons/{person}/faces/{face['id']}/image")
        assert response.status_code == 404 and response.json()["error"]["detail"]["has_image"] is False


def test_same_image_twice_is_409_with_the_existing_sample(client: TestClient) -> None:
    person = _person(client, "person01", P1)
    first = client.get(f"/v1/persons/{person}/faces").json()["items"][0]
    again = client.post(f"/v1/persons/{person}/faces", files={"image": ("again.jpg", P1, "image/jpeg")})
    assert again.status_code == 409, again.text
    error = again.json()["error"]
    assert error["code"] == "duplicate_face"
    assert error["detail"]["existing_face"]["id"] == first["id"]
    assert error["detail"]["existing_face"]["image_digest"] == first["image_digest"]
    assert client.get(f"/v1/persons/{person}").json()["face_count"] == 1
    # Another person may hold the same photo (the operator decides who is right), with a warning naming
    # the samples that already have it; new bytes are new.
    other = client.post("/v1/persons", json={"name": "twin"}).json()["id"]
    shared = client.post(f"/v1/persons/{other}/faces", files={"image": ("a.jpg", P1, "image/jpeg")})
    assert shared.status_code == 201
    assert shared.json()["same_image_elsewhere"] == [{"person_id": person, "face_id": first["id"]}]
    fresh = client.post(f"/v1/persons/{person}/faces", files={"image": ("b.jpg", P1_TURNED, "image/jpeg")})
    assert fresh.status_code == 201 and fresh.json()["same_image_elsewhere"] == []


def test_concurrent_identical_uploads_give_one_201_and_409s(client: TestClient) -> None:
    # Issue 20 (5): the early digest check passed for all three, and three identical samples were stored.
    person: str = client.post("/v1/persons", json={"name": "person01"}).json()["id"]
    barrier = threading.Barrier(3)
    statuses: list[int] = []

    def upload() -> None:
        barrier.wait()
        response = client.post(f"/v1/persons/{person}/faces", files={"image": ("a.jpg", P1, "image/jpeg")})
        statuses.append(response.status_code)
        if response.status_code == 409:
            assert response.json()["error"]["code"] == "duplicate_face"

    threads = [threading.Thread(target=upload) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)

    assert sorted(statuses) == [201, 409, 409]
    assert client.get(f"/v1/persons/{person}").json()["face_count"] == 1
