"""Backend outages on two replicas: Redis stopped (a private redis-server, killed), PostgreSQL stopped
(each replica's link cut at a TCP proxy: the shared server itself is never stopped), and one replica's
PostgreSQL link frozen mid-write (the proxy stops forwarding: a partition).

Each outage runs once per module (``redis_outage`` / ``pg_outage`` fixtures); the tests read its record.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest

from evaluation.datasets import Dataset
from service.config import Settings
from tests.scaleout import scenarios as sc

pytestmark = [pytest.mark.postgres, pytest.mark.redis]


@pytest.fixture(scope="module")
def fault_cluster(
    tmp_path_factory: pytest.TempPathFactory,
    scaleout_models: Path,
    fixture_dataset: Dataset,
    needs_postgres: str,
    needs_redis: str,
) -> Iterator[sc.Cluster]:
    if shutil.which("redis-server") is None:
        pytest.skip("redis-server is not installed (needed for a private, killable Redis)")
    with sc.start_cluster(
        run_dir=tmp_path_factory.mktemp("faults"),
        models_dir=scaleout_models,
        replicas=2,
        dataset=fixture_dataset,
        postgres_url=needs_postgres,
        private_redis=True,
        pg_proxies=True,
        name="fault",
    ) as started:
        yield started


@pytest.fixture(scope="module")
def redis_outage(fault_cluster: sc.Cluster, fixture_dataset: Dataset) -> sc.RedisOutageResult:
    return sc.redis_outage(fault_cluster, fixture_dataset)


@pytest.fixture(scope="module")
def pg_outage(
    fault_cluster: sc.Cluster, fixture_dataset: Dataset, redis_outage: sc.RedisOutageResult
) -> sc.PostgresOutageResult:
    # After the Redis outage (the fixture dependency orders them): both share the cluster.
    return sc.postgres_outage(fault_cluster, fixture_dataset, outage_s=1.0)


@pytest.fixture(scope="module")
def pg_freeze(fault_cluster: sc.Cluster, pg_outage: sc.PostgresOutageResult) -> sc.PostgresFreezeResult:
    # After the outage (the fixture dependency orders them): both share the cluster.
    return sc.postgres_freeze(fault_cluster)


def test_redis_down_session_endpoints_answer_503_with_retry_after(redis_outage: sc.RedisOutageResult) -> None:
    session_probes = [p for p in redis_outage.during if "recognize" not in p.what]
    assert len(session_probes) == 8  # new frame, session frame, GET and DELETE session, on both replicas
    for probe in session_probes:
        assert (probe.status, probe.code) == (503, "backend_unavailable"), probe
        assert probe.retry_after is not None and int(probe.retry_after) >= 1, probe


def test_redis_down_recognize_keeps_working(redis_outage: sc.RedisOutageResult) -> None:
    assert [p.status for p in redis_outage.during if "recognize" in p.what] == [200, 200]
    assert redis_outage.recognize_identity_during == "person02"


def test_redis_back_sessions_work_again(redis_outage: sc.RedisOutageResult) -> None:
    assert redis_outage.recovered_after_s < 5.0
    # That Redis kept nothing (--save "", no AOF): a session from before is gone, reported as expired.
    assert (redis_outage.old_session_after.status, redis_outage.old_session_after.code) == (
        404,
        "session_expired",
    )


def test_postgres_down_recognition_from_memory_enrollment_503(pg_outage: sc.PostgresOutageResult) -> None:
    by_kind: dict[str, list[sc.Probe]] = {}
    for probe in pg_outage.during_all:
        by_kind.setdefault(probe.what.split(" ", 1)[1], []).append(probe)
    assert [p.status for p in by_kind["POST /v1/recognize"]] == [200, 200]
    assert pg_outage.recognize_identity_during == ("person03", "person03")
    # Sessions live in Redis, so robots keep being served too.
    assert [p.status for p in by_kind["POST /v1/next-move"]] == [200, 200]
    for probe in by_kind["POST /v1/persons"] + by_kind["POST /v1/persons/{id}/faces"]:
        assert (probe.status, probe.code) == (503, "backend_unavailable"), probe
        assert probe.retry_after is not None, probe


def test_postgres_back_replica_catches_up(pg_outage: sc.PostgresOutageResult) -> None:
    assert pg_outage.new_person_enrolled_via_other  # replica 2 reconnected while replica 1 stayed cut
    assert pg_outage.stale_on_cut_replica
    # GallerySync reconnects with backoff (at most 5 s) and reads from its position: nothing is missed.
    assert pg_outage.catch_up_s < 10.0
    assert pg_outage.enroll_after_restore == 201


def test_postgres_down_replicas_stay_ready(pg_outage: sc.PostgresOutageResult) -> None:
    assert pg_outage.readyz_during == (200, 200)


def test_redis_down_metrics_still_scrape(redis_outage: sc.RedisOutageResult) -> None:
    assert redis_outage.metrics_during == (200, 200)


def test_postgres_down_metrics_still_scrape(pg_outage: sc.PostgresOutageResult) -> None:
    assert pg_outage.metrics_during == (200, 200)


# --- one replica frozen mid-write (issue 25.1) --------------------------------------------------------------

# The server-side bounds every replica runs with (Settings defaults; README "Fleet mode under faults").
IDLE_IN_TRANSACTION_S = float(Settings.model_fields["gallery_idle_in_transaction_s"].default)
LOCK_TIMEOUT_S = float(Settings.model_fields["gallery_lock_timeout_s"].default)
# Scheduling slack on a loaded 2-core machine.
SLACK_S = 2.0


def test_frozen_replica_does_not_block_the_others_writes_for_long(pg_freeze: sc.PostgresFreezeResult) -> None:
    assert pg_freeze.froze
    print(f"freeze: {pg_freeze}")
    # Before the bounds: 503 after 5 s, every time, for as long as the partition lasted.
    assert pg_freeze.writes_back_after_s < IDLE_IN_TRANSACTION_S + SLACK_S, pg_freeze.others
    for attempt in pg_freeze.others[:-1]:  # refused quickly (lock_timeout), with a retryable 503
        assert (attempt.status, attempt.code) == (503, "backend_unavailable"), attempt
        assert attempt.took_s < LOCK_TIMEOUT_S + SLACK_S, attempt
    assert pg_freeze.other_readyz_after["checks"]["gallery_store"] == "ok"  # type: ignore[index]


def test_frozen_replica_readiness_says_it_cannot_write(pg_freeze: sc.PostgresFreezeResult) -> None:
    assert pg_freeze.frozen_readyz["status"] == "degraded", pg_freeze.frozen_readyz
    assert str(pg_freeze.frozen_readyz["checks"]["gallery_store"]).startswith("unavailable")  # type: ignore[index]
    # Its own write got a 503 from the client-side deadline (gallery_timeout_s + 0.5 s), never a 500.
    assert (pg_freeze.frozen_write.status, pg_freeze.frozen_write.code) == (503, "backend_unavailable")


def test_frozen_replica_writes_again_once_restored(pg_freeze: sc.PostgresFreezeResult) -> None:
    assert pg_freeze.frozen_back_after_s < 10.0


# --- the same image to two replicas at once (issue 25.4) ----------------------------------------------------


def test_the_same_image_sent_to_two_replicas_at_once_is_stored_once(
    fault_cluster: sc.Cluster, fixture_dataset: Dataset, pg_freeze: sc.PostgresFreezeResult
) -> None:
    # After the freeze (fixture order): every link is restored by then.
    result = sc.duplicate_enrolment(fault_cluster, fixture_dataset, pairs=10)
    assert [sorted(pair) for pair in result.pairs] == [[201, 409]] * 10, result.pairs
    assert result.stored == 10
    assert result.elsewhere_warned
