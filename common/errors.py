"""The service's exception tree. Every error a client can cause is a :class:`ServiceError` subclass.

Each subclass carries an HTTP ``status_code`` and a stable machine ``code``; the API renders all of them
(and request validation errors) as one JSON shape::

    {"error": {"code": "no_face", "message": "...", "detail": {...}}, "request_id": "..."}

The core raises these without importing FastAPI; ``service.api.errors`` maps them to responses.
Anything that is not a ``ServiceError`` is a bug: it is logged with the request id and answered 500.

    ServiceError
    ├── InvalidImage            400 invalid_image
    ├── Unauthorized            401 unauthorized
    ├── Forbidden               403 forbidden
    ├── NotFound                404 not_found
    │   ├── IdentityNotFound    404 identity_not_found
    │   ├── FaceNotFound        404 face_not_found
    │   └── SessionNotFound     404 session_expired
    ├── Conflict                409 conflict
    │   ├── IdentityExists      409 identity_exists
    │   ├── SessionConflict     409 session_conflict
    │   └── SessionDone         409 session_done
    ├── PayloadTooLarge         413 payload_too_large
    ├── UnsupportedMediaType    415 unsupported_media_type
    ├── Unprocessable           422 unprocessable
    │   ├── NoFace              422 no_face
    │   └── TooManyFaces        422 too_many_faces
    ├── RateLimited             429 rate_limited
    ├── EmbedderMismatch        409 embedder_mismatch
    ├── ModelError              503 model_unavailable
    └── BackendUnavailable      503 backend_unavailable
"""

from __future__ import annotations

from typing import Any, ClassVar

__all__ = [
    "BackendUnavailable",
    "Conflict",
    "EmbedderMismatch",
    "FaceNotFound",
    "Forbidden",
    "IdentityExists",
    "IdentityNotFound",
    "InvalidImage",
    "ModelError",
    "NoFace",
    "NotFound",
    "PayloadTooLarge",
    "RateLimited",
    "ServiceError",
    "SessionConflict",
    "SessionDone",
    "SessionNotFound",
    "TooManyFaces",
    "Unauthorized",
    "Unprocessable",
    "UnsupportedMediaType",
]


class ServiceError(Exception):
    """Root of every error the service reports to a client."""

    status_code: ClassVar[int] = 500
    code: ClassVar[str] = "internal_error"

    def __init__(self, message: str, *, detail: dict[str, Any] | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.detail: dict[str, Any] = detail or {}


class InvalidImage(ServiceError):
    status_code = 400
    code = "invalid_image"


class Unauthorized(ServiceError):
    status_code = 401
    code = "unauthorized"


class Forbidden(ServiceError):
    status_code = 403
    code = "forbidden"


class NotFound(ServiceError):
    status_code = 404
    code = "not_found"


class IdentityNotFound(NotFound):
    code = "identity_not_found"


class FaceNotFound(NotFound):
    code = "face_not_found"


class SessionNotFound(NotFound):
    code = "session_expired"


class Conflict(ServiceError):
    status_code = 409
    code = "conflict"


class IdentityExists(Conflict):
    code = "identity_exists"


class SessionConflict(Conflict):
    """Two frames of one session were processed at once; the later writer must resend."""

    code = "session_conflict"


class SessionDone(Conflict):
    """The session already answered; start a new one."""

    code = "session_done"


class EmbedderMismatch(ServiceError):
    """The stored gallery was built by a different embedder; its vectors are not comparable."""

    status_code = 409
    code = "embedder_mismatch"


class PayloadTooLarge(ServiceError):
    status_code = 413
    code = "payload_too_large"


class UnsupportedMediaType(ServiceError):
    status_code = 415
    code = "unsupported_media_type"


class Unprocessable(ServiceError):
    status_code = 422
    code = "unprocessable"


class NoFace(Unprocessable):
    code = "no_face"


class TooManyFaces(Unprocessable):
    code = "too_many_faces"


class RateLimited(ServiceError):
    """Too many requests for one API key; ``retry_after`` seconds until a token is available."""

    status_code = 429
    code = "rate_limited"

    def __init__(
        self, message: str, *, detail: dict[str, Any] | None = None, retry_after: float = 1.0
    ) -> None:
        super().__init__(message, detail=detail)
        self.retry_after = retry_after


class ModelError(ServiceError):
    status_code = 503
    code = "model_unavailable"


class BackendUnavailable(ServiceError):
    status_code = 503
    code = "backend_unavailable"
