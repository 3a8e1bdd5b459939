"""Retries, error mapping and request building, driven by ``httpx.MockTransport`` (no app, no sleeping)."""

from __future__ import annotations

import json
import random
from collections.abc import Callable

import httpx
import pytest

import common.errors as service_errors
from clients.sdk import (
    ActiveFaceClient,
    APIError,
    AsyncActiveFaceClient,
    Conflict,
    Forbidden,
    InvalidInput,
    NotFound,
    RateLimited,
    RetryPolicy,
    ServerError,
    TransportError,
    Unauthorized,
)
from clients.sdk._exceptions import error_class_for_status
from common.errors import ServiceError

FAST = RetryPolicy(attempts=3, backoff_s=0.0, max_backoff_s=0.0)
HEALTH = {"status": "ok", "checks": {}}
RECOGNIZED = {"faces": [], "image_size": [1, 1], "threshold": 1.0, "timings_ms": {}}
JPEG = b"\xff\xd8fake\xff\xd9"


def _error(status: int, code: str, *, headers: dict[str, str] | None = None) -> httpx.Response:
    body = {"error": {"code": code, "message": f"{code}!", "detail": {"x": 1}}, "request_id": "rid-1"}
    return httpx.Response(status, json=body, headers=headers)


class Script:
    """A MockTransport handler answering from a list, recording every request it saw."""

    def __init__(self, *answers: httpx.Response | Exception) -> None:
        self.answers = list(answers)
        self.requests: list[httpx.Request] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        answer = self.answers.pop(0)
        if isinstance(answer, Exception):
            raise answer
        return answer


def _client(script: Script, **kwargs: object) -> ActiveFaceClient:
    options: dict[str, object] = {"retry": FAST, **kwargs}
    return ActiveFaceClient("http://svc", transport=httpx.MockTransport(script), **options)  # type: ignore[arg-type]


def test_503_then_200_is_retried_with_one_request_id() -> None:
    script = Script(
        _error(503, "backend_unavailable", headers={"Retry-After": "0"}), httpx.Response(200, json=HEALTH)
    )
    assert _client(script).health().status == "ok"
    assert len(script.requests) == 2
    ids = {r.headers["x-request-id"] for r in script.requests}
    assert len(ids) == 1, "retries of one call share its request id"


def test_connection_error_then_200_is_retried() -> None:
    script = Script(httpx.ConnectError("refused"), httpx.Response(200, json=RECOGNIZED))
    assert _client(script).recognize(JPEG).faces == []
    assert len(script.requests) == 2


def test_retries_give_up_with_the_last_error() -> None:
    script = Script(*[_error(503, "model_unavailable", headers={"Retry-After": "0"}) for _ in range(3)])
    with pytest.raises(ServerError) as caught:
        _client(script).list_persons()
    assert len(script.requests) == 3
    err = caught.value
    assert (err.status, err.code, err.message, err.detail, err.request_id) == (
        503,
        "model_unavailable",
        "model_unavailable!",
        {"x": 1},
        "rid-1",
    )
    assert err.retry_after == 0.0

    down = Script(*[httpx.ConnectError("refused") for _ in range(3)])
    with pytest.raises(TransportError) as transport:
        _client(down).get_person("p")
    assert isinstance(transport.value.__cause__, httpx.ConnectError) and len(down.requests) == 3


def test_429_is_retried_and_reported() -> None:
    script = Script(_error(429, "rate_limited", headers={"Retry-After": "0.0"}), httpx.Response(204))
    _client(script).delete_person("p")
    assert len(script.requests) == 2
    once = Script(_error(429, "rate_limited", headers={"Retry-After": "2.5"}))
    with pytest.raises(RateLimited) as caught:
        _client(once, retry=RetryPolicy(attempts=1)).delete_face("p", "f")
    assert caught.value.retry_after == 2.5 and caught.value.code == "rate_limited"
    # A wait longer than max_backoff_s is left to the caller: raised at once, not slept through.
    long_wait = Script(_error(429, "rate_limited", headers={"Retry-After": "30"}))
    with pytest.raises(RateLimited):
        _client(long_wait, retry=RetryPolicy(attempts=3, max_backoff_s=1.0)).health()
    assert len(long_wait.requests) == 1


@pytest.mark.parametrize(
    "call",
    [
        lambda c: c.create_person("a"),
        lambda c: c.add_face("p", JPEG),
        lambda c: c.next_move(JPEG),
        lambda c: c.update_person("p", name="b"),
    ],
    ids=["create_person", "add_face", "next_move", "update_person"],
)
def test_non_idempotent_calls_are_never_replayed(call: Callable[[ActiveFaceClient], object]) -> None:
    script = Script(_error(503, "backend_unavailable", headers={"Retry-After": "0"}))
    with pytest.raises(ServerError):
        call(_client(script))
    assert len(script.requests) == 1
    lost = Script(httpx.ConnectError("refused"))
    with pytest.raises(TransportError):
        call(_client(lost))
    assert len(lost.requests) == 1


def test_read_timeout_is_not_retried() -> None:
    # The server may still be computing: replaying would multiply its load.
    script = Script(httpx.ReadTimeout("slow"))
    with pytest.raises(TransportError) as caught:
        _client(script).recognize(JPEG)
    assert isinstance(caught.value.__cause__, httpx.ReadTimeout) and len(script.requests) == 1


def test_readyz_503_is_an_answer_not_an_error() -> None:
    script = Script(httpx.Response(503, json={"status": "not_ready", "checks": {"models": "loading"}}))
    assert _client(script).ready().status == "not_ready"
    assert len(script.requests) == 1


@pytest.mark.parametrize(
    "status, cls",
    [
        (400, InvalidInput),
        (401, Unauthorized),
        (403, Forbidden),
        (404, NotFound),
        (409, Conflict),
        (413, InvalidInput),
        (415, InvalidInput),
        (422, InvalidInput),
        (429, RateLimited),
        (500, ServerError),
        (502, ServerError),
        (405, APIError),
    ],
)
def test_status_mapping(status: int, cls: type[APIError]) -> None:
    script = Script(_error(status, "some_code"))
    with pytest.raises(APIError) as caught:
        _client(script, retry=RetryPolicy(attempts=1)).get_person("p")
    assert type(caught.value) is cls and caught.value.status == status and caught.value.code == "some_code"


def _service_errors(cls: type[ServiceError] = ServiceError) -> list[type[ServiceError]]:
    out: list[type[ServiceError]] = []
    for sub in cls.__subclasses__():
        out += [sub, *_service_errors(sub)]
    return out


@pytest.mark.parametrize("cls", _service_errors(), ids=lambda c: c.__name__)
def test_every_service_error_has_a_specific_sdk_class(cls: type[ServiceError]) -> None:
    # As httpx asserts every httpcore error is mapped: a new service status must not fall back to APIError.
    assert error_class_for_status(cls.status_code) is not APIError, (cls.__name__, cls.status_code)
    assert cls.__name__ in service_errors.__all__


def test_non_json_error_and_undecodable_success() -> None:
    script = Script(httpx.Response(502, text="<html>Bad gateway</html>", headers={"X-Request-ID": "px"}))
    with pytest.raises(ServerError) as caught:
        _client(script, retry=RetryPolicy(attempts=1)).health()
    assert caught.value.code == "http_502" and "Bad gateway" in caught.value.message
    assert caught.value.request_id == "px"

    garbage = Script(httpx.Response(200, json={"unexpected": True}))
    with pytest.raises(TransportError, match="schema"):
        _client(garbage).health()


def test_request_building_and_auth_headers() -> None:
    script = Script(
        httpx.Response(
            201,
            json={
                "id": "1",
                "name": "a",
                "metadata": {"k": 1},
                "created_at": "2026-01-01T00:00:00Z",
                "updated_at": "2026-01-01T00:00:00Z",
                "face_count": 0,
            },
        ),
        httpx.Response(200, json={"items": [], "total": 0, "offset": 5, "limit": 7}),
        httpx.Response(200, json=RECOGNIZED),
    )
    client = _client(script, api_key="secret")
    client.create_person("a", metadata={"k": 1})
    client.list_persons(offset=5, limit=7)
    client.recognize(JPEG)
    create, page, recognize = script.requests
    assert create.method == "POST" and str(create.url) == "http://svc/v1/persons"
    assert json.loads(create.content) == {"name": "a", "metadata": {"k": 1}}
    assert create.headers["x-api-key"] == "secret" and "authorization" not in create.headers
    assert create.headers["user-agent"].startswith("activeface-sdk/")
    assert page.url.params["offset"] == "5" and page.url.params["limit"] == "7"
    assert recognize.headers["content-type"].startswith("multipart/form-data")
    assert (
        b'name="image"' in recognize.content
        and JPEG in recognize.content
        and b"image/jpeg" in recognize.content
    )
    assert "secret" not in repr(client)

    bearer = Script(httpx.Response(200, json=HEALTH))
    _client(bearer, api_key="tok", auth_scheme="bearer").health()
    assert bearer.requests[0].headers["authorization"] == "Bearer tok"
    assert "x-api-key" not in bearer.requests[0].headers


def test_form_fields_of_synthesize_and_next_move() -> None:
    synth_body = {
        "face_index": 0,
        "source_pose": {"yaw": 0, "pitch": 0, "roll": 0},
        "source_box": [0, 0, 1, 1],
        "views": [],
        "timings_ms": {},
    }
    script = Script(
        httpx.Response(200, json=synth_body),
        httpx.Response(
            422, json={"error": {"code": "unprocessable", "message": "m", "detail": {}}, "request_id": "r"}
        ),
    )
    client = _client(script, retry=RetryPolicy(attempts=1))
    client.synthesize(JPEG, yaw_deltas=[-15, 7.5], recognize=True, image_format="jpeg")
    with pytest.raises(InvalidInput):
        client.next_move(JPEG, session_id="s1", moved_deg=-15.0, moved=False, max_steps=3)
    synth, move = (r.content for r in script.requests)
    assert b'name="yaw_deltas"\r\n\r\n-15.0,7.5' in synth and b'name="recognize"\r\n\r\ntrue' in synth
    assert b'name="format"\r\n\r\njpeg' in synth
    assert b'name="session_id"\r\n\r\ns1' in move and b'name="moved"\r\n\r\nfalse' in move
    assert b'name="moved_deg"\r\n\r\n-15.0' in move and b'name="max_steps"\r\n\r\n3' in move
    assert b'name="policy"' not in move, "fields left None use the server default"


def test_configuration_is_checked() -> None:
    with pytest.raises(ValueError, match="base_url"):
        ActiveFaceClient("127.0.0.1:8080")
    with pytest.raises(ValueError, match="not both"):
        ActiveFaceClient(transport=httpx.MockTransport(Script()), http_client=httpx.Client())
    with pytest.raises(ValueError):
        RetryPolicy(attempts=0)
    script = Script(httpx.Response(200, json=HEALTH))
    ActiveFaceClient("http://svc/prefix/", transport=httpx.MockTransport(script)).health()
    assert str(script.requests[0].url) == "http://svc/prefix/healthz"


def test_backoff_is_jittered_capped_and_honours_retry_after() -> None:
    policy = RetryPolicy(attempts=5, backoff_s=0.5, max_backoff_s=2.0)
    rng = random.Random(0)
    for retry in range(6):
        delay = policy.delay(retry, retry_after=None, rng=rng)
        assert delay is not None and 0.0 <= delay <= min(2.0, 0.5 * 2**retry)
    assert policy.delay(0, retry_after=1.5, rng=rng) == 1.5
    assert policy.delay(0, retry_after=60.0, rng=rng) is None, "too long a Retry-After is not waited out"


@pytest.mark.anyio
async def test_async_twin_retries_the_same_way() -> None:
    script = Script(
        httpx.ConnectError("refused"),
        _error(503, "x", headers={"Retry-After": "0"}),
        httpx.Response(200, json=HEALTH),
    )
    async with AsyncActiveFaceClient(
        "http://svc", transport=httpx.MockTransport(script), retry=FAST
    ) as client:
        assert (await client.health()).status == "ok"
        assert len(script.requests) == 3
        once = Script(_error(503, "x"))
        client_once = AsyncActiveFaceClient("http://svc", transport=httpx.MockTransport(once), retry=FAST)
        with pytest.raises(ServerError):
            await client_once.create_person("a")
        assert len(once.requests) == 1
        await client_once.aclose()


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"
