"""Property-based fuzzing of every route against the service's own OpenAPI document (schemathesis).

Each operation gets positive (schema-valid) and negative (schema-violating) generated requests, sent
in-process to the real app (converted models, SQLite gallery on ``tmp_path``). Every answer must be
below 500 and conform to what the route declares: status code, content type and body schema. The
routes declare their error responses (``service.api.openapi.ROUTE_ERRORS``) and their multipart / JSON frame
bodies (``openapi_extra``), so a mismatch here is a bug in the route or in its declaration.

Generation is derandomized with no example database, so every run sends the same requests; a failure
prints the offending request as a curl command. About 1,300 requests in ~20 s on two cores: generated
frames are almost never decodable images, so the models rarely run (the image corpus covers those).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from fastapi import FastAPI
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.python.asgi import shutdown_lifespans
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from service.app import create_app
from service.config import Settings
from tests.hardening.conftest import FRONT_FACES, enroll

CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]
#: Generated requests per operation. The operations with inputs must each reach MIN_CASES, which
#: keeps the run above 1,000 requests in all (13 such operations).
MAX_EXAMPLES = 120
MIN_CASES = 100
SQLITE_MAX_INTEGER = 2**63 - 1


def _operations() -> list[tuple[str, str]]:
    # Building the app reads no files and starts nothing (the lifespan builds the core), so the
    # operations can be listed at collection time from the very document the tests load.
    document: dict[str, Any] = create_app(Settings(data_dir=Path("unused"))).openapi()
    return [(method.upper(), path) for path, item in document["paths"].items() for method in item]


OPERATIONS = _operations()
#: Operations without parameters or body: hypothesis can only generate one distinct request.
NO_INPUT = {("GET", "/"), ("GET", "/healthz"), ("GET", "/readyz"), ("GET", "/metrics")}


@pytest.fixture
def schema(app: FastAPI) -> Iterator[schemathesis.BaseSchema]:
    loaded = schemathesis.openapi.from_asgi("/openapi.json", app)
    yield loaded
    # schemathesis keeps an app's lifespan running for the whole process; end it with the test.
    shutdown_lifespans()


def test_every_route_is_fuzzed() -> None:
    assert len(OPERATIONS) >= 16
    assert NO_INPUT.issubset(OPERATIONS)
    assert len(OPERATIONS) - len(NO_INPUT) >= 13


@pytest.mark.parametrize(("method", "path"), OPERATIONS, ids=[f"{m} {p}" for m, p in OPERATIONS])
def test_operation_conforms_to_its_schema(
    method: str, path: str, schema: schemathesis.BaseSchema, api: TestClient
) -> None:
    operation = schema[path][method]
    # One more strategy names a real person, so person-scoped operations reach their 2xx paths too.
    person_id = enroll(api, name="Fuzz Target", image=FRONT_FACES[0])
    strategies = [operation.as_strategy(mode) for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE)]
    if "{person_id}" in path:
        strategies.append(operation.as_strategy(path_parameters={"person_id": person_id}))
    statuses: list[int] = []

    @settings(
        max_examples=MAX_EXAMPLES,
        derandomize=True,
        database=None,
        deadline=None,
        phases=[Phase.explicit, Phase.generate, Phase.shrink],
        suppress_health_check=list(HealthCheck),
    )
    @given(case=st.one_of(strategies))
    def check(case: schemathesis.Case[Any]) -> None:
        response = case.call()
        statuses.append(response.status_code)
        case.validate_response(response, checks=CHECKS)

    check()
    assert len(statuses) >= (1 if (method, path) in NO_INPUT else MIN_CASES)


def test_list_persons_offset_beyond_sqlite_integer_is_a_4xx_or_an_empty_page(api: TestClient) -> None:
    response = api.get("/v1/persons", params={"limit": 1, "offset": SQLITE_MAX_INTEGER + 1})
    assert response.status_code in (200, 422), response.text
    if response.status_code == 200:
        assert response.json()["items"] == []
