"""Render every error as the one JSON shape of :class:`service.api.schemas.ErrorResponse`.

Which errors each route declares in OpenAPI is :data:`service.api.openapi.ROUTE_ERRORS`."""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match, Mount

from common.errors import RateLimited, RequestInvalid, ServiceError

__all__ = ["error_body", "error_response", "install_error_handlers", "validation_details"]


_HTTP_CODES = {401: "unauthorized", 403: "forbidden", 404: "not_found", 405: "method_not_allowed"}
#: The methods a route of this service may serve (HEAD follows GET; OPTIONS is never served).
_METHODS = ("DELETE", "GET", "PATCH", "POST", "PUT")


def _request_id(request: Request) -> str:
    return str(getattr(request.state, "request_id", "-"))


def error_body(request_id: str, *, code: str, message: str, detail: Any = None) -> dict[str, Any]:
    """The one error shape, as a JSON-ready dict."""
    return {
        "error": {"code": code, "message": message, "detail": detail if detail is not None else {}},
        "request_id": request_id,
    }


def error_response(
    request: Request,
    *,
    status: int,
    code: str,
    message: str,
    detail: Any = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    body = error_body(_request_id(request), code=code, message=message, detail=detail)
    return _ErrorJSON(body, status_code=status, headers=headers)


class _ErrorJSON(JSONResponse):
    """ASCII-escaped JSON: an error may quote client input, and a lone surrogate in it must not turn
    the error into a 500 while encoding (it becomes a ``\\udc00`` escape instead)."""

    def render(self, content: Any) -> bytes:
        return json.dumps(content, separators=(",", ":")).encode("ascii")


async def _service_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ServiceError)
    headers = None
    if isinstance(exc, RateLimited):
        headers = {"Retry-After": str(max(1, math.ceil(exc.retry_after)))}
    elif exc.status_code == 503:
        headers = {"Retry-After": "1"}
    return error_response(
        request,
        status=exc.status_code,
        code=exc.code,
        message=exc.message,
        detail=exc.detail,
        headers=headers,
    )


def validation_details(errors: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """pydantic's validation errors as the error shape's ``detail``: where, what, which rule. The input
    itself is left out: it may be megabytes, or not encodable."""
    details = []
    for e in errors:
        msg = str(e.get("msg", ""))
        # A validator's own ValueError reads "Value error, must not contain NUL…": the prefix says nothing.
        details.append(
            {
                "loc": list(e.get("loc", ())),
                "msg": msg.removeprefix("Value error, "),
                "type": str(e.get("type", "")),
            }
        )
    return details


async def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    errors = validation_details(exc.errors())
    return error_response(
        request,
        status=RequestInvalid.status_code,
        code=RequestInvalid.code,
        message="the request does not match the schema",
        detail=errors,
    )


async def _http_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    if exc.status_code == 400 and "parsing the body" in str(exc.detail):
        # FastAPI raises this for a body that is not JSON; the frame routes answer that case 422
        # "unprocessable", and one mistake should get one answer everywhere.
        return error_response(request, status=422, code="unprocessable", message="the body is not valid JSON")
    code = _HTTP_CODES.get(exc.status_code, f"http_{exc.status_code}")
    headers = dict(exc.headers or {})
    if exc.status_code == 405:
        headers["Allow"] = _allowed_methods(request) or headers.get("Allow", "")
    return error_response(
        request, status=exc.status_code, code=code, message=str(exc.detail), headers=headers
    )


def _allowed_methods(request: Request) -> str:
    """Every method some route serves at this path. Starlette's 405 names only the first route that
    matched the path (``PUT /v1/persons`` said ``Allow: POST``, though GET is served there too), so each
    method is tried against the app's routes (included routers match through their own routes)."""
    # A mount (static files) matches every method; it names its own (GET, HEAD).
    routes = [route for route in request.app.router.routes if not isinstance(route, Mount)]
    allowed = {
        method
        for method in _METHODS
        if any(route.matches({**request.scope, "method": method})[0] is Match.FULL for route in routes)
    }
    if "GET" in allowed:
        allowed.add("HEAD")  # answered for every GET route (service.api.middleware.RequestGuard)
    return ", ".join(sorted(allowed))


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(ServiceError, _service_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    # Unexpected exceptions (bugs) are answered by service.api.middleware.RequestGuard: logged with the
    # request id, 500 with Connection: close, never relabelled 4xx and never re-raised to the server.
