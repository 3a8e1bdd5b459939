"""Evidence fusion over views and the settled stop rule."""

from __future__ import annotations

from service.active import Candidate, Observation, PolicyConfig, ViewScore, fuse, policy_from_config


def _view(*rows: tuple[str, float, float]) -> ViewScore:
    """Candidates (person, distance, confidence); FRC from the 1.128 threshold."""
    return ViewScore(tuple(Candidate(p, p.upper(), d, max(0.0, 1 - d / 1.128), c) for p, d, c in rows))


def test_one_view_is_the_static_confidence() -> None:
    view = _view(("a", 0.6, 0.8), ("b", 1.0, 0.05))
    fused = fuse([view], "evidence", evidence_weight=0.5, prior=0.5)
    assert fused is not None and fused.identity.person_id == "a"
    assert abs(fused.confidence - 0.8) < 1e-9 and fused.view == 0
    assert [c.person_id for c in fused.ranking] == ["a", "b"]


def test_more_views_of_a_stranger_lower_the_confidence_max_would_raise() -> None:
    # A stranger who resembles "a" in one view only: max-fusion keeps that view, evidence does not.
    views = [_view(("a", 0.9, 0.3), ("b", 1.1, 0.05)), _view(("a", 1.05, 0.1), ("b", 1.1, 0.08))]
    lucky = _view(("a", 0.85, 0.35), ("b", 1.1, 0.05))
    once = fuse(views[:1], "evidence", prior=0.5)
    more = fuse([*views, lucky], "evidence", prior=0.5)
    assert once is not None and more is not None
    assert more.confidence < 0.35  # below its best single view
    best_max = fuse([*views, lucky], "max")
    assert best_max is not None and best_max.confidence == 0.35


def test_agreeing_views_make_an_enrolled_person_more_certain() -> None:
    views = [_view(("a", 0.7, 0.7), ("b", 1.1, 0.02)), _view(("a", 0.6, 0.8), ("b", 1.1, 0.02))]
    fused = fuse(views, "evidence", evidence_weight=0.5, prior=0.5)
    assert fused is not None and fused.confidence > 0.8


def test_a_person_missing_from_a_view_is_charged_that_views_floor() -> None:
    views = [_view(("a", 0.7, 0.7), ("b", 1.0, 0.1)), _view(("b", 0.9, 0.3), ("c", 1.0, 0.05))]
    fused = fuse(views, "evidence", prior=0.5)
    assert fused is not None
    a = next(c for c in fused.ranking if c.person_id == "a")
    assert a.confidence < 0.7


def test_settled_stop_names_or_gives_up_without_moving() -> None:
    config = PolicyConfig(
        stop="settled", min_confidence=0.6, unknown_below=0.05, fusion="evidence", prior=0.5
    )
    policy = policy_from_config("pose-steps", config)
    state = policy.start()
    named = Observation(real=_view(("a", 0.5, 0.9)), yaw=60.0)
    _, decision = policy.step(state, named)
    assert decision.done and decision.reason == "confident" and decision.recognized
    _, decision = policy.step(policy.start(), Observation(real=_view(("a", 1.1, 0.01)), yaw=60.0))
    assert decision.done and decision.reason == "settled_unknown" and not decision.recognized
    # Unsure: it moves (towards frontal), and the answer is not named yet.
    _, decision = policy.step(policy.start(), Observation(real=_view(("a", 0.9, 0.3)), yaw=60.0))
    assert not decision.done and decision.yaw_change_deg == -15.0 and not decision.recognized


def test_paper_stop_is_unchanged_by_confidence() -> None:
    config = PolicyConfig(stop="paper", min_confidence=0.6, fusion="max")
    policy = policy_from_config("pose-steps", config)
    _, decision = policy.step(policy.start(), Observation(real=_view(("a", 0.9, 0.99)), yaw=60.0))
    assert not decision.done  # FRC 0.2 < t = 0.5: the paper's rule moves


def test_a_pooled_answer_needs_the_session_operating_point() -> None:
    config = PolicyConfig(
        stop="settled",
        min_confidence=0.6,
        session_min_confidence=0.9,
        unknown_below=0.05,
        fusion="evidence",
        prior=0.5,
    )
    policy = policy_from_config("pose-steps", config)
    state, decision = policy.step(policy.start(), Observation(real=_view(("a", 0.9, 0.3)), yaw=60.0))
    assert not decision.done and decision.min_confidence == 0.6
    # The second view lifts "a" above the per-frame point (pooled ≈ 0.72) but not to the session's.
    second = Observation(real=_view(("a", 0.6, 0.8)), yaw=45.0, moved_deg=-15.0)
    state, decision = policy.step(state, second)
    assert 0.6 < decision.confidence < 0.9 and decision.min_confidence == 0.9
    assert not decision.recognized and not decision.done
    # A view that settles it names "a" against the session's point.
    third = Observation(real=_view(("a", 0.3, 0.999)), yaw=30.0, moved_deg=-15.0)
    _, decision = policy.step(state, third)
    assert decision.done and decision.recognized and decision.confidence >= 0.9
