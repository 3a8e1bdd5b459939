"""The in-process evaluation's gallery and frame scorer: a gallery enrolled from cached embeddings, and
:class:`CachedScorer`, which answers the policy's observations from the :class:`AnalysisCache` through
the service's own scoring code (:class:`service.recognition.Recognizer`).

Usage::

    gallery = enroll(dataset, split.gallery, cache, config)
    scorer = CachedScorer(dataset, gallery, caches, config)
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from evaluation.analysis import AnalysisCache, ViewRecord, record_context
from evaluation.datasets import DatasetImage
from gallery.service import Gallery
from gallery.store import open_store
from service.active import (
    Decision,
    Identity,
    Observation,
    ViewScore,
    delta_key,
)
from service.enrollment_views import ViewAugmenter
from service.recognition import Recognizer

__all__ = ["CachedScorer", "EnrolledGallery", "enroll"]

logger = logging.getLogger(__name__)


def _cached_image_digest(img: DatasetImage) -> str:
    """The digest of a gallery face enrolled from a cached embedding (no upload to hash): one per dataset
    image, so a person's several images are several samples (the store keeps one per digest and person)."""
    return hashlib.sha256(f"activeface-eval:{img.path}".encode()).hexdigest()


@dataclass(slots=True)
class EnrolledGallery:
    """An in-memory gallery enrolled from cached embeddings, and which dataset identity each person is."""

    gallery: Gallery
    identity_of: dict[str, str]
    faces: int
    without_face: tuple[DatasetImage, ...]

    @property
    def persons(self) -> int:
        return len(self.identity_of)

    @property
    def enrolled_identities(self) -> frozenset[str]:
        return frozenset(self.identity_of.values())

    def close(self) -> None:
        self.gallery.close()


def enroll(
    images: Sequence[DatasetImage], cache: AnalysisCache, *, views: ViewAugmenter | None = None
) -> EnrolledGallery:
    """Enroll ``images`` (their real embeddings) into a fresh in-memory gallery, one person per identity.

    With ``views`` (the service's pose-augmented enrollment, ``ViewAugmenter.from_settings``), each image
    also gets the synthetic samples ``POST /v1/persons/{id}/faces`` would store, rendered by the same code.
    Images without a detected face are skipped (and listed); a person all of whose images lack a face is
    still created, so its queries count as errors instead of silently disappearing.
    """
    embedder = cache.pipeline.embedder
    gallery = Gallery.open(
        store=open_store("memory://"), embedder_fingerprint=embedder.fingerprint, dim=embedder.dim
    )
    identity_of: dict[str, str] = {}
    person_of: dict[str, str] = {}
    faces = 0
    without: list[DatasetImage] = []
    for img in images:
        if img.identity not in person_of:
            person = gallery.create_person(name=img.identity)
            person_of[img.identity] = person.id
            identity_of[person.id] = img.identity
        record = cache.real(img)
        if not record.found:
            without.append(img)
            continue
        sample = gallery.add_face(
            person_id=person_of[img.identity],
            embedding=record.embedding,
            pose=record.pose,
            image_digest=_cached_image_digest(img),
        )
        faces += 1
        if views is not None:
            pixels = cache.read_pixels(img)
            # The largest face, as the cache's record is (enrollment itself insists on exactly one).
            face = cache.pipeline.analyze(pixels).faces[0]
            gallery.add_synthetic_faces(
                source_face_id=sample.id, views=views.render(cache.pipeline, pixels, face)
            )
    if without:
        logger.warning("%d gallery images show no face and were not enrolled", len(without))
    return EnrolledGallery(gallery=gallery, identity_of=identity_of, faces=faces, without_face=tuple(without))


class CachedScorer:
    """A :class:`evaluation.episode.FrameScorer` over an :class:`AnalysisCache` and an enrolled gallery.

    Scoring is the service's own (:class:`service.recognition.Recognizer` over the enrolled gallery:
    same search, FRC, calibrated confidence and operating point); this class only memoises each view's
    result. A synthesized view the synthesizer refused scores as "no candidate" (FRC 0), so it never
    looks better than a real frame.

    Usage::

        scorer = CachedScorer(cache=cache, enrolled=enrolled, recognizer=recognizer)
        episode = run_episode(policy, VirtualRobot(dataset, start=query), scorer)
    """

    def __init__(self, *, cache: AnalysisCache, enrolled: EnrolledGallery, recognizer: Recognizer) -> None:
        self._cache = cache
        self._enrolled = enrolled
        self.recognizer = recognizer
        self._scores: dict[tuple[str, float | None], ViewScore] = {}

    @property
    def threshold(self) -> float:
        return self.recognizer.threshold

    def cache_key(self, image: DatasetImage) -> str:
        return self._cache.key(image)

    def identity_of(self, identity: Identity | None) -> str | None:
        """The dataset identity of a decision's gallery identity."""
        return None if identity is None else self._enrolled.identity_of.get(identity.person_id)

    def is_enrolled(self, identity: str) -> bool:
        """Whether the dataset identity has a person in the gallery (False: a stranger)."""
        return identity in self._enrolled.enrolled_identities

    def _score_batch(self, records: Sequence[ViewRecord]) -> list[ViewScore]:
        if not records or self._enrolled.faces == 0:
            return [ViewScore() for _ in records]
        return self.recognizer.score(
            np.stack([r.embedding for r in records]), [record_context(r) for r in records]
        )

    def _score(self, record: ViewRecord) -> ViewScore:
        if not record.found:
            return ViewScore()
        return self._score_batch([record])[0]

    def prime(self, images: Sequence[DatasetImage]) -> int:
        """Search every view the cache holds for ``images`` in one batch; returns the views searched.

        One batched search costs about as much as a few single ones (faiss's per-call overhead
        dominates on a gallery this small), so priming makes the episodes search-free.
        """
        pending: list[tuple[tuple[str, float | None], ViewRecord]] = []
        for img in dict.fromkeys(images):
            base = self._cache.key(img)
            for delta, record in self._cache.stored(img):
                key = (base, delta)
                if key in self._scores:
                    continue
                if delta is None and not record.found:
                    continue  # real frame without a face: real_score answers None
                if not record.found:
                    self._scores[key] = ViewScore()
                else:
                    pending.append((key, record))
        if pending:
            for (key, _), score in zip(pending, self._score_batch([r for _, r in pending]), strict=True):
                self._scores[key] = score
        return len(pending)

    def real_score(self, image: DatasetImage) -> ViewScore | None:
        """Scores of the real frame, None when it shows no face."""
        key = (self._cache.key(image), None)
        if key not in self._scores:
            record = self._cache.real(image)
            if not record.found:
                return None
            self._scores[key] = self._score(record)
        return self._scores[key]

    def observe(self, image: DatasetImage) -> Observation:
        score = self.real_score(image)
        if score is None:
            return Observation.no_face()
        pose = self._cache.real(image).pose
        return Observation(real=score, yaw=pose.yaw, pitch=pose.pitch)

    def synthesize(self, image: DatasetImage, deltas: tuple[float, ...]) -> Mapping[float, ViewScore]:
        out: dict[float, ViewScore] = {}
        base = self._cache.key(image)
        for delta in deltas:
            d = delta_key(delta)
            key = (base, d)
            if key not in self._scores:
                self._scores[key] = self._score(self._cache.synth(image, d))
            out[d] = self._scores[key]
        return out

    def judge(self, score: ViewScore | None, identity: str) -> tuple[bool, bool]:
        """(named right at the operating point, correct as nearest identity) for one view's scores."""
        if score is None or score.best is None:
            return False, False
        closed = self._enrolled.identity_of.get(score.best.person_id) == identity
        return closed and self.recognizer.named(score) is not None, closed

    def judge_decision(self, decision: Decision, identity: str) -> tuple[bool, bool]:
        closed = decision.identity is not None and self.identity_of(decision.identity) == identity
        return closed and decision.recognized, closed
