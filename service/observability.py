"""Prometheus metrics (one registry per app, no globals) and JSON-lines logging."""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

if TYPE_CHECKING:
    from gallery.sync import GallerySync

__all__ = ["JsonFormatter", "Metrics", "configure_logging", "method_label"]

_LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
_STAGE_BUCKETS = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0)
# Any token is a valid HTTP method name, so the method label keeps only the standard ones: one keyless
# client sending made-up methods must not add series (and scrape cost) without bound.
_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS", "TRACE", "CONNECT"})


def method_label(method: str) -> str:
    """``method`` if it is a standard HTTP method, else ``other`` (bounded label and log values)."""
    return method if method in _METHODS else "other"


def _guarded(read: Callable[[], float]) -> Callable[[], float]:
    def value() -> float:
        try:
            return float(read())
        except Exception:  # a backend outage must not fail the whole exposition
            return math.nan

    return value


class Metrics:
    """The service's metrics. Labels are bounded: route *templates*, not raw paths, and standard methods.

    Usage::

        metrics = Metrics(gallery_size=lambda: (persons, faces), active_sessions=lambda: n)
        metrics.observe_request(route="/v1/recognize", method="POST", status=200, seconds=0.031)
        metrics.observe_stages({"detect": 4.2, "embed": 25.1})   # milliseconds, as pipelines report
        body = metrics.render()
    """

    content_type = "text/plain; version=0.0.4; charset=utf-8"

    def __init__(
        self,
        *,
        gallery_size: Callable[[], tuple[int, int]] | None = None,
        active_sessions: Callable[[], int] | None = None,
        indexed_faces: Callable[[], int] | None = None,
        gallery_sync: Callable[[], GallerySync | None] | None = None,
    ) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "activeface_http_requests_total",
            "HTTP requests",
            ["route", "method", "status"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "activeface_http_request_duration_seconds",
            "HTTP request latency",
            ["route", "method"],
            buckets=_LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.stages = Histogram(
            "activeface_inference_stage_seconds",
            "Time per pipeline stage",
            ["stage"],
            buckets=_STAGE_BUCKETS,
            registry=self.registry,
        )
        self.decisions = Counter(
            "activeface_decisions_total", "Next-move decisions", ["action", "reason"], registry=self.registry
        )
        persons = Gauge("activeface_gallery_persons", "Enrolled persons", registry=self.registry)
        faces = Gauge("activeface_gallery_faces", "Enrolled face samples", registry=self.registry)
        sessions = Gauge("activeface_active_sessions", "Live robot sessions", registry=self.registry)
        # Gauges are read when scraped, so they never go stale and cost nothing per request. A backend
        # that is down reads as NaN: the scrape (and the request counters in it) must survive an outage.
        if gallery_size is not None:
            persons.set_function(_guarded(lambda: gallery_size()[0]))
            faces.set_function(_guarded(lambda: gallery_size()[1]))
        if active_sessions is not None:
            sessions.set_function(_guarded(active_sessions))
        # The store counts what is enrolled; this, what this replica can match (they differ while its
        # follower lags or is dead).
        indexed = Gauge(
            "activeface_gallery_indexed_faces",
            "Face samples in this replica's search index",
            registry=self.registry,
        )
        if indexed_faces is not None:
            indexed.set_function(_guarded(indexed_faces))
        if gallery_sync is not None:
            self._sync_gauges(gallery_sync)

    def _sync_gauges(self, current: Callable[[], GallerySync | None]) -> None:
        """The follower of the shared gallery (PostgreSQL): NaN on a replica that follows nothing."""

        def read(field: Callable[[GallerySync], float | None]) -> Callable[[], float]:
            def value() -> float:
                sync = current()
                got = field(sync) if sync is not None else None
                return math.nan if got is None else float(got)

            return value

        def behind(sync: GallerySync) -> float | None:
            # The store's head read now, not the follower's last view of it: a stuck or dead follower
            # shows its true lag.
            position = sync.status.position
            return None if position is None else max(0, sync.store_head() - position)

        def age(sync: GallerySync) -> float | None:
            at = sync.status.last_catch_up_at
            return None if at is None else max(0.0, time.time() - at)

        gauges: dict[str, tuple[str, Callable[[GallerySync], float | None]]] = {
            "running": ("1 while the follower thread runs (0: this replica's index no longer follows)",
                        lambda s: float(s.alive)),
            "connected": ("1 while the follower is connected to the change feed",
                          lambda s: float(s.status.connected)),
            "position": ("Last change seq applied to this replica's index", lambda s: s.status.position),
            "behind": ("Changes in the store (read at scrape) not yet in this index", behind),
            "lag_seconds": ("Age of the newest applied change when it was applied", lambda s: s.status.lag_s),
            "last_catch_up_age_seconds": ("Seconds since the follower last read the feed", age),
            "reconnects": ("Reconnection attempts of the follower", lambda s: s.status.reconnects),
            "reloads": ("Full index reloads by the follower", lambda s: s.status.reloads),
        }  # fmt: skip
        for name, (doc, field) in gauges.items():
            gauge = Gauge(f"activeface_gallery_sync_{name}", doc, registry=self.registry)
            gauge.set_function(_guarded(read(field)))

    def observe_request(self, *, route: str, method: str, status: int, seconds: float) -> None:
        method = method_label(method)
        self.requests.labels(route=route, method=method, status=str(status)).inc()
        self.latency.labels(route=route, method=method).observe(seconds)

    def observe_stages(self, timings_ms: Mapping[str, float]) -> None:
        for stage, ms in timings_ms.items():
            self.stages.labels(stage=stage).observe(ms / 1e3)

    def observe_decision(self, *, action: str, reason: str) -> None:
        self.decisions.labels(action=action, reason=reason).inc()

    def render(self) -> bytes:
        return generate_latest(self.registry)


_RESERVED = set(logging.LogRecord("", 0, "", 0, "", (), None).__dict__) | {"message", "asctime"}


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time, level, logger, message and any ``extra=`` fields."""

    def format(self, record: logging.LogRecord) -> str:
        payload: dict[str, Any] = {
            "ts": round(record.created, 3),
            "level": record.levelname,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        payload.update({k: v for k, v in record.__dict__.items() if k not in _RESERVED})
        if record.exc_info:
            payload["exc"] = self.formatException(record.exc_info)
        return json.dumps(payload, default=str)


#: Loggers the server configures with its own plain-text handlers; they are routed through ours instead.
_SERVER_LOGGERS = ("uvicorn", "uvicorn.error", "uvicorn.access", "uvicorn.asgi")


def configure_logging(*, level: str, json_lines: bool) -> None:
    """Configure the root logger once (called by the server entry points, never on import).

    Uvicorn's loggers lose their own handlers and propagate to the root one, so with ``json_lines``
    every line the process writes is one JSON object (a traceback is a field, not extra lines).
    """
    handler = logging.StreamHandler()
    handler.setFormatter(
        JsonFormatter() if json_lines else logging.Formatter("%(asctime)s %(levelname)s %(name)s %(message)s")
    )
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    for name in _SERVER_LOGGERS:
        server_logger = logging.getLogger(name)
        server_logger.handlers[:] = []
        server_logger.propagate = True
