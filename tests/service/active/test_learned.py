"""The ``learned`` policy: its parameters file, and decisions that follow the Q-values and keep the rules."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from service.active import Candidate, LearnedPolicy, Observation, PolicyConfig, ViewScore, get_policy
from service.active.learned import (
    FEATURES,
    PACKAGED_PARAMETERS,
    LearnedParameters,
    features,
    load_parameters,
    packaged_parameters,
)
from tests.service.active.scripted import Frame, drive

UNSURE = 0.3  # calibrated confidence below the operating point 0.6 and above unknown_below 0.05


def _view(*rows: tuple[str, float, float]) -> ViewScore:
    """Candidates ``(person_id, frc, confidence)``; threshold 1, so distance = 1 - frc."""
    return ViewScore(tuple(Candidate(p, p.title(), 1.0 - f, f, c) for p, f, c in rows))


def _params(*, stay: float, towards: float, away: float, horizon: int = 2) -> LearnedParameters:
    """Constant Q-values (bias weights only): the policy's choice is then known in advance."""
    zeros = [0.0] * (len(FEATURES) - 1)

    def row(q: float) -> list[float]:
        return [q, *zeros]

    return LearnedParameters.from_dict(
        {
            "version": 1,
            "features": list(FEATURES),
            "actions": [
                {"name": "stay", "yaw": 0, "pitch": 0},
                {"name": "yaw_towards", "yaw": -1, "pitch": 0},
                {"name": "yaw_away", "yaw": 1, "pitch": 0},
            ],
            "horizon": horizon,
            "stay": row(stay),
            "moves": {"yaw_towards": [row(towards)] * horizon, "yaw_away": [row(away)] * horizon},
        }
    )


def _config(**options: Any) -> PolicyConfig:
    base: dict[str, Any] = {
        "stop": "settled",
        "min_confidence": 0.6,
        "unknown_below": 0.05,
        "fusion": "evidence",
        "prior": 0.5,
        "max_steps": 2,
    }
    return PolicyConfig(**{**base, **options})


def _unsure(yaw: float | None, **kw: Any) -> Frame:
    return Frame(_view(("a", 0.4, UNSURE), ("b", 0.2, 0.1)), yaw=yaw, **kw)


class TestParametersFile:
    def test_packaged_file_loads_and_records_how_it_was_fitted(self) -> None:
        params = packaged_parameters()
        assert params is packaged_parameters()  # read once per process
        assert params.features == FEATURES
        assert [a.name for a in params.actions] == ["stay", "yaw_towards", "yaw_away"]
        assert PACKAGED_PARAMETERS.stat().st_size < 16_000  # a few kilobytes
        meta = params.metadata
        assert meta["dataset"] == "pointing04 series 1 only"
        assert set(meta["objective"]) >= {"per_move", "wrong_name_or_stranger_named"}
        assert meta["splits"] and meta["degradations"][0] == "clean"

    def test_round_trip(self, tmp_path: Path) -> None:
        path = tmp_path / "p.json"
        path.write_text(json.dumps(packaged_parameters().to_dict()))
        assert load_parameters(path) == packaged_parameters()

    @pytest.mark.parametrize(
        ("change", "message"),
        [
            ({"version": 2}, "version 2 is not 1"),
            ({"features": ["bias"]}, "fitted on features"),
            ({"stay": [1.0]}, "finite numbers"),
            ({"moves": {"yaw_towards": []}}, "do not match"),
            ({"actions": [{"name": "yaw_away", "yaw": 1, "pitch": 0}]}, "first action must be 'stay'"),
            ({"horizon": None}, "malformed"),
            (
                {
                    "actions": [
                        {"name": "stay", "yaw": 0, "pitch": 0},
                        {"name": "yaw_towards", "yaw": -1, "pitch": 0},
                        {"name": "yaw_away", "yaw": 0, "pitch": 1},
                    ]
                },
                "only yaw moves",
            ),
        ],
    )
    def test_refuses_a_file_it_would_misread(self, change: dict[str, Any], message: str) -> None:
        data = {**_params(stay=0, towards=0, away=0).to_dict(), **change}
        with pytest.raises(ValueError, match=message):
            LearnedParameters.from_dict(data)


class TestDecisions:
    def test_moves_towards_frontal_on_either_side(self) -> None:
        policy = LearnedPolicy(_config(), parameters=_params(stay=0.1, towards=0.5, away=0.2))
        assert drive(policy, [_unsure(60.0)]).moves == [-15.0]
        assert drive(policy, [_unsure(-45.0)]).moves == [15.0]

    def test_away_is_the_opposite_move(self) -> None:
        policy = LearnedPolicy(_config(), parameters=_params(stay=0.1, towards=0.2, away=0.5))
        assert drive(policy, [_unsure(60.0)]).moves == [15.0]

    def test_stays_when_stay_wins_and_at_max_steps(self) -> None:
        stay = LearnedPolicy(_config(), parameters=_params(stay=0.5, towards=0.5, away=0.1))
        run = drive(stay, [_unsure(60.0)])
        assert run.final.done and run.reasons == ["learned_stay"]  # ties go to stay
        mover = LearnedPolicy(_config(), parameters=_params(stay=0.1, towards=0.5, away=0.2))
        run = drive(mover, [_unsure(60.0), _unsure(45.0, moved=-15.0), _unsure(30.0, moved=-15.0)])
        assert run.reasons == ["learned_move", "learned_move", "max_steps"] and run.final.step == 2

    def test_keeps_the_settled_stop_and_the_operating_point(self) -> None:
        mover = LearnedPolicy(_config(), parameters=_params(stay=0.0, towards=1.0, away=0.0))
        named = drive(mover, [Frame(_view(("a", 0.6, 0.9)), yaw=60.0)])
        assert named.reasons == ["confident"] and named.final.recognized
        stranger = drive(mover, [Frame(_view(("a", 0.1, 0.01)), yaw=60.0)])
        assert stranger.reasons == ["settled_unknown"] and not stranger.final.recognized
        # Moving on an unsure frame never names anyone below the operating point.
        run = drive(mover, [_unsure(60.0), _unsure(45.0, moved=-15.0), _unsure(30.0, moved=-15.0)])
        assert not any(d.recognized for d in run.decisions)

    def test_a_refused_move_finishes(self) -> None:
        policy = LearnedPolicy(_config(), parameters=_params(stay=0.1, towards=0.2, away=0.5))
        run = drive(policy, [_unsure(90.0), _unsure(90.0, cnm=True)])
        assert run.reasons == ["learned_move", "cannot_move"] and run.final.step == 0

    def test_never_asks_for_synthesized_views(self) -> None:
        policy = LearnedPolicy(_config(), parameters=_params(stay=0.1, towards=0.5, away=0.2))
        assert drive(policy, [_unsure(60.0)]).asked == [()]

    def test_by_name_uses_the_packaged_parameters(self) -> None:
        policy = get_policy("learned", max_steps=2)
        assert isinstance(policy, LearnedPolicy) and policy.parameters is packaged_parameters()


def test_features_are_mirrored_with_the_pose() -> None:
    # max_steps 1: the second frame finishes, so the state keeps the first move's direction.
    policy = LearnedPolicy(_config(max_steps=1), parameters=_params(stay=0.1, towards=0.5, away=0.2))
    config = policy.config
    rows = []
    for yaw in (60.0, -60.0):
        state, _ = policy.step(policy.start(), _unsure(yaw).observation())
        # The state after a move towards frontal, seen from the next frame (15° more frontal).
        obs = Observation(real=_view(("a", 0.5, 0.35)), yaw=yaw - 15.0 * (1 if yaw > 0 else -1))
        state, _ = policy.step(state, obs)
        rows.append(features(config, state, obs))
    assert rows[0] == rows[1]
    named = dict(zip(FEATURES, rows[0], strict=True))
    assert named["last_move"] == -1.0 and named["offset"] == pytest.approx(-15.0 / 90)
    assert named["moves"] == 0.25 and named["confidence_gain"] != 0.0
