"""Liveness over HTTP (issue 22): a real multi-view sequence is live after the liveness move, the same photo
shown as a flat print is not, and ``liveness=required`` names someone only when live."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from bench._presentation_attacks import render_attack
from service.config import Settings
from service.vision.pipeline import VisionPipeline
from tests.conftest import app_client, fixture_image

FIRST = "person01146+0+0.jpg"  # series 1, yaw 0
# The fixture image of person01 series 1 at each observed yaw (yaw = -pan).
AT_YAW = {0.0: FIRST, 30.0: "person01144+0-30.jpg", -30.0: "person01148+0+30.jpg"}


def _jpeg(pixels: np.ndarray) -> dict[str, tuple[str, bytes, str]]:
    return {"image": ("f.png", cv2.imencode(".png", pixels)[1].tobytes(), "image/png")}


def _file(name: str) -> dict[str, tuple[str, bytes, str]]:
    path = fixture_image(name)
    return {"image": (path.name, path.read_bytes(), "image/jpeg")}


def _enroll(client: TestClient) -> str:
    pid = str(client.post("/v1/persons", json={"name": "person01"}).json()["id"])
    assert client.post(f"/v1/persons/{pid}/faces", files=_file("person01246+0+0.jpg")).status_code == 201
    return pid


def _first(client: TestClient, **data: str) -> dict[str, Any]:
    response = client.post("/v1/next-move", files=_file(FIRST), data={"policy": "static", **data})
    assert response.status_code == 200, response.text
    return dict(response.json())


def _second(client: TestClient, first: dict[str, Any], files: dict[str, Any], **data: str) -> dict[str, Any]:
    response = client.post(
        "/v1/next-move",
        files=files,
        data={
            "session_id": first["session_id"],
            "seq": "2",
            "moved_deg": str(first["yaw_change_deg"]),
            **data,
        },
    )
    assert response.status_code == 200, response.text
    return dict(response.json())


def test_required_names_a_real_head_after_one_move(client: TestClient) -> None:
    pid = _enroll(client)
    first = _first(client, liveness="required")
    # Named with no move: the session asks the liveness move first and names nobody yet.
    assert not first["done"] and first["reason"] == "liveness_move" and first["identity"] is None
    assert first["liveness"] == {"score": None, "decision": "undecided", "required": True}
    assert abs(first["yaw_change_deg"]) == Settings().liveness_move_deg
    after = _second(client, first, _file(AT_YAW[first["yaw_change_deg"]]))
    assert after["done"] and after["reason"] == "liveness_checked" and after["step"] == 1
    assert after["liveness"]["decision"] == "live", after["liveness"]
    assert after["identity"]["person_id"] == pid


def test_the_same_photo_shown_flat_is_not_live_and_not_named(client: TestClient) -> None:
    _enroll(client)
    photo = cv2.imread(str(fixture_image(FIRST)), cv2.IMREAD_COLOR)
    first = _first(client, liveness="required")
    assert first["reason"] == "liveness_move"
    printed = render_attack(photo, "flat", yaw_change_deg=first["yaw_change_deg"])
    after = _second(client, first, _jpeg(printed))
    assert after["done"] and after["liveness"]["decision"] != "live", after["liveness"]
    assert after["identity"] is None
    # The recognition alone would have named the photo's person: only liveness withheld it.
    assert (
        after["candidates"]
        and after["candidates"][0]["confidence"] >= after["operating_point"]["min_confidence"]
    )


def test_optional_reports_liveness_and_changes_nothing(client: TestClient) -> None:
    pid = _enroll(client)
    first = _first(client)
    assert first["done"] and first["step"] == 0 and first["identity"]["person_id"] == pid
    assert first["liveness"] == {"score": None, "decision": "undecided", "required": False}


def test_a_later_frame_may_repeat_liveness_but_not_change_it(client: TestClient) -> None:
    _enroll(client)
    first = _first(client, liveness="required")
    changed = client.post(
        "/v1/next-move",
        files=_file(AT_YAW[first["yaw_change_deg"]]),
        data={
            "session_id": first["session_id"],
            "seq": "2",
            "moved_deg": str(first["yaw_change_deg"]),
            "liveness": "optional",
        },
    )
    assert changed.status_code == 409, changed.text
    error = changed.json()["error"]
    assert error["code"] == "session_settings_conflict"
    assert error["detail"]["settings"] == {"liveness": {"given": "optional", "session": "required"}}
    same = _second(client, first, _file(AT_YAW[first["yaw_change_deg"]]), liveness="required")
    assert same["seq"] == 2 and same["done"]
    bad = client.post("/v1/next-move", files=_file(FIRST), data={"liveness": "maybe"})
    assert bad.status_code == 422 and bad.json()["error"]["code"] == "unprocessable"


def test_the_setting_makes_every_session_require_liveness(
    settings: Settings, pipeline: VisionPipeline
) -> None:
    with app_client(settings.model_copy(update={"liveness": "required"}), pipeline) as (client, _):
        _enroll(client)
        first = _first(client)
        assert first["reason"] == "liveness_move" and first["liveness"]["required"]
        # A first frame may still say so explicitly, or opt out.
        assert _first(client, liveness="optional")["reason"] != "liveness_move"


@pytest.mark.parametrize("component", ["NextMoveResponse", "LivenessPublic"])
def test_openapi_declares_liveness(client: TestClient, component: str) -> None:
    document = client.get("/openapi.json").json()
    schemas = document["components"]["schemas"]
    if component == "NextMoveResponse":
        assert "LivenessPublic" in str(schemas[component]["properties"]["liveness"])
        body = document["paths"]["/v1/next-move"]["post"]["requestBody"]["content"]
        form = next(iter(body.values()))["schema"]
        form = schemas[form["$ref"].rsplit("/", 1)[1]] if "$ref" in form else form
        assert "liveness" in str(form)
    else:
        assert schemas[component]["properties"]["decision"]["enum"] == ["live", "attack", "undecided"]
        assert set(schemas[component]["required"]) == {"score", "decision", "required"}
