"""The open-set model: one posterior over "which enrolled person is this face, or nobody".

For one face the service knows the distances to its nearest enrolled persons (nearest sample of each)
and their sample counts, the face's :class:`FaceContext` (its embedding and its cohort among the
enrolled faces; pose, detector score, face size, the embedding's raw norm) and how many persons are
enrolled (N). The model turns that into

* per listed person i an **evidence** ``llr_i = log p(d_i | face is i) / p(d_i | face is someone else)``
  (:meth:`ConfidenceModel.evidence`), and
* a **posterior** (:meth:`ConfidenceModel.posterior`): with a prior π that the face is enrolled at all,
  spread evenly over the N enrolled persons,

      P(i | face) = LR_i / (S + Σ_j LR_j),    P(nobody | face) = S / (S + Σ_j LR_j),    S = N·(1 − π)/π

  (sums over the listed persons; the persons not listed are further away than every listed one and
  carry almost no mass). The confidences of all persons plus P(nobody) sum to 1, so two enrolled persons
  that match a face equally well split its mass and neither is named; and the stranger term grows with
  the gallery, because the more people are enrolled, the likelier one of them resembles a stranger.

The evidence is a logistic function of one per-query statistic meant to transfer between cameras and
populations (fitted on one dataset, checked on another: ``docs/results/open-set.md``), ``z`` and ``z²``:
the face's cosine similarity to the person **normalised against a cohort**, the face's own similarities
to impostors. The cohort is the background population's (its mean embedding and covariance,
:attr:`ConfidenceModel.background_mean` / ``…_cov``: statistics, no face template; ``mean = q·m``,
``var = qᵀ C q``) pulled towards the deployment's own (``FaceContext.gallery_cohort``: a random sample
of the enrolled faces, the nearest person's left out) the more persons stand behind it. An image
condition that makes every face look alike (greyscale, a tight low-resolution crop) raises all of a
face's similarities, and the cohort absorbs it; a studio whose people all look alike to the recogniser
raises the deployment's cohort. A person's similarity is that of its nearest sample, the largest of n,
so its z is read as the best of n draws (:func:`best_of`): an impostor enrolled nine times reaches
further into the tail than one enrolled once.

Pose, face size, detector score and the embedding's raw norm (a face-quality estimate) carry information
on one dataset (genuine similarities halve between the highest and lowest quartile of norms on
Pointing'04) but, as extra terms, they made the model worse on the dataset left out of the fit: they
mostly tell the datasets apart (docs/results/open-set.md). They stay in :class:`FaceContext`, the
record of what the service knows about a face, and the model does not read them.

The operating point comes from the target false-accept rate: ``far_table`` holds, for a grid of FARs,
the posterior above which that share of the fit data's faces that should not be named (strangers, and
enrolled faces whose nearest person is someone else) would still be named, under every image condition
and gallery size of the fit data. ``session_table``: the same for an answer pooled over two or more
views (fitted on virtual-robot episodes, :mod:`service.calibration.fit`).

Usage::

    model = load_model()                                            # the shipped asset
    ctx = FaceContext(yaw=32.0, pitch=-4.0, det_score=0.93, face_size=88.0, quality=9.5,
                      embedding=unit_vector)
    confidences, nobody = model.posterior([0.71, 1.02, 1.10], ctx, enrolled=40)
    model.min_confidence(0.01)                                      # the operating point for FAR 1 %
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from statistics import NormalDist
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = [
    "DEFAULT_ASSET",
    "FEATURE_NAMES",
    "MODEL_FORMAT",
    "ConfidenceModel",
    "FaceContext",
    "ModelError",
    "best_of",
    "features",
    "load_model",
]

#: The shipped, versioned model (refit with ``activeface calibrate DIR`` or ``bench/fit_confidence.py``).
DEFAULT_ASSET = Path(__file__).resolve().parent / "assets" / "confidence.json"
#: Bump when the asset layout or the meaning of a feature changes.
MODEL_FORMAT = 3
FEATURE_NAMES: tuple[str, ...] = ("z", "z_sq")
#: How many enrolled persons' worth of evidence the background cohort counts as (a gallery of this many
#: persons weighs as much as the background).
COHORT_PRIOR_PERSONS = 8.0
# Probabilities are kept inside (ε, 1 - ε) so log-odds stay finite when views are pooled.
_EPS = 1e-9
_LLR_CAP = 40.0


class ModelError(ValueError):
    """A confidence model asset that cannot be used; the message names the file."""


@dataclass(frozen=True, slots=True)
class FaceContext:
    """What the service knows about a face besides its distances to enrolled persons (the model reads
    ``embedding`` and ``gallery_cohort``; see the module docstring for why not the rest).

    Attributes:
        yaw, pitch: estimated head pose in degrees (sign ignored).
        det_score: the detector's score of the face (for a synthesized view: its source face's).
        face_size: the face box side in pixels, √(w·h).
        quality: the embedding's L2 norm before normalisation (a face-quality estimate); 0 = unknown.
        embedding: the face's unit embedding, for the cohort statistics; None = the background's
            average cohort (callers that only have distances).
        gallery_cohort: ``(mean, variance, persons)`` of the face's cosine similarities to a sample
            of the enrolled faces, the nearest person's excluded (the deployment's own impostors);
            None = none known. Blended with the background's by the number of persons behind it.
    """

    yaw: float
    pitch: float
    det_score: float
    face_size: float
    quality: float = 0.0
    embedding: npt.NDArray[np.float32] | None = field(default=None, compare=False, repr=False)
    gallery_cohort: tuple[float, float, int] | None = None

    def __post_init__(self) -> None:
        for name in ("yaw", "pitch", "det_score", "face_size", "quality"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)!r}")
        if self.quality < 0:
            raise ValueError(f"quality must be >= 0, got {self.quality!r}")


_NORMAL = NormalDist()


def best_of(z: float, n: int) -> float:
    """The z of a similarity as the best of ``n`` samples: the normal quantile with the same upper tail
    as the largest of n independent draws, ``Φ⁻¹(Φ(z)ⁿ)`` (z itself for n = 1).

    A person's similarity is that of its nearest sample: an impostor enrolled nine times is about nine
    times as likely to reach a high similarity as one enrolled once, so the same similarity is weaker
    evidence for it.
    """
    if n <= 1:
        return z
    upper = 0.5 * math.erfc(z / math.sqrt(2.0))  # P(one draw > z), accurate far into the tail
    tail = -math.expm1(min(int(n), 1_000_000) * math.log1p(-min(upper, 1.0 - 1e-16)))
    return -_NORMAL.inv_cdf(min(max(tail, 1e-300), 1.0 - 1e-16))


def features(
    similarities: Sequence[float] | np.ndarray,
    ctx: FaceContext,
    cohort: tuple[float, float],
    samples: Sequence[int] | None = None,
) -> np.ndarray:
    """One row of :data:`FEATURE_NAMES` per listed person, given its cosine similarities, the face's
    cohort ``(mean, std)`` of similarities to an impostor face, and each person's sample count (None:
    one each)."""
    s = np.asarray(similarities, dtype=np.float64)
    out = np.zeros((len(s), len(FEATURE_NAMES)), dtype=np.float64)
    if len(s) == 0:
        return out
    mean, std = cohort
    std = max(std, 1e-3)
    counts = [1] * len(s) if samples is None else list(samples)
    if len(counts) != len(s):
        raise ValueError("one sample count per listed person")
    z = np.asarray([best_of(float(v), n) for v, n in zip((s - mean) / std, counts, strict=True)])
    out[:, 0] = z
    out[:, 1] = z * z
    return out


def _similarity(distances: Sequence[float]) -> np.ndarray:
    d = np.asarray(distances, dtype=np.float64)
    return 1.0 - d * d / 2.0


@dataclass(frozen=True, slots=True, kw_only=True)
class ConfidenceModel:
    """A fitted model (see the module docstring). Build with :func:`load_model` or the fit.

    Attributes:
        weights: one weight per feature of :data:`FEATURE_NAMES`, then the bias: the evidence (log
            likelihood ratio) of a listed person.
        background_mean, background_cov: mean unit embedding and covariance of the background
            population (the cohort; statistics only).
        far_table: ``(far, min_confidence)`` pairs, FAR increasing, confidence not increasing.
        session_table: the same for a session's answer pooled over two or more views (same FARs;
            each entry at least ``far_table``'s).
        evidence_weight: α, how much each further view's evidence counts when a session pools its
            views (1 = independent views; 0.5 by choice, not fitted, because views of one face
            correlate).
        prior: π, the prior probability that a face is enrolled at all (0.5: no side favoured).
        version: free text naming the fit (data, date).
        fitted_on: short description of the data.
    """

    weights: tuple[float, ...]
    background_mean: tuple[float, ...]
    background_cov: tuple[tuple[float, ...], ...]
    far_table: tuple[tuple[float, float], ...]
    session_table: tuple[tuple[float, float], ...]
    evidence_weight: float
    prior: float
    version: str
    fitted_on: str = ""
    _mean: np.ndarray = field(init=False, repr=False, compare=False)
    _cov: np.ndarray = field(init=False, repr=False, compare=False)
    _w: np.ndarray = field(init=False, repr=False, compare=False)
    _default_cohort: tuple[float, float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if len(self.weights) != len(FEATURE_NAMES) + 1:
            raise ValueError(f"weights need {len(FEATURE_NAMES) + 1} numbers, got {len(self.weights)}")
        dim = len(self.background_mean)
        if dim == 0 or len(self.background_cov) != dim or any(len(r) != dim for r in self.background_cov):
            raise ValueError("background_cov must be a square matrix matching background_mean")
        w = np.asarray(self.weights, dtype=np.float64)
        mean = np.asarray(self.background_mean, dtype=np.float64)
        cov = np.asarray(self.background_cov, dtype=np.float64)
        for name, arr in (("weights", w), ("background_mean", mean), ("background_cov", cov)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} must be finite numbers")
        if not np.allclose(cov, cov.T, atol=1e-9) or float(np.linalg.eigvalsh(cov).min()) < -1e-9:
            raise ValueError("background_cov must be symmetric positive semi-definite")
        for name in ("far_table", "session_table"):
            table = getattr(self, name)
            if not table:
                raise ValueError(f"{name} is empty")
            fars = [f for f, _ in table]
            confs = [c for _, c in table]
            if not all(math.isfinite(v) for v in fars + confs):
                raise ValueError(f"{name} must hold finite numbers")
            if fars != sorted(fars) or len(set(fars)) != len(fars) or not all(0.0 < f < 1.0 for f in fars):
                raise ValueError(f"{name} FARs must increase strictly within (0, 1)")
            if not all(0.0 <= c <= 1.0 for c in confs):
                raise ValueError(f"{name} confidences must be in [0, 1]")
            if any(b > a for a, b in itertools.pairwise(confs)):
                raise ValueError(f"{name} confidences must not increase with the FAR")
        if [f for f, _ in self.session_table] != [f for f, _ in self.far_table]:
            raise ValueError("session_table must hold far_table's FARs")
        if any(s < c for (_, c), (_, s) in zip(self.far_table, self.session_table, strict=True)):
            raise ValueError("session_table confidences must be at least far_table's")
        if not (math.isfinite(self.evidence_weight) and 0.0 < self.evidence_weight <= 1.0):
            raise ValueError(f"evidence_weight must be in (0, 1], got {self.evidence_weight!r}")
        if not (math.isfinite(self.prior) and 0.0 < self.prior < 1.0):
            raise ValueError(f"prior must be in (0, 1), got {self.prior!r}")
        object.__setattr__(self, "_w", w)
        object.__setattr__(self, "_mean", mean)
        object.__setattr__(self, "_cov", cov)
        # A face whose embedding is unknown gets the cohort of the background's average face.
        avg = mean / max(float(np.linalg.norm(mean)), 1e-12)
        object.__setattr__(self, "_default_cohort", self._cohort_of(avg))

    # -- scoring -----------------------------------------------------------------------------------

    @property
    def dim(self) -> int:
        return len(self.background_mean)

    def _cohort_of(self, q: np.ndarray) -> tuple[float, float]:
        mean = float(q @ self._mean)
        var = float(q @ self._cov @ q)
        return mean, math.sqrt(max(var, 1e-8))

    def cohort(self, ctx: FaceContext) -> tuple[float, float]:
        """Mean and spread of the similarity of this face to an impostor: the background's, pulled
        towards the gallery's own (``ctx.gallery_cohort``) the more persons stand behind it."""
        if ctx.embedding is None:
            mean, std = self._default_cohort
        else:
            q = np.asarray(ctx.embedding, dtype=np.float64).reshape(-1)
            if q.shape[0] != self.dim:
                raise ValueError(f"embedding has {q.shape[0]} dimensions, the model {self.dim}")
            mean, std = self._cohort_of(q)
        if ctx.gallery_cohort is None:
            return mean, std
        g_mean, g_var, persons = ctx.gallery_cohort
        if persons <= 0 or not (math.isfinite(g_mean) and math.isfinite(g_var)):
            return mean, std
        w = persons / (persons + COHORT_PRIOR_PERSONS)
        blended_mean = w * g_mean + (1.0 - w) * mean
        blended_var = w * max(g_var, 0.0) + (1.0 - w) * std * std
        return blended_mean, math.sqrt(max(blended_var, 1e-8))

    def evidence(
        self, distances: Sequence[float], ctx: FaceContext, samples: Sequence[int] | None = None
    ) -> np.ndarray:
        """Log-likelihood ratio per listed person: this person versus someone else (see the module
        docstring). ``samples``: each listed person's enrolled sample count (None: one each)."""
        x = features(_similarity(distances), ctx, self.cohort(ctx), samples)
        llr: np.ndarray = np.clip(x @ self._w[:-1] + self._w[-1], -_LLR_CAP, _LLR_CAP)
        return llr

    def stranger_odds(self, enrolled: int) -> float:
        """S = N·(1 − π)/π: the prior odds of "nobody enrolled" against one given enrolled person."""
        return max(1, int(enrolled)) * (1.0 - self.prior) / self.prior

    def person_prior(self, enrolled: int) -> float:
        """The prior of one enrolled person against "nobody": 1 / (1 + S) (what the session fusion
        weighs a view's evidence against, :func:`service.active.fuse`)."""
        return 1.0 / (1.0 + self.stranger_odds(enrolled))

    def posterior(
        self,
        distances: Sequence[float],
        ctx: FaceContext,
        *,
        enrolled: int,
        samples: Sequence[int] | None = None,
    ) -> tuple[list[float], float]:
        """``(P(listed person i), P(nobody enrolled))`` for a face (``distances`` nearest first) in a
        gallery of ``enrolled`` persons (``samples``: each listed person's sample count); everything
        sums to 1."""
        if len(distances) == 0:
            return [], 1.0
        llr = self.evidence(distances, ctx, samples)
        log_s = math.log(self.stranger_odds(max(enrolled, len(distances))))
        top = max(float(llr.max()), log_s)
        ratios = np.exp(llr - top)
        stranger = math.exp(log_s - top)
        total = stranger + float(ratios.sum())
        conf = np.clip(ratios / total, _EPS, 1.0 - _EPS)
        return [float(c) for c in conf], float(stranger / total)

    def confidences(
        self,
        distances: Sequence[float],
        ctx: FaceContext,
        *,
        enrolled: int,
        samples: Sequence[int] | None = None,
    ) -> list[float]:
        """P(person i is this face's identity) per listed person (the first of :meth:`posterior`)."""
        return self.posterior(distances, ctx, enrolled=enrolled, samples=samples)[0]

    # -- operating point -----------------------------------------------------------------------------

    def min_confidence(self, target_far: float) -> float:
        """The confidence at or above which a face is named, for a target false-accept rate.

        Interpolated in log FAR between the table's points; a target outside the table takes its end.
        """
        return _interpolate(self.far_table, target_far)

    def session_min_confidence(self, target_far: float) -> float:
        """The operating point for a session's answer pooled over two or more views; never below
        :meth:`min_confidence` for the same target."""
        return max(self.min_confidence(target_far), _interpolate(self.session_table, target_far))

    # -- persistence -------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": MODEL_FORMAT,
            "version": self.version,
            "fitted_on": self.fitted_on,
            "features": list(FEATURE_NAMES),
            "weights": list(self.weights),
            "far_table": [list(p) for p in self.far_table],
            "session_table": [list(p) for p in self.session_table],
            "evidence_weight": self.evidence_weight,
            "prior": self.prior,
            "background_mean": list(self.background_mean),
            "background_cov": [list(r) for r in self.background_cov],
        }

    @classmethod
    def from_dict(cls, data: Any) -> ConfidenceModel:
        """Build from :meth:`to_dict`'s shape; ValueError (never another error) for anything else."""
        if not isinstance(data, Mapping):
            raise ValueError(f"a confidence model is a JSON object, got {type(data).__name__}")
        if data.get("format") != MODEL_FORMAT:
            raise ValueError(f"confidence model format {data.get('format')!r} is not {MODEL_FORMAT}")
        if list(data.get("features", ())) != list(FEATURE_NAMES):
            raise ValueError(f"confidence model features {data.get('features')!r} are not {FEATURE_NAMES}")
        try:
            return cls(
                weights=tuple(float(v) for v in data["weights"]),
                background_mean=tuple(float(v) for v in data["background_mean"]),
                background_cov=tuple(tuple(float(v) for v in row) for row in data["background_cov"]),
                far_table=tuple((float(f), float(c)) for f, c in data["far_table"]),
                session_table=tuple((float(f), float(c)) for f, c in data["session_table"]),
                evidence_weight=float(data["evidence_weight"]),
                prior=float(data["prior"]),
                version=str(data["version"]),
                fitted_on=str(data.get("fitted_on", "")),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"malformed confidence model: {exc}") from exc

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

    Raises :class:`ModelError` naming the file for anything unreadable, malformed or out of range.
    """
    source = path or DEFAULT_ASSET
    try:
        data = json.loads(source.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelError(f"confidence model {source}: cannot read it as JSON ({exc})") from exc
    try:
        return ConfidenceModel.from_dict(data)
    except ValueError as exc:
        raise ModelError(f"confidence model {source}: {exc}") from exc
