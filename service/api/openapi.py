"""The OpenAPI document: per-route error responses (one table), links, security schemes and examples.

:data:`ROUTE_ERRORS` is the one place that says which errors each operation can answer; the document's
4xx/5xx responses are generated from it, grouped by status, each listing its codes. Tests keep it honest:
every route has an entry, every ``ServiceError`` subclass is either listed somewhere or named in
:data:`NOT_ROUTE_ERRORS`, and the schema fuzzer (``tests/hardening``) fails on any status a route answers
but does not declare. The response examples are real answers recorded against a running app by
``tests/service/api/test_openapi.py`` into ``examples.json`` beside this file.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from functools import cache
from pathlib import Path
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from common.errors import (
    ArchiveNotReembeddable,
    BackendUnavailable,
    Conflict,
    CorrectionExists,
    CorrectionNotFound,
    DuplicateFace,
    EmbedderMismatch,
    FaceNotFound,
    Forbidden,
    FrameOutOfOrder,
    IdentityExists,
    IdentityNotFound,
    InvalidArchive,
    InvalidImage,
    LowQuality,
    ModelError,
    NoEnrolledFace,
    NoFace,
    NotFound,
    NothingNamed,
    Overloaded,
    PayloadTooLarge,
    RateLimited,
    RequestInvalid,
    ServiceError,
    SessionConflict,
    SessionDone,
    SessionNotFound,
    SessionSettingsConflict,
    TooManyFaces,
    Unauthorized,
    Unprocessable,
    UnsupportedMediaType,
)
from service.api.schemas import ErrorResponse

__all__ = [
    "EXAMPLES_PATH",
    "NOT_ROUTE_ERRORS",
    "ROUTE_ERRORS",
    "ROUTE_LINKS",
    "SECURITY_SCHEMES",
    "build_openapi",
]

Errors = tuple[type[ServiceError], ...]

# Building blocks. A robot route accepts every role, so it can never answer 403.
_ROBOT: Errors = (Unauthorized, RateLimited)
_OPERATOR: Errors = (Unauthorized, Forbidden, RateLimited)
_ADMIN: Errors = _OPERATOR
_STARTING: Errors = (ModelError,)  # the core is still loading (503 + Retry-After)
_STORE: Errors = (BackendUnavailable,)
# Overloaded: the replica's decode memory budget stayed full for the whole wait (503 + Retry-After).
_FRAME: Errors = (InvalidImage, PayloadTooLarge, UnsupportedMediaType, Unprocessable, Overloaded)
_JSON_BODY: Errors = (RequestInvalid, Unprocessable)

#: operationId (``<tag>-<function>``, see ``service.app``) → every error that operation can answer.
ROUTE_ERRORS: Mapping[str, Errors] = {
    "health-healthz": (),
    "health-readyz": (),  # its 503 is a HealthPublic body, declared on the route
    "meta-root": (),
    "gallery-create_person": (*_OPERATOR, *_JSON_BODY, *_STARTING, *_STORE),
    # Unprocessable: a ?name= search holding NUL (gallery._checks.check_text).
    "gallery-list_persons": (*_OPERATOR, RequestInvalid, Unprocessable, *_STARTING, *_STORE),
    "gallery-get_person": (*_OPERATOR, IdentityNotFound, *_STARTING, *_STORE),
    "gallery-update_person": (*_OPERATOR, *_JSON_BODY, IdentityNotFound, *_STARTING, *_STORE),
    "gallery-delete_person": (*_OPERATOR, IdentityNotFound, *_STARTING, *_STORE),
    "gallery-add_face": (
        *_OPERATOR,
        *_FRAME,
        IdentityNotFound,
        NoFace,
        TooManyFaces,
        LowQuality,
        DuplicateFace,
        *_STARTING,
        *_STORE,
    ),
    "gallery-list_faces": (*_OPERATOR, RequestInvalid, IdentityNotFound, *_STARTING, *_STORE),
    "gallery-get_face_image": (*_OPERATOR, IdentityNotFound, FaceNotFound, *_STARTING, *_STORE),
    "gallery-delete_face": (*_OPERATOR, IdentityNotFound, FaceNotFound, *_STARTING, *_STORE),
    "transfer-export_gallery": (*_ADMIN, *_STARTING, *_STORE),
    # Overloaded: re-embedding a photo (another embedder's archive) decodes it under the decode budget.
    "transfer-import_gallery": (
        *_ADMIN,
        InvalidArchive,
        PayloadTooLarge,
        ArchiveNotReembeddable,
        Overloaded,
        *_STARTING,
        *_STORE,
    ),
    "recognition-recognize": (*_ROBOT, *_FRAME, *_STARTING),
    "recognition-verify_faces": (
        *_ROBOT,
        *_FRAME,
        NoFace,
        IdentityNotFound,
        NoEnrolledFace,
        *_STARTING,
        *_STORE,
    ),
    "synthesis-synthesize": (*_ROBOT, *_FRAME, NoFace, *_STARTING),
    "active-next_move": (
        *_ROBOT,
        *_FRAME,
        SessionNotFound,
        SessionConflict,
        SessionDone,
        SessionSettingsConflict,
        FrameOutOfOrder,
        *_STARTING,
        *_STORE,
    ),
    "active-list_sessions": (*_OPERATOR, RequestInvalid, *_STARTING, *_STORE),
    "active-get_session": (*_ROBOT, SessionNotFound, *_STARTING, *_STORE),
    "active-delete_session": (*_ROBOT, SessionNotFound, *_STARTING, *_STORE),
    "corrections-correct_session_answer": (
        *_ROBOT,
        SessionNotFound,
        NothingNamed,
        IdentityNotFound,
        CorrectionExists,
        *_STARTING,
        *_STORE,
    ),
    "corrections-correct_image_answer": (
        *_OPERATOR,
        *_FRAME,
        IdentityNotFound,
        NoFace,
        CorrectionExists,
        *_STARTING,
        *_STORE,
    ),
    "corrections-list_corrections": (*_OPERATOR, RequestInvalid, *_STARTING, *_STORE),
    "corrections-delete_correction": (*_OPERATOR, CorrectionNotFound, *_STARTING, *_STORE),
    "observability-metrics": _ADMIN,
}


def _link(operation_id: str, description: str, **parameters: str) -> dict[str, Any]:
    # Each parameter is a JSON pointer into the answer's body, e.g. person_id="items/0/id".
    return {
        "operationId": operation_id,
        "description": description,
        "parameters": {name: f"$response.body#/{pointer}" for name, pointer in parameters.items()},
    }


def _person_links(pointer: str) -> dict[str, Any]:
    return {
        "GetPerson": _link("gallery-get_person", "Read this person.", person_id=pointer),
        "UpdatePerson": _link(
            "gallery-update_person", "Rename it or replace its metadata.", person_id=pointer
        ),
        "DeletePerson": _link("gallery-delete_person", "Delete it.", person_id=pointer),
        "AddFace": _link("gallery-add_face", "Enrol a photo of it.", person_id=pointer),
        "ListFaces": _link("gallery-list_faces", "List its samples.", person_id=pointer),
    }


def _face_links(item: str) -> dict[str, Any]:
    ids = {"person_id": f"{item}person_id", "face_id": f"{item}id"}
    return {
        "GetFaceImage": _link("gallery-get_face_image", "The sample's enrolled image.", **ids),
        "DeleteFace": _link("gallery-delete_face", "Delete the sample.", **ids),
    }


def _session_links(pointer: str) -> dict[str, Any]:
    return {
        "GetSession": _link("active-get_session", "Read the session's state.", session_id=pointer),
        "DeleteSession": _link("active-delete_session", "End the session.", session_id=pointer),
    }


def _correction_links(pointer: str) -> dict[str, Any]:
    return {
        "DeleteCorrection": _link("corrections-delete_correction", "Undo it.", correction_id=pointer),
    }


#: operationId → (status, links): where the ids of an answer lead (OpenAPI links), so a client and the
#: stateful fuzzer (tests/hardening/test_openapi_fuzz.py, .ci/run) follow create → read → delete.
ROUTE_LINKS: Mapping[str, tuple[str, dict[str, Any]]] = {
    "gallery-create_person": ("201", _person_links("id")),
    "gallery-list_persons": ("200", _person_links("items/0/id")),
    "gallery-add_face": (
        "201",
        {
            **_face_links(""),
            # No id to carry: an enrolled face is what a robot session then recognizes (the workflow).
            "StartSession": {
                "operationId": "active-next_move",
                "description": "A robot session (first frame) can now recognize the enrolled person.",
            },
        },
    ),
    "gallery-list_faces": ("200", _face_links("items/0/")),
    "active-next_move": ("200", _session_links("session_id")),
    # From the list, where the console corrects a live session (a robot has the id of its own answer).
    "active-list_sessions": (
        "200",
        {
            **_session_links("items/0/session_id"),
            "CorrectSession": _link(
                "corrections-correct_session_answer",
                "That's not X: the person its answer named is wrong.",
                session_id="items/0/session_id",
            ),
        },
    ),
    "corrections-correct_session_answer": ("201", _correction_links("id")),
    "corrections-correct_image_answer": ("201", _correction_links("id")),
    "corrections-list_corrections": ("200", _correction_links("items/0/id")),
}

#: Errors no route answers: abstract parents, and start-up refusals (the process exits instead).
NOT_ROUTE_ERRORS: frozenset[type[ServiceError]] = frozenset(
    {ServiceError, NotFound, Conflict, IdentityExists, EmbedderMismatch}
)

SECURITY_SCHEMES: dict[str, Any] = {
    "bearer": {
        "type": "http",
        "scheme": "bearer",
        "description": "`Authorization: Bearer <key>`: an API key (see README, Keys).",
    },
    "apiKey": {
        "type": "apiKey",
        "in": "header",
        "name": "X-API-Key",
        "description": "The same API key in the `X-API-Key` header.",
    },
}

EXAMPLES_PATH = Path(__file__).with_name("examples.json")

_STATUS_TEXT = {
    400: "Invalid input",
    401: "Missing or invalid API key",
    403: "The key's role does not allow this",
    404: "Unknown id",
    409: "Conflict",
    413: "Too many bytes or pixels",
    415: "Not an image",
    422: "Unusable request",
    429: "Rate limit exceeded (see `Retry-After`)",
    503: "Not available yet or a backend is down (see `Retry-After`)",
}


def _error_responses(errors: Errors) -> dict[str, Any]:
    by_status: dict[int, list[type[ServiceError]]] = {}
    for error in errors:
        by_status.setdefault(error.status_code, []).append(error)
    responses: dict[str, Any] = {}
    for status in sorted(by_status):
        codes = [e.code for e in by_status[status]]
        listed = ", ".join(f"`{c}`" for c in codes)
        responses[str(status)] = {
            "description": f"{_STATUS_TEXT.get(status, 'Error')}: {listed}",
            "content": {
                "application/json": {
                    "schema": {"$ref": "#/components/schemas/ErrorResponse"},
                    "examples": {
                        code: {
                            "value": {
                                "error": {"code": code, "message": "…", "detail": {}},
                                "request_id": "5f0c…",
                            }
                        }
                        for code in codes
                    },
                }
            },
        }
    return responses


@cache
def _recorded_examples() -> dict[str, dict[str, Any]]:
    if not EXAMPLES_PATH.is_file():
        return {}
    loaded: dict[str, dict[str, Any]] = json.loads(EXAMPLES_PATH.read_text(encoding="utf-8"))
    return loaded


def build_openapi(app: FastAPI) -> dict[str, Any]:
    """FastAPI's document plus error responses from :data:`ROUTE_ERRORS`, security and examples."""
    if app.openapi_schema:
        return app.openapi_schema
    document = get_openapi(
        title=app.title,
        version=app.version,
        summary=app.summary,
        description=app.description,
        routes=app.routes,
        tags=app.openapi_tags,
    )
    components = document.setdefault("components", {})
    schemas = components.setdefault("schemas", {})
    error_schema = ErrorResponse.model_json_schema(ref_template="#/components/schemas/{model}")
    schemas.update(error_schema.pop("$defs", {}))
    schemas["ErrorResponse"] = error_schema
    # FastAPI's own 422 body (HTTPValidationError) is never sent: validation errors use ErrorResponse.
    for name in ("HTTPValidationError", "ValidationError"):
        schemas.pop(name, None)
    components["securitySchemes"] = SECURITY_SCHEMES
    examples = _recorded_examples()
    for item in document["paths"].values():
        for operation in item.values():
            op_id = operation["operationId"]
            errors = ROUTE_ERRORS[op_id]  # a KeyError here means a route is missing from the table
            responses = operation.setdefault("responses", {})
            for status in [s for s in responses if s.isdigit() and int(s) >= 400 and s != "503"]:
                del responses[status]
            if op_id != "health-readyz":
                responses.pop("503", None)
            responses.update(_error_responses(errors))
            if Unauthorized in errors:
                operation["security"] = [{"bearer": []}, {"apiKey": []}]
            if op_id in ROUTE_LINKS:
                status, links = ROUTE_LINKS[op_id]
                responses[status]["links"] = links
            for status, body in examples.get(op_id, {}).items():
                content = responses.get(status, {}).get("content", {}).get("application/json")
                if content is not None:
                    content["example"] = body
    app.openapi_schema = document
    return document
