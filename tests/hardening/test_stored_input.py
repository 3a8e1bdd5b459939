"""What the gallery stores must be answerable later: a person the API accepted can always be read back.

Lone surrogates, deep nesting or megabytes in ``metadata`` used to be stored, answered 500 on the POST
(so the caller never learnt the id) and then broke every listing page holding the person. NUL in a name
was stored by SQLite but refused by PostgreSQL. Each is now a 422 before anything is written, on both
backends, and the listing stays empty and answerable.
"""

from __future__ import annotations

import json
from typing import Any

import pytest
from fastapi.testclient import TestClient

from gallery._checks import METADATA_MAX_BYTES, METADATA_MAX_DEPTH
from tests.hardening.conftest import GALLERY_BACKENDS


def _nested(depth: int) -> dict[str, Any]:
    value: dict[str, Any] = {}
    for _ in range(depth - 1):
        value = {"k": value}
    return value


def _raw_json(api: TestClient, method: str, url: str, text: str) -> Any:
    # json= would re-encode the surrogate; send the exact escape a hostile client sends.
    return api.request(method, url, content=text.encode(), headers={"content-type": "application/json"})


REFUSED_BODIES = {
    "lone-surrogate-value": '{"name": "a", "metadata": {"k": "\\udc00"}}',
    "lone-surrogate-key": '{"name": "a", "metadata": {"\\ud800": 1}}',
    "lone-surrogate-name": '{"name": "a\\udc00", "metadata": {}}',
    "nul-in-name": '{"name": "a\\u0000b"}',
    "nested-256": json.dumps({"name": "a", "metadata": _nested(256)}),
    "nested-past-limit": json.dumps({"name": "a", "metadata": _nested(METADATA_MAX_DEPTH + 1)}),
    "metadata-too-large": json.dumps({"name": "a", "metadata": {"blob": "x" * METADATA_MAX_BYTES}}),
}


@pytest.mark.parametrize("gallery_url", GALLERY_BACKENDS, indirect=True)
@pytest.mark.parametrize("body", REFUSED_BODIES.values(), ids=list(REFUSED_BODIES))
def test_unstorable_person_is_refused_and_nothing_is_stored(backend_api: TestClient, body: str) -> None:
    response = _raw_json(backend_api, "POST", "/v1/persons", body)
    assert response.status_code == 422, response.text
    assert response.json()["error"]["code"] in ("unprocessable", "validation_error")
    listing = backend_api.get("/v1/persons")
    assert listing.status_code == 200 and listing.json()["total"] == 0, listing.text


@pytest.mark.parametrize("gallery_url", GALLERY_BACKENDS, indirect=True)
@pytest.mark.parametrize("body", REFUSED_BODIES.values(), ids=list(REFUSED_BODIES))
def test_unstorable_update_is_refused_and_the_person_stays_readable(
    backend_api: TestClient, body: str
) -> None:
    created = backend_api.post("/v1/persons", json={"name": "Ada", "metadata": {"team": "qa"}})
    assert created.status_code == 201, created.text
    url = f"/v1/persons/{created.json()['id']}"
    response = _raw_json(backend_api, "PATCH", url, body)
    assert response.status_code == 422, response.text
    person = backend_api.get(url)
    assert person.status_code == 200 and person.json()["metadata"] == {"team": "qa"}
    assert backend_api.get("/v1/persons").status_code == 200


@pytest.mark.parametrize("gallery_url", GALLERY_BACKENDS, indirect=True)
def test_metadata_at_the_limits_round_trips(backend_api: TestClient) -> None:
    deep = _nested(METADATA_MAX_DEPTH - 1)  # one level is the metadata object itself
    text = {"emoji": "😀 Ünïcødé", "deep": deep}
    created = backend_api.post("/v1/persons", json={"name": "Zoë 😀", "metadata": text})
    assert created.status_code == 201, created.text
    page = backend_api.get("/v1/persons")
    assert page.status_code == 200
    assert page.json()["items"][0]["metadata"] == text and page.json()["items"][0]["name"] == "Zoë 😀"
