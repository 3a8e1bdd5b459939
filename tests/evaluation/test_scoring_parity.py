"""One frame scorer: the evaluation harness and the HTTP API give the same decisions, episode by episode.

Protocol (f) on the 24-image Pointing'04 fixture (person01 and person03 enrolled, person02 a stranger):
every query is played in-process (:func:`evaluation.episode.run_episode` over the cached analysis) and as
a robot session on ``/v1/next-move``; identities, confidences, reasons and every move asked must agree.
Then the open-set guarantees the issue asks for are checked on the same episodes. ``learned`` is among the
policies: the service and the evaluation load the same parameters and decide alike, frame by frame.
"""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from clients.sdk import ActiveFaceClient
from evaluation.analysis import AnalysisCache
from evaluation.datasets import Dataset, load_manifest
from evaluation.episode import run_episode
from evaluation.protocols import PROTOCOLS, select
from evaluation.remote import RemoteBackend
from evaluation.runner import seed_for
from evaluation.scorer import CachedScorer, enroll
from evaluation.simulator import VirtualRobot
from evaluation.specs import EvalConfig, PolicySpec
from service.active import PolicyConfig, policy_from_config
from service.config import Settings
from service.vision.pipeline import VisionPipeline
from service.vision.synthesis import ViewSynthesizer
from tests.conftest import P04_FIXTURE

POLICIES = ("static", "pose-steps", "synthesis", "learned")


@pytest.fixture(scope="module")
def dataset() -> Dataset:
    return load_manifest(P04_FIXTURE / "manifest.csv")


def _remote_episode(
    sdk: ActiveFaceClient, dataset: Dataset, query: object, policy: str, stop: str, theta: float
) -> dict[str, object]:
    robot = VirtualRobot(dataset, start=query)  # type: ignore[arg-type]
    image = robot.current
    reply = sdk.next_move(image.path, policy=policy, theta_deg=theta, max_steps=2, k=5, stop=stop)
    asked = [reply.yaw_change_deg]
    while not reply.done:
        moved, moved_deg = True, None
        if reply.yaw_change_deg != 0:
            result = robot.move(reply.yaw_change_deg)
            image = result.image
            moved = not result.could_not_move
            moved_deg = result.moved_deg if moved else None
        reply = sdk.next_move(image.path, session_id=reply.session_id, moved_deg=moved_deg, moved=moved, k=5)
        asked.append(reply.yaw_change_deg)
    return {
        "asked": asked,
        "named": reply.identity.name.rsplit("-", 1)[-1] if reply.identity else None,
        "best": reply.candidates[0].name.rsplit("-", 1)[-1] if reply.candidates else None,
        "confidence": reply.confidence,
        "reason": reply.reason,
        "moves": reply.step,
    }


# The default stop rule answers most fixture frames before any policy decides; "paper" leaves every
# decision to the policy (so ``learned``'s Q-values choose the moves, frame by frame), and θ = 30° lets
# the robot reach the fixture's series-2 frontal frame from its yaw-30 queries.
@pytest.mark.parametrize(("stop", "theta"), [("settled", 15.0), ("paper", 30.0)])
def test_harness_and_http_agree(
    client: TestClient,
    settings: Settings,
    pipeline: VisionPipeline,
    dataset: Dataset,
    stop: str,
    theta: float,
) -> None:
    split = select(PROTOCOLS["f"], dataset)
    assert {q.identity for q in split.queries} == {"person01", "person02", "person03"}
    cache = AnalysisCache(pipeline=pipeline, synthesizer=ViewSynthesizer(), root=dataset.root)
    config = EvalConfig(theta=theta, steps=(2,), settings=settings)
    # The same synthetic samples HTTP enrollment stores (pose-augmented enrollment).
    enrolled = enroll(split.gallery, cache, views=config.enrollment_views(pipeline))
    sdk = ActiveFaceClient("http://testserver", http_client=client)
    remote = RemoteBackend(client=sdk, dataset=dataset, split=split, theta=theta)
    try:
        recognizer = config.recognizer(pipeline=pipeline, gallery=enrolled.gallery)
        scorer = CachedScorer(cache=cache, enrolled=enrolled, recognizer=recognizer)
        compared = 0
        learned_moves = 0
        for name in POLICIES:
            options = config.policy_options(recognizer, PolicySpec(name, name))
            options.update(max_steps=2, stop=stop)
            policy = policy_from_config(name, PolicyConfig.from_dict(options))
            for query in split.queries:
                episode = run_episode(policy, VirtualRobot(dataset, start=query), scorer, seed=seed_for(name))
                final = episode.final
                here = {
                    "asked": [d.yaw_change_deg for d in episode.decisions],
                    "named": scorer.identity_of(final.identity) if final.recognized else None,
                    "best": scorer.identity_of(final.identity),
                    "confidence": final.confidence,
                    "reason": final.reason.value,
                    "moves": final.step,
                }
                there = _remote_episode(sdk, dataset, query, name, stop, theta)
                assert there["confidence"] == pytest.approx(here["confidence"], abs=1e-6), (name, query.path)
                assert {k: v for k, v in there.items() if k != "confidence"} == {
                    k: v for k, v in here.items() if k != "confidence"
                }, (name, query.path)
                # Open set: a stranger is never named; an enrolled person is never named as someone else.
                if query.identity == "person02":
                    assert here["named"] is None
                else:
                    assert here["named"] in (None, query.identity)
                compared += 1
                learned_moves += final.step if name == "learned" else 0
        assert compared == len(POLICIES) * len(split.queries)
        if stop == "paper":
            assert learned_moves > 0  # the comparison covered frames after learned's own moves
    finally:
        remote.close()
        enrolled.close()
        sdk.close()
