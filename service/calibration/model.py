"""The calibrated confidence model: P(the named person is right | what the service saw).

For one face and one enrolled person the model reads eight numbers (:func:`features`):

* ``distance``: L2 distance between the face's unit embedding and the person's nearest sample;
* ``margin``: distance to the nearest OTHER listed person minus ``distance`` (clipped to ±0.5; +0.5
  when no other person is listed): positive for the nearest person, negative for the runners-up;
* ``det_score``: the detector's score of the face;
* ``size``: log2 of the face box side (√(w·h)) over 64 px, clipped to [-3, 3];
* ``pitch`` and ``yaw``: the estimated |pitch| and |yaw| over 90°;
* ``distance_sq`` and ``size_sq``: the squares of ``distance`` and ``size``. Odds do not fall linearly
  with distance, and size is U-shaped: very small faces (far away) and very large ones (a tight crop
  upscaled to fill the frame) are both less reliable than a face of ordinary size. Without them the
  2×-upscaled 100 px crops were over-confident (ECE 0.063 on series 2).

It is a logistic regression per bin of estimated |yaw| (``yaw_edges``, default 20° and 40°: the pose
estimator saturates near ±52°, so finer profile bins would not separate anything): the weights of the
face's bin give the log-odds that the person is the face's identity. The fit
(:mod:`service.calibration.fit`) uses labelled events in which a person is wrong either because the face
is someone else enrolled or because it is a stranger, so a low confidence means "probably not this
person, maybe nobody we know".

The open-set operating point comes from a target false-accept rate: ``far_table`` holds, for a grid of
FARs, the confidence above which that share of the training faces that should NOT be named (strangers,
and enrolled people whose nearest person is someone else) would still be named. See
:meth:`ConfidenceModel.min_confidence`. A session that has pooled more than one view is named against
``session_table`` instead (:meth:`ConfidenceModel.session_min_confidence`, never below the per-frame
point): pooling lets a stranger's later, more frontal view lift an undecided first view, so the cut
for pooled answers is fitted on virtual-robot episodes (see :mod:`service.calibration.fit`).

Usage::

    model = load_model()                         # the shipped asset
    ctx = FaceContext(yaw=32.0, pitch=-4.0, det_score=0.93, face_size=88.0)
    model.confidences([0.71, 1.02, 1.10], ctx)    # one probability per listed person, nearest first
    model.min_confidence(0.01)                   # the operating point for FAR 1 %
    model.session_min_confidence(0.01)           # ... for a session's answer pooled over views
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "DEFAULT_ASSET",
    "FEATURE_NAMES",
    "MARGIN_CAP",
    "MODEL_FORMAT",
    "ConfidenceModel",
    "FaceContext",
    "features",
    "load_model",
]

#: The shipped, versioned model (refit with ``activeface calibrate DIR`` or ``bench/fit_confidence.py``).
DEFAULT_ASSET = Path(__file__).resolve().parent / "assets" / "confidence.json"
#: Bump when the asset layout or the meaning of a feature changes.
MODEL_FORMAT = 2
FEATURE_NAMES: tuple[str, ...] = (
    "distance",
    "margin",
    "det_score",
    "size",
    "pitch",
    "yaw",
    "distance_sq",
    "size_sq",
)
#: Margins beyond this carry no more information (and a lone enrolled person gets exactly this).
MARGIN_CAP = 0.5
_SIZE_REF_PX = 64.0
# Probabilities are kept inside (ε, 1 - ε) so log-odds stay finite when views are pooled.
_EPS = 1e-6


@dataclass(frozen=True, slots=True)
class FaceContext:
    """What the service knows about a face besides its embedding.

    Attributes:
        yaw, pitch: estimated head pose in degrees (sign ignored).
        det_score: the detector's score of the face (for a synthesized view: its source face's).
        face_size: the face box side in pixels, √(w·h).
    """

    yaw: float
    pitch: float
    det_score: float
    face_size: float

    def __post_init__(self) -> None:
        for name in ("yaw", "pitch", "det_score", "face_size"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)!r}")


def features(distances: Sequence[float], ctx: FaceContext) -> np.ndarray:
    """One row of :data:`FEATURE_NAMES` per listed person (``distances`` nearest first)."""
    d = np.asarray(distances, dtype=np.float64)
    n = len(d)
    out = np.zeros((n, len(FEATURE_NAMES)), dtype=np.float64)
    if n == 0:
        return out
    order = np.sort(d)
    nearest, second = order[0], (order[1] if n > 1 else math.inf)
    # Nearest OTHER person of each row: the overall nearest, or the second for the nearest itself.
    other = np.where(d <= nearest, second, nearest)
    margin = np.clip(other - d, -MARGIN_CAP, MARGIN_CAP)
    size = float(np.clip(math.log2(max(ctx.face_size, 1.0) / _SIZE_REF_PX), -3.0, 3.0))
    out[:, 0] = d
    out[:, 1] = margin
    out[:, 2] = min(1.0, max(0.0, ctx.det_score))
    out[:, 3] = size
    out[:, 4] = min(abs(ctx.pitch), 90.0) / 90.0
    out[:, 5] = min(abs(ctx.yaw), 90.0) / 90.0
    out[:, 6] = d * d
    out[:, 7] = size * size
    return out


@dataclass(frozen=True, slots=True, kw_only=True)
class ConfidenceModel:
    """A fitted model (see the module docstring). Build with :func:`load_model` or the fit.

    Attributes:
        yaw_edges: bin edges of estimated |yaw| in degrees (k edges → k + 1 bins).
        weights: per bin, one weight per feature of :data:`FEATURE_NAMES` then the bias.
        far_table: ``(far, min_confidence)`` pairs, FAR increasing, confidence decreasing.
        session_table: the same for a session's answer pooled over two or more views (same FARs;
            each entry at least ``far_table``'s).
        evidence_weight: α, how much each further view's log-likelihood ratio counts when a session
            pools its views (1 = independent views; 0.5 by choice, not fitted, because views of one
            face correlate).
        prior: the share of events in which a listed person is right in the fit data (the base rate a
            likelihood ratio is taken against).
        version: free text naming the fit (data, date); reported by ``/v1/health`` callers and docs.
        fitted_on: short description of the data.
    """

    yaw_edges: tuple[float, ...]
    weights: tuple[tuple[float, ...], ...]
    far_table: tuple[tuple[float, float], ...]
    session_table: tuple[tuple[float, float], ...]
    evidence_weight: float
    prior: float
    version: str
    fitted_on: str = ""

    def __post_init__(self) -> None:
        # A NaN weight or an out-of-range table would load and then fail or mislead every request
        # (NaN confidences answer 500; a cut of -1 names strangers), so the model refuses them here.
        numbers = [*self.yaw_edges, *(v for w in self.weights for v in w)]
        numbers += [v for table in (self.far_table, self.session_table) for pair in table for v in pair]
        if not all(math.isfinite(v) for v in numbers):
            raise ValueError("yaw_edges, weights and the tables must be finite numbers")
        if len(self.weights) != len(self.yaw_edges) + 1:
            raise ValueError("weights need one row per yaw bin (len(yaw_edges) + 1)")
        if any(len(w) != len(FEATURE_NAMES) + 1 for w in self.weights):
            raise ValueError(f"each weight row needs {len(FEATURE_NAMES) + 1} numbers")
        if list(self.yaw_edges) != sorted(self.yaw_edges):
            raise ValueError("yaw_edges must increase")
        if not self.far_table:
            raise ValueError("far_table is empty")
        fars = [f for f, _ in self.far_table]
        if fars != sorted(fars) or not all(0.0 < f < 1.0 for f in fars):
            raise ValueError("far_table FARs must increase within (0, 1)")
        if [f for f, _ in self.session_table] != fars:
            raise ValueError("session_table must hold far_table's FARs")
        for name, table in (("far_table", self.far_table), ("session_table", self.session_table)):
            confidences = [c for _, c in table]
            if not all(0.0 <= c <= 1.0 for c in confidences):
                raise ValueError(f"{name} confidences must be within [0, 1]")
            if confidences != sorted(confidences, reverse=True):
                raise ValueError(f"{name} confidences must not increase with the FAR")
        if any(s < c for (_, c), (_, s) in zip(self.far_table, self.session_table, strict=True)):
            raise ValueError("session_table confidences must be at least far_table's")
        if not 0.0 < self.evidence_weight <= 1.0:
            raise ValueError(f"evidence_weight must be in (0, 1], got {self.evidence_weight!r}")
        if not 0.0 < self.prior < 1.0:
            raise ValueError(f"prior must be in (0, 1), got {self.prior!r}")

    # -- scoring -----------------------------------------------------------------------------------

    def bin_of(self, yaw: float) -> int:
        return int(np.searchsorted(np.asarray(self.yaw_edges), abs(yaw), side="right"))

    def logits(self, distances: Sequence[float], ctx: FaceContext) -> np.ndarray:
        """Log-odds per listed person (see :meth:`confidences`)."""
        x = features(distances, ctx)
        w = np.asarray(self.weights[self.bin_of(ctx.yaw)], dtype=np.float64)
        return np.asarray(x @ w[:-1] + w[-1], dtype=np.float64)

    def confidences(self, distances: Sequence[float], ctx: FaceContext) -> list[float]:
        """P(person i is this face's identity) for each listed person's distance (nearest first)."""
        z = self.logits(distances, ctx)
        p = 1.0 / (1.0 + np.exp(-np.clip(z, -30.0, 30.0)))
        return [float(v) for v in np.clip(p, _EPS, 1.0 - _EPS)]

    # -- operating point -----------------------------------------------------------------------------

    def min_confidence(self, target_far: float) -> float:
        """The confidence at or above which a face is named, for a target false-accept rate.

        Interpolated in log FAR between the table's points; a target outside the table takes its end.

        >>> table = ((0.001, 0.99), (0.1, 0.5))
        >>> m = ConfidenceModel(yaw_edges=(), weights=((0.0,) * 9,), far_table=table,
        ...     session_table=table, evidence_weight=0.5, prior=0.2, version="t")
        >>> round(m.min_confidence(0.01), 3)
        0.745
        """
        return _interpolate(self.far_table, target_far)

    def session_min_confidence(self, target_far: float) -> float:
        """The operating point for a session's answer pooled over two or more views (see the module
        docstring); never below :meth:`min_confidence` for the same target."""
        return max(self.min_confidence(target_far), _interpolate(self.session_table, target_far))

    # -- persistence -------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": MODEL_FORMAT,
            "version": self.version,
            "fitted_on": self.fitted_on,
            "features": list(FEATURE_NAMES),
            "yaw_edges": list(self.yaw_edges),
            "weights": [list(w) for w in self.weights],
            "far_table": [list(p) for p in self.far_table],
            "session_table": [list(p) for p in self.session_table],
            "evidence_weight": self.evidence_weight,
            "prior": self.prior,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ConfidenceModel:
        if not isinstance(data, Mapping):
            raise ValueError(f"a confidence model is a JSON object, not a {type(data).__name__}")
        if data.get("format") != MODEL_FORMAT:
            raise ValueError(f"confidence model format {data.get('format')!r} is not {MODEL_FORMAT}")
        if list(data.get("features", ())) != list(FEATURE_NAMES):
            raise ValueError(f"confidence model features {data.get('features')!r} are not {FEATURE_NAMES}")
        try:
            return cls(
                yaw_edges=tuple(float(v) for v in data["yaw_edges"]),
                weights=tuple(tuple(float(v) for v in row) for row in data["weights"]),
                far_table=tuple((float(f), float(c)) for f, c in data["far_table"]),
                session_table=tuple((float(f), float(c)) for f, c in data["session_table"]),
                evidence_weight=float(data["evidence_weight"]),
                prior=float(data["prior"]),
                version=str(data["version"]),
                fitted_on=str(data.get("fitted_on", "")),
            )
        except (KeyError, TypeError) as exc:
            raise ValueError(f"malformed confidence model: {exc!r}") from exc

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=1) + "\n", encoding="utf-8")


def _interpolate(table: Sequence[tuple[float, float]], target_far: float) -> float:
    """A table's confidence at ``target_far``, interpolated in log FAR (ends beyond the table)."""
    if not 0.0 < target_far < 1.0:
        raise ValueError(f"target FAR must be in (0, 1), got {target_far!r}")
    fars = np.log([f for f, _ in table])
    confs = np.asarray([c for _, c in table])
    return float(np.interp(math.log(target_far), fars, confs))


def load_model(path: Path | None = None) -> ConfidenceModel:
    """Load a model asset (default: the shipped :data:`DEFAULT_ASSET`).

    ``ValueError`` naming the file for one that is not valid JSON or not a valid model (the service then
    refuses to start: it cannot answer a recognition without one)."""
    source = path or DEFAULT_ASSET
    text = source.read_text(encoding="utf-8")
    try:
        return ConfidenceModel.from_dict(json.loads(text))
    except ValueError as exc:  # json.JSONDecodeError is one
        raise ValueError(f"confidence model {source} is unusable: {exc}") from exc
