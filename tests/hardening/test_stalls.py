"""A backend that stops answering (SIGSTOP: the socket stays open, nothing comes back) must cost a bounded
time: ``/readyz`` answers within 1 s from cached checks, and a request that needs the stalled backend
answers 503 within the configured timeout, then everything recovers when the backend resumes.

The servers are private (``tests/hardening/backends.py``): stopping the shared ones would stall every
other test on the machine.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.config import Settings
from service.vision.pipeline import VisionPipeline
from tests.conftest import app_client, fixture_image
from tests.hardening.backends import PrivateServer, private_postgres, private_redis, stopped

GALLERY_TIMEOUT_S = 1.0
SESSIONS_TIMEOUT_S = 0.5
#: What a Kubernetes readiness probe may take here (its timeout is typically 1-2 s).
READYZ_LIMIT_S = 1.0
#: Slack for scheduling on a loaded 2-core machine, on top of the configured timeouts.
SLACK_S = 1.0


@pytest.fixture(scope="module")
def postgres() -> Iterator[PrivateServer]:
    try:
        with private_postgres() as server:
            yield server
    except FileNotFoundError as exc:
        pytest.skip(str(exc))


@pytest.fixture(scope="module")
def redis_server() -> Iterator[PrivateServer]:
    try:
        with private_redis() as server:
            yield server
    except FileNotFoundError as exc:
        pytest.skip(str(exc))


@pytest.fixture
def stalling_api(
    tmp_path: Path,
    model_cache: Path,
    pipeline: VisionPipeline,
    postgres: PrivateServer,
    redis_server: PrivateServer,
) -> Iterator[TestClient]:
    settings = Settings(
        data_dir=tmp_path / "data",
        model_cache_dir=model_cache,
        threads=1,
        gallery_url=f"{postgres.url}?schema=t{tmp_path.name[-8:].replace('-', '_')}",
        sessions_url=redis_server.url,
        gallery_timeout_s=GALLERY_TIMEOUT_S,
        sessions_timeout_s=SESSIONS_TIMEOUT_S,
        readiness_budget_s=0.5,
    )
    with app_client(settings, pipeline) as (client, _):
        yield client


def _timed(call: object) -> tuple[object, float]:
    start = time.monotonic()
    result = call()  # type: ignore[operator]
    return result, time.monotonic() - start


def _probe_while_stalled(api: TestClient) -> dict[str, str]:
    """Probe like a kubelet for ~2 s: every answer within the limit; returns the last checks."""
    checks: dict[str, str] = {}
    for _ in range(4):
        ready, took = _timed(lambda: api.get("/readyz"))
        assert took < READYZ_LIMIT_S, took
        assert ready.status_code == 200, ready.text  # type: ignore[attr-defined]
        checks = ready.json()["checks"]  # type: ignore[attr-defined]
        time.sleep(0.5)  # past the cache age, so the next probe starts (or waits on) a fresh check
    return checks


def _recovers(api: TestClient) -> None:
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        ready = api.get("/readyz").json()
        if ready["status"] == "ready":
            return
        time.sleep(0.2)
    raise AssertionError(f"still not ready after the backend resumed: {ready}")


@pytest.mark.postgres
@pytest.mark.redis
def test_stalled_postgres_readyz_within_1s_and_enrollment_503_within_the_timeout(
    stalling_api: TestClient, postgres: PrivateServer
) -> None:
    api = stalling_api
    assert api.get("/readyz").json()["status"] == "ready"
    person = api.post("/v1/persons", json={"name": "before"})
    assert person.status_code == 201, person.text
    image = fixture_image("person01146+0+0.jpg").read_bytes()
    with stopped(postgres):
        checks = _probe_while_stalled(api)
        assert checks["gallery_store"].startswith("unavailable"), checks
        created, took = _timed(lambda: api.post("/v1/persons", json={"name": "during"}))
        assert created.status_code == 503, created.text  # type: ignore[attr-defined]
        assert created.json()["error"]["code"] == "backend_unavailable"  # type: ignore[attr-defined]
        assert took < GALLERY_TIMEOUT_S + 0.5 + SLACK_S, took
        enrolled, took = _timed(
            lambda: api.post(
                f"/v1/persons/{person.json()['id']}/faces", files={"image": ("f.jpg", image, "image/jpeg")}
            )
        )
        assert enrolled.status_code == 503, enrolled.text  # type: ignore[attr-defined]
        assert took < GALLERY_TIMEOUT_S + 0.5 + SLACK_S, took
    _recovers(api)
    assert api.post("/v1/persons", json={"name": "after"}).status_code == 201


@pytest.mark.postgres
@pytest.mark.redis
def test_stalled_redis_readyz_within_1s_and_next_move_503_within_the_timeout(
    stalling_api: TestClient, redis_server: PrivateServer
) -> None:
    api = stalling_api
    frame = {"image": ("f.jpg", fixture_image("person02146+0+0.jpg").read_bytes(), "image/jpeg")}
    assert api.post("/v1/next-move", files=frame).status_code == 200
    with stopped(redis_server):
        checks = _probe_while_stalled(api)
        assert checks["sessions"].startswith("unavailable"), checks
        moved, took = _timed(lambda: api.post("/v1/next-move", files=frame))
        assert moved.status_code == 503, moved.text  # type: ignore[attr-defined]
        assert moved.json()["error"]["code"] == "backend_unavailable"  # type: ignore[attr-defined]
        assert took < SESSIONS_TIMEOUT_S + SLACK_S + 1.0, took  # + the frame's own inference
    _recovers(api)
    assert api.post("/v1/next-move", files=frame).status_code == 200
