"""Issue 15: moves in pitch as well as yaw (pose-steps), and yaw-only sessions exactly as before."""

from __future__ import annotations

import json

import pytest

from service.active import (
    Observation,
    PolicyConfig,
    Reason,
    SessionState,
    get_policy,
    pitch_action_for,
    pitch_change_sign,
)
from service.active.state import STATE_VERSION
from tests.service.active.scripted import one
from tests.service.active.yaw_replay import FIXTURE, replay

_PITCH_KEYS = {"pitch_change_deg": 0.0, "total_pitch_change_deg": 0.0}
# Added since the recording too (issue 22): the scripted frames carry no landmarks, so never decided.
_LIVENESS_KEYS = {"liveness": {"score": None, "decision": "undecided", "required": False}}


def test_yaw_only_sessions_decide_exactly_as_before_the_pitch_axis() -> None:
    """The scripted episodes of every policy, replayed now, give the decisions main gave before
    (recorded in the fixture); the only difference is the two new pitch fields, at 0."""
    before = json.loads(FIXTURE.read_text())
    # Policies added since the recording (``learned``) have no "before" to match.
    recorded = {e["policy"] for e in before}
    now = [e for e in replay() if e["policy"] in recorded]
    assert len(now) == len(before)
    for old, new in zip(before, now, strict=True):
        assert (new["policy"], new["episode"]) == (old["policy"], old["episode"])
        assert [{**d, **_PITCH_KEYS, **_LIVENESS_KEYS} for d in old["decisions"]] == new["decisions"]


def test_pitch_action_names_and_signs() -> None:
    assert [pitch_action_for(d) for d in (-20.0, 20.0, 0.0)] == ["up", "down", "stay"]
    for delta in (-20.0, 20.0, 0.0):
        assert pitch_change_sign(pitch_action_for(delta)) == (delta > 0) - (delta < 0)
    with pytest.raises(ValueError):
        pitch_change_sign("left")


def test_pose_steps_moves_pitch_towards_frontal_when_pitch_is_further_off() -> None:
    policy = get_policy("pose-steps", axes="yaw,pitch", pitch_theta=20, max_steps=4)
    state = policy.start()
    # Face looks up 30° (3 dead zones of 10°), yaw 10° (1.3 dead zones of 7.5°): pitch first, camera up.
    state, d = policy.step(state, Observation(real=one(0.1), yaw=10.0, pitch=30.0))
    assert (d.action, d.pitch_change_deg, d.yaw_change_deg, d.reason) == ("up", -20.0, 0.0, Reason.PITCH_STEP)
    assert state.pending_pitch_deg == -20.0 and state.pending_deg is None
    # The robot reports the recorded tilt it reached (30° lower); the yaw is left: yaw next.
    state, d = policy.step(state, Observation(real=one(0.1), yaw=10.0, pitch=2.0, moved_pitch_deg=-30.0))
    assert (d.action, d.yaw_change_deg, d.reason) == ("right", -15.0, Reason.POSE_STEP)
    assert (state.moves, state.pitch_moves, state.pitch_offset_deg) == (1, 1, -30.0)
    assert d.total_pitch_change_deg == -30.0 and d.step == 1
    state, d = policy.step(state, Observation(real=one(0.1), yaw=-2.0, pitch=2.0))
    assert d.done and d.reason == Reason.NEAR_FRONTAL
    assert (state.moves, state.pitch_moves, state.offset_deg) == (2, 1, -15.0)
    assert [v.pitch_offset_deg for v in state.views] == [0.0, -30.0, -30.0]


def test_pitch_is_ignored_unless_the_robot_declared_it() -> None:
    for name in ("pose-steps", "frontal-jump", "synthesis", "random"):
        policy = get_policy(name)
        obs = Observation(real=one(0.1), yaw=3.0, pitch=50.0)
        obs = obs.with_synth({d: one(0.0) for d in policy.views_needed(policy.start(), obs)})
        _, d = policy.step(policy.start(), obs)
        assert d.pitch_change_deg == 0.0 and d.action in ("stay", "left", "right")
    # Declared, but pitch within its dead zone and yaw frontal: done.
    policy = get_policy("pose-steps", axes="yaw,pitch", pitch_theta=20)
    _, d = policy.step(policy.start(), Observation(real=one(0.1), yaw=3.0, pitch=-9.0))
    assert d.done and d.reason == Reason.NEAR_FRONTAL
    # No pitch estimate: pitch is left alone, yaw decides.
    _, d = policy.step(policy.start(), Observation(real=one(0.1), yaw=40.0, pitch=None))
    assert d.action == "right" and d.pitch_change_deg == 0.0


def test_a_refused_pitch_move_falls_back_to_yaw_and_vice_versa() -> None:
    policy = get_policy("pose-steps", axes="yaw,pitch", pitch_theta=20, max_steps=4)
    state, d = policy.step(policy.start(), Observation(real=one(0.1), yaw=-20.0, pitch=-60.0))
    assert d.action == "down" and state.fallback_deg == 15.0
    state, d = policy.step(state, Observation(real=one(0.1), yaw=-20.0, pitch=-60.0, could_not_move=True))
    assert (d.action, d.reason, state.moves) == ("left", Reason.TRY_OTHER_AXIS, 0)
    # A yaw move refused with pitch also off: the pitch move is tried.
    state, d = policy.step(policy.start(), Observation(real=one(0.1), yaw=60.0, pitch=15.0))
    assert d.action == "right" and state.fallback_pitch_deg == -20.0
    state, d = policy.step(state, Observation(real=one(0.1), yaw=60.0, pitch=15.0, moved_deg=0.0))
    assert (d.action, d.reason) == ("up", Reason.TRY_OTHER_AXIS)
    # Both refused: done.
    state, d = policy.step(state, Observation(real=one(0.1), yaw=60.0, pitch=15.0, could_not_move=True))
    assert d.done and d.reason == Reason.CANNOT_MOVE


def test_two_axis_moves_share_the_move_budget_and_the_settled_stop() -> None:
    policy = get_policy("pose-steps", axes="yaw,pitch", pitch_theta=20, max_steps=1)
    # 60/10 dead zones of pitch beat 40/7.5 of yaw.
    state, d = policy.step(policy.start(), Observation(real=one(0.1), yaw=40.0, pitch=60.0))
    assert d.action == "up"
    state, d = policy.step(state, Observation(real=one(0.1), yaw=40.0, pitch=20.0))
    assert d.done and d.reason == Reason.MAX_STEPS and state.moves == 1
    settled = get_policy(
        "pose-steps", axes="yaw,pitch", stop="settled", min_confidence=0.5, fusion="evidence", max_steps=4
    )
    sure = one(0.6)
    sure = type(sure)((type(sure.candidates[0])("alice", "Alice", 0.4, 0.6, 0.99),))
    _, d = settled.step(settled.start(), Observation(real=sure, yaw=40.0, pitch=50.0))
    assert d.done and d.reason == Reason.CONFIDENT


def test_state_round_trips_with_pitch_and_reads_version_1() -> None:
    policy = get_policy("pose-steps", axes="yaw,pitch", pitch_theta=20, max_steps=4)
    state, _ = policy.step(policy.start(), Observation(real=one(0.1), yaw=0.0, pitch=40.0))
    data = json.loads(json.dumps(state.to_dict()))
    assert data["version"] == STATE_VERSION == 3
    assert SessionState.from_dict(data) == state
    old = dict(data, version=1)
    for key in ("pitch_moves", "pitch_offset_deg", "pending_pitch_deg", "fallback_pitch_deg"):
        del old[key]
    old["views"] = [{k: v for k, v in view.items() if not k.startswith("pitch")} for view in data["views"]]
    restored = SessionState.from_dict(old)
    assert restored.pending_pitch_deg is None and restored.views[0].pitch is None
    with pytest.raises(ValueError, match="version"):
        SessionState.from_dict(dict(data, version=4))
    with pytest.raises(ValueError, match="both axes"):
        SessionState.from_dict(dict(data, pending_deg=15.0))


def test_config_validates_axes_and_pitch_theta() -> None:
    assert PolicyConfig().axes == "yaw" and not PolicyConfig().moves_pitch
    assert PolicyConfig(axes="yaw,pitch").moves_pitch
    for bad in ({"axes": "pitch"}, {"pitch_theta": 0}, {"pitch_theta": 91}, {"pitch_theta": True}):
        with pytest.raises(ValueError):
            PolicyConfig(**bad)  # type: ignore[arg-type]
    assert (
        PolicyConfig.from_dict(PolicyConfig(axes="yaw,pitch", pitch_theta=25).to_dict()).pitch_theta == 25.0
    )
