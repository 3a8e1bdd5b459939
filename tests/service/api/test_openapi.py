"""The OpenAPI document: one error table covering every route and code, security, real examples.

The examples in ``service/api/examples.json`` are answers of this app to the requests below. After an API
change, regenerate them with ``ACTIVEFACE_WRITE_EXAMPLES=1 .venv/bin/python -m pytest
tests/service/api/test_openapi.py``; without it the test fails when an answer's fields and the recorded
example's differ.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest
from fastapi.openapi.utils import get_openapi
from fastapi.testclient import TestClient

import common.errors as errors_module
from common.errors import ServiceError, Unauthorized
from service.api.openapi import EXAMPLES_PATH, NOT_ROUTE_ERRORS, ROUTE_ERRORS
from service.app import create_app
from service.config import Settings
from tests.conftest import fixture_image

WRITE = os.environ.get("ACTIVEFACE_WRITE_EXAMPLES") == "1"


def _all_errors() -> set[type[ServiceError]]:
    return {
        value
        for value in vars(errors_module).values()
        if isinstance(value, type) and issubclass(value, ServiceError)
    }


def _document() -> dict[str, Any]:
    return create_app(Settings(data_dir=Path("unused"))).openapi()


def test_every_route_has_an_error_entry_and_no_entry_is_stale() -> None:
    app = create_app(Settings(data_dir=Path("unused")))
    plain = get_openapi(title=app.title, version=app.version, routes=app.routes)  # FastAPI's, not ours
    ids = {operation["operationId"] for item in plain["paths"].values() for operation in item.values()}
    assert ids == set(ROUTE_ERRORS)


def test_every_error_code_is_declared_by_some_route_or_said_not_to_be() -> None:
    listed = {error for errors in ROUTE_ERRORS.values() for error in errors}
    assert _all_errors() - listed - NOT_ROUTE_ERRORS == set(), "place the new error in ROUTE_ERRORS"
    assert listed & NOT_ROUTE_ERRORS == set()


def test_operations_list_exactly_their_codes_and_security() -> None:
    document = _document()
    schemes = document["components"]["securitySchemes"]
    assert schemes["bearer"] == {
        "type": "http",
        "scheme": "bearer",
        "description": schemes["bearer"]["description"],
    }
    assert (schemes["apiKey"]["in"], schemes["apiKey"]["name"]) == ("header", "X-API-Key")
    assert "HTTPValidationError" not in document["components"]["schemas"]
    for path, item in document["paths"].items():
        for method, operation in item.items():
            expected = ROUTE_ERRORS[operation["operationId"]]
            declared = {
                (int(status), code)
                for status, response in operation["responses"].items()
                if int(status) >= 400
                and "examples" in response.get("content", {}).get("application/json", {})
                for code in response["content"]["application/json"]["examples"]
            }
            assert declared == {(e.status_code, e.code) for e in expected}, (method, path)
            assert operation.get("summary") and operation.get("description"), (method, path)
            if Unauthorized in expected:
                assert operation["security"] == [{"bearer": []}, {"apiKey": []}], (method, path)
            else:
                assert "security" not in operation, (method, path)


def _shape(value: Any) -> Any:
    # The fields of an answer (ids, numbers and timings vary from run to run; names of fields do not).
    if isinstance(value, dict):
        return sorted(value)
    if isinstance(value, list) and value and isinstance(value[0], dict):
        return [sorted(value[0])]
    return type(value).__name__


def _shorten(value: Any) -> Any:
    # Base64 images would make the document megabytes long; an example only needs to show the field.
    if isinstance(value, dict):
        return {k: _shorten(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_shorten(v) for v in value[:8]]
    if isinstance(value, str) and len(value) > 80:
        return value[:40] + "…"
    if isinstance(value, float):
        return round(value, 4)
    return value


def _upload(name: str) -> dict[str, Any]:
    return {"image": (name, fixture_image(name).read_bytes(), "image/jpeg")}


def _record(client: TestClient) -> dict[str, dict[str, Any]]:
    answers: dict[str, dict[str, Any]] = {}

    def keep(op_id: str, response: Any, status: int) -> Any:
        assert response.status_code == status, (op_id, response.text)
        body = response.json()
        answers[op_id] = {str(status): body}
        return body

    keep("health-healthz", client.get("/healthz"), 200)
    keep("health-readyz", client.get("/readyz"), 200)
    keep("meta-root", client.get("/"), 200)
    person = keep("gallery-create_person", client.post("/v1/persons", json={"name": "person01"}), 201)
    pid = person["id"]
    face = keep(
        "gallery-add_face", client.post(f"/v1/persons/{pid}/faces", files=_upload("person01146+0+0.jpg")), 201
    )
    keep("gallery-get_person", client.get(f"/v1/persons/{pid}"), 200)
    keep("gallery-list_persons", client.get("/v1/persons"), 200)
    keep("gallery-update_person", client.patch(f"/v1/persons/{pid}", json={"metadata": {"badge": 7}}), 200)
    keep("gallery-list_faces", client.get(f"/v1/persons/{pid}/faces"), 200)
    assert client.get(f"/v1/persons/{pid}/faces/{face['id']}/image").status_code == 200
    keep("recognition-recognize", client.post("/v1/recognize", files=_upload("person01244+0-30.jpg")), 200)
    keep(
        "recognition-verify_faces",
        client.post("/v1/verify", files=_upload("person01244+0-30.jpg"), data={"person_id": pid}),
        200,
    )
    keep(
        "synthesis-synthesize",
        client.post("/v1/synthesize", files=_upload("person01146+0+0.jpg"), data={"yaw_deltas": "-15,15"}),
        200,
    )
    first = keep("active-next_move", client.post("/v1/next-move", files=_upload("person01143+0-45.jpg")), 200)
    keep("active-get_session", client.get(f"/v1/sessions/{first['session_id']}"), 200)
    # Corrections last: they change what the gallery names.
    named = client.post("/v1/next-move", files=_upload("person01146+0+0.jpg")).json()
    keep(
        "corrections-correct_session_answer",
        client.post(f"/v1/sessions/{named['session_id']}/correction"),
        201,
    )
    keep(
        "corrections-correct_image_answer",
        client.post("/v1/corrections", files=_upload("person01244+0-30.jpg"), data={"person_id": pid}),
        201,
    )
    keep("corrections-list_corrections", client.get("/v1/corrections"), 200)
    return answers


def test_examples_are_real_answers(client: TestClient) -> None:
    answers = _record(client)
    if WRITE:
        shortened = {op: {s: _shorten(b) for s, b in by.items()} for op, by in answers.items()}
        EXAMPLES_PATH.write_text(json.dumps(shortened, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")
    recorded = json.loads(EXAMPLES_PATH.read_text(encoding="utf-8"))
    assert set(recorded) == set(answers), "regenerate with ACTIVEFACE_WRITE_EXAMPLES=1"
    for op_id, by_status in answers.items():
        for status, body in by_status.items():
            example = recorded[op_id][status]
            assert {k: _shape(v) for k, v in example.items()} == {k: _shape(v) for k, v in body.items()}, (
                f"{op_id} {status}: regenerate with ACTIVEFACE_WRITE_EXAMPLES=1"
            )


def test_examples_appear_in_the_document() -> None:
    document = _document()
    recognize = document["paths"]["/v1/recognize"]["post"]["responses"]["200"]["content"]["application/json"]
    assert recognize["example"]["faces"][0]["identity"]["name"] == "person01"
    create = document["paths"]["/v1/persons"]["post"]["responses"]["201"]["content"]["application/json"]
    assert create["example"]["name"] == "person01"


@pytest.mark.parametrize("path", ["/docs", "/redoc"])
def test_docs_pages_name_the_document(client: TestClient, path: str) -> None:
    page = client.get(path)
    assert page.status_code == 200 and "/openapi.json" in page.text
