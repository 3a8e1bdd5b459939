"""/v1/synthesize and /v1/next-move + /v1/sessions over HTTP with real images."""

from __future__ import annotations

import base64

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from evaluation.datasets import load_manifest
from evaluation.simulator import VirtualRobot
from tests.conftest import P04_FIXTURE, fixture_image


def _upload(path_or_name: str) -> dict[str, tuple[str, bytes, str]]:
    path = fixture_image(path_or_name)
    return {"image": (path.name, path.read_bytes(), "image/jpeg")}


def _enroll(client: TestClient, name: str, image: str) -> str:
    pid = str(client.post("/v1/persons", json={"name": name}).json()["id"])
    assert client.post(f"/v1/persons/{pid}/faces", files=_upload(image)).status_code == 201
    return pid


@pytest.fixture
def enrolled(client: TestClient) -> dict[str, str]:
    return {
        "person01": _enroll(client, "person01", "person01146+0+0.jpg"),
        "person02": _enroll(client, "person02", "person02146+0+0.jpg"),
        "person03": _enroll(client, "person03", "person03146+0+0.jpg"),
    }


def test_synthesize_default_deltas_and_recognize(client: TestClient, enrolled: dict[str, str]) -> None:
    response = client.post(
        "/v1/synthesize", files=_upload("person01145+0-15.jpg"), data={"recognize": "true"}
    )
    assert response.status_code == 200, response.text
    body = response.json()
    assert [v["yaw_delta"] for v in body["views"]] == [-15.0, 15.0]
    for view in body["views"]:
        assert view["ok"], view["reason"]
        image = cv2.imdecode(
            np.frombuffer(base64.b64decode(view["image_base64"]), np.uint8), cv2.IMREAD_COLOR
        )
        assert image.shape == (288, 384, 3)
        assert len(view["landmarks"]) == 5 and 0.0 <= view["frc"] <= 1.0
    assert body["views"][0]["identity"]["person_id"] == enrolled["person01"]
    # Δ = +15 makes the nose move towards the image's right relative to the eyes.
    lm_minus = np.array(body["views"][0]["landmarks"])
    lm_plus = np.array(body["views"][1]["landmarks"])
    rel = lambda lm: lm[2, 0] - (lm[0, 0] + lm[1, 0]) / 2  # noqa: E731
    assert rel(lm_plus) > rel(lm_minus)


def test_synthesize_png_single_view_and_errors(client: TestClient) -> None:
    png = client.post(
        "/v1/synthesize",
        files=_upload("person02146+0+0.jpg"),
        data={"yaw_deltas": "20"},
        headers={"accept": "image/png"},
    )
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert cv2.imdecode(np.frombuffer(png.content, np.uint8), cv2.IMREAD_COLOR).shape == (288, 384, 3)
    cases = [
        ({"files": _upload("person02146+0+0.jpg"), "data": {"yaw_deltas": "abc"}}, 422),
        ({"files": _upload("person02146+0+0.jpg"), "data": {"yaw_deltas": "500"}}, 422),
        ({"files": _upload("person02146+0+0.jpg"), "data": {"face_index": "3"}}, 422),
        ({"files": {"image": ("x.jpg", b"\x01\x02garbage", "image/jpeg")}}, 400),
        (
            {
                "files": {
                    "image": (
                        "b.png",
                        cv2.imencode(".png", np.zeros((50, 50, 3), np.uint8))[1].tobytes(),
                        "image/png",
                    )
                }
            },
            422,
        ),
        ({"content": b"x", "headers": {"content-type": "text/plain"}}, 415),
    ]
    for kwargs, status in cases:
        response = client.post("/v1/synthesize", **kwargs)  # type: ignore[arg-type]
        assert response.status_code == status, (kwargs.get("data"), response.text)
        assert "code" in response.json()["error"]


def test_full_session_with_virtual_robot(client: TestClient, enrolled: dict[str, str]) -> None:
    dataset = load_manifest(P04_FIXTURE / "manifest.csv")
    start = dataset.lookup("person02", "1", tilt_deg=0, yaw_deg=45)
    assert start is not None
    robot = VirtualRobot(dataset, start=start)
    data: dict[str, str] = {"max_steps": "2", "threshold_t": "0.9"}
    decisions = []
    for _ in range(6):
        image = robot.current
        response = client.post(
            "/v1/next-move",
            files={"image": (image.path.name, image.path.read_bytes(), "image/jpeg")},
            data=data,
        )
        assert response.status_code == 200, response.text
        body = response.json()
        decisions.append(body)
        assert body["action"] in ("stay", "left", "right")
        if body["done"]:
            break
        move = robot.move(body["yaw_change_deg"])
        data = {"session_id": body["session_id"]}
        data.update({"moved": "false"} if move.could_not_move else {"moved_deg": str(move.moved_deg)})
    final = decisions[-1]
    assert final["done"]
    assert final["identity"]["person_id"] == enrolled["person02"]
    assert final["step"] <= 2
    # Non-final answers ask for a move whose name matches its sign (robot-centric).
    for body in decisions[:-1]:
        assert (body["action"] == "right") == (body["yaw_change_deg"] < 0)
    session = client.get(f"/v1/sessions/{final['session_id']}").json()
    assert session["done"] and session["frames"] == len(decisions)
    again = client.post(
        "/v1/next-move", files=_upload("person02146+0+0.jpg"), data={"session_id": final["session_id"]}
    )
    assert again.status_code == 409 and again.json()["error"]["code"] == "session_done"
    assert client.delete(f"/v1/sessions/{final['session_id']}").status_code == 204
    gone = client.get(f"/v1/sessions/{final['session_id']}")
    assert gone.status_code == 404 and gone.json()["error"]["code"] == "session_expired"


def test_next_move_bad_input(client: TestClient) -> None:
    ok = _upload("person01146+0+0.jpg")
    cases = [
        ({"files": ok, "data": {"session_id": "nope"}}, 404, "session_expired"),
        ({"files": ok, "data": {"max_steps": "99"}}, 422, "unprocessable"),
        ({"files": ok, "data": {"policy": "teleport"}}, 422, "unprocessable"),
        ({"files": ok, "data": {"theta_deg": "abc"}}, 422, "unprocessable"),
        ({"files": ok, "data": {"moved": "maybe"}}, 422, "unprocessable"),
        ({"files": {"image": ("x.jpg", b"", "image/jpeg")}}, 400, "invalid_image"),
        ({"json": {"image_base64": "%%%"}}, 400, "invalid_image"),
    ]
    for kwargs, status, code in cases:
        response = client.post("/v1/next-move", **kwargs)  # type: ignore[arg-type]
        assert response.status_code == status, (kwargs.get("data"), response.text)
        assert response.json()["error"]["code"] == code


def test_next_move_no_face_frame_keeps_session(client: TestClient, enrolled: dict[str, str]) -> None:
    # The random baseline always moves on the first frame, so there is a second frame to send.
    first = client.post(
        "/v1/next-move", files=_upload("person03144+0-30.jpg"), data={"policy": "random", "stop": "paper"}
    ).json()
    assert not first["done"] and first["action"] in ("left", "right")
    blank = cv2.imencode(".png", np.full((288, 384, 3), 80, np.uint8))[1].tobytes()
    body = client.post(
        "/v1/next-move",
        files={"image": ("b.png", blank, "image/png")},
        data={"session_id": first["session_id"], "moved_deg": str(first["yaw_change_deg"])},
    ).json()
    assert body["real_frc"] is None and body["face"] is None and body["faces_in_frame"] == 0
    # The best real frame so far (the first one) still answers for the session.
    assert body["identity"]["person_id"] == enrolled["person03"]


def test_a_later_frame_may_repeat_its_sessions_settings_but_not_change_them(
    client: TestClient, enrolled: dict[str, str]
) -> None:
    settings = {"policy": "random", "stop": "paper", "theta_deg": "15", "max_steps": "3"}
    first = client.post("/v1/next-move", files=_upload("person03144+0-30.jpg"), data=settings).json()
    assert not first["done"]
    sid, moved = first["session_id"], str(first["yaw_change_deg"])
    changed = client.post(
        "/v1/next-move",
        files=_upload("person03145+0-15.jpg"),
        data={**settings, "session_id": sid, "seq": "2", "moved_deg": moved, "theta_deg": "10"},
    )
    assert changed.status_code == 409, changed.text
    error = changed.json()["error"]
    assert error["code"] == "session_settings_conflict"
    assert error["detail"]["settings"] == {"theta": {"given": 10.0, "session": 15.0}}
    # Refused means not applied: the same frame with the session's own settings is frame 2.
    same = client.post(
        "/v1/next-move",
        files=_upload("person03145+0-15.jpg"),
        data={**settings, "session_id": sid, "seq": "2", "moved_deg": moved},
    )
    assert same.status_code == 200, same.text
    assert same.json()["seq"] == 2


def test_session_view_never_names_a_stranger(
    client: TestClient, enrolled: dict[str, str], astronaut: np.ndarray
) -> None:
    # Issue 25 (2): the session's last_decision carried the policy's most likely person (recognized
    # false) while /v1/next-move answered identity null; a robot reading it after a failover would have
    # greeted the stranger by that name.
    jpeg = cv2.imencode(".jpg", astronaut)[1].tobytes()
    answer = client.post(
        "/v1/next-move", files={"image": ("a.jpg", jpeg, "image/jpeg")}, data={"max_steps": "0"}
    )
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert body["done"] and body["identity"] is None
    session = client.get(f"/v1/sessions/{body['session_id']}").json()
    assert session["last_decision"]["identity"] is None
    assert session["last_decision"]["recognized"] is False
    assert session["last_decision"]["frc"] == body["frc"]
    # A robot finishing its session again sees the same public answer in the 409.
    again = client.post(
        "/v1/next-move",
        files={"image": ("a.jpg", jpeg, "image/jpeg")},
        data={"session_id": body["session_id"]},
    )
    assert again.status_code == 409
    assert again.json()["error"]["detail"]["last_decision"]["identity"] is None
