"""Fleet mode health (issue 25.1, 25.5): ``/readyz`` and ``/metrics`` show whether this replica can write
to the shared gallery and whether its follower keeps its index in step.

A replica whose follower thread is gone keeps answering from an index that no longer changes, so it is
not ready (503); one that is disconnected, lagging, or whose store cannot write is "degraded" (200).
"""

from __future__ import annotations

import re
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass

import psycopg
import pytest
from psycopg import sql

from gallery.store.postgres import PostgresStore
from gallery.sync import SyncStatus
from service.api.readiness import sync_check
from service.config import Settings
from service.vision.pipeline import VisionPipeline
from tests.conftest import app_client

pytestmark = pytest.mark.postgres


@pytest.fixture
def gallery_url(needs_postgres: str) -> Iterator[str]:
    schema = f"activeface_test_health_{uuid.uuid4().hex[:12]}"
    yield f"{needs_postgres}?schema={schema}"
    with psycopg.connect(needs_postgres, autocommit=True) as conn:
        conn.execute(sql.SQL("DROP SCHEMA IF EXISTS {} CASCADE").format(sql.Identifier(schema)))


def _gauge(body: str, name: str) -> float:
    match = re.search(rf"^{name} (\S+)$", body, re.M)
    assert match, f"{name} missing from /metrics"
    return float(match.group(1))


def test_a_stopped_follower_shows_in_metrics_and_makes_the_replica_not_ready(
    settings: Settings, pipeline: VisionPipeline, gallery_url: str
) -> None:
    fleet = settings.model_copy(update={"gallery_url": gallery_url, "gallery_sync_poll_s": 0.1})
    with app_client(fleet, pipeline) as (client, core):
        assert core.gallery_sync is not None
        deadline = time.monotonic() + 5
        while (ready := client.get("/readyz").json())["status"] != "ready" and time.monotonic() < deadline:
            time.sleep(0.05)
        assert ready["status"] == "ready", ready
        assert ready["checks"]["gallery_store"] == "ok"
        assert ready["checks"]["gallery_sync"].startswith("ok (seq ")
        metrics = client.get("/metrics").text
        assert _gauge(metrics, "activeface_gallery_sync_running") == 1
        assert _gauge(metrics, "activeface_gallery_sync_connected") == 1
        assert _gauge(metrics, "activeface_gallery_sync_behind") == 0
        assert _gauge(metrics, "activeface_gallery_indexed_faces") == 0

        core.gallery_sync.stop()
        # Another replica writes meanwhile: this one's index no longer follows.
        with PostgresStore(gallery_url) as other:
            other.create_person(name="elsewhere", metadata={})

        answer = client.get("/readyz")
        assert answer.status_code == 503
        assert answer.json()["status"] == "not_ready"
        assert answer.json()["checks"]["gallery_sync"].startswith("stopped")
        metrics = client.get("/metrics").text
        assert _gauge(metrics, "activeface_gallery_sync_running") == 0
        assert _gauge(metrics, "activeface_gallery_sync_connected") == 0
        assert _gauge(metrics, "activeface_gallery_sync_behind") == 1
        assert _gauge(metrics, "activeface_gallery_sync_last_catch_up_age_seconds") >= 0


@dataclass
class _Follower:
    alive: bool
    status: SyncStatus


def test_sync_check_reports_disconnected_and_lagging_followers() -> None:
    now = 1000.0
    healthy = SyncStatus(running=True, connected=True, position=7, head=9, last_catch_up_at=now - 0.2)
    assert sync_check(_Follower(True, healthy), stale_after_s=5, now=now) == "ok (seq 7, 2 behind)"  # type: ignore[arg-type]
    stuck = SyncStatus(running=True, connected=True, position=7, last_catch_up_at=now - 30)
    assert sync_check(_Follower(True, stuck), stale_after_s=5, now=now).startswith(  # type: ignore[arg-type]
        "unavailable: no read of the change feed for 30.0 s"
    )
    away = SyncStatus(running=True, connected=False, position=7)
    assert sync_check(_Follower(True, away), stale_after_s=5, now=now).startswith("unavailable: disconnected")  # type: ignore[arg-type]
    dead = SyncStatus(running=False, last_error="Gallery is closed")
    assert sync_check(_Follower(False, dead), stale_after_s=5, now=now) == (  # type: ignore[arg-type]
        "stopped: the follower thread is not running (Gallery is closed)"
    )
