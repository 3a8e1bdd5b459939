"""Enrolment quality: what is measured about an enrolment photo's face, and the bar it must clear.

A gallery sample is compared with every later query of its person, so one poor photo (a tiny face, a
blurred one, a profile) costs recognitions for as long as it is enrolled. Each enrolled face gets a
:class:`gallery.models.FaceQuality` report (:func:`measure_quality`); :class:`QualityBar` says which
measures must reach which values (``ACTIVEFACE_ENROLLMENT_MIN_*`` / ``_MAX_*``), and enrolment refuses a
face below it (422 ``low_quality``) unless the operator forces it, in which case the sample is stored
flagged, with the shortfalls kept in its report.

Usage::

    bar = QualityBar.from_settings(settings)
    report = measure_quality(pixels, face, crop_size=pipeline.embedder.input_size[0])
    shortfalls = bar.shortfalls(report)   # () = it clears the bar
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from gallery.models import FaceQuality, QualityShortfall
from service.config import Settings
from service.recognition import face_side
from service.vision.align import align_face
from service.vision.pipeline import AnalyzedFace

__all__ = ["QualityBar", "measure_quality", "sharpness"]

# A crop whose grey levels vary less than this (a flat or blank patch) has no edges to measure.
_FLAT_VARIANCE = 1.0


def sharpness(crop: np.ndarray) -> float:
    """Variance of the Laplacian of an aligned face crop over the crop's grey-level variance.

    Measured on the aligned crop, whose size is the embedder's whatever the face's, so a small face
    upscaled into it reads as blurred as it looks to the embedder; dividing by the grey-level variance
    makes the number independent of contrast and exposure (a dark photo is not a blurred one).
    """
    grey = cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY) if crop.ndim == 3 else crop
    grey = grey.astype(np.float64)
    spread = float(grey.var())
    if spread < _FLAT_VARIANCE:
        return 0.0
    return float(cv2.Laplacian(grey, cv2.CV_64F).var() / spread)


def measure_quality(pixels: np.ndarray, face: AnalyzedFace, *, crop_size: int = 112) -> FaceQuality:
    """The quality report of ``face``, one face the pipeline found in ``pixels`` (no shortfalls yet)."""
    landmarks = np.asarray(face.detection.landmarks, dtype=np.float64)
    crop = align_face(pixels, face.detection.landmarks, size=crop_size)
    return FaceQuality(
        # Landmarks 0 and 1 are the eyes (service.vision.types).
        eye_distance_px=float(np.linalg.norm(landmarks[0] - landmarks[1])),
        face_px=face_side(face.detection.box),
        sharpness=sharpness(crop),
        yaw_deg=float(face.pose.yaw),
        pitch_deg=float(face.pose.pitch),
        detector_score=float(face.detection.score),
        embedding_norm=float(face.quality),
    )


@dataclass(frozen=True, slots=True)
class QualityBar:
    """The least an enrolment face must measure: each ``min_*`` is a floor, each ``max_abs_*`` a bound on
    the absolute value; 0 (floors) or 90 (pose bounds) switches a measure off.

    The defaults and why are in :class:`service.config.Settings` (``enrollment_min_*``,
    ``enrollment_max_abs_*``); docs/results/enrolment-quality.md has the measurements.
    """

    min_eye_distance_px: float = 0.0
    min_sharpness: float = 0.0
    max_abs_yaw_deg: float = 90.0
    max_abs_pitch_deg: float = 90.0
    min_detector_score: float = 0.0
    min_embedding_norm: float = 0.0

    @classmethod
    def from_settings(cls, settings: Settings) -> QualityBar:
        return cls(
            min_eye_distance_px=settings.enrollment_min_eye_distance_px,
            min_sharpness=settings.enrollment_min_sharpness,
            max_abs_yaw_deg=settings.enrollment_max_abs_yaw_deg,
            max_abs_pitch_deg=settings.enrollment_max_abs_pitch_deg,
            min_detector_score=settings.enrollment_min_detector_score,
            min_embedding_norm=settings.enrollment_min_embedding_norm,
        )

    def as_dict(self) -> dict[str, float]:
        return {name: float(getattr(self, name)) for name in self.__slots__}

    def shortfalls(self, report: FaceQuality) -> tuple[QualityShortfall, ...]:
        """The measures of ``report`` that miss this bar, in the report's order (empty: it clears it)."""
        floors = (
            ("eye_distance_px", report.eye_distance_px, self.min_eye_distance_px),
            ("sharpness", report.sharpness, self.min_sharpness),
            ("detector_score", report.detector_score, self.min_detector_score),
            ("embedding_norm", report.embedding_norm, self.min_embedding_norm),
        )
        bounds = (
            ("yaw_deg", report.yaw_deg, self.max_abs_yaw_deg),
            ("pitch_deg", report.pitch_deg, self.max_abs_pitch_deg),
        )
        missed = [QualityShortfall(measure=m, value=v, bar=b, rule="min") for m, v, b in floors if v < b]
        missed += [
            QualityShortfall(measure=m, value=v, bar=b, rule="max_abs") for m, v, b in bounds if abs(v) > b
        ]
        order = {name: i for i, name in enumerate(report.measures())}
        return tuple(sorted(missed, key=lambda s: order[s.measure]))

    def judge(self, report: FaceQuality) -> FaceQuality:
        """``report`` with its shortfalls against this bar filled in."""
        return replace(report, shortfalls=self.shortfalls(report))
