"""/v1/next-move with the pitch axis (issue 15): the robot declares axes=yaw,pitch on its first frame."""

from __future__ import annotations

from fastapi.testclient import TestClient

from tests.conftest import fixture_image


def _upload(name: str) -> dict[str, tuple[str, bytes, str]]:
    path = fixture_image(name)
    return {"image": (path.name, path.read_bytes(), "image/jpeg")}


def test_two_axis_session_moves_pitch_and_reports_it(client: TestClient) -> None:
    # A frontal face: yaw within its dead zone; a 1° pitch step leaves a 0.5° pitch dead zone, which the
    # estimated pitch of a real photo exceeds, so the pose-steps answer is a pitch move.
    first = client.post(
        "/v1/next-move",
        files=_upload("person02146+0+0.jpg"),
        data={"axes": "pitch, yaw", "pitch_theta_deg": "1", "max_steps": "2", "stop": "paper"},
    )
    assert first.status_code == 200, first.text
    body = first.json()
    assert body["face"] is not None
    pitch = body["face"]["pose"]["pitch"]
    assert abs(pitch) > 0.5 and not body["done"]
    assert body["action"] == ("up" if pitch > 0 else "down") and body["reason"] == "pitch_step"
    assert body["pitch_change_deg"] == (-1.0 if pitch > 0 else 1.0) and body["yaw_change_deg"] == 0.0
    session = client.get(f"/v1/sessions/{body['session_id']}").json()
    assert session["config"]["axes"] == "yaw,pitch" and session["config"]["pitch_theta"] == 1.0
    # The robot reports the pitch change it really made.
    second = client.post(
        "/v1/next-move",
        files=_upload("person02146+0+0.jpg"),
        data={"session_id": body["session_id"], "moved_pitch_deg": str(-15.0 if pitch > 0 else 15.0)},
    ).json()
    assert second["total_pitch_change_deg"] == (-15.0 if pitch > 0 else 15.0)
    assert second["step"] == 1 and second["total_yaw_change_deg"] == 0.0


def test_yaw_only_session_answers_no_pitch(client: TestClient) -> None:
    body = client.post("/v1/next-move", files=_upload("person02143+0-45.jpg"), data={"stop": "paper"}).json()
    assert body["action"] in ("left", "right") and body["pitch_change_deg"] == 0.0
    assert body["total_pitch_change_deg"] == 0.0
    assert client.get(f"/v1/sessions/{body['session_id']}").json()["config"]["axes"] == "yaw"


def test_two_axis_bad_input(client: TestClient) -> None:
    ok = _upload("person01146+0+0.jpg")
    first = client.post("/v1/next-move", files=ok, data={"policy": "random", "stop": "paper"}).json()
    cases = [
        {"axes": "pitch"},
        {"axes": "yaw,roll"},
        {"pitch_theta_deg": "abc"},
        {"pitch_theta_deg": "0"},
        {"moved_pitch_deg": "nan"},
        {"moved": "false", "moved_pitch_deg": "5"},
    ]
    for data in cases:
        response = client.post("/v1/next-move", files=ok, data=data)
        assert response.status_code == 422, (data, response.text)
        assert response.json()["error"]["code"] == "unprocessable"
    # A later frame cannot turn a yaw-only session into a two-axis one: its axes are the session's.
    later = client.post(
        "/v1/next-move", files=ok, data={"session_id": first["session_id"], "axes": "yaw,pitch"}
    )
    assert later.status_code == 409, later.text
    assert later.json()["error"]["code"] == "session_settings_conflict"


def test_sdk_sends_the_pitch_fields(client: TestClient) -> None:
    from clients.sdk import ActiveFaceClient

    image = fixture_image("person02146+0+0.jpg")
    with ActiveFaceClient("http://testserver", http_client=client) as sdk:
        first = sdk.next_move(image, axes="yaw,pitch", pitch_theta_deg=1, max_steps=2, stop="paper")
        assert first.action in ("up", "down") and first.pitch_change_deg != 0.0
        second = sdk.next_move(image, session_id=first.session_id, moved_pitch_deg=first.pitch_change_deg)
        assert second.total_pitch_change_deg == first.pitch_change_deg and second.step == 1


def test_a_move_reported_where_none_was_asked_is_422_or_ignored(client: TestClient) -> None:
    # A first frame asked nothing yet (422: the document says so too); a yaw-only session never asks a
    # pitch move (ignored, documented: whether it applies depends on the session, which a request's
    # schema cannot know). Both used to be counted (total_yaw_change_deg=90 after one frame;
    # moved_pitch_deg in a yaw-only session's totals).
    frame = _upload("person02143+0-45.jpg")
    for data in ({"moved_deg": "90"}, {"moved_pitch_deg": "-90"}, {"moved_deg": "0", "moved_pitch_deg": "0"}):
        first = client.post("/v1/next-move", files=frame, data={"stop": "paper", **data})
        assert first.status_code == 422, (data, first.text)
        error = first.json()["error"]
        assert error["code"] == "unprocessable" and set(error["detail"]["fields"]) == set(data), error
    started = client.post("/v1/next-move", files=frame, data={"stop": "paper"}).json()
    pitch = client.post(
        "/v1/next-move", files=frame, data={"session_id": started["session_id"], "moved_pitch_deg": "30"}
    )
    assert pitch.status_code == 200, pitch.text
    assert pitch.json()["total_pitch_change_deg"] == 0.0
