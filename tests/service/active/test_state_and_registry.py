"""State serialisation, configuration validation, the registry and the package surface."""

from __future__ import annotations

import json
import math
from typing import Any

import pytest

import service.active as active
from service.active import (
    MIN_STEP_DEG,
    POLICIES,
    Decision,
    PolicyConfig,
    SessionState,
    ViewScore,
    frc_from_distance,
    get_policy,
    policy_from_config,
    policy_names,
)
from tests.service.active.scripted import Frame, drive, score

SCRIPT = [
    Frame(score(("alice", 0.2), ("bob", 0.1)), yaw=30, synth={-15: 0.4, 15: 0.5}),
    Frame(0.2, cnm=True),
    Frame(0.3, yaw=12.5, moved=-14.0, synth={-15: 0.4}),
    Frame(0.35, synth={-15: 0.36}),
    Frame(0.6),
]


def test_state_round_trips_through_json_mid_session_and_replays_identically() -> None:
    policy = get_policy("synthesis", max_steps=4)
    straight = drive(policy, SCRIPT)
    for cut in range(1, len(straight.decisions)):
        head = drive(policy, SCRIPT[:cut])
        restored = SessionState.from_dict(json.loads(json.dumps(head.state.to_dict())))
        assert restored == head.state
        tail = drive(policy, SCRIPT[cut:], state=restored)
        assert head.decisions + tail.decisions == straight.decisions
    assert straight.reasons == ["synth_better", "try_other_side", "synth_better", "synth_better", "confident"]


def test_random_state_keeps_its_generator() -> None:
    policy = get_policy("random", max_steps=2)
    state = policy.start(seed=12345)
    restored = SessionState.from_dict(json.loads(json.dumps(state.to_dict())))
    frames = [Frame(0.1)] * 3
    assert drive(policy, frames, state=restored).moves == drive(policy, frames, seed=12345).moves


@pytest.mark.parametrize(
    "mutate",
    [
        lambda d: d.update(version=99),
        lambda d: d.pop("moves"),
        lambda d: d.update(direction=7),
        lambda d: d.update(views=[{"yaw": None}]),
    ],
)
def test_malformed_state_is_refused(mutate: Any) -> None:
    data = drive(get_policy("synthesis"), SCRIPT[:1]).state.to_dict()
    mutate(data)
    with pytest.raises(ValueError):
        SessionState.from_dict(data)


def test_decision_to_dict_is_json_safe() -> None:
    run = drive(get_policy("synthesis"), SCRIPT[:1])
    data: dict[str, Any] = json.loads(json.dumps(run.final.to_dict()))
    assert data["action"] == "left" and data["reason"] == "synth_better" and data["done"] is False
    assert data["identity"] == {"person_id": "alice", "name": "Alice"}
    assert data["synth_frc"] == [{"delta_deg": -15.0, "frc": 0.4}, {"delta_deg": 15.0, "frc": 0.5}]


class TestConfig:
    @pytest.mark.parametrize(
        ("options", "message"),
        [
            ({"theta": 0}, "theta"),
            ({"theta": -15}, "theta"),
            ({"theta": 91}, "theta"),
            ({"theta": math.nan}, "theta"),
            ({"theta": True}, "theta"),
            # Issue 20 #6: a step below a degree (1e-308 overflowed frontal-jump, 5e-324 halved to 0).
            ({"theta": 0.999}, "theta"),
            ({"theta": 1e-308}, "theta"),
            ({"pitch_theta": 5e-324}, "pitch_theta"),
            ({"pitch_theta": 0.5}, "pitch_theta"),
            ({"max_steps": -1}, "max_steps"),
            ({"max_steps": 9}, "max_steps"),
            ({"max_steps": 2.0}, "max_steps"),
            ({"max_steps": True}, "max_steps"),
            ({"threshold_t": -0.1}, "threshold_t"),
            ({"threshold_t": 1.5}, "threshold_t"),
            ({"fusion": "median"}, "fusion"),
            ({"side": "left"}, "side"),
            ({"no_face_retries": -1}, "no_face_retries"),
            ({"synth_views": 0}, "synth_views"),
        ],
    )
    def test_invalid_values_raise_a_clear_value_error(self, options: dict[str, Any], message: str) -> None:
        with pytest.raises(ValueError, match=message):
            PolicyConfig(**options)
        with pytest.raises(ValueError, match=message):
            get_policy("synthesis", **options)

    def test_limits_are_accepted(self) -> None:
        PolicyConfig(theta=90, max_steps=8, threshold_t=1)
        PolicyConfig(theta=MIN_STEP_DEG, pitch_theta=MIN_STEP_DEG, max_steps=0, threshold_t=0)

    def test_round_trip_and_unknown_keys(self) -> None:
        config = PolicyConfig(theta=10, max_steps=4, fusion="mean_distance", side="combined", seed=3)
        assert PolicyConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
        with pytest.raises(ValueError, match="unknown policy option"):
            PolicyConfig.from_dict({"thetaa": 10})

    def test_defaults_are_the_papers(self) -> None:
        config = get_policy("synthesis").config
        assert (config.theta, config.max_steps, config.fusion, config.side, config.early_stop) == (
            15.0,
            2,
            "max",
            "synthesis",
            False,
        )


class TestRegistry:
    def test_names(self) -> None:
        assert policy_names() == (
            "synthesis",
            "static",
            "random",
            "frontal-jump",
            "pose-steps",
            "synthetic-frontal",
            "static+synthetic",
            "learned",
        )
        assert all(POLICIES[name].name == name for name in policy_names())

    def test_unknown_name(self) -> None:
        with pytest.raises(ValueError, match="unknown policy 'greedy'; choose one of: synthesis, static"):
            get_policy("greedy")

    def test_registry_is_immutable(self) -> None:
        with pytest.raises(TypeError):
            POLICIES["x"] = POLICIES["static"]  # type: ignore[index]

    def test_policy_from_config(self) -> None:
        config = PolicyConfig(max_steps=4)
        policy = policy_from_config("pose-steps", config)
        assert policy.config is config and policy.name == "pose-steps"

    @pytest.mark.parametrize("name", policy_names())
    def test_every_policy_finishes_a_long_session(self, name: str) -> None:
        deltas = {k * s * 15.0: 0.9 for k in range(1, 5) for s in (-1, 1)}
        frames = [Frame(0.1, yaw=60, synth=deltas)] + [
            Frame(0.1, yaw=60 - 15 * k, synth=deltas) for k in range(1, 12)
        ]
        run = drive(get_policy(name, max_steps=8), frames)
        assert run.final.done and run.final.step <= 8


class TestScores:
    def test_frc_from_distance_clamps(self) -> None:
        assert frc_from_distance(0.2, 0.8) == pytest.approx(0.75)
        assert frc_from_distance(1.2, 0.8) == 0.0 and frc_from_distance(-0.1, 0.8) == 1.0
        with pytest.raises(ValueError):
            frc_from_distance(0.2, 0.0)

    def test_view_score_sorts_and_keeps_one_entry_per_identity(self) -> None:
        view = ViewScore.from_distances(
            [("b", "Bob", 0.5), ("a", "Ada", 0.3), ("b", "Bob", 0.2), ("c", "Cy", 0.9)], threshold=0.8
        )
        assert [(c.person_id, c.distance) for c in view.candidates] == [("b", 0.2), ("a", 0.3), ("c", 0.9)]
        assert view.frc == pytest.approx(0.75) and view.candidates[-1].frc == 0.0
        assert ViewScore.from_dict(view.to_dict()) == view
        assert (ViewScore().frc, ViewScore().identity, ViewScore().distance) == (0.0, None, None)


def test_exported_members_match_all() -> None:
    exported = {name for name in dir(active) if not name.startswith("_")}
    modules = {
        *("baselines", "config", "direction", "fusion", "learned", "liveness", "observation", "paper"),
        *("policy", "registry", "state", "synthetic_answer", "target"),
    }
    assert exported - modules == set(active.__all__)


def test_decision_is_frozen() -> None:
    decision = drive(get_policy("static"), [Frame(0.3)]).final
    assert isinstance(decision, Decision)
    with pytest.raises(AttributeError):
        decision.done = False  # type: ignore[misc]
