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

import base64
import json
import urllib.parse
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
from schemathesis.config import SchemathesisConfig
from schemathesis.engine import Status, events, from_schema
from schemathesis.python.asgi import shutdown_lifespans
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from service.app import create_app
from service.auth import generate_key, hash_key_line
from service.config import Settings
from service.core import Core
from tests.conftest import fixture_image
from tests.hardening.conftest import FRONT_FACES, enroll
from tests.hardening.real_faces import with_real_faces

CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]
#: Generated requests per operation. The operations with inputs must each reach MIN_CASES, which
#: keeps the run above 1,000 requests in all (13 such operations).
MAX_EXAMPLES = 120
MIN_CASES = 100
SQLITE_MAX_INTEGER = 2**63 - 1
#: The stateful test's seeds, tried in turn until every link target was reached (.ci uses 1, 4242, 90001).
STATEFUL_SEEDS = (5, 1, 2, 3, 4, 6, 7, 8)
#: The live run's schemathesis configuration (its credential); the stateful test loads it too.
LIVE_CONFIG = Path(__file__).resolve().parents[2] / ".ci" / "schemathesis.toml"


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

    # Besides what schemathesis derives from the schema, every generated body and query may have one
    # field replaced by a hostile value (HOSTILE_JSON / HOSTILE_TEXT below): the classes of input
    # that broke the service were all schema-valid in type but not in value.
    @loaded.hook
    def flatmap_body(context: Any, body: Any) -> st.SearchStrategy[Any]:
        variants = _hostile_bodies(body)
        return st.one_of(st.just(body), st.sampled_from(variants)) if variants else st.just(body)

    @loaded.hook
    def flatmap_query(context: Any, query: Any) -> st.SearchStrategy[Any]:
        variants = [
            {**query, name: value.decode("utf-8", "replace")}
            for name in (query or {})
            for value in HOSTILE_TEXT.values()
        ]
        return st.one_of(st.just(query), st.sampled_from(variants)) if variants else st.just(query)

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
        if _is_hostile(case):
            hostile.append(response.status_code)
        case.validate_response(response, checks=CHECKS)

    hostile: list[int] = []
    check()
    assert len(statuses) >= (1 if (method, path) in NO_INPUT else MIN_CASES)
    if method in ("POST", "PATCH") or (path == "/v1/persons" and method == "GET"):
        assert hostile, "no hostile value was generated for an operation with a body or query"


# --- stateful: create → read → delete through the document's links -------------------------------------


def _link_targets(document: dict[str, Any]) -> set[str]:
    return {
        link["operationId"]
        for item in document["paths"].values()
        for operation in item.values()
        for response in operation["responses"].values()
        for link in response.get("links", {}).values()
    }


def test_every_operation_with_an_id_is_the_target_of_a_link(app: FastAPI) -> None:
    # Issue 26: without links, the stateful phase sent made-up ids to the face and session routes (404).
    document = app.openapi()
    with_ids = {
        operation["operationId"]
        for path, item in document["paths"].items()
        if "{" in path
        for operation in item.values()
    }
    assert len(with_ids) == 9
    assert with_ids <= _link_targets(document)


def test_stateful_phase_follows_the_links_to_every_operation_without_a_failure(
    core: Core, monkeypatch: pytest.MonkeyPatch
) -> None:
    """schemathesis's stateful phase, run by its engine as the CLI runs it (.ci/schemathesis_live.sh), in
    process: links followed from the create and list operations, every default check, an app with an
    admin key (the CLI's config file names it), positive frames carrying real faces. No check may fail,
    and each operation a link leads to must be reached (answered other than 404) at least once. About
    200-400 requests in ~30 s on two cores per run (usually one, at most five)."""
    key = generate_key()
    admin = hash_key_line(key_id="fuzz", role="admin", key=key)
    app = create_app(core.settings.model_copy(update={"api_keys": [admin]}), core=core)
    monkeypatch.setenv("ACTIVEFACE_FUZZ_KEY", key)
    operation_ids = {
        f"{method.upper()} {path}": operation["operationId"]
        for path, item in app.openapi()["paths"].items()
        for method, operation in item.items()
    }
    targets = _link_targets(app.openapi())
    answered: dict[str, set[int]] = {}
    failures: list[str] = []
    # A link's values are drawn at random (schemathesis seeds them apart from the run's seed), so a chain
    # a run did not complete gets another run, with the next seed, up to all of them.
    for seed in STATEFUL_SEEDS:
        loaded = schemathesis.openapi.from_asgi(
            "/openapi.json", app, config=SchemathesisConfig.from_path(LIVE_CONFIG)
        )
        loaded.hook("map_case")(with_real_faces)
        loaded.config.phases.update(phases=["stateful"])
        loaded.config.seed = seed
        try:
            for event in from_schema(loaded).execute():
                if isinstance(event, (events.NonFatalError, events.FatalError)):
                    failures.append(f"error: {event}")
                if not isinstance(event, events.ScenarioFinished):
                    continue
                recorder = event.recorder
                for case_id, interaction in recorder.interactions.items():
                    if interaction.response is not None:
                        operation = operation_ids[recorder.cases[case_id].value.operation.label]
                        answered.setdefault(operation, set()).add(interaction.response.status_code)
                for cid, checks in recorder.checks.items():
                    for check in checks:
                        if check.status is Status.FAILURE:
                            inter = recorder.interactions.get(cid)
                            case = recorder.cases[cid].value
                            body = case.body
                            if isinstance(body, dict):
                                body = {k: (v if "image" not in k else "...") for k, v in body.items()}
                            print(
                                "FAILCASE",
                                check.name,
                                case.operation.label,
                                body,
                                inter.response.status_code if inter and inter.response else None,
                                inter.response.content[:600] if inter and inter.response else None,
                                flush=True,
                            )
                            failures.append(check.name)
        finally:
            shutdown_lifespans()
        assert not failures, (seed, failures)
        pass
    unreached = {op for op in targets if not answered.get(op, set()) - {404}}
    assert not unreached, [f"{op}: {sorted(answered.get(op, ()))}" for op in sorted(unreached)]
    assert all(status < 500 for statuses in answered.values() for status in statuses), answered


def test_list_persons_offset_beyond_sqlite_integer_is_a_4xx_or_an_empty_page(api: TestClient) -> None:
    response = api.get("/v1/persons", params={"limit": 1, "offset": SQLITE_MAX_INTEGER + 1})
    assert response.status_code in (200, 422), response.text
    if response.status_code == 200:
        assert response.json()["items"] == []


# --- every field × every hostile value ------------------------------------------------------------------
#
# Generated cases rarely hit the values that broke the service (lone surrogates, integers beyond float
# range, NaN, nesting past the parsers' limits), so every field the OpenAPI document declares — path,
# query, JSON body and multipart field — also gets each of these, one field at a time, on an otherwise
# valid request. JSON values are written as raw JSON text: an encoder would refuse NaN or a surrogate
# before the server ever saw them, and a hostile client has no such encoder.

HOSTILE_JSON = {
    "nan": "NaN",
    "infinity": "Infinity",
    "-infinity": "-Infinity",
    "huge-int": "1" + "0" * 400,
    "-huge-int": "-1" + "0" * 400,
    "max-float": "1.7976931348623157e308",
    "float-overflow": "1e400",
    "lone-surrogate": '"\\udc00"',
    "surrogate-key": '{"\\ud800": 1}',
    "nul": '"a\\u0000b"',
    "deep-list": "[" * 5000 + "]" * 5000,
    "deep-object": '{"k":' * 300 + "1" + "}" * 300,
    "long-string": '"' + "x" * 100_000 + '"',
    "true": "true",
    "null": "null",
    "empty-object": "{}",
}
HOSTILE_TEXT: dict[str, bytes] = {
    "nan": b"nan",
    "inf": b"inf",
    "-inf": b"-inf",
    "huge-int": b"1" + b"0" * 400,
    "float-overflow": b"1e400",
    "nul": b"a\x00b",
    "invalid-utf8": b"\xed\xb3\x80",
    "long": b"x" * 10_000,
    "brackets": b"[" * 5000,
}
_PLACEHOLDER = "__hostile__"


def _is_hostile(case: schemathesis.Case[Any]) -> bool:
    texts = {v.decode("utf-8", "replace") for v in HOSTILE_TEXT.values()}
    body = case.body
    if isinstance(body, bytes):
        return True
    if isinstance(body, dict) and any(
        v in HOSTILE_TEXT.values() for v in body.values() if isinstance(v, bytes)
    ):
        return True
    return any(isinstance(v, str) and v in texts for v in (case.query or {}).values())


def _hostile_bodies(body: Any) -> list[Any]:
    """``body`` with one field replaced by each hostile value: raw JSON bytes, or multipart bytes."""
    if not isinstance(body, dict) or not body:
        return [body]
    if "image" in body:  # multipart: text fields travel as bytes
        return [{**body, name: raw} for name in body if name != "image" for raw in HOSTILE_TEXT.values()]
    out: list[Any] = []
    for name in body:
        try:
            text = json.dumps({**body, name: _PLACEHOLDER})
        except (TypeError, ValueError):
            return [body]
        out += [text.replace(json.dumps(_PLACEHOLDER), value, 1).encode() for value in HOSTILE_JSON.values()]
    return out


def _fields(document: dict[str, Any], method: str, path: str) -> dict[str, list[str]]:
    """The fields of one operation by location: path, query, json, multipart."""
    operation = document["paths"][path][method.lower()]
    out: dict[str, list[str]] = {"path": [], "query": [], "json": [], "multipart": []}
    for parameter in operation.get("parameters", []):
        out[parameter["in"]].append(parameter["name"])
    for media, content in operation.get("requestBody", {}).get("content", {}).items():
        schema = content["schema"]
        if "$ref" in schema:
            schema = document["components"]["schemas"][schema["$ref"].rsplit("/", 1)[1]]
        names = [n for n in schema.get("properties", {}) if n != "image"]
        out["json" if media == "application/json" else "multipart"] = names
    return out


def _send(
    api: TestClient,
    method: str,
    url: str,
    *,
    json_body: dict[str, Any] | None,
    hostile_json: tuple[str, str] | None = None,
    form: dict[str, bytes] | None = None,
    query: str = "",
) -> Any:
    target = url + (f"?{query}" if query else "")
    if form is not None:
        files = {"image": ("f.jpg", FACE_BYTES, "image/jpeg")}
        return api.request(method, target, files=files, data=form)  # type: ignore[arg-type]
    if json_body is None:
        return api.request(method, target)
    text = json.dumps(json_body)
    if hostile_json is not None:
        _name, value = hostile_json
        text = text.replace(json.dumps(_PLACEHOLDER), value, 1)
    return api.request(method, target, content=text.encode(), headers={"content-type": "application/json"})


FACE_BYTES = fixture_image(FRONT_FACES[1]).read_bytes()


def _baseline(path: str, fields: dict[str, list[str]]) -> dict[str, Any] | None:
    if "image_base64" in fields["json"]:
        return {"image_base64": base64.b64encode(FACE_BYTES).decode()}
    if fields["json"]:
        return {"name": "Fuzz", "metadata": {}}
    return None


INPUT_OPERATIONS = [op for op in OPERATIONS if op not in NO_INPUT]


@pytest.mark.parametrize(("method", "path"), INPUT_OPERATIONS, ids=[f"{m} {p}" for m, p in INPUT_OPERATIONS])
def test_every_field_survives_hostile_values(app: FastAPI, api: TestClient, method: str, path: str) -> None:
    document = app.openapi()
    fields = _fields(document, method, path)
    person_id = enroll(api, name="Fuzz Target", image=FRONT_FACES[0])
    face_id = api.get(f"/v1/persons/{person_id}/faces").json()["items"][0]["id"]
    session_id = api.post("/v1/next-move", files={"image": ("f.jpg", FACE_BYTES, "image/jpeg")}).json()[
        "session_id"
    ]
    real = {"person_id": person_id, "face_id": face_id, "session_id": session_id}
    answers: list[tuple[str, int]] = []

    def url(replace: str | None = None, value: str = "") -> str:
        out = path
        for name in fields["path"]:
            out = out.replace("{" + name + "}", value if name == replace else real[name])
        return out

    def check(label: str, response: Any) -> None:
        answers.append((label, response.status_code))
        assert response.status_code < 500, (
            f"{method} {path} {label}: {response.status_code} {response.text[:300]}"
        )
        if response.status_code >= 400 and response.headers.get("content-type", "").startswith(
            "application/json"
        ):
            assert set(response.json()) == {"error", "request_id"}, response.text[:300]

    baseline = _baseline(path, fields)
    for name in fields["path"]:
        for label, raw in HOSTILE_TEXT.items():
            check(
                f"path {name}={label}",
                _send(api, method, url(name, urllib.parse.quote(raw)), json_body=baseline),
            )
    for name in fields["query"]:
        for label, raw in HOSTILE_TEXT.items():
            query = f"{name}={urllib.parse.quote(raw)}"
            check(f"query {name}={label}", _send(api, method, url(), json_body=baseline, query=query))
    for name in fields["json"]:
        for label, snippet in HOSTILE_JSON.items():
            body = {**(baseline or {}), name: _PLACEHOLDER}
            check(
                f"json {name}={label}",
                _send(api, method, url(), json_body=body, hostile_json=(label, snippet)),
            )
        if name == "metadata":  # and one level down, where stored values live
            for label, snippet in HOSTILE_JSON.items():
                body = {**(baseline or {}), name: {"k": _PLACEHOLDER}}
                check(
                    f"json {name}.k={label}",
                    _send(api, method, url(), json_body=body, hostile_json=(label, snippet)),
                )
    for name in fields["multipart"]:
        for label, raw in HOSTILE_TEXT.items():
            check(f"form {name}={label}", _send(api, method, url(), json_body=None, form={name: raw}))
    assert answers, f"{method} {path} declares no field"
    # Whatever was stored on the way must still be answerable.
    assert api.get("/v1/persons", params={"limit": 500}).status_code == 200
