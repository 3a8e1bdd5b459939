"""Three replicas on one PostgreSQL schema and one Redis prefix: same decisions as one process, gallery
changes seen everywhere within a second, and a replica killed under load loses no session.

A reduced run of ``python -m bench.scaleout`` (6 robots instead of 16); the bench prints the full tables.
"""

from __future__ import annotations

import pytest

from evaluation.datasets import Dataset
from tests.scaleout import scenarios as sc
from tests.scaleout.fleet import RobotSpec, Step, robot_specs

pytestmark = [pytest.mark.postgres, pytest.mark.redis]

ROBOTS = 6


@pytest.fixture(scope="module")
def specs(fixture_dataset: Dataset) -> list[RobotSpec]:
    return robot_specs(fixture_dataset, 2 * ROBOTS)


def test_round_robin_sessions_decide_like_one_process(
    cluster: sc.Cluster,
    fixture_dataset: Dataset,
    specs: list[RobotSpec],
    expected: dict[str, tuple[Step, ...]],
) -> None:
    result = sc.consistency(cluster, fixture_dataset, specs, expected, robots=ROBOTS, sessions_per_robot=2)

    assert result.mismatched == ()
    assert result.matching == result.sessions == 2 * ROBOTS
    # Frames really were spread: consecutive frames of a session on different replicas, all three used.
    assert result.round_robin_ok
    assert all(n > 0 for n in result.replicas_used)
    # The sessions live in the shared Redis under this run's prefix (nowhere else).
    assert result.sessions_in_redis == result.sessions


def test_enroll_and_delete_propagate_within_a_second(cluster: sc.Cluster) -> None:
    result = sc.propagation(cluster, rounds=1)

    assert result.max_enroll_s < 1.0
    assert result.max_delete_s < 1.0


def test_kill_9_replica_under_load_loses_no_session(
    cluster: sc.Cluster,
    fixture_dataset: Dataset,
    specs: list[RobotSpec],
    expected: dict[str, tuple[Step, ...]],
) -> None:
    frames = sum(len(expected[s.key]) for s in specs)
    result = sc.replica_kill(
        cluster,
        fixture_dataset,
        specs,
        expected,
        robots=ROBOTS,
        sessions_per_robot=2,
        kill_after_frames=max(1, frames // 3),
        victim=1,
    )

    assert result.lost == 0
    assert result.mismatched == ()
    assert result.completed == result.sessions
    assert result.frames_before_kill > 0  # the kill happened during the load, not after it
    assert result.failovers > 0  # frames meant for the dead replica were answered by another
    assert result.restarted_serves  # restarted on the same schema: index reloaded, decisions unchanged
