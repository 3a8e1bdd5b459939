"""The ActiveFace clients: one non-I/O base, and thin sync / async twins that only send and sleep.

How a call flows: a ``_Call`` (method, path, body, how to decode, whether it may be replayed) is built by
a function in ``_Endpoints``; the base turns it into an ``httpx.Request``, decides after each answer or
failure whether to retry and how long to wait, and decodes the final answer into the SDK's pydantic
models (``clients.sdk._schemas``, generated from the server's OpenAPI) or raises the mapped
:mod:`clients.sdk._exceptions` error.

Adding an endpoint is one ``_Endpoints`` function plus a one-line delegate in each twin.
"""

from __future__ import annotations

import itertools
import logging
import random
import time
import uuid
from collections.abc import AsyncIterator, Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from types import TracebackType
from typing import IO, Any, Generic, Literal, Self, TypeAlias, TypeVar
from urllib.parse import quote

import anyio
import httpx
import pydantic

from clients.sdk._config import DEFAULT_TIMEOUT, RetryPolicy
from clients.sdk._exceptions import APIError, TransportError, error_class_for_status
from clients.sdk._models import ImageInput, image_upload
from clients.sdk._schemas import (
    CorrectionPublic,
    ErrorResponse,
    FacePublic,
    FacesPublic,
    GalleryImportReport,
    HealthPublic,
    NextMoveResponse,
    PersonCreate,
    PersonPublic,
    PersonsPublic,
    PersonUpdate,
    RecognizeResponse,
    SessionPublic,
    SynthesizeResponse,
    VerifyResponse,
)

__all__ = ["DEFAULT_BASE_URL", "ActiveFaceClient", "AsyncActiveFaceClient", "AuthScheme"]

logger = logging.getLogger("clients.sdk")

DEFAULT_BASE_URL = "http://127.0.0.1:8080"
_USER_AGENT = "activeface-sdk/0.1.0"
_DEFAULT_RETRY = RetryPolicy()
# Statuses that mean "try again later" rather than "you are wrong".
_RETRY_STATUSES = frozenset({429, 503})
# Failures after which the request certainly or very probably never reached the handler, or the
# connection died under it. Read/write *timeouts* are left out on purpose: the server may still be
# working on the frame, and replaying it would multiply the load and blow the caller's time budget.
_RETRY_ERRORS: tuple[type[httpx.TransportError], ...] = (
    httpx.ConnectError,
    httpx.ConnectTimeout,
    httpx.PoolTimeout,
    httpx.ReadError,
    httpx.WriteError,
    httpx.RemoteProtocolError,
)

# Failures before a connection existed: the request cannot have reached a handler.
_NEVER_SENT: tuple[type[httpx.TransportError], ...] = (httpx.ConnectError, httpx.ConnectTimeout)

AuthScheme: TypeAlias = Literal["api-key", "bearer"]
_ARCHIVE = "application/x-tar"
# A gallery archive is read and written in pieces of this size.
_ARCHIVE_CHUNK = 256 * 1024
T = TypeVar("T")
M = TypeVar("M", bound=pydantic.BaseModel)
_Files: TypeAlias = dict[str, tuple[str, bytes, str]]


@dataclass(frozen=True, slots=True)
class _Call(Generic[T]):
    """One API call, before any I/O: what to send, which statuses succeed, how to decode them."""

    method: str
    path: str
    decode: Callable[[httpx.Response], T]
    retry: bool  # may be replayed (on 429/503/connection failures)
    ok: frozenset[int] = frozenset({200})
    params: Mapping[str, int | str] | None = None
    json: dict[str, Any] | None = None
    files: _Files | None = None
    data: dict[str, str] | None = None
    content: Iterable[bytes] | None = None  # a raw body streamed as it is read (never replayed)
    # The answer may take as long as the work it reports (a whole-gallery import): no read/write bound.
    unbounded: bool = False
    headers: Mapping[str, str] = field(default_factory=dict)


def _model(model: type[M]) -> Callable[[httpx.Response], M]:
    def decode(response: httpx.Response) -> M:
        return model.model_validate_json(response.content)

    return decode


def _no_content(response: httpx.Response) -> None:
    return None


def _segment(value: str, what: str) -> str:
    # An empty id would turn DELETE /v1/persons/{id} into DELETE /v1/persons/ (redirected to the list);
    # quoting with safe="" keeps a "/" or "?" in an id from changing which route is hit.
    if not value:
        raise ValueError(f"{what} must be a non-empty string")
    return quote(value, safe="")


def _image_files(image: ImageInput) -> _Files:
    upload = image_upload(image)
    return {"image": (upload.filename, upload.data, upload.media_type)}


def _form(fields: Mapping[str, str | float | int | bool | None]) -> dict[str, str]:
    """Multipart text fields; ``None`` means "not given" (the server's default applies)."""
    out: dict[str, str] = {}
    for name, value in fields.items():
        if value is None:
            continue
        out[name] = ("true" if value else "false") if isinstance(value, bool) else str(value)
    return out


class _Endpoints:
    """Every API call as a ``_Call``. Pure: no client state, no I/O."""

    @staticmethod
    def health() -> _Call[HealthPublic]:
        return _Call("GET", "/healthz", _model(HealthPublic), retry=True)

    @staticmethod
    def ready() -> _Call[HealthPublic]:
        # /readyz answers 503 with a HealthPublic body while loading: that is the answer, not an error,
        # so it is decoded rather than raised (and never retried: the caller is the one polling).
        return _Call("GET", "/readyz", _model(HealthPublic), retry=False, ok=frozenset({200, 503}))

    @staticmethod
    def create_person(name: str, metadata: Mapping[str, Any] | None) -> _Call[PersonPublic]:
        # model_construct reuses the API's request schema for serialisation without validating here, so a
        # bad name is refused by the server (422 InvalidInput) and there is one error path, not two.
        body = PersonCreate.model_construct(name=name, metadata=dict(metadata or {}))
        return _Call(
            "POST",
            "/v1/persons",
            _model(PersonPublic),
            retry=False,
            ok=frozenset({201}),
            json=body.model_dump(mode="json"),
        )

    @staticmethod
    def list_persons(offset: int, limit: int, name: str | None) -> _Call[PersonsPublic]:
        params: dict[str, int | str] = {"offset": offset, "limit": limit}
        if name is not None:
            params["name"] = name
        return _Call("GET", "/v1/persons", _model(PersonsPublic), retry=True, params=params)

    @staticmethod
    def get_person(person_id: str) -> _Call[PersonPublic]:
        path = f"/v1/persons/{_segment(person_id, 'person_id')}"
        return _Call("GET", path, _model(PersonPublic), retry=True)

    @staticmethod
    def update_person(
        person_id: str, name: str | None, metadata: Mapping[str, Any] | None
    ) -> _Call[PersonPublic]:
        body = PersonUpdate.model_construct(
            name=name, metadata=dict(metadata) if metadata is not None else None
        )
        path = f"/v1/persons/{_segment(person_id, 'person_id')}"
        # Only GET/DELETE and the pure computations are replayed; PATCH is kept out to keep the rule simple.
        return _Call(
            "PATCH",
            path,
            _model(PersonPublic),
            retry=False,
            json=body.model_dump(mode="json", exclude_none=True),
        )

    @staticmethod
    def delete_person(person_id: str) -> _Call[None]:
        path = f"/v1/persons/{_segment(person_id, 'person_id')}"
        return _Call("DELETE", path, _no_content, retry=True, ok=frozenset({204}))

    @staticmethod
    def add_face(person_id: str, image: ImageInput, force: bool) -> _Call[FacePublic]:
        path = f"/v1/persons/{_segment(person_id, 'person_id')}/faces"
        # Not idempotent: a replay after a lost answer would store the sample twice.
        return _Call(
            "POST",
            path,
            _model(FacePublic),
            retry=False,
            ok=frozenset({201}),
            files=_image_files(image),
            data=_form({"force": True}) if force else None,
        )

    @staticmethod
    def list_faces(person_id: str) -> _Call[FacesPublic]:
        path = f"/v1/persons/{_segment(person_id, 'person_id')}/faces"
        return _Call("GET", path, _model(FacesPublic), retry=True)

    @staticmethod
    def delete_face(person_id: str, face_id: str) -> _Call[None]:
        path = f"/v1/persons/{_segment(person_id, 'person_id')}/faces/{_segment(face_id, 'face_id')}"
        return _Call("DELETE", path, _no_content, retry=True, ok=frozenset({204}))

    @staticmethod
    def export_gallery() -> _Call[None]:
        # Streamed by the client itself (ActiveFaceClient.export_gallery): decode is never called.
        return _Call(
            "GET",
            "/v1/gallery/export",
            _no_content,
            retry=False,
            headers={"Accept": _ARCHIVE},
            unbounded=True,
        )

    @staticmethod
    def import_gallery(archive: Iterable[bytes]) -> _Call[GalleryImportReport]:
        # Never replayed: the body is a stream, read once.
        return _Call(
            "POST",
            "/v1/gallery/import",
            _model(GalleryImportReport),
            retry=False,
            content=archive,
            headers={"Content-Type": _ARCHIVE},
            unbounded=True,
        )

    @staticmethod
    def recognize(image: ImageInput, k: int | None = None) -> _Call[RecognizeResponse]:
        # A pure computation over the frame: safe to replay.
        return _Call(
            "POST",
            "/v1/recognize",
            _model(RecognizeResponse),
            retry=True,
            files=_image_files(image),
            data=_form({"k": k}),
        )

    @staticmethod
    def verify(image: ImageInput, image2: ImageInput | None, person_id: str | None) -> _Call[VerifyResponse]:
        if (image2 is None) == (person_id is None):
            raise ValueError("give exactly one of image2 and person_id")
        files = _image_files(image)
        if image2 is not None:
            second = image_upload(image2)
            files["image2"] = (second.filename, second.data, second.media_type)
        # A pure comparison: safe to replay.
        return _Call(
            "POST",
            "/v1/verify",
            _model(VerifyResponse),
            retry=True,
            files=files,
            data=_form({"person_id": person_id}),
        )

    @staticmethod
    def synthesize(
        image: ImageInput,
        yaw_deltas: Sequence[float] | None,
        face_index: int | None,
        recognize: bool,
        image_format: Literal["png", "jpeg"],
    ) -> _Call[SynthesizeResponse]:
        fields = _form(
            {
                "yaw_deltas": ",".join(repr(float(d)) for d in yaw_deltas)
                if yaw_deltas is not None
                else None,
                "face_index": face_index,
                "recognize": recognize or None,
                "format": image_format,
            }
        )
        return _Call(
            "POST",
            "/v1/synthesize",
            _model(SynthesizeResponse),
            retry=True,
            files=_image_files(image),
            data=fields,
        )

    @staticmethod
    def next_move(
        image: ImageInput,
        *,
        session_id: str | None,
        moved_deg: float | None,
        moved: bool,
        policy: str | None,
        theta_deg: float | None,
        max_steps: int | None,
        threshold_t: float | None,
        fusion: str | None,
        side: str | None,
        seq: int | None,
        stop: str | None = None,
        unknown_below: float | None = None,
        k: int | None = None,
        moved_pitch_deg: float | None = None,
        axes: str | None = None,
        pitch_theta_deg: float | None = None,
        liveness: str | None = None,
    ) -> _Call[NextMoveResponse]:
        if seq is not None and seq < 1:
            raise ValueError(f"seq is the frame's number in its session (1 for the first), got {seq}")
        fields = _form(
            {
                "session_id": session_id,
                "seq": seq,
                "moved_deg": moved_deg,
                # Only sent when false: the server assumes the robot made the asked move.
                "moved": None if moved else False,
                "policy": policy,
                "theta_deg": theta_deg,
                "max_steps": max_steps,
                "threshold_t": threshold_t,
                "fusion": fusion,
                "side": side,
                "stop": stop,
                "unknown_below": unknown_below,
                "k": k,
                "moved_pitch_deg": moved_pitch_deg,
                "axes": axes,
                "pitch_theta_deg": pitch_theta_deg,
                "liveness": liveness,
            }
        )
        # Each frame advances the session's state machine, so a frame is replayed only when it carries
        # its number: the server then answers an already-applied frame from the session instead of
        # applying it again. The first frame (no session yet) is never replayed: a replay after a lost
        # answer would open a second session.
        return _Call(
            "POST",
            "/v1/next-move",
            _model(NextMoveResponse),
            retry=seq is not None and session_id is not None,
            files=_image_files(image),
            data=fields,
        )

    @staticmethod
    def get_session(session_id: str) -> _Call[SessionPublic]:
        path = f"/v1/sessions/{_segment(session_id, 'session_id')}"
        return _Call("GET", path, _model(SessionPublic), retry=True)

    @staticmethod
    def delete_session(session_id: str) -> _Call[None]:
        path = f"/v1/sessions/{_segment(session_id, 'session_id')}"
        return _Call("DELETE", path, _no_content, retry=True, ok=frozenset({204}))

    @staticmethod
    def correct_session(session_id: str) -> _Call[CorrectionPublic]:
        # Not replayed: a replay after a lost answer would only be told the correction exists (409).
        path = f"/v1/sessions/{_segment(session_id, 'session_id')}/correction"
        return _Call("POST", path, _model(CorrectionPublic), retry=False, ok=frozenset({201}))


def _checked_url(base_url: str) -> str:
    url = httpx.URL(base_url)
    if url.scheme not in ("http", "https") or not url.host:
        raise ValueError(f"base_url must be an http(s) URL with a host, got {base_url!r}")
    # Keep a path prefix (a reverse proxy mounting the API under /activeface) but no trailing slash.
    return str(url).rstrip("/")


def _retry_after(response: httpx.Response) -> float | None:
    # Only the delta-seconds form; the service sends that, and an HTTP-date would need clock agreement.
    value = response.headers.get("retry-after")
    if value is None:
        return None
    try:
        return max(float(value), 0.0)
    except ValueError:
        return None


def _api_error(response: httpx.Response) -> APIError:
    """Map a non-2xx answer to the most specific :class:`APIError`, whatever its body looks like."""
    cls = error_class_for_status(response.status_code)
    header_id = response.headers.get("x-request-id")
    try:
        body = ErrorResponse.model_validate_json(response.content)
    except pydantic.ValidationError:
        # Not the service's shape (a proxy page, a crash before the handler): keep what we can.
        text = response.text.strip()[:200] or response.reason_phrase
        return cls(
            status=response.status_code,
            code=f"http_{response.status_code}",
            message=text,
            request_id=header_id,
            retry_after=_retry_after(response),
        )
    return cls(
        status=response.status_code,
        code=body.error.code,
        message=body.error.message,
        detail=body.error.detail,
        request_id=body.request_id or header_id,
        retry_after=_retry_after(response),
    )


class _BaseClient:
    """Configuration, request building, retry decisions and decoding shared by both twins (no I/O)."""

    def __init__(
        self,
        *,
        base_url: str,
        api_key: str | None,
        auth_scheme: AuthScheme,
        timeout: httpx.Timeout,
        retry: RetryPolicy,
        failover_urls: Sequence[str] = (),
    ) -> None:
        if isinstance(failover_urls, str):
            raise TypeError("failover_urls is a sequence of URLs, not one string")
        self._urls = tuple(_checked_url(u) for u in (base_url, *failover_urls))
        if len(set(self._urls)) != len(self._urls):
            raise ValueError("base_url and failover_urls must all differ")
        # The replica calls go to; moved on (and kept there) when it refuses a connection or answers 503.
        self._current = 0
        self._timeout = timeout
        self._retry = retry
        self._headers = {"User-Agent": _USER_AGENT, "Accept": "application/json"}
        if api_key is not None:
            if auth_scheme == "bearer":
                self._headers["Authorization"] = f"Bearer {api_key}"
            else:
                self._headers["X-API-Key"] = api_key
        self._rng = random.Random()
        self._closed = False

    @property
    def base_url(self) -> str:
        """The URL calls go to now (the first one until a failover)."""
        return self._urls[self._current]

    @property
    def urls(self) -> tuple[str, ...]:
        """Every URL this client may call: ``base_url`` first, then ``failover_urls``."""
        return self._urls

    def __repr__(self) -> str:
        # Never show the API key.
        return f"<{type(self).__name__} base_url={self.base_url!r}>"

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"{type(self).__name__} is closed; create a new client")

    def _build(
        self, http: httpx.Client | httpx.AsyncClient, call: _Call[Any], request_id: str, replica: int
    ) -> httpx.Request:
        # build_request (not httpx.Request) so headers/cookies of a caller-supplied http_client still apply.
        return http.build_request(
            call.method,
            self._urls[replica] + call.path,
            params=dict(call.params) if call.params else None,
            json=call.json,
            files=call.files,
            data=call.data,
            content=call.content,
            headers={**self._headers, **call.headers, "X-Request-ID": request_id},
            timeout=httpx.Timeout(None, connect=self._timeout.connect) if call.unbounded else self._timeout,
        )

    @staticmethod
    def _new_request_id() -> str:
        # One id per logical call, shared by its retries, so the service's log shows them as one.
        return uuid.uuid4().hex

    def _attempts(self) -> int:
        # Every replica gets at least one try, however few attempts the policy allows.
        return max(self._retry.attempts, len(self._urls))

    def _fail_over(self, replica: int, attempt: int) -> bool:
        """Move to the next URL after ``replica`` failed; True when that one is untried in this call, so
        the retry goes out at once (another replica is no reason to wait)."""
        if len(self._urls) == 1:
            return False
        if self._current == replica:  # another thread may already have moved on
            self._current = (replica + 1) % len(self._urls)
            logger.warning("%s unavailable; failing over to %s", self._urls[replica], self.base_url)
        return attempt + 1 < len(self._urls)

    def _delay_after_response(
        self, call: _Call[Any], attempt: int, response: httpx.Response, replica: int
    ) -> float | None:
        """Seconds to wait before retrying, or None when ``response`` is final."""
        if response.status_code in call.ok or not call.retry:
            return None
        if response.status_code not in _RETRY_STATUSES or attempt + 1 >= self._attempts():
            return None
        # 503: this replica cannot serve now, another may. 429 is fleet-wide: wait, on the same one.
        if response.status_code == 503 and self._fail_over(replica, attempt):
            return 0.0
        delay = self._retry.delay(attempt, retry_after=_retry_after(response), rng=self._rng)
        if delay is None:
            return None
        logger.info(
            "%s %s answered %d; retry %d/%d in %.2fs",
            call.method,
            call.path,
            response.status_code,
            attempt + 1,
            self._attempts() - 1,
            delay,
        )
        return delay

    def _delay_after_error(
        self, call: _Call[Any], attempt: int, error: httpx.HTTPError, replica: int
    ) -> float:
        """Seconds to wait before retrying after a transport failure; raises when not retrying."""
        # A connection that was never made carried no request: any call may go to another replica.
        never_sent = isinstance(error, _NEVER_SENT) and len(self._urls) > 1
        retryable = (call.retry and isinstance(error, _RETRY_ERRORS)) or never_sent
        url = self._urls[replica]
        if not retryable or attempt + 1 >= self._attempts():
            raise TransportError(f"{call.method} {url}{call.path} failed: {error!r}") from error
        if self._fail_over(replica, attempt):
            return 0.0
        delay = self._retry.delay(attempt, retry_after=None, rng=self._rng) or 0.0
        logger.info(
            "%s %s failed (%s); retry %d/%d in %.2fs",
            call.method,
            call.path,
            type(error).__name__,
            attempt + 1,
            self._attempts() - 1,
            delay,
        )
        return delay

    @staticmethod
    def _finish(call: _Call[T], response: httpx.Response) -> T:
        """Decode a final answer or raise the mapped error."""
        if response.status_code not in call.ok:
            raise _api_error(response)
        try:
            return call.decode(response)
        except pydantic.ValidationError as exc:
            raise TransportError(
                f"{call.method} {call.path}: the answer does not match the API schema (version skew?)"
            ) from exc

    @staticmethod
    def _next_offset(page: PersonsPublic, offset: int) -> int | None:
        offset += len(page.items)
        return None if not page.items or offset >= page.total else offset


class ActiveFaceClient(_BaseClient):
    """Synchronous client for the ActiveFace HTTP API.

    Usage::

        from pathlib import Path
        from clients.sdk import ActiveFaceClient, NotFound

        with ActiveFaceClient("http://127.0.0.1:8080", api_key="...") as client:
            alice = client.create_person("alice", metadata={"team": "a"})
            client.add_face(alice.id, Path("alice.jpg"))
            for face in client.recognize(Path("frame.jpg")).faces:
                print(face.identity, face.frc)

    Parameters:
        base_url: the service root, e.g. ``http://127.0.0.1:8080`` (a path prefix is kept).
        api_key: sent as ``X-API-Key`` (or ``Authorization: Bearer`` with ``auth_scheme="bearer"``).
        timeout: per-request ``httpx.Timeout``; default :data:`DEFAULT_TIMEOUT`.
        retry: how idempotent calls are retried on 429/503/connection failures; see :class:`RetryPolicy`.
        failover_urls: more replicas of the same service (sharing gallery and sessions). A call that
            may be replayed moves to the next URL, at once, when a connection fails or a replica answers
            503, and later calls stay there; every URL gets a try before the retry policy's waits
            start. ``next_move`` is replayed only with ``seq`` (the server then answers a frame it
            already applied from the session, instead of applying it twice).
        transport: an ``httpx.BaseTransport`` for the client the SDK creates (``httpx.MockTransport``
            in tests).
        http_client: an existing ``httpx.Client`` to send through instead, e.g. a
            ``fastapi.testclient.TestClient`` driving the app in-process. The SDK never closes a client
            it was given.

    Methods return the API's response models (``clients.sdk._schemas``) and raise
    :class:`APIError` subclasses or :class:`TransportError`.
    """

    def __init__(
        self,
        base_url: str = DEFAULT_BASE_URL,
        *,
        api_key: str | None = None,
        auth_scheme: AuthScheme = "api-key",
        timeout: httpx.Timeout = DEFAULT_TIMEOUT,
        retry: RetryPolicy = _DEFAULT_RETRY,
        failover_urls: Sequence[str] = (),
        transport: httpx.BaseTransport | None = None,
        http_client: httpx.Client | None = None,
    ) -> None:
        if transport is not None and http_client is not None:
            raise ValueError("give transport= or http_client=, not both")
        super().__init__(
            base_url=base_url,
            api_key=api_key,
            auth_scheme=auth_scheme,
            timeout=timeout,
            retry=retry,
            failover_urls=failover_urls,
        )
        self._owns_http = http_client is None
        self._http = http_client if http_client is not None else httpx.Client(transport=transport)

    def __enter__(self) -> Self:
        self._check_open()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        """Close the connection pool (unless the ``httpx.Client`` was given by the caller)."""
        if not self._closed and self._owns_http:
            self._http.close()
        self._closed = True

    def _send(self, call: _Call[T]) -> T:
        self._check_open()
        request_id = self._new_request_id()
        for attempt in itertools.count():
            replica = self._current
            try:
                response = self._http.send(self._build(self._http, call, request_id, replica))
            except httpx.HTTPError as exc:
                time.sleep(self._delay_after_error(call, attempt, exc, replica))
                continue
            delay = self._delay_after_response(call, attempt, response, replica)
            if delay is None:
                return self._finish(call, response)
            response.close()
            time.sleep(delay)
        raise AssertionError("unreachable")  # pragma: no cover - itertools.count() never ends

    # -- health ------------------------------------------------------------------------------------

    def health(self) -> HealthPublic:
        """``GET /healthz``: the process is up."""
        return self._send(_Endpoints.health())

    def ready(self) -> HealthPublic:
        """``GET /readyz``: ``status == "ready"`` once models and gallery answer (a 503 is returned)."""
        return self._send(_Endpoints.ready())

    # -- persons -----------------------------------------------------------------------------------

    def create_person(self, name: str, *, metadata: Mapping[str, Any] | None = None) -> PersonPublic:
        """``POST /v1/persons`` (never retried: a replay would create a second person)."""
        return self._send(_Endpoints.create_person(name, metadata))

    def list_persons(self, *, offset: int = 0, limit: int = 50, name: str | None = None) -> PersonsPublic:
        """``GET /v1/persons``: one page, oldest first; ``name`` keeps the names containing it (any case)."""
        return self._send(_Endpoints.list_persons(offset, limit, name))

    def iter_persons(self, *, page_size: int = 100) -> Iterator[PersonPublic]:
        """Every person, fetching pages of ``page_size`` as needed."""
        offset: int | None = 0
        while offset is not None:
            page = self.list_persons(offset=offset, limit=page_size)
            yield from page.items
            offset = self._next_offset(page, offset)

    def get_person(self, person_id: str) -> PersonPublic:
        """``GET /v1/persons/{id}``; raises :class:`NotFound` (``identity_not_found``)."""
        return self._send(_Endpoints.get_person(person_id))

    def update_person(
        self, person_id: str, *, name: str | None = None, metadata: Mapping[str, Any] | None = None
    ) -> PersonPublic:
        """``PATCH /v1/persons/{id}``: change the fields given; ``metadata`` is replaced whole."""
        return self._send(_Endpoints.update_person(person_id, name, metadata))

    def delete_person(self, person_id: str) -> None:
        """``DELETE /v1/persons/{id}`` with all its faces."""
        self._send(_Endpoints.delete_person(person_id))

    # -- faces -------------------------------------------------------------------------------------

    def add_face(self, person_id: str, image: ImageInput, *, force: bool = False) -> FacePublic:
        """``POST /v1/persons/{id}/faces``: enroll the one face in ``image`` (never retried). The answer's
        ``quality`` is the face's quality report; ``force=True`` enrols a face below the service's quality
        bar, flagged.

        Raises :class:`InvalidInput` with code ``no_face`` / ``too_many_faces`` / ``low_quality`` (the
        face misses the bar: ``detail["reasons"]``) / ``invalid_image``.
        """
        return self._send(_Endpoints.add_face(person_id, image, force))

    def list_faces(self, person_id: str) -> FacesPublic:
        """``GET /v1/persons/{id}/faces``."""
        return self._send(_Endpoints.list_faces(person_id))

    def delete_face(self, person_id: str, face_id: str) -> None:
        """``DELETE /v1/persons/{id}/faces/{face_id}``."""
        self._send(_Endpoints.delete_face(person_id, face_id))

    # -- whole-gallery archives (admin) -------------------------------------------------------------

    def export_gallery(self, out: IO[bytes], *, progress: Callable[[int], None] | None = None) -> int:
        """``GET /v1/gallery/export``: stream the archive into ``out``; returns the bytes written.

        Never retried: an archive cut short lacks its ``end.json`` (an import refuses it), so call again.
        ``progress(n)`` is called with the byte count of each piece written.
        """
        self._check_open()
        call = _Endpoints.export_gallery()
        replica = self._current
        request = self._build(self._http, call, self._new_request_id(), replica)
        written = 0
        try:
            response = self._http.send(request, stream=True)
            try:
                if response.status_code != 200:
                    response.read()
                    raise _api_error(response)
                for chunk in response.iter_bytes(_ARCHIVE_CHUNK):
                    out.write(chunk)
                    written += len(chunk)
                    if progress is not None:
                        progress(len(chunk))
            finally:
                response.close()
        except httpx.HTTPError as exc:
            url = self._urls[replica]
            raise TransportError(f"{call.method} {url}{call.path} failed: {exc!r}") from exc
        return written

    def import_gallery(
        self, archive: IO[bytes], *, progress: Callable[[int], None] | None = None
    ) -> GalleryImportReport:
        """``POST /v1/gallery/import``: upload an archive (streamed from ``archive``), get the report.

        Waits as long as the service works (it checks the whole archive, then stores it: about a minute
        for 1,500 samples on a loaded 2-core machine), with no read timeout; the connect timeout holds.
        Never retried; importing the same archive again is safe (what is there is skipped). Raises
        :class:`InvalidInput` (``invalid_archive``) or :class:`Conflict` (``archive_not_reembeddable``).
        """

        def pieces() -> Iterator[bytes]:
            while chunk := archive.read(_ARCHIVE_CHUNK):
                if progress is not None:
                    progress(len(chunk))
                yield chunk

        return self._send(_Endpoints.import_gallery(pieces()))

    # -- recognition, synthesis, active sessions ---------------------------------------------------

    def recognize(self, image: ImageInput, *, k: int | None = None) -> RecognizeResponse:
        """``POST /v1/recognize``: every face, largest first, with identity (null when unknown),
        distance, FRC, calibrated confidence and the ``k`` nearest candidates."""
        return self._send(_Endpoints.recognize(image, k))

    def verify(
        self, image: ImageInput, *, image2: ImageInput | None = None, person_id: str | None = None
    ) -> VerifyResponse:
        """``POST /v1/verify``: is ``image``'s face the same person as ``image2``'s, or as ``person_id``?"""
        return self._send(_Endpoints.verify(image, image2, person_id))

    def synthesize(
        self,
        image: ImageInput,
        *,
        yaw_deltas: Sequence[float] | None = None,
        face_index: int | None = None,
        recognize: bool = False,
        image_format: Literal["png", "jpeg"] = "png",
    ) -> SynthesizeResponse:
        """``POST /v1/synthesize``: the face re-rendered at each yaw change (default ``[-θ, +θ]``)."""
        return self._send(_Endpoints.synthesize(image, yaw_deltas, face_index, recognize, image_format))

    def next_move(
        self,
        image: ImageInput,
        *,
        session_id: str | None = None,
        moved_deg: float | None = None,
        moved: bool = True,
        policy: str | None = None,
        theta_deg: float | None = None,
        max_steps: int | None = None,
        threshold_t: float | None = None,
        fusion: str | None = None,
        side: str | None = None,
        seq: int | None = None,
        stop: str | None = None,
        unknown_below: float | None = None,
        k: int | None = None,
        moved_pitch_deg: float | None = None,
        axes: str | None = None,
        pitch_theta_deg: float | None = None,
        liveness: str | None = None,
    ) -> NextMoveResponse:
        """``POST /v1/next-move``: one robot frame; omit ``session_id`` on the first.

        ``seq`` is the frame's number in its session (the first frame is 1): with it, a frame of an open
        session is replayed on connection failures and 503, on another replica if ``failover_urls`` are
        set, and the server answers an already-applied frame from the session instead of applying it
        twice. Without it (or on the first frame) a frame is sent once.

        ``moved_deg`` reports the observed-yaw change actually made since the last frame, ``moved=False``
        that the asked move was impossible. ``policy``/``theta_deg``/``max_steps``/``threshold_t``/
        ``fusion``/``side``/``stop``/``unknown_below`` are first-frame options (``None``: the server's
        default); ``k`` is how many candidates the answer lists. A robot whose camera can also move
        up/down passes ``axes="yaw,pitch"`` (and optionally ``pitch_theta_deg``) on the first frame and
        reports pitch moves (answers with ``pitch_change_deg``, action up/down) as ``moved_pitch_deg``.
        ``liveness="required"`` (first frame) names someone only once the robot's moves showed a 3D head
        (the answer's ``liveness``).
        """
        return self._send(
            _Endpoints.next_move(
                image,
                session_id=session_id,
                moved_deg=moved_deg,
                moved=moved,
                policy=policy,
                theta_deg=theta_deg,
                max_steps=max_steps,
                threshold_t=threshold_t,
                fusion=fusion,
                side=side,
                seq=seq,
                stop=stop,
                unknown_below=unknown_below,
                k=k,
                moved_pitch_deg=moved_pitch_deg,
                axes=axes,
                pitch_theta_deg=pitch_theta_deg,
                liveness=liveness,
            )
        )

    def get_session(self, session_id: str) -> SessionPublic:
        """``GET /v1/sessions/{id}``; raises :class:`NotFound` (``session_expired``)."""
        return self._send(_Endpoints.get_session(session_id))

    def delete_session(self, session_id: str) -> None:
        """``DELETE /v1/sessions/{id}``."""
        self._send(_Endpoints.delete_session(session_id))

    def correct_session(self, session_id: str) -> CorrectionPublic:
        """``POST /v1/sessions/{id}/correction``: "that's not X", the person this session's answer named
        is wrong; raises :class:`Conflict` (``nothing_named``, ``correction_exists``), :class:`NotFound`."""
        return self._send(_Endpoints.correct_session(session_id))


class AsyncActiveFaceClient(_BaseClient):
    """Asynchronous twin of :class:`ActiveFaceClient` (same methods, awaited).

    Usage::

        async with AsyncActiveFaceClient("http://127.0.0.1:8080") as client:
            result = await client.recognize(frame_bgr)

        # In-process, against the app (run its lifespan yourself: ASGITransport does not):
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with AsyncActiveFaceClient("http://app", transport=transport) as client:
                ...

    Parameters are those of :class:`ActiveFaceClient`, with ``transport: httpx.AsyncBaseTransport`` and
    ``http_client: httpx.AsyncClient``.
    """

    def __init__(
        self,
        base_url: str = DEFAULT_BASE_URL,
        *,
        api_key: str | None = None,
        auth_scheme: AuthScheme = "api-key",
        timeout: httpx.Timeout = DEFAULT_TIMEOUT,
        retry: RetryPolicy = _DEFAULT_RETRY,
        failover_urls: Sequence[str] = (),
        transport: httpx.AsyncBaseTransport | None = None,
        http_client: httpx.AsyncClient | None = None,
    ) -> None:
        if transport is not None and http_client is not None:
            raise ValueError("give transport= or http_client=, not both")
        super().__init__(
            base_url=base_url,
            api_key=api_key,
            auth_scheme=auth_scheme,
            timeout=timeout,
            retry=retry,
            failover_urls=failover_urls,
        )
        self._owns_http = http_client is None
        self._http = http_client if http_client is not None else httpx.AsyncClient(transport=transport)

    async def __aenter__(self) -> Self:
        self._check_open()
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        """Close the connection pool (unless the ``httpx.AsyncClient`` was given by the caller)."""
        if not self._closed and self._owns_http:
            await self._http.aclose()
        self._closed = True

    async def _send(self, call: _Call[T]) -> T:
        self._check_open()
        request_id = self._new_request_id()
        for attempt in itertools.count():
            replica = self._current
            try:
                response = await self._http.send(self._build(self._http, call, request_id, replica))
            except httpx.HTTPError as exc:
                await anyio.sleep(self._delay_after_error(call, attempt, exc, replica))
                continue
            delay = self._delay_after_response(call, attempt, response, replica)
            if delay is None:
                return self._finish(call, response)
            await response.aclose()
            await anyio.sleep(delay)
        raise AssertionError("unreachable")  # pragma: no cover - itertools.count() never ends

    async def health(self) -> HealthPublic:
        return await self._send(_Endpoints.health())

    async def ready(self) -> HealthPublic:
        return await self._send(_Endpoints.ready())

    async def create_person(self, name: str, *, metadata: Mapping[str, Any] | None = None) -> PersonPublic:
        return await self._send(_Endpoints.create_person(name, metadata))

    async def list_persons(
        self, *, offset: int = 0, limit: int = 50, name: str | None = None
    ) -> PersonsPublic:
        return await self._send(_Endpoints.list_persons(offset, limit, name))

    async def iter_persons(self, *, page_size: int = 100) -> AsyncIterator[PersonPublic]:
        offset: int | None = 0
        while offset is not None:
            page = await self.list_persons(offset=offset, limit=page_size)
            for person in page.items:
                yield person
            offset = self._next_offset(page, offset)

    async def get_person(self, person_id: str) -> PersonPublic:
        return await self._send(_Endpoints.get_person(person_id))

    async def update_person(
        self, person_id: str, *, name: str | None = None, metadata: Mapping[str, Any] | None = None
    ) -> PersonPublic:
        return await self._send(_Endpoints.update_person(person_id, name, metadata))

    async def delete_person(self, person_id: str) -> None:
        await self._send(_Endpoints.delete_person(person_id))

    async def add_face(self, person_id: str, image: ImageInput, *, force: bool = False) -> FacePublic:
        return await self._send(_Endpoints.add_face(person_id, image, force))

    async def list_faces(self, person_id: str) -> FacesPublic:
        return await self._send(_Endpoints.list_faces(person_id))

    async def delete_face(self, person_id: str, face_id: str) -> None:
        await self._send(_Endpoints.delete_face(person_id, face_id))

    async def recognize(self, image: ImageInput, *, k: int | None = None) -> RecognizeResponse:
        return await self._send(_Endpoints.recognize(image, k))

    async def verify(
        self, image: ImageInput, *, image2: ImageInput | None = None, person_id: str | None = None
    ) -> VerifyResponse:
        return await self._send(_Endpoints.verify(image, image2, person_id))

    async def synthesize(
        self,
        image: ImageInput,
        *,
        yaw_deltas: Sequence[float] | None = None,
        face_index: int | None = None,
        recognize: bool = False,
        image_format: Literal["png", "jpeg"] = "png",
    ) -> SynthesizeResponse:
        return await self._send(_Endpoints.synthesize(image, yaw_deltas, face_index, recognize, image_format))

    async def next_move(
        self,
        image: ImageInput,
        *,
        session_id: str | None = None,
        moved_deg: float | None = None,
        moved: bool = True,
        policy: str | None = None,
        theta_deg: float | None = None,
        max_steps: int | None = None,
        threshold_t: float | None = None,
        fusion: str | None = None,
        side: str | None = None,
        seq: int | None = None,
        stop: str | None = None,
        unknown_below: float | None = None,
        k: int | None = None,
        moved_pitch_deg: float | None = None,
        axes: str | None = None,
        pitch_theta_deg: float | None = None,
        liveness: str | None = None,
    ) -> NextMoveResponse:
        return await self._send(
            _Endpoints.next_move(
                image,
                session_id=session_id,
                moved_deg=moved_deg,
                moved=moved,
                policy=policy,
                theta_deg=theta_deg,
                max_steps=max_steps,
                threshold_t=threshold_t,
                fusion=fusion,
                side=side,
                seq=seq,
                stop=stop,
                unknown_below=unknown_below,
                k=k,
                moved_pitch_deg=moved_pitch_deg,
                axes=axes,
                pitch_theta_deg=pitch_theta_deg,
                liveness=liveness,
            )
        )

    async def get_session(self, session_id: str) -> SessionPublic:
        return await self._send(_Endpoints.get_session(session_id))

    async def delete_session(self, session_id: str) -> None:
        await self._send(_Endpoints.delete_session(session_id))

    async def correct_session(self, session_id: str) -> CorrectionPublic:
        return await self._send(_Endpoints.correct_session(session_id))
