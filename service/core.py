"""Build and tear down everything a running service holds: models, pipeline, gallery, recognizer.

:func:`build_core` is what the app's lifespan calls (and what in-process tools such as the evaluation
and the benchmarks call without HTTP). Nothing here imports FastAPI.
"""

from __future__ import annotations

import logging
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from gallery.index import set_search_threads
from gallery.service import Gallery
from gallery.store import open_store
from service.config import Settings
from service.enrollment_views import ViewAugmenter
from service.recognition import Recognizer
from service.sessions import SessionStore, open_session_store
from service.vision.detector import YuNetDetector
from service.vision.embedder import SFaceEmbedder
from service.vision.image import DecodeBudget, DecodedImage, decode_image
from service.vision.models import DETECTOR, EMBEDDER, EMBEDDER_INT8, ModelSpec, prepare_model
from service.vision.pipeline import VisionPipeline
from service.vision.pose import HeadPoseEstimator
from service.vision.synthesis import ViewSynthesizer

if TYPE_CHECKING:
    from gallery.sync import GallerySync

__all__ = ["Core", "GalleryLoading", "build_core", "build_pipeline"]

logger = logging.getLogger(__name__)


@dataclass(slots=True)
class Core:
    """The service's long-lived objects; owned by the app lifespan, closed on shutdown."""

    settings: Settings
    pipeline: VisionPipeline
    gallery: Gallery
    recognizer: Recognizer
    synthesizer: ViewSynthesizer
    sessions: SessionStore
    # Renders each enrolled face at the configured poses (synthetic samples); names the gallery's renderer.
    enrollment_views: ViewAugmenter
    # Follows the shared gallery's change sequence when it lives in PostgreSQL (several replicas).
    gallery_sync: GallerySync | None = None
    # Decoded pixels held at once by this replica's requests (None: unbounded, e.g. offline tools).
    decode_budget: DecodeBudget | None = None

    def decode(self, data: bytes, *, media_type: str | None = None) -> DecodedImage:
        """Decode an uploaded image under this service's byte and pixel limits (4xx errors on bad input)."""
        return decode_image(
            data,
            max_bytes=self.settings.max_upload_bytes,
            max_pixels=self.settings.max_image_pixels,
            media_type=media_type,
            budget=self.decode_budget,
        )

    def close(self) -> None:
        # Stop following first, so no change is applied to a gallery that is closing.
        if self.gallery_sync is not None:
            self.gallery_sync.stop()
        self.sessions.close()
        self.gallery.close()


def _model_path(override: Path | None, *, settings: Settings, spec: ModelSpec) -> Path:
    if override is not None:
        if not override.is_file():
            raise FileNotFoundError(f"configured model file {override} does not exist")
        return override
    return prepare_model(spec, cache_dir=settings.models_dir)


def build_pipeline(settings: Settings) -> VisionPipeline:
    """Convert (once, cached) and load the models named by ``settings``."""
    detector = YuNetDetector(
        _model_path(settings.detector_path, settings=settings, spec=DETECTOR),
        score_threshold=settings.detector_score_threshold,
        fallback_threshold=settings.detector_fallback,
        max_side=settings.detector_max_side,
        min_face_size=settings.min_face_size,
        max_faces=settings.max_faces,
        extra_views=settings.detector_extra_views,
        threads=settings.threads,
    )
    spec = EMBEDDER_INT8 if settings.precision == "int8" else EMBEDDER
    embedder = SFaceEmbedder(
        _model_path(settings.embedder_path, settings=settings, spec=spec),
        threads=settings.threads,
        source_digest=None if settings.embedder_path else spec.space_digest,
        batching=settings.embed_batching,
        batch_wait_s=settings.embed_batch_wait_ms / 1e3,
        max_queue=settings.embed_queue_faces,
        queue_wait_s=settings.decode_wait_s,
    )
    pose = HeadPoseEstimator(focal_scale=settings.camera_focal_scale)
    return VisionPipeline(detector=detector, embedder=embedder, pose=pose)


@dataclass(slots=True)
class GalleryLoading:
    """How far the gallery has loaded (for readiness): updated by :meth:`Gallery.open`'s progress calls."""

    loaded: int = 0
    total: int = 0
    started: bool = False

    def __call__(self, loaded: int, total: int) -> None:
        self.loaded, self.total = loaded, total


def build_core(
    settings: Settings,
    *,
    pipeline: VisionPipeline | None = None,
    synthesizer: ViewSynthesizer | None = None,
    loading: GalleryLoading | None = None,
) -> Core:
    """Load models and open the gallery; ``pipeline``/``synthesizer`` may be shared (tests, tools).

    ``loading`` is told how many faces are loaded as the gallery opens.
    """
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    set_search_threads(settings.search_threads)
    pipeline = pipeline or build_pipeline(settings)
    # Share the pipeline's pose estimator so synthesis and /recognize report the same source pose.
    pose = pipeline.pose if isinstance(pipeline.pose, HeadPoseEstimator) else None
    if synthesizer is None:
        synthesizer = ViewSynthesizer(pose_estimator=pose)
    enrollment_views = ViewAugmenter.from_settings(settings, pose_estimator=pose)
    url = settings.resolved_gallery_url
    store = open_store(
        url,
        timeout_s=settings.gallery_timeout_s,
        lock_timeout_s=settings.gallery_lock_timeout_s,
        idle_in_transaction_s=settings.gallery_idle_in_transaction_s,
    )
    since: int | None = None
    if urllib.parse.urlsplit(url).scheme.startswith("postgres"):
        from gallery.store.postgres import PostgresStore

        assert isinstance(store, PostgresStore)
        # Read the change position BEFORE loading the index, so no change between the two is missed.
        since = store.last_change_seq()
    if loading is not None:
        loading.started = True
    gallery = Gallery.open(
        store=store,
        embedder_fingerprint=pipeline.embedder.fingerprint,
        dim=pipeline.embedder.dim,
        index_config=settings.index_config,
        snapshot=settings.index_snapshot_path,
        progress=loading,
        renderer_fingerprint=enrollment_views.fingerprint,
    )
    gallery_sync = None
    if since is not None:
        from gallery.sync import GallerySync

        gallery_sync = GallerySync(
            gallery=gallery,
            store=store,  # type: ignore[arg-type]
            since=since,
            poll_interval_s=settings.gallery_sync_poll_s,
            changes_retention_s=settings.gallery_changes_retention_s,
        )
        gallery_sync.start()
    recognizer = Recognizer.from_settings(settings, pipeline=pipeline, gallery=gallery)
    logger.info("gallery open: %d faces", gallery.count_faces())  # the URL may hold credentials
    sessions = open_session_store(
        settings.sessions_url,
        ttl_s=settings.session_ttl_s,
        key_prefix=settings.sessions_key_prefix,
        timeout_s=settings.sessions_timeout_s,
    )
    return Core(
        settings=settings,
        pipeline=pipeline,
        gallery=gallery,
        recognizer=recognizer,
        synthesizer=synthesizer,
        sessions=sessions,
        enrollment_views=enrollment_views,
        gallery_sync=gallery_sync,
        decode_budget=DecodeBudget(
            limit_bytes=settings.decode_memory_budget_mb << 20, wait_s=settings.decode_wait_s
        ),
    )
