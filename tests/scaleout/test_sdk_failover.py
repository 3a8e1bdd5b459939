"""The SDK alone survives a replica going away: 16 robots, 3 replicas, one killed mid-session.

Each robot is one :class:`ActiveFaceClient` given all three URLs (its own first, so the load spreads)
and numbers its frames (``seq``). When its replica dies the client moves to the next one and replays the
frame; the server answers a frame it had already applied from the session (``Idempotent-Replay``)
instead of applying it again. Checked: every session completes with the single-process decisions, and
the session's frame count equals the frames the robot sent — no frame counted twice.

Needs the server side of ``seq`` (the hostile-input work, branch i14); skipped until the service's
``NextMoveResponse`` carries ``seq``.
"""

from __future__ import annotations

import threading

import pytest

from clients.sdk import ActiveFaceClient, RetryPolicy
from evaluation.datasets import Dataset
from evaluation.simulator import VirtualRobot
from service.api.schemas import NextMoveResponse
from tests.scaleout import scenarios as sc
from tests.scaleout.fleet import RobotSpec, Step, robot_specs

pytestmark = [
    pytest.mark.postgres,
    pytest.mark.redis,
    pytest.mark.skipif(
        "seq" not in NextMoveResponse.model_fields,
        reason="the service does not implement next-move's seq contract yet (branch i14)",
    ),
]

ROBOTS = 16
MAX_FRAMES = 12
# Fail over at once, then a few short waits: a kill is over in milliseconds, the survivors are up.
RETRY = RetryPolicy(attempts=6, backoff_s=0.05, max_backoff_s=0.5)


@pytest.fixture(scope="module")
def specs(fixture_dataset: Dataset) -> list[RobotSpec]:
    return robot_specs(fixture_dataset, ROBOTS)


def _drive(
    client: ActiveFaceClient,
    dataset: Dataset,
    spec: RobotSpec,
    *,
    first_answered: threading.Event,
    go_on: threading.Event,
) -> tuple[str, tuple[Step, ...], int]:
    """One session to done through the SDK alone; returns (session id, decisions, frames sent).

    After the first answer the robot sets ``first_answered`` and waits for ``go_on`` (the kill)."""
    start = dataset.lookup(spec.identity, spec.series, tilt_deg=0, yaw_deg=spec.yaw_deg)
    assert start is not None
    robot = VirtualRobot(dataset, start=start)
    session_id: str | None = None
    moved: float | None = None
    blocked = False
    steps: list[Step] = []
    for seq in range(1, MAX_FRAMES + 1):
        first = session_id is None
        answer = client.next_move(
            robot.current.path,
            session_id=session_id,
            moved_deg=moved,
            moved=not blocked,
            policy=spec.policy if first else None,
            max_steps=spec.max_steps if first else None,
            threshold_t=spec.threshold_t if first else None,
            stop=spec.stop if first else None,
            seq=seq,
        )
        assert answer.model_dump().get("seq") == seq
        if seq == 1:
            first_answered.set()
            assert go_on.wait(timeout=120)
        session_id = answer.session_id
        steps.append(Step.from_response(answer))
        if answer.done:
            return session_id, tuple(steps), seq
        move = robot.move(answer.yaw_change_deg)
        moved, blocked = (None if move.could_not_move else move.moved_deg), move.could_not_move
    raise AssertionError(f"{spec.key}: not done after {MAX_FRAMES} frames")


def test_sixteen_robots_survive_a_killed_replica_with_no_frame_counted_twice(
    cluster: sc.Cluster,
    fixture_dataset: Dataset,
    specs: list[RobotSpec],
    expected: dict[str, tuple[Step, ...]],
) -> None:
    urls = cluster.urls
    victim = cluster.replicas[1]
    results: dict[str, tuple[str, tuple[Step, ...], int]] = {}
    errors: list[BaseException] = []
    moved: list[str] = []  # robots whose client ended on another replica than it started with
    first_frames = [threading.Event() for _ in specs]
    killed = threading.Event()
    free = threading.Event()
    free.set()

    def robot(i: int, spec: RobotSpec) -> None:
        own = urls[i % len(urls) :] + urls[: i % len(urls)]
        # Robots homed on the victim pause after their first frame until it is killed, so their
        # sessions are in flight when it dies; the others run freely meanwhile.
        go_on = killed if own[0] == victim.url else free
        try:
            with ActiveFaceClient(own[0], failover_urls=own[1:], retry=RETRY) as client:
                results[spec.key] = _drive(
                    client, fixture_dataset, spec, first_answered=first_frames[i], go_on=go_on
                )
                if client.base_url != own[0]:
                    moved.append(spec.key)
        except BaseException as exc:  # reported below, with the robot it happened to
            errors.append(exc)

    threads = [threading.Thread(target=robot, args=(i, s)) for i, s in enumerate(specs)]
    for t in threads:
        t.start()
    # Kill once every robot homed on the victim has a session there.
    for i, event in enumerate(first_frames):
        if urls[i % len(urls)] == victim.url:
            assert event.wait(timeout=120)
    victim.kill()
    killed.set()
    for t in threads:
        t.join(timeout=300)

    assert errors == []
    print(f"{len(moved)} of {len(specs)} robots failed over: {sorted(moved)}")
    assert moved  # the kill hit sessions in flight: their clients failed over
    assert set(results) == {s.key for s in specs}
    assert {key: steps for key, (_, steps, _) in results.items()} == {s.key: expected[s.key] for s in specs}
    with cluster.client(0) as client:
        for session_id, _, sent in results.values():
            assert client.get_session(session_id).frames == sent
