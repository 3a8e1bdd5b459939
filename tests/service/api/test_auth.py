"""Each role × each endpoint → allowed, 401 or 403 exactly as the README's table says; rate limits."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from service.app import create_app
from service.auth import KeyRing, Role, generate_key, hash_key_line
from service.config import Settings
from service.core import build_core
from service.vision.pipeline import VisionPipeline
from tests.conftest import app_client, fixture_image

KEYS = {role: generate_key() for role in ("robot", "operator", "admin")}
LINES = [hash_key_line(key_id=f"{role}-1", role=role, key=key) for role, key in KEYS.items()]
IMAGE = {"image": ("a.jpg", fixture_image("person01146+0+0.jpg").read_bytes(), "image/jpeg")}

# (method, path, kwargs, minimum role or None for open)
ENDPOINTS: list[tuple[str, str, dict[str, object], str | None]] = [
    ("GET", "/healthz", {}, None),
    ("GET", "/readyz", {}, None),
    ("GET", "/", {}, None),
    ("GET", "/docs", {}, None),
    ("GET", "/redoc", {}, None),
    ("GET", "/console/", {}, None),
    ("POST", "/v1/recognize", {"files": IMAGE}, "robot"),
    ("POST", "/v1/verify", {"files": IMAGE, "data": {"person_id": "none"}}, "robot"),
    ("POST", "/v1/synthesize", {"files": IMAGE}, "robot"),
    ("POST", "/v1/next-move", {"files": IMAGE}, "robot"),
    ("GET", "/v1/sessions", {}, "operator"),
    ("GET", "/v1/sessions/none", {}, "robot"),
    ("DELETE", "/v1/sessions/none", {}, "robot"),
    # A robot corrects its own sessions' answers; images, the list and undoing are the operator's.
    ("POST", "/v1/sessions/none/correction", {}, "robot"),
    ("POST", "/v1/corrections", {"files": IMAGE, "data": {"person_id": "none"}}, "operator"),
    ("GET", "/v1/corrections", {}, "operator"),
    ("DELETE", "/v1/corrections/none", {}, "operator"),
    ("GET", "/v1/persons", {}, "operator"),
    ("POST", "/v1/persons", {"json": {"name": "x"}}, "operator"),
    ("GET", "/v1/persons/none", {}, "operator"),
    ("PATCH", "/v1/persons/none", {"json": {"name": "y"}}, "operator"),
    ("DELETE", "/v1/persons/none", {}, "operator"),
    ("POST", "/v1/persons/none/faces", {"files": IMAGE}, "operator"),
    ("GET", "/v1/persons/none/faces", {}, "operator"),
    # A robot can recognize people but never read their stored photos.
    ("GET", "/v1/persons/none/faces/none/image", {}, "operator"),
    ("DELETE", "/v1/persons/none/faces/none", {}, "operator"),
    ("GET", "/metrics", {}, "admin"),
    # The whole gallery, embeddings and photos included, moves only with an admin key.
    ("GET", "/v1/gallery/export", {}, "admin"),
    ("POST", "/v1/gallery/import", {"content": b"not an archive"}, "admin"),
]


@pytest.fixture
def keyed(tmp_path, model_cache, pipeline: VisionPipeline) -> Iterator[TestClient]:  # type: ignore[no-untyped-def]
    settings = Settings(
        data_dir=tmp_path / "d", model_cache_dir=model_cache, threads=1, api_keys=LINES, host="0.0.0.0"
    )
    with app_client(settings, pipeline) as (client, _):
        yield client


@pytest.mark.parametrize(
    "method, path, kwargs, needed", ENDPOINTS, ids=[f"{m} {p}" for m, p, _, _ in ENDPOINTS]
)
def test_role_matrix(
    keyed: TestClient, method: str, path: str, kwargs: dict[str, object], needed: str | None
) -> None:
    anonymous = keyed.request(method, path, **kwargs)  # type: ignore[arg-type]
    if needed is None:
        assert anonymous.status_code == 200
        return
    assert anonymous.status_code == 401 and anonymous.json()["error"]["code"] == "unauthorized"
    wrong = keyed.request(method, path, headers={"X-API-Key": "afk_wrong"}, **kwargs)  # type: ignore[arg-type]
    assert wrong.status_code == 401
    for role, key in KEYS.items():
        headers = {"Authorization": f"Bearer {key}"} if role == "robot" else {"X-API-Key": key}
        response = keyed.request(method, path, headers=headers, **kwargs)  # type: ignore[arg-type]
        if Role[role] >= Role[needed]:
            assert response.status_code not in (401, 403), (role, response.text)
        else:
            assert response.status_code == 403 and response.json()["error"]["code"] == "forbidden", role


def test_metrics_content(keyed: TestClient) -> None:
    keyed.post("/v1/recognize", files=IMAGE, headers={"X-API-Key": KEYS["robot"]})
    body = keyed.get("/metrics", headers={"X-API-Key": KEYS["admin"]}).text
    for name in (
        "activeface_http_requests_total",
        "activeface_http_request_duration_seconds",
        "activeface_inference_stage_seconds",
        "activeface_gallery_faces",
        "activeface_active_sessions",
        "activeface_decisions_total",
    ):
        assert name in body
    assert 'route="/v1/recognize"' in body and 'stage="embed"' in body


def test_rate_limit_answers_429_with_retry_after(tmp_path, model_cache, pipeline: VisionPipeline) -> None:  # type: ignore[no-untyped-def]
    settings = Settings(
        data_dir=tmp_path / "d",
        model_cache_dir=model_cache,
        api_keys=LINES,
        rate_limit_per_s=0.5,
        rate_limit_burst=2,
    )
    core = build_core(settings, pipeline=pipeline)
    with TestClient(create_app(settings, core=core)) as client:
        headers = {"X-API-Key": KEYS["operator"]}
        codes = [client.get("/v1/persons", headers=headers).status_code for _ in range(3)]
        assert codes[:2] == [200, 200] and codes[2] == 429
        limited = client.get("/v1/persons", headers=headers)
        assert limited.json()["error"]["code"] == "rate_limited" and int(limited.headers["retry-after"]) >= 1
        # Another key has its own bucket.
        assert client.get("/v1/persons", headers={"X-API-Key": KEYS["admin"]}).status_code == 200
    core.close()


def test_non_loopback_bind_without_keys_is_refused(tmp_path) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValidationError, match="without API keys"):
        Settings(data_dir=tmp_path, host="0.0.0.0")
    assert Settings(data_dir=tmp_path, host="127.0.0.1").binds_loopback_only


def test_key_lines_never_hold_the_secret() -> None:
    key = generate_key()
    line = hash_key_line(key_id="k", role="robot", key=key)
    assert key not in line
    ring = KeyRing.from_lines([line, "# comment", ""])
    assert ring.authenticate(key).key_id == "k"
    with pytest.raises(ValueError):
        KeyRing.from_lines(["k:superuser:00:00"])


def test_a_route_whose_router_names_no_role_is_still_protected() -> None:
    from fastapi import APIRouter, FastAPI

    from service.api.errors import install_error_handlers
    from service.api.middleware import RouteRule
    from service.api.security import Security
    from service.app import protected_router
    from service.auth import RateLimiter

    forgetful = APIRouter(prefix="/v1")

    @forgetful.get("/new-thing")
    def new_thing() -> dict[str, str]:
        return {"ok": "yes"}

    assert [rule.protected for rule in RouteRule.of(forgetful, keyed=True)] == [True]
    parent = protected_router(forgetful)
    app = FastAPI()
    app.state.security = Security(keyring=KeyRing.from_lines(LINES), limiter=RateLimiter(rate=0, burst=1))
    install_error_handlers(app)
    app.include_router(parent)
    with TestClient(app) as client:
        refused = client.get("/v1/new-thing")
        assert refused.status_code == 401 and refused.json()["error"]["code"] == "unauthorized"
        allowed = client.get("/v1/new-thing", headers={"X-API-Key": KEYS["robot"]})
        assert allowed.status_code == 200 and allowed.json() == {"ok": "yes"}
