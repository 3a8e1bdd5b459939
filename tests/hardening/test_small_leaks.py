"""Issue 20, item 14: what an answer repeats, negotiates, publishes and lets a browser do."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.config import Settings
from service.vision.pipeline import VisionPipeline
from tests.conftest import app_client, fixture_image

FACE = fixture_image("person01146+0+0.jpg").read_bytes()
LONG_ID = "x" * 5000


@pytest.mark.parametrize(
    ("method", "path"),
    [
        ("GET", f"/v1/persons/{LONG_ID}"),
        ("DELETE", f"/v1/persons/{LONG_ID}"),
        ("GET", f"/v1/sessions/{LONG_ID}"),
        ("DELETE", f"/v1/sessions/{LONG_ID}"),
    ],
)
def test_an_error_does_not_echo_a_long_id_in_full(api: TestClient, method: str, path: str) -> None:
    response = api.request(method, path)
    assert response.status_code == 404, response.text
    assert LONG_ID not in response.text and len(response.text) < 1200, len(response.text)
    assert response.json()["error"]["code"] in ("identity_not_found", "session_expired")


def test_a_long_face_id_is_not_echoed_either(api: TestClient) -> None:
    person = api.post("/v1/persons", json={"name": "Ada"}).json()["id"]
    response = api.delete(f"/v1/persons/{person}/faces/{LONG_ID}")
    assert response.status_code == 404 and LONG_ID not in response.text and len(response.text) < 1200


@pytest.mark.parametrize(
    ("accept", "png"),
    [
        ("image/png;q=0, application/json", False),
        ("application/json;q=0.9, image/png;q=0.5", False),
        ("*/*", False),
        ("image/png", True),
        ("application/json;q=0.5, image/png", True),
    ],
)
def test_synthesize_honours_accept_quality(api: TestClient, accept: str, png: bool) -> None:
    response = api.post(
        "/v1/synthesize",
        files={"image": ("f.jpg", FACE, "image/jpeg")},
        data={"yaw_deltas": "15"},
        headers={"accept": accept},
    )
    assert response.status_code == 200, response.text
    assert response.headers["content-type"].startswith("image/png" if png else "application/json")


@pytest.fixture
def eval_api(settings: Settings, pipeline: VisionPipeline, tmp_path: Path) -> Iterator[TestClient]:
    folder = tmp_path / "eval"
    folder.mkdir()
    (folder / "accuracy.png").write_bytes(b"\x89PNG\r\n\x1a\nplot")
    (folder / "report.json").write_text(json.dumps({"per_image": ["person01 ..."]}))
    (folder / "report.md").write_text("# report")
    outside = tmp_path / "outside.png"
    outside.write_bytes(b"\x89PNG\r\n\x1a\nsecret")
    (folder / "linked.png").symlink_to(outside)
    with app_client(settings.model_copy(update={"console_eval_dir": folder}), pipeline) as (api, _):
        yield api


def test_the_eval_folder_publishes_only_its_plots(eval_api: TestClient) -> None:
    listing = eval_api.get("/console/eval/index.json")
    assert listing.status_code == 200 and listing.json() == {"plots": ["accuracy.png"]}
    plot = eval_api.get("/console/eval/accuracy.png")
    assert plot.status_code == 200 and plot.headers["content-type"] == "image/png"
    for name in ("report.json", "report.md", "linked.png", "..%2Foutside.png", "missing.png"):
        refused = eval_api.get(f"/console/eval/{name}")
        assert refused.status_code == 404, (name, refused.text)
        assert "secret" not in refused.text and "per_image" not in refused.text


@pytest.mark.parametrize("path", ["/healthz", "/v1/persons", "/console/", "/docs", "/nowhere"])
def test_every_answer_forbids_sniffing_and_referrers(api: TestClient, path: str) -> None:
    response = api.get(path)
    assert response.headers["x-content-type-options"] == "nosniff"
    assert response.headers["referrer-policy"] == "no-referrer"


def test_the_console_allows_no_inline_script_and_swagger_keeps_no_key(api: TestClient) -> None:
    console = api.get("/console/").headers["content-security-policy"]
    directives = dict(d.strip().split(" ", 1) for d in console.split(";"))
    assert "'unsafe-inline'" not in directives["script-src"] + directives["style-src"]
    assert "frame-ancestors 'self'" in console
    docs = api.get("/docs")
    assert "'unsafe-inline'" in docs.headers["content-security-policy"]  # FastAPI's Swagger page needs it
    assert '"persistAuthorization": false' in docs.text and '"persistAuthorization": true' not in docs.text


@pytest.mark.parametrize(
    "name", ["\u200b", "\u200b \u2060", "\u202eevil", "Ada\u202e", "\u2067x\u2069"], ids=repr
)
def test_a_name_that_would_look_blank_or_reversed_is_refused(api: TestClient, name: str) -> None:
    created = api.post("/v1/persons", json={"name": name})
    assert created.status_code == 422, created.text
    assert created.json()["error"]["code"] in ("unprocessable", "validation_error")
    person = api.post("/v1/persons", json={"name": "Ada"}).json()["id"]
    renamed = api.patch(f"/v1/persons/{person}", json={"name": name})
    assert renamed.status_code == 422, renamed.text
    assert api.get(f"/v1/persons/{person}").json()["name"] == "Ada"
