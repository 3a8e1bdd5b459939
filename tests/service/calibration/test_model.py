"""The confidence model, its fit and the shipped asset."""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service.active import ViewScore, fuse
from service.calibration import ConfidenceModel, FaceContext, load_model
from service.calibration.fit import (
    Episode,
    EpisodeView,
    Event,
    answer_confidences,
    ece,
    fit_model,
    reliability,
)
from service.calibration.model import features

FRONTAL = FaceContext(yaw=5.0, pitch=0.0, det_score=0.95, face_size=100.0)
PROFILE = FaceContext(yaw=70.0, pitch=0.0, det_score=0.85, face_size=80.0)


def _events(n: int, seed: int = 0) -> list[Event]:
    """Genuine faces are nearer the right person the more frontal they are; strangers list nobody right."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        ctx = FRONTAL if i % 2 else PROFILE
        spread = 0.15 if ctx is FRONTAL else 0.3
        if i % 3 == 0:  # a stranger
            d = np.sort(rng.normal(1.25, 0.12, 5).clip(0.3, 2.0))
            out.append(Event(tuple(float(v) for v in d), ctx, None))
        else:
            true = float(np.clip(rng.normal(0.75, spread), 0.1, 1.9))
            others = rng.normal(1.25, 0.12, 4).clip(0.3, 2.0)
            d = np.sort(np.concatenate([[true], others]))
            out.append(Event(tuple(float(v) for v in d), ctx, int(np.searchsorted(d, true))))
    return out


def test_features_margin_and_clipping() -> None:
    x = features([0.5, 0.9, 1.6], FRONTAL)
    assert x.shape == (3, 8)
    assert x[0, 1] == pytest.approx(0.4) and x[1, 1] == pytest.approx(-0.4) and x[2, 1] == -0.5
    assert features([0.5], FRONTAL)[0, 1] == 0.5  # a lone person gets the cap
    assert features([], FRONTAL).shape == (0, 8)
    assert x[1, 6] == pytest.approx(0.81) and x[0, 7] == pytest.approx(x[0, 3] ** 2)


def test_shipped_asset_is_sane() -> None:
    model = load_model()
    assert model.version and model.fitted_on.startswith("Pointing'04 series 1")
    # Nearer is more likely right; the same distance is less telling in profile with a smaller margin.
    near, far = model.confidences([0.5, 1.3], FRONTAL)
    assert near > 0.9 > 0.05 > far
    assert model.confidences([1.0, 1.3], FRONTAL)[0] > model.confidences([1.0, 1.05], FRONTAL)[0]
    # A lower target FAR asks for more confidence.
    assert model.min_confidence(0.001) >= model.min_confidence(0.01) >= model.min_confidence(0.1)
    # A pooled session answer is never named on less than a single frame is.
    for far in (0.001, 0.01, 0.1):
        assert model.session_min_confidence(far) >= model.min_confidence(far)
    assert ConfidenceModel.from_dict(model.to_dict()) == model


def test_fit_is_calibrated_and_meets_its_far_on_fresh_data() -> None:
    model = fit_model(_events(3000), version="test", yaw_edges=(40.0,))
    fresh = _events(3000, seed=1)
    conf, right = answer_confidences(model, fresh)
    assert ece(conf, right) < 0.05
    assert sum(c for *_, c in reliability(conf, right)) == len(conf)
    tau = model.min_confidence(0.02)
    strangers = np.array([e.truth is None for e in fresh])
    assert (conf[strangers] >= tau).mean() <= 0.03
    assert (conf[~strangers & right] >= tau).mean() > 0.5


def test_fit_needs_both_labels_per_bin_unless_a_fallback_is_given() -> None:
    frontal_only = [e for e in _events(600) if e.ctx is FRONTAL]
    with pytest.raises(ValueError, match="yaw bin"):
        fit_model(frontal_only, version="x", yaw_edges=(40.0,))
    shipped = load_model()
    refit = fit_model(frontal_only, version="x", fallback=shipped, yaw_edges=shipped.yaw_edges)
    assert refit.weights[-1] == shipped.weights[-1] and refit.weights[0] != shipped.weights[0]


def test_bad_models_are_refused() -> None:
    good = load_model().to_dict()
    with pytest.raises(ValueError):
        ConfidenceModel.from_dict({**good, "format": 99})
    with pytest.raises(ValueError):
        ConfidenceModel.from_dict({**good, "weights": good["weights"][:1]})
    with pytest.raises(ValueError):
        load_model().min_confidence(0.0)


def _with(good: dict[str, Any], key: str, edit: Callable[[Any], None]) -> dict[str, Any]:
    data = copy.deepcopy(good)
    edit(data[key])
    return data


def _set(row: int, col: int, value: float) -> Callable[[Any], None]:
    def edit(table: Any) -> None:
        table[row][col] = value

    return edit


BAD_ASSETS = {
    # A model with bad values used to load: NaN answered 500 on every request, a cut of -1 named strangers.
    "nan-weight": lambda good: json.dumps(_with(good, "weights", _set(0, 0, math.nan))),
    "inf-weight": lambda good: json.dumps(_with(good, "weights", _set(1, 8, math.inf))),
    "negative-far-confidence": lambda good: json.dumps(
        _with(_with(good, "far_table", _set(-1, 1, -1.0)), "session_table", _set(-1, 1, -1.0))
    ),
    "confidence-above-one": lambda good: json.dumps(
        _with(_with(good, "far_table", _set(0, 1, 1.5)), "session_table", _set(0, 1, 1.5))
    ),
    "rising-session-table": lambda good: json.dumps(_with(good, "session_table", _set(-1, 1, 0.99999))),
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


def _episode(identity: str | None, *views: tuple[float, float]) -> Episode:
    """Views listing persons "a" and "b" at these distances (frontal faces)."""
    return Episode(tuple(EpisodeView((("a", a), ("b", b)), FRONTAL) for a, b in views), identity)


def test_session_cut_rises_above_every_false_pooled_answer() -> None:
    events = _events(3000)
    plain = fit_model(events, version="t", yaw_edges=(40.0,))
    far = 0.01
    cut = plain.min_confidence(far)
    assert plain.session_min_confidence(far) == cut  # no episodes: the per-frame table
    # A stranger whose first view is undecided (well below the cut at every FAR near 1 %) and whose
    # second looks like "a" until pooled past the cut.
    first = next(d for d in np.linspace(0.6, 1.2, 601) if plain.confidences([d, 1.3], FRONTAL)[0] < cut / 2)
    stranger = _episode(None, (float(first), 1.3), (0.55, 1.3))
    right = _episode("a", (float(first), 1.3), (0.5, 1.3))
    fitted = fit_model(events, version="t", yaw_edges=(40.0,), episodes=[stranger, right])
    assert fitted.min_confidence(far) == cut and fitted.weights == plain.weights
    pooled = fuse(
        [
            ViewScore.from_distances(
                [("a", "a", d), ("b", "b", 1.3)],
                threshold=2.0,
                confidences=fitted.confidences([d, 1.3], FRONTAL),
            )
            for d in (float(first), 0.55)
        ],
        "evidence",
        evidence_weight=fitted.evidence_weight,
        prior=fitted.prior,
    )
    assert pooled is not None and pooled.confidence >= cut  # the guard is needed here
    assert fitted.session_min_confidence(far) > pooled.confidence
    # A right answer never raises it: with only the genuine episode it stays at the per-frame cut.
    assert (
        fit_model(events, version="t", yaw_edges=(40.0,), episodes=[right]).session_min_confidence(far) == cut
    )
