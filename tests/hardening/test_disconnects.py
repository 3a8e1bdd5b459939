"""A client that hangs up mid-body is counted as 499 (client closed request), never as a 500 with an
ERROR traceback: any robot key could otherwise inflate the 5xx alerts at will (issue 20, item 7)."""

from __future__ import annotations

import asyncio
import logging
import socket
import time
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from service.app import create_app
from service.auth import generate_key, hash_key_line
from service.config import Settings
from service.core import Core
from tests.live import serving

KEY = generate_key()
AUTH = {"x-api-key": KEY}


@pytest.fixture
def keyed_app(settings: Settings, core: Core) -> Iterator[FastAPI]:
    keys = [hash_key_line(key_id="admin", role="admin", key=KEY)]
    app = create_app(settings.model_copy(update={"api_keys": keys}), core=core)
    with TestClient(app):
        yield app


def _hang_up(app: FastAPI, path: str, content_type: str, first: bytes) -> None:
    """POST ``first`` of a declared 100 000-byte body straight through ASGI, then disconnect."""
    messages: list[dict[str, Any]] = [
        {"type": "http.request", "body": first, "more_body": True},
        {"type": "http.disconnect"},
    ]

    async def receive() -> dict[str, Any]:
        if len(messages) > 1:
            return messages.pop(0)
        return messages[0]  # the disconnect, again, however often the app asks

    async def send(message: dict[str, Any]) -> None:
        return None

    headers = {"content-type": content_type, "content-length": "100000", **AUTH}
    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "POST",
        "scheme": "http",
        "path": path,
        "raw_path": path.encode(),
        "query_string": b"",
        "headers": [(k.encode(), v.encode()) for k, v in headers.items()],
        "client": ("127.0.0.1", 50000),
        "server": ("127.0.0.1", 8080),
        "state": {},
    }
    asyncio.run(app(scope, receive, send))  # type: ignore[arg-type]


def _statuses(client: TestClient, route: str) -> dict[str, float]:
    scrape = client.get("/metrics", headers=AUTH).text
    out = {}
    for line in scrape.splitlines():
        if line.startswith("activeface_http_requests_total{") and f'route="{route}"' in line:
            status = line.split('status="')[1].split('"')[0]
            out[status] = float(line.rsplit(" ", 1)[1])
    return out


PART = b'--x\r\nContent-Disposition: form-data; name="image"; filename="a.jpg"\r\n\r\n\xff\xd8'
CASES = {
    "recognize-json": ("/v1/recognize", "application/json", b'{"image_base64": "AAAA'),
    "verify-json": ("/v1/verify", "application/json", b'{"image_base64": "AAAA'),
    "next-move-json": ("/v1/next-move", "application/json", b'{"image_base64": "AAAA'),
    "synthesize-json": ("/v1/synthesize", "application/json", b'{"image_base64": "AAAA'),
    "recognize-multipart": ("/v1/recognize", "multipart/form-data; boundary=x", PART),
    "create-person-json": ("/v1/persons", "application/json", b'{"name": "Ada", "meta'),
}


@pytest.mark.parametrize(("path", "content_type", "first"), CASES.values(), ids=CASES.keys())
def test_a_client_gone_mid_body_is_499_without_an_error_log(
    keyed_app: FastAPI, path: str, content_type: str, first: bytes, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.INFO):
        _hang_up(keyed_app, path, content_type, first)
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR], caplog.text
    assert [r.status for r in caplog.records if r.name == "service.access"] == [499]  # type: ignore[attr-defined]
    assert _statuses(TestClient(keyed_app), path) == {"499": 1.0}  # the fixture runs the lifespan


def test_a_raw_socket_closed_mid_body_is_counted_as_499(
    keyed_app: FastAPI, caplog: pytest.LogCaptureFixture
) -> None:
    # What the probe did: Content-Length 100000, 20 bytes, close.
    with caplog.at_level(logging.INFO), serving(keyed_app) as port:
        with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
            head = (
                "POST /v1/recognize HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                f"Content-Length: 100000\r\nX-API-Key: {KEY}\r\n\r\n"
            )
            sock.sendall(head.encode() + b'{"image_base64": "AA')
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            if any(getattr(r, "status", None) == 499 for r in caplog.records):
                break
            time.sleep(0.05)
    assert any(getattr(r, "status", None) == 499 for r in caplog.records), caplog.text
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR], caplog.text
