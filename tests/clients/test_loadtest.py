"""Load test: against a live uvicorn on a random loopback port, and its parts in isolation."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Iterator

import httpx
import pytest

from clients.cli import main
from clients.loadtest import (
    DEFAULT_IMAGES,
    LoadTestConfig,
    check_loopback,
    find_images,
    percentile,
    run_loadtest,
)
from service.app import create_app
from service.config import Settings
from service.core import Core
from tests.live import serving


@pytest.fixture
def live_url(settings: Settings, core: Core) -> Iterator[str]:
    with serving(create_app(settings, core=core)) as port:
        yield f"http://127.0.0.1:{port}"


def test_two_robots_for_a_second(live_url: str, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["loadtest", "--url", live_url, "--robots", "2", "--duration", "1.0", "--json"])
    report = json.loads(capsys.readouterr().out)
    assert code == 0, report
    assert report["robots"] == 2 and report["errors"] == {}
    assert report["requests"] == report["frames"] > 0 and report["requests_per_s"] > 0
    assert 0.9 < report["elapsed_s"] < 5.0
    stats = report["endpoints"]["recognize"]
    assert stats["ok"] == report["requests"]
    assert 0 < stats["p50_ms"] <= stats["p95_ms"] <= stats["p99_ms"]


def test_next_move_sessions_by_count(live_url: str, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["loadtest", "--url", live_url, "--scenario", "next-move", "--requests", "6"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "requests 6 " in out and "next_move" in out and "errors: none" in out


def test_errors_are_counted_by_status_not_retried() -> None:
    calls = 0

    def handler(request: httpx.Request) -> httpx.Response:
        nonlocal calls
        calls += 1
        if calls % 2:
            return httpx.Response(503, headers={"Retry-After": "0"}, json={})
        raise httpx.ConnectError("refused")

    config = LoadTestConfig(
        url="http://127.0.0.1:1", robots=2, requests=10, images=find_images(DEFAULT_IMAGES)[:2]
    )
    report = asyncio.run(run_loadtest(config, transport=httpx.MockTransport(handler)))
    assert calls == 10 and report.requests == 10 and report.frames == 0
    assert report.errors == {"503": 5, "transport": 5}
    assert "503: 5, transport: 5" in report.format_text()


def test_guards() -> None:
    for url in ("http://127.0.0.1:8080", "http://localhost", "http://[::1]:80", "http://127.2.3.4"):
        check_loopback(url)
    for url in ("http://10.0.0.1", "http://example.com", "http://0.0.0.0:8080"):
        with pytest.raises(ValueError, match="allow-remote"):
            check_loopback(url)
    LoadTestConfig(url="http://example.com", requests=1, allow_remote=True)
    with pytest.raises(ValueError, match="duration_s or requests"):
        LoadTestConfig(url="http://127.0.0.1")
    with pytest.raises(ValueError, match="robots"):
        LoadTestConfig(url="http://127.0.0.1", robots=0, requests=1)
    with pytest.raises(ValueError, match="duration_s"):
        LoadTestConfig(url="http://127.0.0.1", duration_s=1e9)


def test_percentile_and_images() -> None:
    assert percentile([], 50) != percentile([], 50)  # NaN
    assert percentile([1.0], 99) == 1.0
    assert percentile([1.0, 2.0, 3.0, 4.0], 50) == 2.5
    assert percentile([float(i) for i in range(101)], 95) == 95.0
    assert len(find_images(DEFAULT_IMAGES)) == 24
    assert len(find_images(str(DEFAULT_IMAGES / "Person01" / "*+0+0.jpg"))) == 2
