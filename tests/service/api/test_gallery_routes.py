"""Enrollment over HTTP: persons CRUD, faces, persistence across restarts, concurrency."""

from __future__ import annotations

import base64
import threading
from pathlib import Path

import cv2
import numpy as np
from fastapi.testclient import TestClient

from service.app import create_app
from service.config import Settings
from service.core import build_core
from service.vision.pipeline import VisionPipeline
from tests.conftest import fixture_image


def _upload(name: str) -> dict[str, tuple[str, bytes, str]]:
    return {"image": (name, fixture_image(name).read_bytes(), "image/jpeg")}


def _create(client: TestClient, name: str) -> str:
    response = client.post("/v1/persons", json={"name": name, "metadata": {"team": "a"}})
    assert response.status_code == 201, response.text
    body = response.json()
    assert body["name"] == name and body["metadata"] == {"team": "a"} and body["face_count"] == 0
    return str(body["id"])


def test_person_crud_and_paging(client: TestClient) -> None:
    ids = [_create(client, f"p{i}") for i in range(5)]
    page = client.get("/v1/persons", params={"offset": 1, "limit": 2}).json()
    assert page["total"] == 5 and len(page["items"]) == 2
    got = client.get(f"/v1/persons/{ids[0]}").json()
    assert got["id"] == ids[0]
    patched = client.patch(f"/v1/persons/{ids[0]}", json={"name": "renamed"}).json()
    assert patched["name"] == "renamed" and patched["metadata"] == {"team": "a"}
    assert client.delete(f"/v1/persons/{ids[0]}").status_code == 204
    missing = client.get(f"/v1/persons/{ids[0]}")
    assert missing.status_code == 404 and missing.json()["error"]["code"] == "identity_not_found"
    assert client.patch(f"/v1/persons/{ids[0]}", json={"name": "x"}).status_code == 404
    assert client.delete(f"/v1/persons/{ids[0]}").status_code == 404


def test_persons_are_searched_by_name_on_the_server(client: TestClient) -> None:
    for name in ("Ada Lovelace", "Grace Hopper", "ada byron"):
        _create(client, name)
    page = client.get("/v1/persons", params={"name": "ADA", "limit": 1}).json()
    assert [p["name"] for p in page["items"]] == ["Ada Lovelace"] and page["total"] == 2
    assert client.get("/v1/persons", params={"name": ""}).json()["total"] == 3
    assert client.get("/v1/persons", params={"name": "x" * 201}).status_code == 422


def test_person_schema_errors(client: TestClient) -> None:
    for bad in ({}, {"name": ""}, {"name": 3}, {"name": "a", "extra": 1}):
        response = client.post("/v1/persons", json=bad)
        assert response.status_code == 422, bad
        assert response.json()["error"]["code"] == "validation_error"
    assert client.get("/v1/persons", params={"limit": 0}).status_code == 422


def test_enroll_recognize_delete(client: TestClient) -> None:
    alice, bob = _create(client, "alice"), _create(client, "bob")
    face = client.post(f"/v1/persons/{alice}/faces", files=_upload("person01146+0+0.jpg"))
    assert face.status_code == 201, face.text
    body = face.json()
    assert body["person_id"] == alice and set(body["pose"]) == {"yaw", "pitch", "roll"}
    b64 = base64.b64encode(fixture_image("person02146+0+0.jpg").read_bytes()).decode()
    assert client.post(f"/v1/persons/{bob}/faces", json={"image_base64": b64}).status_code == 201
    assert client.get(f"/v1/persons/{alice}").json()["face_count"] == 1

    result = client.post("/v1/recognize", files=_upload("person01246+0+0.jpg")).json()
    assert len(result["faces"]) == 1
    top = result["faces"][0]
    assert top["identity"] == {"person_id": alice, "name": "alice"}
    assert 0 < top["frc"] <= 1 and top["distance"] < 1.128

    assert client.delete(f"/v1/persons/{alice}/faces/{body['id']}").status_code == 204
    assert client.get(f"/v1/persons/{alice}/faces").json()["total"] == 0
    after = client.post("/v1/recognize", files=_upload("person01246+0+0.jpg")).json()["faces"][0]
    assert after["identity"] is None or after["identity"]["person_id"] != alice
    assert client.delete(f"/v1/persons/{alice}/faces/{body['id']}").status_code == 404


def test_enroll_requires_exactly_one_face(client: TestClient) -> None:
    pid = _create(client, "x")
    blank = cv2.imencode(".png", np.full((200, 200, 3), 90, np.uint8))[1].tobytes()
    none = client.post(f"/v1/persons/{pid}/faces", files={"image": ("b.png", blank, "image/png")})
    assert none.status_code == 422 and none.json()["error"]["code"] == "no_face"
    assert none.json()["error"]["detail"] == {"faces_found": 0}
    a = cv2.imread(str(fixture_image("person01146+0+0.jpg")))
    two = cv2.imencode(".jpg", np.hstack([a, a]))[1].tobytes()
    many = client.post(f"/v1/persons/{pid}/faces", files={"image": ("t.jpg", two, "image/jpeg")})
    assert many.status_code == 422 and many.json()["error"]["detail"] == {"faces_found": 2}
    unknown = client.post("/v1/persons/nope/faces", files=_upload("person01146+0+0.jpg"))
    assert unknown.status_code == 404
    assert client.get(f"/v1/persons/{pid}").json()["face_count"] == 0


def test_enrollment_survives_restart(tmp_path: Path, model_cache: Path, pipeline: VisionPipeline) -> None:
    settings = Settings(data_dir=tmp_path / "d", model_cache_dir=model_cache, threads=1)
    with TestClient(create_app(settings)) as first:
        pid = _create(first, "carol")
        assert first.post(f"/v1/persons/{pid}/faces", files=_upload("person03146+0+0.jpg")).status_code == 201
    # A brand-new app over the same data dir: the index is rebuilt from SQLite at start.
    with TestClient(create_app(settings)) as second:
        top = second.post("/v1/recognize", files=_upload("person03246+0+0.jpg")).json()["faces"][0]
        assert top["identity"]["person_id"] == pid and top["frc"] > 0


def test_eight_threads_enrolling_lose_nothing(settings: Settings, pipeline: VisionPipeline) -> None:
    core = build_core(settings, pipeline=pipeline)
    names = ["person01146+0+0.jpg", "person02146+0+0.jpg", "person03146+0+0.jpg", "person01145+0-15.jpg"]
    with TestClient(create_app(settings, core=core)) as client:
        ids = [_create(client, f"t{i}") for i in range(8)]
        errors: list[str] = []

        def work(i: int) -> None:
            for j in range(2):
                r = client.post(f"/v1/persons/{ids[i]}/faces", files=_upload(names[(i + j) % len(names)]))
                if r.status_code != 201:
                    errors.append(r.text)

        threads = [threading.Thread(target=work, args=(i,)) for i in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert errors == []
        assert all(client.get(f"/v1/persons/{i}").json()["face_count"] == 2 for i in ids)
    core.close()
    reopened = build_core(settings, pipeline=pipeline)
    assert reopened.gallery.count_faces(synthetic=False) == 16
    reopened.close()
