"""Enrolment quality through the HTTP API: every sample's report, the bar's 422, ``force``, older samples."""

from __future__ import annotations

import base64
import hashlib

import numpy as np
from fastapi.testclient import TestClient

from common.pose import Pose
from gallery.models import QUALITY_MEASURES
from service.config import Settings
from service.vision.pipeline import VisionPipeline
from tests.conftest import app_client, fixture_image

FRONTAL = fixture_image("person01146+0+0.jpg").read_bytes()
TURNED = fixture_image("person01145+0-15.jpg").read_bytes()


def _person(client: TestClient) -> str:
    person_id: str = client.post("/v1/persons", json={"name": "person01"}).json()["id"]
    return person_id


def _enrol(client: TestClient, person_id: str, image: bytes, **fields: str) -> tuple[int, dict]:
    answer = client.post(
        f"/v1/persons/{person_id}/faces", files={"image": ("a.jpg", image, "image/jpeg")}, data=fields
    )
    return answer.status_code, answer.json()


def test_every_enrolled_sample_has_a_quality_report(client: TestClient) -> None:
    pid = _person(client)
    status, face = _enrol(client, pid, FRONTAL)
    assert status == 201, face
    quality = face["quality"]
    assert set(quality) == {*QUALITY_MEASURES, "flagged", "shortfalls"}
    assert (quality["flagged"], quality["shortfalls"]) == (False, [])
    # A frontal ~120 px studio face: eyes tens of pixels apart, near-zero pose, a confident detection.
    assert 20 < quality["eye_distance_px"] < quality["face_px"] < 200
    assert abs(quality["yaw_deg"]) < 15 and abs(quality["pitch_deg"]) < 20
    assert quality["yaw_deg"] == face["pose"]["yaw"] and quality["detector_score"] == face["score"]
    assert quality["sharpness"] > 0 and quality["embedding_norm"] > 0
    [listed] = client.get(f"/v1/persons/{pid}/faces").json()["items"]
    assert listed["quality"] == quality


def test_a_face_below_the_bar_is_refused_with_reasons_and_nothing_is_stored(
    settings: Settings, pipeline: VisionPipeline
) -> None:
    strict = settings.model_copy(
        update={"enrollment_min_eye_distance_px": 500.0, "enrollment_max_abs_yaw_deg": 5.0}
    )
    with app_client(strict, pipeline) as (client, _):
        pid = _person(client)
        status, body = _enrol(client, pid, TURNED)
        assert status == 422 and body["error"]["code"] == "low_quality", body
        reasons = body["error"]["detail"]["reasons"]
        assert [(r["measure"], r["bar"], r["rule"]) for r in reasons] == [
            ("eye_distance_px", 500.0, "min"),
            ("yaw_deg", 5.0, "max_abs"),
        ]
        assert reasons[0]["value"] < 500 and abs(reasons[1]["value"]) > 5
        assert set(body["error"]["detail"]["quality"]) == set(QUALITY_MEASURES)
        assert body["error"]["detail"]["bar"]["min_eye_distance_px"] == 500.0
        assert "force=true" in body["error"]["message"] and "eye_distance_px" in body["error"]["message"]
        assert client.get(f"/v1/persons/{pid}/faces").json()["total"] == 0
        assert client.get(f"/v1/persons/{pid}").json()["face_count"] == 0


def test_force_stores_a_weak_face_flagged_with_its_shortfalls(
    settings: Settings, pipeline: VisionPipeline
) -> None:
    strict = settings.model_copy(update={"enrollment_min_sharpness": 1000.0})
    with app_client(strict, pipeline) as (client, _):
        pid = _person(client)
        status, face = _enrol(client, pid, FRONTAL, force="true")
        assert status == 201, face
        assert face["quality"]["flagged"] is True
        [shortfall] = face["quality"]["shortfalls"]
        assert shortfall == {
            "measure": "sharpness",
            "value": face["quality"]["sharpness"],
            "bar": 1000.0,
            "rule": "min",
        }
        [listed] = client.get(f"/v1/persons/{pid}/faces").json()["items"]
        assert listed["quality"] == face["quality"]
        # force in a JSON body too; the same bytes again are still a duplicate, force or not.
        json_body = {"image_base64": base64.b64encode(TURNED).decode(), "force": True}
        forced = client.post(f"/v1/persons/{pid}/faces", json=json_body)
        assert forced.status_code == 201 and forced.json()["quality"]["flagged"] is True
        again = client.post(f"/v1/persons/{pid}/faces", json=json_body)
        assert again.status_code == 409 and again.json()["error"]["code"] == "duplicate_face"
        # force=false is the default: refused.
        status, body = _enrol(client, pid, fixture_image("person01147+0+15.jpg").read_bytes(), force="false")
        assert status == 422 and body["error"]["code"] == "low_quality"


def test_a_sample_stored_without_a_report_lists_null(settings: Settings, pipeline: VisionPipeline) -> None:
    # What a gallery enrolled before schema 4 (or by the evaluation's in-process enrolment) holds.
    with app_client(settings, pipeline) as (client, core):
        pid = _person(client)
        digest = hashlib.sha256(b"old").hexdigest()
        vector = np.random.default_rng(0).standard_normal(core.pipeline.embedder.dim).astype(np.float32)
        old = core.gallery.add_face(
            person_id=pid, embedding=vector, pose=Pose(0.0, 0.0, 0.0), image_digest=digest
        )
        [listed] = client.get(f"/v1/persons/{pid}/faces").json()["items"]
        assert listed["id"] == old.id and listed["quality"] is None


def test_the_default_bar_takes_every_fixture_photo(client: TestClient) -> None:
    # The shipped bar refuses only clearly unusable photos: the test fixtures (Pointing'04 studio
    # photos, ~100 px faces, up to 45 degrees of yaw) all clear it.
    pid = _person(client)
    for path in sorted(fixture_image("person01146+0+0.jpg").parent.parent.glob("Person0*/*.jpg")):
        status, body = _enrol(
            client, pid if path.name.startswith("person01") else _person(client), path.read_bytes()
        )
        assert status == 201, (path.name, body)
        assert body["quality"]["flagged"] is False
