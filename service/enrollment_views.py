"""The rules every enrolled face goes through, with no service around them: exactly one face per
image (:func:`single_face`), and the synthetic views rendered from it (:class:`ViewAugmenter`).

The core builds its augmenter from here at start-up, and the offline commands (re-embed, augment) use
the same rules without a running service; :mod:`service.enrollment` stores what they produce.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from common.errors import NoFace, TooManyFaces
from common.pose import Pose
from gallery.models import SyntheticView
from service.config import Settings
from service.vision.image import decode_image
from service.vision.pipeline import AnalyzedFace, VisionPipeline
from service.vision.pose import HeadPoseEstimator
from service.vision.synthesis import SynthesizedView, ViewSynthesizer

__all__ = ["ViewAugmenter", "reembedder", "single_face", "view_renderer"]


class ViewAugmenter:
    """Render an enrollment face at fixed pose changes and embed the views as synthetic samples.

    Usage::

        augmenter = ViewAugmenter(synthesizer=ViewSynthesizer(), yaw_deltas=[-30, -15, 15, 30])
        views = augmenter.render(pipeline, pixels, face)   # [] if the renderer refuses the face
        gallery.add_synthetic_faces(source_face_id=sample.id, views=views)

    Views are rendered at each ``yaw_deltas`` entry (pitch unchanged) and each ``pitch_deltas`` entry
    (yaw unchanged). A view is embedded at the landmarks the renderer reports for it, not re-detected:
    the renderer places them exactly, and a detector miss on a good render would only lose a sample.
    """

    def __init__(
        self,
        *,
        synthesizer: ViewSynthesizer,
        yaw_deltas: Sequence[float],
        pitch_deltas: Sequence[float] = (),
    ) -> None:
        self._synthesizer = synthesizer
        self._yaws = tuple(float(d) for d in yaw_deltas)
        self._pitches = tuple(float(d) for d in pitch_deltas)

    @classmethod
    def from_settings(
        cls, settings: Settings, *, pose_estimator: HeadPoseEstimator | None = None
    ) -> ViewAugmenter:
        """The augmenter ``settings`` describe (``enrollment_view_*``); it renders nothing when both
        delta lists are empty, but still names the renderer for the gallery's fingerprint."""
        synthesizer = ViewSynthesizer(
            pose_estimator=pose_estimator,
            symmetry=settings.enrollment_view_symmetry,
            max_source_yaw=settings.enrollment_view_max_source_yaw,
        )
        return cls(
            synthesizer=synthesizer,
            yaw_deltas=settings.enrollment_view_yaws,
            pitch_deltas=settings.enrollment_view_pitches,
        )

    @property
    def fingerprint(self) -> str:
        """The renderer's fingerprint, which the gallery records next to the embedder's."""
        return self._synthesizer.fingerprint

    @property
    def synthesizer(self) -> ViewSynthesizer:
        return self._synthesizer

    @property
    def deltas(self) -> tuple[tuple[float, float], ...]:
        """Every ``(yaw, pitch)`` change rendered, in order."""
        return tuple((y, 0.0) for y in self._yaws) + tuple((0.0, p) for p in self._pitches)

    def render(self, pipeline: VisionPipeline, pixels: np.ndarray, face: AnalyzedFace) -> list[SyntheticView]:
        """The embedded views of ``face`` (the one face of ``pixels``) the renderer accepts."""
        return self.render_deltas(pipeline, pixels, face, self.deltas)

    def render_deltas(
        self,
        pipeline: VisionPipeline,
        pixels: np.ndarray,
        face: AnalyzedFace,
        deltas: Sequence[tuple[float, float]],
    ) -> list[SyntheticView]:
        """Like :meth:`render`, for the given ``(yaw, pitch)`` changes (the offline command fills gaps)."""
        if not deltas:
            return []
        by_pitch: dict[float, list[float]] = {}
        for yaw, pitch in deltas:
            by_pitch.setdefault(pitch, []).append(yaw)
        rendered: list[SynthesizedView] = []
        for pitch, yaws in by_pitch.items():
            # render_many shares the mesh fit and texture analysis between the views of one pitch.
            views = self._synthesizer.render_many(pixels, face.detection.landmarks, yaws, pitch)
            rendered.extend(v for v in views if v.ok)
        if not rendered:
            return []
        embeddings = pipeline.embed_views([(v.image, v.landmarks) for v in rendered])
        source = face.pose
        return [
            SyntheticView(
                embedding=embedding,
                pose=Pose(yaw=source.yaw + v.yaw_delta, pitch=source.pitch + v.pitch_delta, roll=source.roll),
                yaw_delta=v.yaw_delta,
                pitch_delta=v.pitch_delta,
            )
            for v, embedding in zip(rendered, embeddings, strict=True)
        ]


def single_face(pipeline: VisionPipeline, pixels: np.ndarray) -> AnalyzedFace:
    """The one face of an enrollment image; the rule every enrollment (and re-embedding) applies.

    Raises:
        NoFace / TooManyFaces: the image does not show exactly one face (422, with the count).
    """
    faces = pipeline.analyze(pixels).faces
    if not faces:
        raise NoFace(
            "no face was found in the enrollment image; exactly one is required", detail={"faces_found": 0}
        )
    if len(faces) > 1:
        raise TooManyFaces(
            f"{len(faces)} faces were found in the enrollment image; exactly one is required",
            detail={"faces_found": len(faces)},
        )
    return faces[0]


def reembedder(pipeline: VisionPipeline, settings: Settings) -> Callable[[bytes], np.ndarray]:
    """``bytes → embedding`` for :func:`gallery.service.reembed_store`, with enrollment's rules."""

    def embed(data: bytes) -> np.ndarray:
        image = decode_image(data, max_bytes=settings.max_upload_bytes, max_pixels=settings.max_image_pixels)
        return single_face(pipeline, image.pixels).embedding

    return embed


def view_renderer(
    pipeline: VisionPipeline, settings: Settings, augmenter: ViewAugmenter
) -> Callable[[bytes], list[SyntheticView]]:
    """``bytes → synthetic views`` for :func:`gallery.service.reembed_store`, with enrollment's rules."""

    def render(data: bytes) -> list[SyntheticView]:
        image = decode_image(data, max_bytes=settings.max_upload_bytes, max_pixels=settings.max_image_pixels)
        return augmenter.render(pipeline, image.pixels, single_face(pipeline, image.pixels))

    return render
