"""The one ASGI middleware every request passes first: what must hold before and around any route.

In order, before the route runs (and so before anyone reads the body):

1. **Request id.** A client's ``X-Request-ID`` is kept only if it is short and plain
   (:data:`REQUEST_ID_PATTERN`); anything else gets a fresh id, so a 60 KB header is neither echoed
   nor logged.
2. **Open mode serves loopback only.** With no API keys, a request that arrived on a non-loopback
   local address is refused (403). This checks the socket the connection was actually accepted on,
   so ``uvicorn --factory --host 0.0.0.0`` cannot bypass the check that ``Settings.host`` gets.
3. **Authentication.** On every route that needs a role, the key is checked here (401 without
   reading a byte of the body); the route's own dependency then checks the role and the rate limit.
4. **A bounded body.** ``Content-Length`` over the route's limit is refused at once (413); a chunked
   body is counted as it is read and refused the moment it passes the limit. Routes whose body
   FastAPI parses as a model get ``max_json_body_bytes``; frame routes get the upload limit; the
   gallery archive import (its document says the body is a tar) gets ``max_import_bytes``.

Around the route: one JSON log line and the request metrics per request, ``X-Request-ID`` on every
answer, a client that disconnects before its body is complete counted as :data:`CLIENT_CLOSED_REQUEST`
(499, whatever the route then raised or answered: nobody is listening, and it is not a server error), and
the catch-all for bugs: an unexpected exception is logged (one JSON line, traceback
included as a field) and answered 500 in the error shape with ``Connection: close``, and does not
propagate to the server, which would print a plain-text traceback and drop the connection without
telling the client.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import re
import time
import uuid
from collections.abc import MutableMapping, Sequence
from dataclasses import dataclass
from typing import Any

from fastapi import APIRouter
from fastapi.routing import APIRoute
from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from common.errors import Forbidden, PayloadTooLarge, ServiceError
from service.api.errors import error_body
from service.api.security import Security, authenticate, requires_role
from service.observability import Metrics, method_label

__all__ = ["CLIENT_CLOSED_REQUEST", "REQUEST_ID_PATTERN", "BodyLimits", "RequestGuard", "RouteRule"]

logger = logging.getLogger("service.access")
error_logger = logging.getLogger("service.api.errors")

#: Client request ids kept as given; anything else is replaced (bounded logs, no header injection).
REQUEST_ID_PATTERN = r"[A-Za-z0-9._:+=/-]{1,128}"
_REQUEST_ID_RE = re.compile(REQUEST_ID_PATTERN)
#: Status recorded (metrics, log) for a request whose client left before sending its whole body (nginx's
#: convention): any robot key could otherwise inflate the 5xx count by hanging up mid-upload.
CLIENT_CLOSED_REQUEST = 499
# The media type that marks a route's body as a gallery archive (service.api.routes.gallery_transfer).
_ARCHIVE = "application/x-tar"


@dataclass(frozen=True, slots=True)
class RouteRule:
    """What the guard needs to know of one route before it runs."""

    route: APIRoute
    protected: bool  # needs an API key (its router or route requires a role)
    frame: bool  # takes an uploaded frame (bounded by the upload limit, not the JSON limit)
    archive: bool = False  # takes a gallery archive (bounded by the import limit)

    @classmethod
    def of(cls, router: APIRouter, *, keyed: bool = False) -> list[RouteRule]:
        """Rules for every route of a module router (before it is included in the app); ``keyed``: it is
        included under :func:`service.app.protected_router`, so every route needs a key."""
        return [
            cls(
                route=route,
                protected=keyed or requires_role(router.dependencies) or requires_role(route.dependencies),
                # Frame routes read the body through a FrameBody (no body model), declared in openapi_extra.
                frame=route.body_field is None and bool(route.openapi_extra),
                archive=_ARCHIVE in (route.openapi_extra or {}).get("requestBody", {}).get("content", {}),
            )
            for route in router.routes
            if isinstance(route, APIRoute)
        ]


@dataclass(frozen=True, slots=True)
class BodyLimits:
    """Most bytes a request body may have: JSON-model routes, routes that take a frame, the archive import."""

    json_bytes: int
    frame_bytes: int
    archive_bytes: int = 0


class _BodyTooLarge(Exception):
    """Raised inside ``receive`` once a streamed body passes its limit (the guard answers 413)."""


class RequestGuard:
    """See the module docstring. Added by ``create_app`` with the rules of every route it includes."""

    def __init__(
        self,
        inner: ASGIApp,
        *,
        rules: Sequence[RouteRule],
        security: Security,
        metrics: Metrics,
        limits: BodyLimits,
    ) -> None:
        self._inner = inner
        self._rules = tuple(rules)
        self._security = security
        self._metrics = metrics
        self._limits = limits

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self._inner(scope, receive, send)
            return
        method = scope["method"]
        if method == "HEAD":
            # HEAD is GET without the body (RFC 9110 §9.3.2), so every GET route answers it, with GET's
            # status and headers (a load balancer's `HEAD /healthz` probe included); _Exchange drops the body.
            scope = {**scope, "method": "GET"}
        state: MutableMapping[str, Any] = scope.setdefault("state", {})
        headers = _headers(scope)
        given = headers.get("x-request-id", "")
        request_id = given if _REQUEST_ID_RE.fullmatch(given) else uuid.uuid4().hex
        state["request_id"] = request_id
        state["key_id"] = None
        exchange = _Exchange(send, request_id=request_id, head=method == "HEAD")
        start = time.perf_counter()
        route = self._route(scope)
        try:
            refusal = self._refusal(scope, headers, state, route)
            if refusal is not None:
                await exchange.refuse(refusal)
            else:
                limit = self._limit(route)
                declared = headers.get("content-length", "")
                if declared.isdigit() and int(declared) > limit:
                    await exchange.refuse(_too_large(int(declared), limit))
                else:
                    await self._inner(scope, _counted(receive, limit, exchange), exchange.send)
                    if exchange.overflowed is not None:
                        await exchange.refuse(_too_large(exchange.overflowed, limit))
        except Exception as exc:
            if exchange.overflowed is not None:
                await exchange.refuse(_too_large(exchange.overflowed, self._limit(route)))
            elif exchange.disconnected:
                pass  # the route failed reading a body that will never come (ClientDisconnect)
            else:
                error_logger.exception(
                    "unhandled error",
                    extra={
                        "request_id": request_id,
                        "method": method_label(str(scope.get("method"))),
                        "path": scope.get("path"),
                    },
                )
                if not exchange.started:
                    await exchange.send_error(
                        500, "internal_error", "internal server error", detail=None, close=True
                    )
                del exc
        elapsed = time.perf_counter() - start
        # Route templates keep metric labels bounded (no ids from paths).
        template = route.route.path if route is not None else "unmatched"
        status = CLIENT_CLOSED_REQUEST if exchange.disconnected else exchange.status
        self._metrics.observe_request(route=template, method=method, status=status, seconds=elapsed)
        logger.info(
            "request",
            extra={
                "request_id": request_id,
                "method": method_label(method),
                "route": template,
                "status": status,
                "latency_ms": round(elapsed * 1e3, 2),
                "key_id": state.get("key_id"),
            },
        )

    # --- the checks -----------------------------------------------------------------------------------------
    def _route(self, scope: Scope) -> RouteRule | None:
        # A path match with the wrong method (PARTIAL) still counts: it answers 405 only to a valid key.
        partial = None
        for rule in self._rules:
            match, _ = rule.route.matches(scope)
            if match is Match.FULL:
                return rule
            if match is Match.PARTIAL and partial is None:
                partial = rule
        return partial

    def _refusal(
        self, scope: Scope, headers: dict[str, str], state: MutableMapping[str, Any], route: RouteRule | None
    ) -> ServiceError | None:
        keyring = self._security.keyring
        if not keyring.enabled and not _local_address_is_loopback(scope):
            return Forbidden(
                "this server has no API keys configured, so it serves loopback clients only",
                detail={"configure": "ACTIVEFACE_API_KEYS or ACTIVEFACE_API_KEYS_FILE"},
            )
        if route is None or not route.protected:
            return None
        try:
            principal = authenticate(keyring, headers)
        except ServiceError as exc:
            return exc
        state["principal"] = principal
        state["key_id"] = principal.key_id
        return None

    def _limit(self, route: RouteRule | None) -> int:
        if route is not None and route.archive:
            return self._limits.archive_bytes
        return self._limits.frame_bytes if route is not None and route.frame else self._limits.json_bytes


def _too_large(size: int, limit: int) -> PayloadTooLarge:
    return PayloadTooLarge(
        f"the request body is at least {size} bytes; the limit is {limit}",
        detail={"bytes": size, "max_bytes": limit},
    )


def _headers(scope: Scope) -> dict[str, str]:
    # Latin-1 is how HTTP headers travel; the first of repeated headers wins.
    out: dict[str, str] = {}
    for name, value in scope.get("headers", ()):
        out.setdefault(name.decode("latin-1").lower(), value.decode("latin-1"))
    return out


def _local_address_is_loopback(scope: Scope) -> bool:
    server = scope.get("server")
    if not server:
        return True  # a Unix socket: only this host can connect
    try:
        return ipaddress.ip_address(str(server[0])).is_loopback
    except ValueError:
        # Not an IP: a Unix socket path, or an in-process test transport ("testserver"). Servers
        # that accept TCP report the numeric local address.
        return True


def _counted(receive: Receive, limit: int, exchange: _Exchange) -> Receive:
    seen = 0

    async def wrapped() -> Message:
        nonlocal seen
        message = await receive()
        if message["type"] == "http.request":
            seen += len(message.get("body", b""))
            if seen > limit:
                exchange.overflowed = seen
                raise _BodyTooLarge
            exchange.body_complete = not message.get("more_body", False)
        elif message["type"] == "http.disconnect" and not exchange.body_complete:
            exchange.disconnected = True
        return message

    return wrapped


class _Exchange:
    """The response side of one request: status seen, headers added, the app silenced after a 413."""

    def __init__(self, send: Send, *, request_id: str, head: bool = False) -> None:
        self._send = send
        self._request_id = request_id
        self._head = head
        self.status = 500
        self.started = False
        self.overflowed: int | None = None
        # The whole body arrived; or the client hung up before it did (see CLIENT_CLOSED_REQUEST).
        self.body_complete = False
        self.disconnected = False
        self._refused = False

    async def send(self, message: Message) -> None:
        if self.overflowed is not None:
            return  # the body passed its limit: whatever the app answers, the guard answers 413
        if message["type"] == "http.response.start":
            self.started = True
            self.status = int(message["status"])
            headers = [(k, v) for k, v in message.get("headers", []) if k.lower() != b"x-request-id"]
            headers.append((b"x-request-id", self._request_id.encode("latin-1")))
            if self.status == 500:
                # The server may not be able to reuse this connection; say so instead of dropping it.
                headers.append((b"connection", b"close"))
            message = {**message, "headers": headers}
        elif message["type"] == "http.response.body" and self._head:
            message = {**message, "body": b""}  # Content-Length stays GET's, as HEAD requires
        await self._send(message)

    async def refuse(self, error: ServiceError) -> None:
        if self._refused or self.started:
            return
        self._refused = True
        # An unread (or partly read) body may still be on the wire: close the connection after answering.
        await self.send_error(error.status_code, error.code, error.message, detail=error.detail, close=True)

    async def send_error(self, status: int, code: str, message: str, *, detail: Any, close: bool) -> None:
        body = json.dumps(error_body(self._request_id, code=code, message=message, detail=detail)).encode()
        headers = [
            (b"content-type", b"application/json"),
            (b"content-length", str(len(body)).encode()),
            (b"x-request-id", self._request_id.encode("latin-1")),
        ]
        if close:
            headers.append((b"connection", b"close"))
        self.started = True
        self.status = status
        await self._send({"type": "http.response.start", "status": status, "headers": headers})
        await self._send({"type": "http.response.body", "body": b"" if self._head else body})
