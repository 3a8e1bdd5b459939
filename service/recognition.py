"""The one frame scorer: faces + gallery → candidates with distance, FRC and calibrated confidence.

``/v1/recognize``, ``/v1/next-move`` and the evaluation harness all score faces here, so the three
give identical numbers for the same face. For each face the gallery lists the :data:`SCORED_PERSONS`
nearest distinct persons; each gets

* ``distance``: L2 between unit embeddings (nearest sample of that person);
* ``frc``: the paper's ``1 - distance / threshold`` clamped to [0, 1] (``threshold`` = SFace's 1.128);
* ``confidence``: the calibrated probability that this person is the face's identity
  (:class:`service.calibration.ConfidenceModel`: distance, margin to the nearest other person, pose,
  detector score, face size).

A face is **named** only when its nearest person's confidence reaches the operating point derived from
the target false-accept rate (``ACTIVEFACE_TARGET_FAR``) and its distance is within the threshold;
otherwise its identity is None while its candidates are still listed.

**Corrections** ("that's not X", :meth:`gallery.service.Gallery.negative_links`): a person with a
corrected face within ``correction_radius`` (cosine similarity, ``ACTIVEFACE_CORRECTION_RADIUS``) of the
query is not a candidate for it: the operator said this face is not that person, so its likelihood
ratio is 0 and the posterior renormalises over the other listed persons and "nobody". The radius is
chosen (``bench/feedback.py``) so that the stranger's other photos stay within it while the corrected
person's own photos rarely do.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from common.pose import Pose
from gallery.models import Match
from gallery.service import NegativeLinks
from service.active import Identity, ViewScore
from service.calibration import ConfidenceModel, FaceContext, load_model
from service.config import Settings
from service.vision.pipeline import AnalyzedFace, VisionPipeline

__all__ = [
    "DEFAULT_CANDIDATES",
    "MAX_CANDIDATES",
    "SCORED_PERSONS",
    "OperatingPoint",
    "RecognitionResult",
    "RecognizedFace",
    "Recognizer",
    "face_context",
    "face_side",
    "view_context",
]

#: Persons scored per face at least: the margin feature needs the runner-up, and session fusion
#: compares the listed persons across views (sessions keep this many per view).
SCORED_PERSONS = 5
#: Enrolled faces each face is compared with for its cohort (the deployment's own impostors; see
#: :meth:`service.calibration.ConfidenceModel.cohort`): a fixed random sample, redrawn when the gallery
#: changes, so a search stays as cheap at a million faces as at a hundred.
COHORT_FACES = 512
#: The most candidates a response may list (``k``).
MAX_CANDIDATES = 20
#: Candidates listed when the client does not say.
DEFAULT_CANDIDATES = 3


class Searchable(Protocol):
    def search_persons(self, *, embeddings: np.ndarray, k: int = 1) -> list[list[Match]]: ...

    def negative_links(self) -> NegativeLinks: ...

    def person_count(self) -> int: ...

    def face_counts(self, person_ids: Sequence[str]) -> list[int]: ...

    def cohort_sample(self, size: int) -> tuple[np.ndarray, list[str]]: ...


def face_side(box: tuple[float, float, float, float]) -> float:
    """A face box's side in pixels, √(w·h) (the calibration's face-size feature)."""
    return math.sqrt(max(0.0, box[2]) * max(0.0, box[3]))


def face_context(face: AnalyzedFace) -> FaceContext:
    """What the confidence model reads about ``face`` besides its embedding."""
    return FaceContext(
        yaw=face.pose.yaw,
        pitch=face.pose.pitch,
        det_score=float(face.detection.score),
        face_size=face_side(face.detection.box),
        quality=face.quality,
        embedding=face.embedding,
    )


def view_context(source: FaceContext, pose: Pose, embedding: np.ndarray | None = None) -> FaceContext:
    """The context of a view synthesized from a face: the rendered face's estimated pose and embedding,
    and the source face's detector score, size and quality (a rendered view is never detected on its
    own, and its crop is only as good as the frame it was rendered from)."""
    return FaceContext(
        yaw=pose.yaw,
        pitch=pose.pitch,
        det_score=source.det_score,
        face_size=source.face_size,
        quality=source.quality,
        embedding=embedding,
    )


@dataclass(frozen=True, slots=True)
class OperatingPoint:
    """The open-set operating point: name a face when its confidence ≥ ``min_confidence``, which the
    calibration maps from ``target_far`` (the share of strangers that may be named); a session's answer
    pooled over two or more views needs ``session_min_confidence`` (see
    :meth:`service.calibration.ConfidenceModel.session_min_confidence`)."""

    target_far: float
    min_confidence: float
    session_min_confidence: float


@dataclass(frozen=True, slots=True)
class RecognizedFace:
    """A face, its scored candidates (nearest first) and its identity (None: not named)."""

    face: AnalyzedFace
    score: ViewScore
    identity: Identity | None


@dataclass(frozen=True, slots=True)
class RecognitionResult:
    faces: tuple[RecognizedFace, ...]
    timings_ms: dict[str, float]


def _gallery_cohort(
    similarities: np.ndarray, owners: np.ndarray, nearest: str | None
) -> tuple[float, float, int] | None:
    """``(mean, variance, persons)`` of a face's similarities to the cohort sample, the faces of its
    nearest person left out (it may be the face's own identity, which is no impostor)."""
    keep = owners != nearest if nearest is not None else np.ones(len(owners), dtype=bool)
    if not keep.any():
        return None
    sims = similarities[keep]
    return float(sims.mean()), float(sims.var()), len(set(owners[keep].tolist()))


class Recognizer:
    """Score faces against a gallery and recognize whole frames.

    Usage::

        recognizer = Recognizer(pipeline=pipeline, gallery=gallery, threshold=1.128,
                                model=load_model(), target_far=0.01)
        result = recognizer.recognize(image_bgr)
        result.faces[0].identity, result.faces[0].score.confidence
    """

    def __init__(
        self,
        *,
        pipeline: VisionPipeline,
        gallery: Searchable,
        threshold: float,
        model: ConfidenceModel,
        target_far: float,
        synthetic_penalty: float = 0.0,
        correction_radius: float = 1.0,
    ) -> None:
        if threshold <= 0:
            raise ValueError("threshold must be positive")
        if not -1.0 <= correction_radius <= 1.0:
            raise ValueError("correction_radius is a cosine similarity, in [-1, 1]")
        self.correction_radius = correction_radius
        if synthetic_penalty < 0:
            raise ValueError("synthetic_penalty must be >= 0")
        self.synthetic_penalty = synthetic_penalty
        self.pipeline = pipeline
        self.gallery = gallery
        self.threshold = threshold
        self.model = model
        self.operating_point = OperatingPoint(
            target_far, model.min_confidence(target_far), model.session_min_confidence(target_far)
        )

    @classmethod
    def from_settings(
        cls,
        settings: Settings,
        *,
        pipeline: VisionPipeline,
        gallery: Searchable,
        threshold: float | None = None,
    ) -> Recognizer:
        """The recognizer as the service configures it (confidence model, target FAR, synthetic-match
        penalty, correction radius); the evaluation builds its own through here too. ``threshold``
        overrides the setting."""
        return cls(
            pipeline=pipeline,
            gallery=gallery,
            threshold=settings.recognition_threshold if threshold is None else threshold,
            model=load_model(settings.confidence_model_path),
            target_far=settings.target_far,
            synthetic_penalty=settings.enrollment_view_penalty,
            correction_radius=settings.correction_radius,
        )

    def score(
        self, embeddings: np.ndarray, contexts: Sequence[FaceContext], *, k: int = SCORED_PERSONS
    ) -> list[ViewScore]:
        """Score each row of ``embeddings`` (unit vectors) with its face's context, listing
        max(``k``, :data:`SCORED_PERSONS`) persons (so a confidence never depends on ``k``)."""
        if len(embeddings) != len(contexts):
            raise ValueError("one context per embedding")
        if len(embeddings) == 0:
            return []
        rows = self.gallery.search_persons(
            embeddings=np.asarray(embeddings, dtype=np.float32), k=max(k, SCORED_PERSONS)
        )
        enrolled = self.gallery.person_count()
        cohort_vectors, cohort_persons = self.gallery.cohort_sample(COHORT_FACES)
        cohort_sims = np.asarray(embeddings, dtype=np.float64) @ cohort_vectors.T.astype(np.float64)
        owners = np.asarray(cohort_persons, dtype=object)
        refused = self._corrected(embeddings)
        out = []
        for row, (matches, ctx) in enumerate(zip(rows, contexts, strict=True)):
            # A match on a synthetic sample (a rendered view, pose-augmented enrollment) is weaker
            # evidence: it counts synthetic_penalty further away, for FRC and confidence alike. Each
            # person's best match is known, not its best real one, so a person whose photo is within the
            # penalty of its view ranks by the penalised view (slightly pessimistic, never optimistic).
            scored = sorted(
                (
                    (m.person_id, m.name, m.distance + (self.synthetic_penalty if m.synthetic else 0.0))
                    for m in matches
                    if m.person_id not in refused[row]
                ),
                key=lambda row: row[2],
            )
            ctx = replace(
                ctx,
                embedding=np.asarray(embeddings[row], dtype=np.float32),
                gallery_cohort=_gallery_cohort(cohort_sims[row], owners, scored[0][0] if scored else None),
            )
            confidences = (
                self.model.confidences(
                    [d for _, _, d in scored],
                    ctx,
                    enrolled=enrolled,
                    # A person found has a face, even one removed since the search: at least 1.
                    samples=[max(1, n) for n in self.gallery.face_counts([pid for pid, _, _ in scored])],
                )
                if scored
                else []
            )
            out.append(ViewScore.from_distances(scored, threshold=self.threshold, confidences=confidences))
        return out

    def _corrected(self, embeddings: np.ndarray) -> list[frozenset[str]]:
        """Per query row, the persons a correction within :attr:`correction_radius` says it is not."""
        links = self.gallery.negative_links()
        if len(links) == 0:
            return [frozenset()] * len(embeddings)
        sims = np.asarray(embeddings, dtype=np.float32) @ links.vectors.T
        return [frozenset(links.person_ids[near].tolist()) for near in sims >= self.correction_radius]

    def person_prior(self) -> float:
        """The prior of one enrolled person against "nobody" in the gallery as it is now (what a
        session's evidence fusion weighs each view against)."""
        return self.model.person_prior(self.gallery.person_count())

    def named(self, score: ViewScore) -> Identity | None:
        """The identity ``score`` names at the operating point, None when it names nobody."""
        best = score.best
        if best is None or best.frc <= 0.0 or best.confidence < self.operating_point.min_confidence:
            return None
        return best.identity

    def score_faces(self, faces: Sequence[AnalyzedFace], *, k: int = SCORED_PERSONS) -> list[ViewScore]:
        embeddings = (
            np.stack([f.embedding for f in faces])
            if faces
            else np.zeros((0, self.pipeline.embedder.dim), dtype=np.float32)
        )
        return self.score(embeddings, [face_context(f) for f in faces], k=k)

    def score_rendered(
        self, source: AnalyzedFace, views: Sequence[tuple[np.ndarray, np.ndarray]]
    ) -> list[ViewScore]:
        """Score views synthesized from ``source``: ``(image, rendered landmarks)`` pairs."""
        if not views:
            return []
        embeddings = self.pipeline.embed_views(views)
        ctx = face_context(source)
        contexts = [
            view_context(ctx, self.pipeline.pose.infer(lms, (img.shape[1], img.shape[0])), emb)
            for (img, lms), emb in zip(views, embeddings, strict=True)
        ]
        return self.score(embeddings, contexts)

    def recognize(self, image: np.ndarray, *, k: int = SCORED_PERSONS) -> RecognitionResult:
        """Detect, embed and identify every face of ``image`` (largest first)."""
        analysis = self.pipeline.analyze(image)
        t0 = time.perf_counter()
        scores = self.score_faces(analysis.faces, k=k)
        timings = dict(analysis.timings_ms)
        timings["search"] = (time.perf_counter() - t0) * 1e3
        faces = tuple(
            RecognizedFace(face=f, score=s, identity=self.named(s))
            for f, s in zip(analysis.faces, scores, strict=True)
        )
        return RecognitionResult(faces=faces, timings_ms=timings)
