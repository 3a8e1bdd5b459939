"""Enrollment: one uploaded image → exactly one face → a stored, indexed sample, plus its synthetic views.

Pose-augmented enrollment: a robot sees a person from the side far more often than the frontal photo
they were enrolled with. The renderer is good at the easy direction — turning a frontal face away hides
texture instead of inventing it — so each enrolled face is also rendered at a few yaw changes and the
views' embeddings are stored as *synthetic samples* linked to the real one (see
:class:`gallery.models.FaceSample`). A face the renderer refuses is enrolled with its real sample only.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from common.errors import FaceNotFound, LowQuality, ServiceError
from gallery.models import FaceQuality, FaceSample
from gallery.service import Gallery
from gallery.store import open_store
from service.config import Settings
from service.enrollment_views import ViewAugmenter, single_face
from service.quality import QualityBar, measure_quality
from service.vision.image import decode_image
from service.vision.pipeline import VisionPipeline
from service.vision.pose import HeadPoseEstimator
from service.vision.types import Detection

if TYPE_CHECKING:
    from service.core import Core

__all__ = ["AugmentReport", "EnrolledFace", "augment_gallery", "enroll_face", "low_quality"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class EnrolledFace:
    sample: FaceSample
    detection: Detection
    synthetic: tuple[FaceSample, ...] = ()
    # Real samples of *other* persons enrolled from exactly these bytes (when the upload was checked).
    same_image_elsewhere: tuple[FaceSample, ...] = ()


def low_quality(report: FaceQuality, bar: QualityBar) -> LowQuality:
    """The 422 for a face that misses ``bar``: each shortfall with its value and bar, and the report."""
    said = "; ".join(
        f"{s.measure} {s.value:.3g} " + (f"< {s.bar:g}" if s.rule == "min" else f"beyond ±{s.bar:g}")
        for s in report.shortfalls
    )
    return LowQuality(
        f"the face misses the enrolment quality bar ({said}); send it again with force=true to enrol it "
        "anyway, flagged",
        detail={
            "reasons": [
                {"measure": s.measure, "value": s.value, "bar": s.bar, "rule": s.rule}
                for s in report.shortfalls
            ],
            "quality": report.measures(),
            "bar": bar.as_dict(),
        },
    )


def enroll_face(
    core: Core, *, person_id: str, data: bytes, media_type: str | None = None, force: bool = False
) -> EnrolledFace:
    """Decode, require exactly one face, measure it, embed it and store it under ``person_id``, then its
    views. The sample keeps its quality report; a face below the bar (``ACTIVEFACE_ENROLLMENT_*``) is
    refused unless ``force``, which stores it with its shortfalls (flagged).

    Raises:
        IdentityNotFound: unknown person (checked before any model runs).
        DuplicateFace: the person already has a sample of exactly these bytes (409, ``existing_face``),
            also when an identical upload for this person wins a race with this one.
        InvalidImage / UnsupportedMediaType / PayloadTooLarge: unusable bytes.
        NoFace / TooManyFaces: the image does not show exactly one face (422, with the count).
        LowQuality: the face misses the quality bar and ``force`` is false (422, with the reasons).
    """
    core.gallery.get_person(person_id=person_id)
    image = core.decode(data, media_type=media_type)
    # The same bytes twice add no information (and would weigh one photo double): refused once the upload
    # is known to be a valid image, before any model runs. This early check only saves the models' time;
    # the store refuses the duplicate atomically with its insert, so concurrent uploads store it once.
    same_bytes = core.gallery.check_new_image(person_id=person_id, image_digest=image.sha256)
    face = single_face(core.pipeline, image.pixels)
    bar = QualityBar.from_settings(core.settings)
    report = bar.judge(measure_quality(image.pixels, face, crop_size=core.pipeline.embedder.input_size[0]))
    if report.flagged and not force:
        raise low_quality(report, bar)
    # Rendered before anything is stored, so a failure here leaves no half-enrolled sample.
    views = core.enrollment_views.render(core.pipeline, image.pixels, face)
    sample = core.gallery.add_face(
        person_id=person_id,
        embedding=face.embedding,
        pose=face.pose,
        image_digest=image.sha256,
        image_bytes=data if core.settings.store_face_images else None,
        quality=report,
    )
    # A separate write: if the process dies in between, the real sample stands alone and
    # `activeface augment` renders its views later.
    synthetic = core.gallery.add_synthetic_faces(source_face_id=sample.id, views=views)
    # Enrolled, but the same photo filed under two names is usually an operator's mistake: say so.
    return EnrolledFace(
        sample=sample,
        detection=face.detection,
        synthetic=tuple(synthetic),
        same_image_elsewhere=tuple(same_bytes),
    )


@dataclass(frozen=True, slots=True)
class AugmentReport:
    """What :func:`augment_gallery` did. Counts are of real (enrolled) samples unless named otherwise."""

    samples: int
    complete: int  # already had every configured view: nothing to do
    augmented: int  # got at least one new view
    refused: int  # the renderer accepted none of the missing views
    without_image: int  # no stored image to render from
    unusable: int  # the stored image no longer shows exactly one face
    added: int  # synthetic samples added
    removed: int  # synthetic samples of views no longer configured, deleted

    def as_dict(self) -> dict[str, int]:
        return {name: getattr(self, name) for name in self.__slots__}


def augment_gallery(
    settings: Settings,
    *,
    pipeline: VisionPipeline,
    progress: Callable[[int, int], None] | None = None,
) -> AugmentReport:
    """Bring a gallery's synthetic samples in line with the configured views (``enrollment_view_*``).

    For a gallery enrolled before pose-augmented enrollment, or after the view set changed: every real
    sample with a stored image gets the views it lacks, and synthetic samples of views no longer
    configured are deleted. Idempotent: a second run adds and removes nothing (faces the renderer refuses
    are tried again and counted as ``refused``). ``progress(done, total)`` is called after each sample.
    Run it with the server stopped (SQLite) or against the shared PostgreSQL gallery, whose replicas
    follow the change sequence.
    """
    pose = pipeline.pose if isinstance(pipeline.pose, HeadPoseEstimator) else None
    augmenter = ViewAugmenter.from_settings(settings, pose_estimator=pose)
    wanted = {_delta_key(d) for d in augmenter.deltas}
    with Gallery.open(
        store=open_store(settings.resolved_gallery_url),
        embedder_fingerprint=pipeline.embedder.fingerprint,
        dim=pipeline.embedder.dim,
        renderer_fingerprint=augmenter.fingerprint,
    ) as gallery:
        real: list[FaceSample] = []
        have: dict[str, set[tuple[float, float]]] = {}
        stale: list[str] = []
        for face in gallery.iter_all_faces():
            if not face.synthetic:
                real.append(face)
            elif face.view_delta is None or _delta_key(face.view_delta) not in wanted:
                stale.append(face.id)
            else:
                have.setdefault(str(face.source_face_id), set()).add(_delta_key(face.view_delta))
        removed = len(gallery.delete_synthetic_faces(face_ids=stale)) if stale else 0
        counts = dict.fromkeys(("complete", "augmented", "refused", "without_image", "unusable", "added"), 0)
        for done, face in enumerate(real, start=1):
            missing = [d for d in augmenter.deltas if _delta_key(d) not in have.get(face.id, set())]
            outcome, added = _augment_one(gallery, pipeline, settings, augmenter, face, missing)
            counts[outcome] += 1
            counts["added"] += added
            if progress is not None:
                progress(done, len(real))
    report = AugmentReport(samples=len(real), removed=removed, **counts)
    logger.info("gallery augmented: %s", report.as_dict())
    return report


def _augment_one(
    gallery: Gallery,
    pipeline: VisionPipeline,
    settings: Settings,
    augmenter: ViewAugmenter,
    face: FaceSample,
    missing: Sequence[tuple[float, float]],
) -> tuple[str, int]:
    if not missing:
        return "complete", 0
    try:
        data = gallery.get_face_image(person_id=face.person_id, face_id=face.id)
    except FaceNotFound as exc:
        # Enrolled without keeping its image (the error says so), or deleted since it was listed.
        return ("without_image" if exc.detail.get("has_image") is False else "unusable"), 0
    try:
        image = decode_image(data, max_bytes=settings.max_upload_bytes, max_pixels=settings.max_image_pixels)
        analyzed = single_face(pipeline, image.pixels)
    except ServiceError as exc:
        logger.warning("augmenting face %s of person %s: %s", face.id, face.person_id, exc)
        return "unusable", 0
    views = augmenter.render_deltas(pipeline, image.pixels, analyzed, missing)
    if not views:
        return "refused", 0
    try:
        added = gallery.add_synthetic_faces(source_face_id=face.id, views=views)
    except FaceNotFound:
        return "unusable", 0
    return "augmented", len(added)


def _delta_key(delta: tuple[float, float]) -> tuple[float, float]:
    # Stored as REAL/double: round so 15.0 read back equals the configured 15.0 whatever the backend.
    return (round(float(delta[0]), 3) + 0.0, round(float(delta[1]), 3) + 0.0)
