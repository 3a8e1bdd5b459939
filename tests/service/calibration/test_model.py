"""The open-set model (one posterior over the enrolled persons and "nobody"), its fit and the asset."""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.active import ViewScore, fuse
from service.calibration import ConfidenceModel, FaceContext, load_model
from service.calibration.fit import (
    Episode,
    EpisodeView,
    Event,
    answer_confidences,
    background_statistics,
    ece,
    fit_model,
    reliability,
)
from service.calibration.model import best_of

DIM = 8
# Impostor similarities ~ N(0.1, 0.1²) under this background: its mean points along e1, spread 0.1.
BACKGROUND = (np.eye(DIM)[0] * 0.1, np.eye(DIM) * 0.01)
FACE = FaceContext(yaw=5.0, pitch=0.0, det_score=0.95, face_size=100.0)


def _distance(similarity: np.ndarray) -> np.ndarray:
    return np.sqrt(np.maximum(0.0, 2.0 - 2.0 * np.clip(similarity, -1.0, 1.0)))


def _events(n: int, seed: int = 0, *, enrolled: int = 8, condition: str = "") -> list[Event]:
    """Genuine similarities ~ N(0.55, 0.12²), impostors ~ N(0.1, 0.1²); every third face a stranger."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        sims = rng.normal(0.1, 0.1, enrolled)
        truth = None
        if i % 3:
            sims[0] = rng.normal(0.55, 0.12)
            truth = 0
        order = np.argsort(-sims)[:5]
        listed = _distance(sims[order])
        index = None if truth is None else (int(np.flatnonzero(order == 0)[0]) if 0 in order else None)
        out.append(
            Event(tuple(float(d) for d in listed), FACE, index, condition=condition, enrolled=enrolled)
        )
    return out


@pytest.fixture(scope="module")
def fitted() -> ConfidenceModel:
    events = _events(3000) + _events(3000, seed=5, enrolled=64)
    return fit_model(events, background=BACKGROUND, version="test")


def test_fit_is_calibrated_and_meets_its_far_on_fresh_data(fitted: ConfidenceModel) -> None:
    fresh = _events(3000, seed=1)
    conf, right = answer_confidences(fitted, fresh)
    assert ece(conf, right) < 0.05
    assert sum(c for *_, c in reliability(conf, right)) == len(conf)
    tau = fitted.min_confidence(0.02)
    strangers = np.array([e.truth is None and all(True for _ in e.distances) for e in fresh]) & np.array(
        [i % 3 == 0 for i in range(len(fresh))]
    )
    assert (conf[strangers] >= tau).mean() <= 0.04
    assert (conf[~strangers & right] >= tau).mean() > 0.8


@settings(max_examples=200, deadline=None)
@given(
    sims=st.lists(st.floats(-0.3, 1.0), min_size=1, max_size=8),
    enrolled=st.integers(1, 100_000),
    samples=st.integers(1, 50),
    cohort=st.tuples(st.floats(-0.2, 0.6), st.floats(0.0, 0.2), st.integers(0, 5000)),
)
def test_the_posterior_never_exceeds_one(
    fitted: ConfidenceModel,
    sims: list[float],
    enrolled: int,
    samples: int,
    cohort: tuple[float, float, int],
) -> None:
    """For any gallery the candidates' confidences plus P(nobody) sum to 1 (never more)."""
    distances = sorted(float(d) for d in _distance(np.asarray(sims)))
    ctx = FaceContext(yaw=0.0, pitch=0.0, det_score=0.9, face_size=80.0, gallery_cohort=cohort)
    conf, nobody = fitted.posterior(distances, ctx, enrolled=enrolled, samples=[samples] * len(distances))
    assert all(0.0 <= c <= 1.0 for c in conf) and 0.0 <= nobody <= 1.0
    assert sum(conf) + nobody <= 1.0 + 1e-6
    assert sum(conf) + nobody == pytest.approx(1.0, abs=1e-6)


def test_the_same_photo_under_two_names_names_nobody(fitted: ConfidenceModel) -> None:
    cut = fitted.min_confidence(0.01)
    alone = fitted.confidences([0.5], FACE, enrolled=8)[0]
    assert alone >= cut  # one person that close is named ...
    twice = fitted.confidences([0.5, 0.5], FACE, enrolled=8)
    assert twice[0] == pytest.approx(twice[1]) and twice[0] < 0.5 < cut  # ... two split the mass
    near = fitted.confidences([0.5, 0.504], FACE, enrolled=8)  # two photos of one person, two names
    assert near[0] < cut and sum(near) <= 1.0


def test_a_larger_gallery_asks_for_more_evidence(fitted: ConfidenceModel) -> None:
    small = fitted.confidences([0.9, 1.3], FACE, enrolled=8)[0]
    large = fitted.confidences([0.9, 1.3], FACE, enrolled=1000)[0]
    assert large < small


def test_more_samples_and_a_crowded_cohort_weaken_the_evidence(fitted: ConfidenceModel) -> None:
    once, nine = (float(fitted.evidence([0.9], FACE, [n])[0]) for n in (1, 9))
    assert nine < once  # the nearest of nine impostor photos reaches further than one
    crowded = FaceContext(yaw=0.0, pitch=0.0, det_score=0.9, face_size=80.0, gallery_cohort=(0.35, 0.01, 100))
    assert float(fitted.evidence([0.9], crowded)[0]) < once  # every face looks alike here
    assert best_of(2.0, 1) == 2.0
    assert best_of(3.0, 9) < 3.0 and best_of(8.0, 9) < 8.0  # also far in the tail, where names are given
    assert best_of(-1.0, 2) < -1.0 + 1e-9


def test_background_statistics_weigh_each_person_once() -> None:
    x = np.array([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    mean, cov = background_statistics(x, ["a", "a", "a", "b"])
    assert mean == pytest.approx([0.5, 0.5]) and cov == pytest.approx(cov.T)


def test_the_asset_round_trips_and_bad_ones_are_refused(fitted: ConfidenceModel) -> None:
    assert ConfidenceModel.from_dict(fitted.to_dict()) == fitted
    good = fitted.to_dict()
    with pytest.raises(ValueError):
        ConfidenceModel.from_dict({**good, "format": 2})
    with pytest.raises(ValueError):
        ConfidenceModel.from_dict({**good, "weights": good["weights"][:1]})
    with pytest.raises(ValueError):
        fitted.min_confidence(0.0)


def test_shipped_asset_is_sane() -> None:
    model = load_model()
    assert model.version and "Pointing'04 series 1" in model.fitted_on and "LFW" in model.fitted_on
    near, far = model.confidences([0.5, 1.35], FACE, enrolled=8)
    assert near > 0.9 > 0.05 > far
    assert model.min_confidence(0.001) >= model.min_confidence(0.01) >= model.min_confidence(0.1)
    for target in (0.001, 0.01, 0.1):
        assert model.session_min_confidence(target) >= model.min_confidence(target)


def _with(good: dict[str, Any], key: str, edit: Callable[[Any], None]) -> dict[str, Any]:
    data = copy.deepcopy(good)
    edit(data[key])
    return data


def _set(index: int, value: float, col: int | None = None) -> Callable[[Any], None]:
    def edit(table: Any) -> None:
        if col is None:
            table[index] = value
        else:
            table[index][col] = value

    return edit


BAD_ASSETS = {
    # A model with bad values used to load: NaN answered 500 on every request, a cut of -1 named strangers.
    "nan-weight": lambda good: json.dumps(_with(good, "weights", _set(0, math.nan))),
    "inf-weight": lambda good: json.dumps(_with(good, "weights", _set(-1, math.inf))),
    "nan-background": lambda good: json.dumps(_with(good, "background_mean", _set(0, math.nan))),
    "asymmetric-cov": lambda good: json.dumps(_with(good, "background_cov", _set(0, 0.5, col=1))),
    "negative-far-confidence": lambda good: json.dumps(
        _with(_with(good, "far_table", _set(-1, -1.0, col=1)), "session_table", _set(-1, -1.0, col=1))
    ),
    "confidence-above-one": lambda good: json.dumps(
        _with(_with(good, "far_table", _set(0, 1.5, col=1)), "session_table", _set(0, 1.5, col=1))
    ),
    "rising-session-table": lambda good: json.dumps(_with(good, "session_table", _set(-1, 0.99999, col=1))),
    "truncated-json": lambda good: json.dumps(good)[:100],
    "list": lambda good: "[]",
    "string": lambda good: '"x"',
}


@pytest.mark.parametrize("asset", BAD_ASSETS.values(), ids=BAD_ASSETS.keys())
def test_a_bad_model_file_is_refused_naming_the_file(
    asset: Callable[[dict[str, Any]], str], tmp_path: Path
) -> None:
    path = tmp_path / "model.json"
    path.write_text(asset(load_model().to_dict()), encoding="utf-8")
    with pytest.raises(ValueError, match="confidence model") as refused:
        load_model(path)
    assert str(path) in str(refused.value)


def _view(model: ConfidenceModel, a: float, b: float) -> ViewScore:
    return ViewScore.from_distances(
        [("a", "a", a), ("b", "b", b)], threshold=2.0, confidences=model.confidences([a, b], FACE, enrolled=8)
    )


def test_one_view_pools_to_itself_and_a_tie_stays_split(fitted: ConfidenceModel) -> None:
    prior = fitted.person_prior(8)
    view = _view(fitted, 0.9, 1.3)
    pooled = fuse([view], "evidence", evidence_weight=fitted.evidence_weight, prior=prior)
    assert pooled is not None and pooled.confidence == pytest.approx(view.candidates[0].confidence)
    tie = _view(fitted, 0.6, 0.6)
    pooled = fuse([tie, tie], "evidence", evidence_weight=fitted.evidence_weight, prior=prior)
    assert pooled is not None and pooled.confidence < 0.5
    assert sum(c.confidence for c in pooled.ranking) <= 1.0 + 1e-9


def test_session_cut_keeps_moving_sessions_within_the_far(fitted: ConfidenceModel) -> None:
    far = 0.01
    cut = fitted.min_confidence(far)
    assert fitted.session_min_confidence(far) == cut  # no episodes: the per-frame table
    # Strangers whose first view is undecided and whose later views look like "a": pooled past the cut.
    first = next(
        float(d)
        for d in np.linspace(0.8, 1.3, 501)
        if fitted.confidences([d, 1.35], FACE, enrolled=8)[0] < cut / 2
    )
    strangers = [
        Episode(
            tuple(EpisodeView((("a", a), ("b", 1.35)), FACE) for a in (first, 0.62, 0.6)), None, enrolled=8
        )
        for _ in range(5)
    ]
    pooled = fuse(
        [_view(fitted, a, 1.35) for a in (first, 0.62, 0.6)],
        "evidence",
        evidence_weight=fitted.evidence_weight,
        prior=fitted.person_prior(8),
    )
    assert pooled is not None and pooled.confidence >= cut  # the guard is needed here
    refit = fit_model(
        _events(3000) + _events(3000, seed=5, enrolled=64),
        background=BACKGROUND,
        version="t",
        episodes=strangers,
    )
    assert refit.min_confidence(far) == cut
    assert refit.session_min_confidence(far) > pooled.confidence
