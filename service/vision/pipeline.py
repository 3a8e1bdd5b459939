"""The vision pipeline: detect → align → embed (batched over all faces) → pose, with per-stage timings."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from common.pose import Pose
from service.vision.align import align_face
from service.vision.detector import YuNetDetector
from service.vision.embedder import SFaceEmbedder
from service.vision.types import Detection

__all__ = ["AnalyzedFace", "FrameAnalysis", "PoseModel", "VisionPipeline"]


class PoseModel(Protocol):
    def infer(self, landmarks: np.ndarray, image_size: tuple[int, int]) -> Pose: ...


@dataclass(frozen=True, slots=True)
class AnalyzedFace:
    """A detected face with its unit embedding and head pose.

    ``quality`` is the embedding's norm before normalisation (the confidence model's face-quality
    feature; 0 = unknown).
    """

    detection: Detection
    embedding: np.ndarray
    pose: Pose
    quality: float = 0.0


@dataclass(frozen=True, slots=True)
class FrameAnalysis:
    """All faces of one frame (largest first) and milliseconds spent per stage."""

    faces: tuple[AnalyzedFace, ...]
    timings_ms: dict[str, float] = field(default_factory=dict)


class VisionPipeline:
    """Run the per-frame models in order.

    Usage::

        pipeline = VisionPipeline(detector=detector, embedder=embedder, pose=pose_estimator)
        analysis = pipeline.analyze(image_bgr)
        for face in analysis.faces:
            print(face.detection.box, face.pose.yaw)
    """

    def __init__(self, *, detector: YuNetDetector, embedder: SFaceEmbedder, pose: PoseModel) -> None:
        self.detector = detector
        self.embedder = embedder
        self.pose = pose

    def embed(self, image: np.ndarray, landmarks: Sequence[np.ndarray]) -> np.ndarray:
        """Align and embed faces of one image given by their landmarks (no detection), in one batch."""
        return self.embed_views([(image, lm) for lm in landmarks])

    def embed_views(self, views: Sequence[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        """Embed ``(image, landmarks)`` pairs from different images (e.g. synthesized views) in one batch."""
        size = self.embedder.input_size[0]
        return self.embedder.infer([align_face(image, lm, size=size) for image, lm in views])

    def analyze(self, image: np.ndarray) -> FrameAnalysis:
        """Detect every face in ``image`` and embed and pose each one."""
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        detections = self.detector.infer(image)
        t1 = time.perf_counter()
        size = self.embedder.input_size[0]
        crops = [align_face(image, d.landmarks, size=size) for d in detections]
        t2 = time.perf_counter()
        embeddings, norms = self.embedder.infer_with_norms(crops)
        t3 = time.perf_counter()
        h, w = image.shape[:2]
        poses = [self.pose.infer(d.landmarks, (w, h)) for d in detections]
        t4 = time.perf_counter()
        timings.update(
            detect=(t1 - t0) * 1e3, align=(t2 - t1) * 1e3, embed=(t3 - t2) * 1e3, pose=(t4 - t3) * 1e3
        )
        faces = tuple(
            AnalyzedFace(detection=d, embedding=e, pose=p, quality=float(n))
            for d, e, p, n in zip(detections, embeddings, poses, norms, strict=True)
        )
        return FrameAnalysis(faces=faces, timings_ms=timings)
