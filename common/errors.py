"""The service's exception tree. Every error a client can cause is a :class:`ServiceError` subclass.

Each subclass carries an HTTP ``status_code`` and a stable machine ``code``; the API renders all of them
(and request validation errors) as one JSON shape::

    {"error": {"code": "no_face", "message": "...", "detail": {...}}, "request_id": "..."}

The core raises these without importing FastAPI; ``service.api.errors`` maps them to responses.
Anything that is not a ``ServiceError`` is a bug: it is logged with the request id and answered 500.

    ServiceError
    ├── InvalidImage            400 invalid_image
    ├── InvalidArchive          400 invalid_archive
    ├── Unauthorized            401 unauthorized
    ├── Forbidden               403 forbidden
    ├── NotFound                404 not_found
    │   ├── IdentityNotFound    404 identity_not_found
    │   ├── FaceNotFound        404 face_not_found
    │   ├── CorrectionNotFound  404 correction_not_found
    │   └── SessionNotFound     404 session_expired
    ├── Conflict                409 conflict
    │   ├── IdentityExists      409 identity_exists
    │   ├── DuplicateFace       409 duplicate_face
    │   ├── CorrectionExists    409 correction_exists
    │   ├── NothingNamed        409 nothing_named
    │   ├── SessionConflict     409 session_conflict
    │   ├── SessionDone         409 session_done
    │   ├── FrameOutOfOrder     409 frame_out_of_order
    │   └── ArchiveNotReembeddable 409 archive_not_reembeddable
    ├── PayloadTooLarge         413 payload_too_large
    ├── UnsupportedMediaType    415 unsupported_media_type
    ├── Unprocessable           422 unprocessable
    │   ├── RequestInvalid      422 validation_error
    │   ├── NoFace              422 no_face
    │   ├── TooManyFaces        422 too_many_faces
    │   └── LowQuality          422 low_quality
    ├── RateLimited             429 rate_limited
    ├── EmbedderMismatch        409 embedder_mismatch
    ├── ModelError              503 model_unavailable
    ├── BackendUnavailable      503 backend_unavailable
    └── Overloaded              503 overloaded
"""

from __future__ import annotations

import re
from typing import Any, ClassVar

__all__ = [
    "ArchiveNotReembeddable",
    "BackendUnavailable",
    "Conflict",
    "CorrectionExists",
    "CorrectionNotFound",
    "DuplicateFace",
    "EmbedderMismatch",
    "FaceNotFound",
    "Forbidden",
    "FrameOutOfOrder",
    "IdentityExists",
    "IdentityNotFound",
    "InvalidArchive",
    "InvalidImage",
    "LowQuality",
    "ModelError",
    "NoEnrolledFace",
    "NoFace",
    "NotFound",
    "NothingNamed",
    "Overloaded",
    "PayloadTooLarge",
    "RateLimited",
    "RequestInvalid",
    "ServiceError",
    "SessionConflict",
    "SessionDone",
    "SessionNotFound",
    "SessionSettingsConflict",
    "TooManyFaces",
    "Unauthorized",
    "Unprocessable",
    "UnsupportedMediaType",
]

#: Longest run of client input an error repeats: messages and details quote ids, and a 5,000-character
#: id used to come back in full, twice. Anything longer is cut, marked with "…".
ECHO_MAX_CHARS = 256
_LONG_RUN = re.compile(rf"\S{{{ECHO_MAX_CHARS + 1},}}")


def _capped(value: Any) -> Any:
    """``value`` with every string (in dicts and lists, too) cut to :data:`ECHO_MAX_CHARS`."""
    if isinstance(value, str):
        return value if len(value) <= ECHO_MAX_CHARS else value[:ECHO_MAX_CHARS] + "…"
    if isinstance(value, dict):
        return {_capped(k): _capped(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_capped(v) for v in value]
    return value


class ServiceError(Exception):
    """Root of every error the service reports to a client."""

    status_code: ClassVar[int] = 500
    code: ClassVar[str] = "internal_error"

    def __init__(self, message: str, *, detail: dict[str, Any] | None = None) -> None:
        # Capped here, so no raise site can echo unbounded input (the text around an id stays whole).
        message = _LONG_RUN.sub(lambda run: run.group()[:ECHO_MAX_CHARS] + "…", message)
        super().__init__(message)
        self.message = message
        self.detail: dict[str, Any] = _capped(detail or {})


class InvalidImage(ServiceError):
    status_code = 400
    code = "invalid_image"


class InvalidArchive(ServiceError):
    """A gallery archive that cannot be imported as it is (``detail.member`` names the faulty member)."""

    status_code = 400
    code = "invalid_archive"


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


class CorrectionNotFound(NotFound):
    code = "correction_not_found"


class Conflict(ServiceError):
    status_code = 409
    code = "conflict"


class IdentityExists(Conflict):
    code = "identity_exists"


class DuplicateFace(Conflict):
    """This person already has a sample of exactly these image bytes; ``detail.existing_face`` is it."""

    code = "duplicate_face"


class CorrectionExists(Conflict):
    """This answer was already corrected (the same session, or the same image bytes, for this person);
    ``detail.existing_correction`` is the id kept."""

    code = "correction_exists"


class NothingNamed(Conflict):
    """A correction names a session whose answer named nobody: there is no wrong name to correct."""

    code = "nothing_named"


class SessionConflict(Conflict):
    """Two frames of one session were processed at once; the later writer must resend."""

    code = "session_conflict"


class SessionDone(Conflict):
    """The session already answered; start a new one."""

    code = "session_done"


class SessionSettingsConflict(Conflict):
    """A later frame of a session names a policy setting other than the one its first frame fixed."""

    code = "session_settings_conflict"


class NoEnrolledFace(Conflict):
    """The person exists but has no enrolled face to compare with (enrol one first)."""

    code = "no_enrolled_face"


class FrameOutOfOrder(Conflict):
    """A frame's ``seq`` skips frames the session never applied, or names one too old to replay."""

    code = "frame_out_of_order"


class ArchiveNotReembeddable(Conflict):
    """A gallery archive from another embedder holds samples without a photo to re-embed them from."""

    code = "archive_not_reembeddable"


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


class RequestInvalid(Unprocessable):
    """The request does not match the route's schema (FastAPI's validation); ``detail`` lists each error."""

    code = "validation_error"


class NoFace(Unprocessable):
    code = "no_face"


class TooManyFaces(Unprocessable):
    code = "too_many_faces"


class LowQuality(Unprocessable):
    """An enrolment face below the quality bar; ``detail.reasons`` lists each measure that missed it
    (``measure``, ``value``, ``bar``, ``rule``) and ``detail.quality`` the whole report. Sent again with
    ``force=true``, the photo is enrolled, flagged."""

    code = "low_quality"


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


class Overloaded(ServiceError):
    """The replica's decode memory budget stayed full for the whole wait; retry (Retry-After)."""

    status_code = 503
    code = "overloaded"
