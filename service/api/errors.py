"""Render every error as the one JSON shape of :class:`service.api.schemas.ErrorResponse`."""

from __future__ import annotations

import logging
import math
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from common.errors import RateLimited, ServiceError
from service.api.schemas import ErrorResponse

__all__ = ["ERROR_RESPONSES", "error_response", "install_error_handlers"]

logger = logging.getLogger(__name__)

# Declared on routers so OpenAPI documents the error shape.
ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorResponse, "description": text}
    for code, text in {
        400: "Invalid input (e.g. undecodable image)",
        404: "Unknown id",
        409: "Conflict",
        413: "Too many bytes or pixels",
        415: "Unsupported media type",
        401: "Missing or invalid API key",
        403: "The key's role does not allow this",
        422: "Validation error or unusable image (no face / too many faces)",
        429: "Rate limit exceeded (see Retry-After)",
        503: "A backend or model is unavailable",
    }.items()
}

_HTTP_CODES = {401: "unauthorized", 403: "forbidden", 404: "not_found", 405: "method_not_allowed"}


def _request_id(request: Request) -> str:
    return str(getattr(request.state, "request_id", "-"))


def error_response(
    request: Request,
    *,
    status: int,
    code: str,
    message: str,
    detail: Any = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    body = {
        "error": {"code": code, "message": message, "detail": detail if detail is not None else {}},
        "request_id": _request_id(request),
    }
    return JSONResponse(body, status_code=status, headers=headers)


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


async def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    errors = [
        {"loc": list(e.get("loc", ())), "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))}
        for e in exc.errors()
    ]
    return error_response(
        request,
        status=422,
        code="validation_error",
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
    return error_response(
        request, status=exc.status_code, code=code, message=str(exc.detail), headers=dict(exc.headers or {})
    )


async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
    # A bug, not a client mistake: log it with the request id and never relabel it as 4xx.
    logger.exception(
        "unhandled error on %s %s (request %s)", request.method, request.url.path, _request_id(request)
    )
    return error_response(request, status=500, code="internal_error", message="internal server error")


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(ServiceError, _service_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(Exception, _unexpected)
