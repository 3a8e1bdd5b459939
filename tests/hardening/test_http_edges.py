"""HTTP-level defences, in-process (exact) and through a real uvicorn server (what a client sees).

* authentication happens before a body is read, and every body is bounded before it is buffered;
* every numeric field is finite and in range, JSON nesting beyond the parser is a 422, not a 500;
* a 500 says ``Connection: close``, so the client's next request on the connection does not fail;
  the server writes one JSON line for it, never a plain-text traceback;
* a client's ``X-Request-ID`` is kept only when short and plain;
* with no API keys, a connection accepted on a non-loopback address is refused, whatever host the
  settings name (``uvicorn --factory --host 0.0.0.0`` used to bypass the guard).
"""

from __future__ import annotations

import asyncio
import base64
import json
import logging
import socket
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from service.app import create_app
from service.auth import generate_key, hash_key_line
from service.config import Settings
from service.core import Core
from service.observability import JsonFormatter
from tests.conftest import fixture_image
from tests.hardening.conftest import MAX_UPLOAD_BYTES
from tests.live import serving

KEY = generate_key()
FACE = fixture_image("person02146+0+0.jpg").read_bytes()


@pytest.fixture
def keyed_app(settings: Settings, core: Core) -> Iterator[FastAPI]:
    """A keyed app with its lifespan running (the core attached), for direct ASGI calls too."""
    keyed = settings.model_copy(update={"api_keys": [hash_key_line(key_id="op", role="operator", key=KEY)]})
    app = create_app(keyed, core=core)
    with TestClient(app):
        yield app


# --- authenticate before reading; bound before buffering ----------------------------------------------------


def _asgi_post(
    app: FastAPI, path: str, chunks: int, chunk: bytes, headers: dict[str, str], first: bytes = b""
) -> tuple[int, int]:
    """POST a streamed (chunked) body straight through ASGI; returns (status, chunks the app pulled)."""
    pulled = 0
    status = 0

    async def receive() -> dict[str, Any]:
        nonlocal pulled
        pulled += 1
        body = first + chunk if pulled == 1 else chunk
        return {"type": "http.request", "body": body, "more_body": pulled < chunks}

    async def send(message: dict[str, Any]) -> None:
        nonlocal status
        if message["type"] == "http.response.start":
            status = message["status"]

    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "POST",
        "scheme": "http",
        "path": path,
        "raw_path": path.encode(),
        "query_string": b"",
        "headers": [(k.lower().encode(), v.encode()) for k, v in headers.items()],
        "client": ("127.0.0.1", 50000),
        "server": ("127.0.0.1", 8080),
        "state": {},
    }
    asyncio.run(app(scope, receive, send))  # type: ignore[arg-type]
    return status, pulled


@pytest.mark.parametrize(
    ("path", "content_type"),
    [
        ("/v1/persons", "application/json"),
        ("/v1/persons/abc", "application/json"),
        ("/v1/recognize", "multipart/form-data; boundary=x"),
        ("/v1/next-move", "application/json"),
        ("/v1/persons/abc/faces", "multipart/form-data; boundary=x"),
    ],
)
def test_a_keyless_body_is_refused_without_reading_a_byte(
    keyed_app: FastAPI, path: str, content_type: str
) -> None:
    status, pulled = _asgi_post(keyed_app, path, 1000, b"x" * 65536, {"content-type": content_type})
    assert (status, pulled) == (401, 0)


def test_a_chunked_body_past_its_limit_is_refused_as_it_arrives(keyed_app: FastAPI) -> None:
    auth = {"authorization": f"Bearer {KEY}"}
    chunk = b"x" * 65536
    status, pulled = _asgi_post(
        keyed_app, "/v1/persons", 10_000, chunk, {"content-type": "application/json", **auth}
    )
    limit = Settings().max_json_body_bytes
    assert status == 413 and pulled <= limit // len(chunk) + 1
    part = b'--x\r\nContent-Disposition: form-data; name="image"; filename="a.jpg"\r\n\r\n'
    status, pulled = _asgi_post(
        keyed_app,
        "/v1/recognize",
        10_000,
        chunk,
        {"content-type": "multipart/form-data; boundary=x", **auth},
        first=part,
    )
    assert status == 413 and pulled <= (MAX_UPLOAD_BYTES * 4 // 3 + 64 * 1024) // len(chunk) + 1


def test_two_different_keys_in_one_request_are_401(keyed_app: FastAPI) -> None:
    # A valid Bearer key carried a garbage (or empty) X-API-Key past the check; the document's security is
    # one scheme or the other. The same key in both headers is one key.
    client = TestClient(keyed_app)
    bearer = {"Authorization": f"Bearer {KEY}"}
    for other in ("afk_other", ""):
        response = client.get("/v1/persons", headers={**bearer, "X-API-Key": other})
        assert response.status_code == 401, response.text
        assert response.json()["error"]["code"] == "unauthorized"
    assert client.get("/v1/persons", headers={**bearer, "X-API-Key": KEY}).status_code == 200
    assert client.get("/v1/persons", headers={"X-API-Key": KEY}).status_code == 200


def test_invalid_json_without_a_key_is_401_and_a_declared_huge_body_is_413(keyed_app: FastAPI) -> None:
    with TestClient(keyed_app) as api:
        invalid = api.post("/v1/persons", content=b"{not json", headers={"content-type": "application/json"})
        assert invalid.status_code == 401 and invalid.json()["error"]["code"] == "unauthorized"
        huge = api.post(
            "/v1/persons",
            content=b"{}",
            headers={"content-type": "application/json", "content-length": str(1 << 30), "x-api-key": KEY},
        )
        assert huge.status_code == 413 and huge.json()["error"]["code"] == "payload_too_large"
        assert huge.headers["connection"] == "close"


# --- numbers and nesting ---------------------------------------------------------------------------------


def _frame_json(**fields: Any) -> dict[str, Any]:
    return {"image_base64": base64.b64encode(FACE).decode(), **fields}


HUGE = 10**400
NUMERIC_CASES = {
    "moved-false-with-moved-deg": {"moved": False, "moved_deg": 15},
    "moved-deg-max-float": {"moved_deg": 1.7e308},
    "moved-deg-huge-int": {"moved_deg": HUGE},
    "max-steps-huge-int": {"max_steps": HUGE},
    "theta-huge-int": {"theta_deg": HUGE},
    "threshold-huge-int": {"threshold_t": HUGE},
    "seq-huge-int": {"seq": HUGE},
    "seq-zero": {"seq": 0},
    "moved-deg-boolean": {"moved_deg": True},
    "moved-deg-string-inf": {"moved_deg": "inf"},
}


@pytest.mark.parametrize("fields", NUMERIC_CASES.values(), ids=list(NUMERIC_CASES))
def test_next_move_numbers_out_of_range_are_422(api: TestClient, fields: dict[str, Any]) -> None:
    # json.dumps writes 10**400 as a JSON integer: exactly what a hostile client sends.
    body = json.dumps(_frame_json(**fields))
    response = api.post("/v1/next-move", content=body, headers={"content-type": "application/json"})
    assert response.status_code == 422, response.text
    assert response.json()["error"]["code"] == "unprocessable"


TINY_ANGLES = {
    # Issue 20 #6: ZeroDivisionError in pose-steps' _excess, OverflowError in frontal-jump's floor, and a
    # 200 asking the robot to move 1e-300 degrees.
    "pitch-step-subnormal": {"axes": "yaw,pitch", "pitch_theta_deg": 5e-324},
    "frontal-jump-tiny-step": {"policy": "frontal-jump", "theta_deg": 1e-308},
    "step-1e-300": {"theta_deg": 1e-300},
    "step-below-a-degree": {"theta_deg": 0.99},
    "pitch-step-below-a-degree": {"axes": "yaw,pitch", "pitch_theta_deg": 0.5},
}


@pytest.mark.parametrize("fields", TINY_ANGLES.values(), ids=list(TINY_ANGLES))
def test_a_step_below_a_degree_is_422_naming_the_field(api: TestClient, fields: dict[str, Any]) -> None:
    for response in (
        api.post("/v1/next-move", json=_frame_json(**fields)),
        api.post("/v1/next-move", files={"image": ("f.jpg", FACE, "image/jpeg")}, data=fields),
    ):
        assert response.status_code == 422, response.text
        error = response.json()["error"]
        assert error["code"] == "unprocessable" and "greater than or equal to 1" in error["message"]


def test_a_step_of_one_degree_is_served_by_every_policy_on_both_axes(api: TestClient) -> None:
    for policy in ("frontal-jump", "pose-steps", "synthesis"):
        fields = {"policy": policy, "axes": "yaw,pitch", "theta_deg": 1, "pitch_theta_deg": 1, "max_steps": 8}
        response = api.post("/v1/next-move", json=_frame_json(**fields))
        assert response.status_code == 200, response.text
        assert float(response.json()["yaw_change_deg"]).is_integer()  # whole steps of 1°


@pytest.mark.parametrize(
    "fields",
    [{"yaw_deltas": [HUGE]}, {"yaw_deltas": [1e308]}, {"face_index": HUGE}],
    ids=["huge", "big", "index"],
)
def test_synthesize_numbers_out_of_range_are_422(api: TestClient, fields: dict[str, Any]) -> None:
    response = api.post(
        "/v1/synthesize",
        content=json.dumps(_frame_json(**fields)),
        headers={"content-type": "application/json"},
    )
    assert response.status_code == 422, response.text


def test_moved_deg_at_the_limit_twice_keeps_the_session_usable(api: TestClient) -> None:
    first = api.post("/v1/next-move", json=_frame_json(max_steps=8))
    sid = first.json()["session_id"]
    for _ in range(3):
        step = api.post("/v1/next-move", json=_frame_json(session_id=sid, moved_deg=180))
        assert step.status_code in (200, 409), step.text  # 409 once the session has answered
    assert api.get(f"/v1/sessions/{sid}").status_code == 200


def test_a_repeated_field_is_422_on_every_frame_route(app: FastAPI, api: TestClient) -> None:
    # Issue 20 #12: /v1/verify with `image` twice used the last one. Every route with a frame body, from the
    # document, gets a repeated image, and a repeated scalar field of its own where it has one. (A name the
    # route does not read is ignored, repeated or not; an array field takes one part per item.)
    document = app.openapi()
    forms = {
        path.replace("{person_id}", "someone"): item["post"]["requestBody"]["content"]["multipart/form-data"]
        for path, item in document["paths"].items()
        if "multipart/form-data" in item.get("post", {}).get("requestBody", {}).get("content", {})
    }
    assert len(forms) == 6
    image = ("f.jpg", FACE, "image/jpeg")
    for path, form in forms.items():
        scalars = [
            n for n, f in form["schema"]["properties"].items() if f.get("type") in ("integer", "number")
        ]
        repeats = [[("image", image), ("image", image)]]
        repeats += [[("image", image), (name, (None, b"1")), (name, (None, b"1"))] for name in scalars[:1]]
        for parts in repeats:
            response = api.post(path, files=parts)
            assert response.status_code == 422, (path, response.text)
            assert response.json()["error"]["detail"]["repeated"] == [parts[-1][0]]


def test_frame_json_nested_past_the_parser_is_422(api: TestClient) -> None:
    body = '{"image_base64": "AA==", "x": ' + "[" * 100_000 + "]" * 100_000 + "}"
    response = api.post("/v1/next-move", content=body, headers={"content-type": "application/json"})
    assert response.status_code == 422, response.text


# --- request ids -----------------------------------------------------------------------------------------


def test_an_unbounded_request_id_is_replaced_and_a_plain_one_kept(api: TestClient) -> None:
    huge = "a" * 60_000
    replaced = api.get("/healthz", headers={"x-request-id": huge})
    assert replaced.status_code == 200 and len(replaced.headers["x-request-id"]) <= 128
    odd = api.get("/v1/persons/nope", headers={"x-request-id": "id with spaces\t"})
    assert odd.headers["x-request-id"] != "id with spaces\t"
    assert odd.json()["request_id"] == odd.headers["x-request-id"]
    kept = api.get("/healthz", headers={"x-request-id": "robot-7:frame-42"})
    assert kept.headers["x-request-id"] == "robot-7:frame-42"


# --- a real server ---------------------------------------------------------------------------------------


class _Records(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


def test_after_a_500_the_next_request_on_the_connection_succeeds_and_the_log_is_json(
    app: FastAPI, core: Core, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken(**_: object) -> None:
        raise RuntimeError("a bug\nwith a multi-line message")

    records = _Records()
    logging.getLogger().addHandler(records)
    try:
        with (
            serving(app, log_level="info") as port,
            httpx.Client(base_url=f"http://127.0.0.1:{port}") as client,
        ):
            monkeypatch.setattr(core.gallery, "list_persons", broken)
            outcomes = []
            for _ in range(10):  # a bug, then a good request, on one keep-alive client
                failed = client.get("/v1/persons")
                assert failed.status_code == 500 and failed.headers["connection"] == "close"
                assert failed.json()["error"]["code"] == "internal_error"
                outcomes.append(client.get("/healthz").status_code)
            assert outcomes == [200] * 10
    finally:
        logging.getLogger().removeHandler(records)
    # Uvicorn saw no exception (it would log a plain-text traceback and drop the connection) ...
    assert not [r for r in records.records if r.name.startswith("uvicorn") and r.levelno >= logging.ERROR]
    # ... and ours is one JSON line with the traceback as a field.
    ours = [r for r in records.records if r.name == "service.api.errors"]
    assert len(ours) == 10
    line = JsonFormatter().format(ours[0])
    assert "\n" not in line and "RuntimeError" in json.loads(line)["exc"]


def _non_loopback_address() -> str | None:
    # UDP connect sends nothing: it only asks the kernel which local address would route there.
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.connect(("192.0.2.1", 9))
        except OSError:
            return None
        address = str(probe.getsockname()[0])
    return None if address.startswith("127.") or address == "0.0.0.0" else address


def test_open_mode_refuses_a_connection_accepted_on_a_non_loopback_address(app: FastAPI) -> None:
    # In-process: the local address the connection was accepted on decides, not Settings.host.
    with TestClient(app, base_url="http://192.0.2.10") as remote:
        refused = remote.get("/healthz")
        assert refused.status_code == 403 and refused.json()["error"]["code"] == "forbidden"
    address = _non_loopback_address()
    if address is None:
        pytest.skip("this host has no non-loopback IPv4 address to connect through")
    # Settings say 127.0.0.1, the server binds 0.0.0.0: the bypass of issue 14 item 10.
    with serving(app, host="0.0.0.0", log_level="info") as port:
        assert httpx.get(f"http://127.0.0.1:{port}/healthz").status_code == 200
        refused = httpx.get(f"http://{address}:{port}/healthz")
        assert refused.status_code == 403, refused.text
