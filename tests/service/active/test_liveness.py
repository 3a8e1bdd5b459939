"""Liveness from the robot's moves (issue 22): the geometry on synthetic heads and prints, and the
``liveness="required"`` flow of the policies."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.active import Observation, PolicyConfig, Reason, SessionState, ViewScore, get_policy
from service.active.liveness import (
    MAX_ABS_YAW_DEG,
    MIN_MOVE_DEG,
    UNDECIDED,
    Liveness,
    LivenessFeatures,
    assess,
    check_landmarks,
    liveness_features,
    liveness_score,
)
from service.active.registry import policy_from_config
from service.config import Settings

THRESHOLD = Settings().liveness_threshold
FOCAL = 500.0
# A generic head (metres; x to the image's right, y down, z away from the camera): YuNet's 5 points, the
# nose tip 3.5 cm in front of the plane of the eyes and mouth corners.
HEAD = np.array(
    [[-0.032, -0.03, 0.0], [0.032, -0.03, 0.0], [0.0, 0.01, -0.035], [-0.025, 0.04, 0.0], [0.025, 0.04, 0.0]]
)


def _turn(points: np.ndarray, yaw_deg: float) -> np.ndarray:
    """Turn about the vertical axis so that the nose points to the image's right for yaw > 0."""
    a = math.radians(-yaw_deg)
    rot = np.array([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]])
    return np.asarray(points @ rot.T)


def _project(
    points: np.ndarray, *, distance: float, roll_deg: float = 0.0
) -> tuple[tuple[float, float], ...]:
    x = FOCAL * points[:, 0] / (points[:, 2] + distance)
    y = FOCAL * points[:, 1] / (points[:, 2] + distance)
    r = math.radians(roll_deg)
    u, v = x * math.cos(r) - y * math.sin(r) + 320.0, x * math.sin(r) + y * math.cos(r) + 240.0
    return tuple((float(a), float(b)) for a, b in zip(u, v, strict=True))


@dataclass(frozen=True)
class _View:
    yaw: float | None
    offset_deg: float
    landmarks: tuple[tuple[float, float], ...] | None


def head_views(yaw: float, move: float, *, distance: float = 1.0, roll: float = 0.0) -> list[_View]:
    """A head at ``yaw`` seen before and after the robot moved by ``move``: its pose follows the move."""
    return [
        _View(yaw, 0.0, _project(_turn(HEAD, yaw), distance=distance, roll_deg=roll)),
        _View(yaw + move, move, _project(_turn(HEAD, yaw + move), distance=distance, roll_deg=roll)),
    ]


def print_views(yaw: float, move: float, *, distance: float = 1.0, roll: float = 0.0) -> list[_View]:
    """A photo of a head at ``yaw``, printed flat, seen before and after the same move: the print turns by
    the move, the face in it keeps its pose."""
    photo = _turn(HEAD, yaw)
    flat = np.column_stack([photo[:, 0], photo[:, 1], np.zeros(5)])  # the face squashed onto the paper
    return [
        _View(yaw, 0.0, _project(flat, distance=distance, roll_deg=roll)),
        _View(yaw, move, _project(_turn(flat, move), distance=distance, roll_deg=roll)),
    ]


moves = st.floats(MIN_MOVE_DEG, MAX_ABS_YAW_DEG - 10.0).flatmap(lambda m: st.sampled_from([m, -m]))
starts = st.floats(-10.0, 10.0)
distances = st.floats(0.5, 2.0)
rolls = st.floats(-20.0, 20.0)


@settings(max_examples=60, deadline=None)
@given(yaw=starts, move=moves, distance=distances, roll=rolls)
def test_a_head_that_turns_with_the_robot_is_live(
    yaw: float, move: float, distance: float, roll: float
) -> None:
    features = liveness_features(head_views(yaw, move, distance=distance, roll=roll))
    assert features is not None and features.pairs == 1
    assert features.pose_gain == pytest.approx(1.0)
    assert features.parallax > 0.3  # the nose stands out of the plane of the other four
    liveness = assess(head_views(yaw, move, distance=distance, roll=roll), threshold=THRESHOLD)
    assert liveness.decision == "live" and liveness.score is not None and liveness.score >= THRESHOLD


@settings(max_examples=60, deadline=None)
@given(yaw=starts, move=moves, distance=distances, roll=rolls)
def test_a_flat_print_is_an_attack(yaw: float, move: float, distance: float, roll: float) -> None:
    views = print_views(yaw, move, distance=distance, roll=roll)
    features = liveness_features(views)
    assert features is not None
    # One plane: the affine map of four landmarks predicts the nose (up to perspective, ~1e-3).
    assert abs(features.parallax) < 0.05 and features.pose_gain == 0.0
    liveness = assess(views, threshold=THRESHOLD)
    assert liveness.decision == "attack" and liveness.score == 0.0


def test_undecided_before_a_move_large_enough_and_near_profile() -> None:
    assert assess([], threshold=THRESHOLD) == UNDECIDED
    assert assess(head_views(0.0, 0.0)[:1], threshold=THRESHOLD) == UNDECIDED
    assert assess(head_views(0.0, MIN_MOVE_DEG - 1), threshold=THRESHOLD).decision == "undecided"
    # Past MAX_ABS_YAW_DEG a frame is not used: a profile start decides only from later frames.
    profile = head_views(MAX_ABS_YAW_DEG + 10, -30.0)
    assert assess(profile, threshold=THRESHOLD).decision == "undecided"
    later = head_views(MAX_ABS_YAW_DEG - 5, -30.0)
    shifted = [replace(v, offset_deg=v.offset_deg + 30.0) for v in later]
    assert assess([profile[0], *shifted], threshold=THRESHOLD).decision == "live"
    # No pose or no landmarks: nothing to compare.
    no_pose = [replace(v, yaw=None) for v in head_views(0.0, 30.0)]
    assert assess(no_pose, threshold=THRESHOLD).decision == "undecided"


def test_score_counts_each_feature_fully_between_one_and_two_scales_only() -> None:
    scales = (0.5, 0.5)
    assert liveness_score(LivenessFeatures(0.5, 0.5, 1), scales) == 1.0
    assert liveness_score(LivenessFeatures(1.0, 1.0, 1), scales) == 1.0
    assert liveness_score(LivenessFeatures(0.25, 1.0, 1), scales) == pytest.approx(0.5)
    # A head never turns by three times the move; a screen's noisy landmarks can.
    assert liveness_score(LivenessFeatures(1.5, 0.6, 1), scales) == 0.0
    assert liveness_score(LivenessFeatures(-1.0, 0.6, 1), scales) == 0.0


def test_landmarks_are_checked() -> None:
    assert check_landmarks([[1, 2]] * 5) == ((1.0, 2.0),) * 5
    for bad in ([[1, 2]] * 4, [[1, math.nan]] * 5, "abcde", [[1, 2, 3]] * 5, None):
        with pytest.raises(ValueError):
            check_landmarks(bad)
    with pytest.raises(ValueError):
        Observation(landmarks=((1.0, 2.0),) * 3)
    assert Liveness(0.9, "live").to_dict() == {"score": 0.9, "decision": "live"}


# --- the policies with liveness="required" ---------------------------------------------------------------

NAMED = ViewScore.from_distances([("ada", "Ada", 0.2)], threshold=1.0, confidences=[0.99])


def _obs(view: _View, *, moved: float | None = None, score: ViewScore = NAMED) -> Observation:
    return Observation(real=score, yaw=view.yaw, landmarks=view.landmarks, moved_deg=moved)


def _required(name: str = "static", **options: object) -> PolicyConfig:
    return PolicyConfig(liveness="required", liveness_threshold=THRESHOLD, min_confidence=0.5, **options)  # type: ignore[arg-type]


@pytest.mark.parametrize("name", ["static", "pose-steps", "synthesis"])
def test_required_asks_one_move_then_names_a_live_head(name: str) -> None:
    policy = policy_from_config(name, _required(stop="settled"))
    state = policy.start()
    first, after = head_views(5.0, -30.0)
    obs = _obs(first)
    obs = obs.with_synth({d: NAMED for d in policy.views_needed(state, obs)})
    state, decision = policy.step(state, obs)
    # It would have named Ada with no move: it asks the liveness move first, towards frontal.
    assert not decision.done and decision.reason == Reason.LIVENESS_MOVE
    assert decision.yaw_change_deg == -30.0 and decision.identity is not None and not decision.recognized
    assert decision.liveness.decision == "undecided" and decision.liveness_required
    state, decision = policy.step(state, _obs(after, moved=-30.0))
    assert decision.done and decision.reason == Reason.LIVENESS_CHECKED and decision.step == 1
    assert decision.liveness.decision == "live" and decision.recognized


def test_required_withholds_the_name_from_a_print() -> None:
    policy = policy_from_config("static", _required())
    first, after = print_views(5.0, -30.0)
    state, decision = policy.step(policy.start(), _obs(first))
    assert decision.reason == Reason.LIVENESS_MOVE
    state, decision = policy.step(state, _obs(after, moved=-30.0))
    assert decision.done and decision.liveness.decision == "attack"
    assert decision.identified and not decision.recognized
    assert decision.to_dict()["liveness"] == {"score": 0.0, "decision": "attack", "required": True}


def test_required_tries_the_other_side_then_names_nobody_if_it_cannot_move() -> None:
    policy = policy_from_config("static", _required())
    first, _ = head_views(-5.0, 30.0)
    state, decision = policy.step(policy.start(), _obs(first))
    assert decision.yaw_change_deg == 30.0
    state, decision = policy.step(
        state, Observation(real=NAMED, yaw=-5.0, landmarks=first.landmarks, could_not_move=True)
    )
    assert decision.reason == Reason.TRY_OTHER_SIDE and decision.yaw_change_deg == -30.0
    state, decision = policy.step(
        state, Observation(real=NAMED, yaw=-5.0, landmarks=first.landmarks, could_not_move=True)
    )
    assert decision.done and decision.reason == Reason.CANNOT_MOVE
    assert decision.liveness.decision == "undecided" and not decision.recognized


def test_no_liveness_move_when_nobody_would_be_named_or_liveness_is_optional() -> None:
    stranger = ViewScore.from_distances([("ada", "Ada", 0.9)], threshold=1.0, confidences=[0.1])
    first, _ = head_views(0.0, 30.0)
    _, decision = policy_from_config("static", _required()).step(
        get_policy("static").start(), _obs(first, score=stranger)
    )
    assert decision.done and decision.reason == Reason.STATIC and not decision.recognized
    optional = policy_from_config("static", replace(_required(), liveness="optional"))
    _, decision = optional.step(optional.start(), _obs(first))
    assert decision.done and decision.recognized and decision.liveness.decision == "undecided"
    assert not decision.liveness_required


def test_state_keeps_landmarks_and_the_probe_and_reads_version_2() -> None:
    policy = policy_from_config("static", _required())
    first, _ = head_views(5.0, -30.0)
    state, _ = policy.step(policy.start(), _obs(first))
    data = json.loads(json.dumps(state.to_dict()))
    assert data["version"] == 3 and data["liveness_probe"] is True
    restored = SessionState.from_dict(data)
    assert restored == state and restored.views[0].landmarks == first.landmarks
    old = {k: v for k, v in data.items() if k != "liveness_probe"}
    old["version"] = 2
    old["views"] = [{k: v for k, v in view.items() if k != "landmarks"} for view in data["views"]]
    legacy = SessionState.from_dict(old)
    assert legacy.views[0].landmarks is None and not legacy.liveness_probe
    with pytest.raises(ValueError):
        SessionState.from_dict({**data, "views": [{**data["views"][0], "landmarks": [[1, 2]]}]})


def test_config_checks_the_liveness_options() -> None:
    for bad in (
        {"liveness": "maybe"},
        {"liveness_threshold": 1.5},
        {"liveness_move": 10.0},
        {"liveness_move": 95.0},
    ):
        with pytest.raises(ValueError):
            PolicyConfig(**bad)  # type: ignore[arg-type]
    assert PolicyConfig.from_dict(_required().to_dict()) == _required()
