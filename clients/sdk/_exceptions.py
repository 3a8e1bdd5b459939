"""The SDK's exception tree. Catch :class:`ActiveFaceError` for everything, or one of its two branches.

Every answer the service refuses is an :class:`APIError`, built from the service's one error shape
(``{"error": {"code", "message", "detail"}, "request_id"}``); every failure to get an answer at all is a
:class:`TransportError`, which keeps the underlying ``httpx`` exception as ``__cause__``::

    ActiveFaceError
    ├── APIError                 any non-2xx answer: .status .code .message .detail .request_id .retry_after
    │   ├── InvalidInput         400, 413, 415, 422 (invalid_image, no_face, validation_error, ...)
    │   ├── Unauthorized         401
    │   ├── Forbidden            403
    │   ├── NotFound             404 (identity_not_found, face_not_found, session_expired, ...)
    │   ├── Conflict             409 (identity_exists, embedder_mismatch, ...)
    │   ├── RateLimited          429
    │   └── ServerError          5xx (model_unavailable, backend_unavailable, internal_error, ...)
    └── TransportError           connect / timeout / protocol failure, or an answer the SDK cannot decode

Branch on ``.code`` (stable, documented in ``common.errors``) rather than on ``.message`` (prose).
Other 4xx statuses (405, 408, ...) raise a plain :class:`APIError`. Misusing the SDK itself (sending on a
closed client, an unsupported image type) raises ``RuntimeError`` / ``TypeError``, not these.

Usage::

    try:
        client.add_face(person_id, Path("frame.jpg"))
    except InvalidInput as exc:
        if exc.code == "no_face":
            ...
    except TransportError:
        ...  # the service is unreachable; the SDK already retried if the call was idempotent
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "APIError",
    "ActiveFaceError",
    "Conflict",
    "Forbidden",
    "InvalidInput",
    "NotFound",
    "RateLimited",
    "ServerError",
    "TransportError",
    "Unauthorized",
]


class ActiveFaceError(Exception):
    """Root of every error the SDK raises for a failed call."""


class TransportError(ActiveFaceError):
    """No usable answer: the request could not be sent, timed out, or the reply was not decodable.

    The ``httpx`` (or pydantic) exception that caused it is ``__cause__``.
    """


class APIError(ActiveFaceError):
    """The service answered with a non-2xx status.

    Attributes:
        status: the HTTP status code.
        code: the stable machine code, e.g. ``identity_not_found``; ``http_<status>`` when the body is
            not the service's error shape (a proxy's HTML page, say).
        message: human-readable explanation.
        detail: structured extra information (``{"faces_found": 0}``, the 422 validation list, ...).
        request_id: the id the service logged the request under (quote it in bug reports), if known.
        retry_after: seconds the server asked us to wait (``Retry-After``), if it said.
    """

    def __init__(
        self,
        *,
        status: int,
        code: str,
        message: str,
        detail: dict[str, Any] | list[Any] | None = None,
        request_id: str | None = None,
        retry_after: float | None = None,
    ) -> None:
        super().__init__(f"{status} {code}: {message}" + (f" (request {request_id})" if request_id else ""))
        self.status = status
        self.code = code
        self.message = message
        self.detail: dict[str, Any] | list[Any] = detail if detail is not None else {}
        self.request_id = request_id
        self.retry_after = retry_after


class InvalidInput(APIError):
    """The request or its image was refused (400, 413, 415, 422): fix the input, do not retry."""


class Unauthorized(APIError):
    """401: missing or unknown API key."""


class Forbidden(APIError):
    """403: the API key is valid but may not do this (e.g. a robot key on an operator route)."""


class NotFound(APIError):
    """404: unknown person, face or session (see ``.code``)."""


class Conflict(APIError):
    """409: the call conflicts with the stored state (see ``.code``)."""


class RateLimited(APIError):
    """429: too many requests; wait ``.retry_after`` seconds (when given) before trying again."""


class ServerError(APIError):
    """5xx: the service failed or is not ready (503 usually carries ``.retry_after``)."""


_BY_STATUS: dict[int, type[APIError]] = {
    400: InvalidInput,
    401: Unauthorized,
    403: Forbidden,
    404: NotFound,
    409: Conflict,
    413: InvalidInput,
    415: InvalidInput,
    422: InvalidInput,
    429: RateLimited,
}


def error_class_for_status(status: int) -> type[APIError]:
    """The most specific :class:`APIError` subclass for an HTTP status (SDK-internal, not exported)."""
    if status >= 500:
        return ServerError
    return _BY_STATUS.get(status, APIError)
