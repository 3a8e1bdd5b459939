"""Per-image analysis for the evaluation, computed once and cached on disk.

Every policy only needs, per dataset image, the largest face's embedding, landmarks and estimated pose,
and the embeddings of views synthesized from it at a few yaw changes. Computing these once (in-process,
with the service's own pipeline and synthesizer) makes running a dozen policies × protocols cheap: the
episodes themselves only do gallery searches.

The cache file name (:meth:`AnalysisCache.cache_name`) is derived from the dataset, the embedder
fingerprint, the detector settings, the query scale and a digest of the vision code, so a model, setting
or code change never reuses stale vectors. Entries are keyed by the image path relative to the dataset
root, so a moved dataset folder keeps its cache.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import time
import zlib
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
import numpy.typing as npt

from common.pose import Pose
from evaluation.datasets import DatasetImage
from evaluation.degradations import DEGRADATIONS
from service.active import DetectedFace, delta_key, select_target
from service.calibration import FaceContext
from service.recognition import face_side
from service.vision.pipeline import VisionPipeline

__all__ = [
    "CACHE_VERSION",
    "AnalysisCache",
    "RenderedView",
    "Synthesizer",
    "ViewRecord",
    "labelled_box",
    "record_context",
    "vision_key",
]

logger = logging.getLogger(__name__)

#: Bump when the file layout or what a record means changes.
CACHE_VERSION = 4

_VISION_DIR = Path(__file__).resolve().parents[2] / "service" / "vision"
_DEGRADATIONS_FILE = Path(__file__).resolve().parent / "degradations.py"


class RenderedView(Protocol):
    """What the evaluation reads from one synthesized view (``service.vision.synthesis.SynthesizedView``)."""

    @property
    def image(self) -> np.ndarray: ...
    @property
    def landmarks(self) -> np.ndarray: ...
    @property
    def ok(self) -> bool: ...


class Synthesizer(Protocol):
    """``service.vision.synthesis.ViewSynthesizer``'s batch entry point."""

    def render_many(
        self, image: np.ndarray, landmarks: np.ndarray, deltas: Sequence[float]
    ) -> Sequence[RenderedView]: ...


@dataclass(frozen=True, slots=True, eq=False)
class ViewRecord:
    """One real or synthesized view of an image.

    ``found`` is False when the real frame shows no face, or the synthesizer refused the view; the other
    fields are then zeros. ``pose`` is the estimated head pose (for a synthesized view: estimated from
    the rendered landmarks). ``det_score``, ``face_size`` (box side √(w·h), px) and ``quality`` (the
    embedding's raw norm) are the real face's; a synthesized view keeps its source face's, as the
    service scores it.
    """

    found: bool
    embedding: npt.NDArray[np.float32]
    pose: Pose
    landmarks: npt.NDArray[np.float32]
    det_score: float = 0.0
    face_size: float = 0.0
    quality: float = 0.0

    @property
    def yaw(self) -> float:
        return self.pose.yaw


def labelled_box(image: DatasetImage, scale: float = 1.0) -> tuple[int, int, int, int] | None:
    """The dataset's own face box ``(x, y, w, h)`` of ``image`` at ``scale``, None when not labelled."""
    try:
        cx, cy = float(image.extra["face_center_x"]), float(image.extra["face_center_y"])
        w, h = float(image.extra["face_width"]), float(image.extra["face_height"])
    except (KeyError, ValueError):
        return None
    return (round((cx - w / 2) * scale), round((cy - h / 2) * scale), round(w * scale), round(h * scale))


def record_context(record: ViewRecord) -> FaceContext:
    """What the service's confidence model reads about the face of ``record`` (for a synthesized view
    this equals :func:`service.recognition.view_context` of its source, which the record copies)."""
    return FaceContext(
        yaw=record.pose.yaw,
        pitch=record.pose.pitch,
        det_score=record.det_score,
        face_size=record.face_size,
        quality=record.quality,
    )


@dataclass(frozen=True, slots=True)
class _Job:
    image: DatasetImage
    deltas: tuple[float, ...]
    frontal: bool  # also render Δ = -yaw (known only once the real frame is analysed)
    need_real: bool


_ZERO_POSE = Pose(yaw=0.0, pitch=0.0, roll=0.0)


def _file_digest(paths: Iterable[Path]) -> str:
    digest = hashlib.sha256()
    for path in sorted(paths):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:12]


def vision_code_digest() -> str:
    """Digest of every file under ``service/vision`` (code and assets): results depend on all of them."""
    return _file_digest(p for p in _VISION_DIR.rglob("*") if p.is_file() and "__pycache__" not in p.parts)


def vision_key(pipeline: VisionPipeline, degradation: str) -> str:
    """Everything a face's analysis under ``degradation`` depends on: the embedder, the detector's
    settings, the vision code and assets, and the degradation's code."""
    det = pipeline.detector
    return "|".join(
        (
            pipeline.embedder.fingerprint,
            f"{det.score_threshold}|{det.fallback_threshold}|{det.max_side}|{det.min_face_size}",
            vision_code_digest(),
            f"degradation={degradation}|{_file_digest([_DEGRADATIONS_FILE])}",
        )
    )


class AnalysisCache:
    """Real and synthesized view records per dataset image, filled in bulk or lazily.

    Usage::

        name = AnalysisCache.cache_name(dataset="pointing04", pipeline=pipeline, scale=1.0)
        cache = AnalysisCache(pipeline=pipeline, synthesizer=ViewSynthesizer(), root=dataset.root,
                              cache_file=Path("out/cache") / name)
        cache.precompute(dataset.images, deltas=(-15.0, 15.0), threads=2)
        cache.real(image).embedding, cache.synth(image, 15.0).found
        cache.save()

    Parameters:
        pipeline: the service's vision pipeline (detector, embedder, pose).
        synthesizer: renders views at yaw changes; None means every synthesized view is "not found".
        cache_file: ``.npz`` to load from (if present) and :meth:`save` to.
        scale: images are downscaled by this factor before analysis (protocol (c): a distant robot);
            synthesized views are rendered from the downscaled frame.
        root: dataset folder; keys are paths relative to it (absolute paths otherwise).
        degradation: a name of :data:`evaluation.degradations.DEGRADATIONS`, applied to every
            frame after the downscale, with a generator seeded by the image's key (reproducible) and the
            dataset's labelled face box when it has one (``face_center_x`` … columns).

    Thread-safety: :meth:`precompute` runs the models in a thread pool but writes the records from the
    calling thread; the reading methods are meant for one thread.
    """

    def __init__(
        self,
        *,
        pipeline: VisionPipeline,
        synthesizer: Synthesizer | None = None,
        cache_file: Path | None = None,
        scale: float = 1.0,
        root: Path | None = None,
        degradation: str = "clean",
    ) -> None:
        if not 0.0 < scale <= 1.0:
            raise ValueError(f"scale must be in (0, 1], got {scale!r}")
        self.pipeline = pipeline
        self.synthesizer = synthesizer
        self.cache_file = cache_file
        self.scale = float(scale)
        self.root = root
        if degradation not in DEGRADATIONS:
            raise ValueError(f"unknown degradation {degradation!r}; known: {', '.join(DEGRADATIONS)}")
        self.degradation = degradation
        self._real: dict[str, ViewRecord] = {}
        self._synth: dict[str, dict[float, ViewRecord]] = {}  # image key -> Δ -> record
        self._keys: dict[Path, str] = {}
        self._dirty = False
        self.computed = 0  # images analysed by this object (not loaded from the file)
        if cache_file is not None and cache_file.is_file():
            self._load(cache_file)

    @staticmethod
    def cache_name(
        *,
        dataset: str,
        pipeline: VisionPipeline,
        scale: float,
        synthesizer: bool = True,
        degradation: str = "clean",
    ) -> str:
        """File name identifying everything the records depend on."""
        parts = (
            f"v{CACHE_VERSION}",
            f"scale={scale}",
            f"synth={synthesizer}",
            vision_key(pipeline, degradation),
        )
        digest = hashlib.sha256("|".join(parts).encode()).hexdigest()[:12]
        tag = "" if degradation == "clean" else f"-{degradation}"
        return f"{dataset}{tag}-x{scale:g}-{digest}.npz"

    def key(self, image: DatasetImage) -> str:
        """The record key of ``image``: its path relative to :attr:`root` when under it."""
        path = image.path
        known = self._keys.get(path)
        if known is not None:
            return known
        key = path.as_posix()
        if self.root is not None:
            with contextlib.suppress(ValueError):  # not under the root: keep the absolute path
                key = path.relative_to(self.root).as_posix()
        self._keys[path] = key  # episodes ask for keys thousands of times; relative_to is slow
        return key

    def __len__(self) -> int:
        return len(self._real)

    @property
    def synth_count(self) -> int:
        """Synthesized-view records held (refused views included)."""
        return sum(len(v) for v in self._synth.values())

    # -- computing ---------------------------------------------------------------------------------

    def read_pixels(self, image: DatasetImage) -> np.ndarray:
        """The image as the evaluation sees it (BGR, downscaled by :attr:`scale`)."""
        pixels = cv2.imread(str(image.path), cv2.IMREAD_COLOR)
        if pixels is None:
            raise FileNotFoundError(f"cannot read {image.path}")
        if self.scale != 1.0:
            h, w = pixels.shape[:2]
            size = (max(1, round(w * self.scale)), max(1, round(h * self.scale)))
            # INTER_AREA: what a camera further away records, without aliasing.
            pixels = cv2.resize(pixels, size, interpolation=cv2.INTER_AREA)
        if self.degradation != "clean":
            seed = zlib.crc32(f"{self.degradation}|{self.key(image)}".encode())
            box = labelled_box(image, self.scale)
            pixels = DEGRADATIONS[self.degradation](pixels, np.random.default_rng(seed), box=box)
        return pixels

    def _empty(self) -> ViewRecord:
        return ViewRecord(
            found=False,
            embedding=np.zeros(self.pipeline.embedder.dim, np.float32),
            pose=_ZERO_POSE,
            landmarks=np.zeros((5, 2), np.float32),
        )

    def _compute(self, job: _Job) -> tuple[ViewRecord | None, dict[float, ViewRecord]]:
        """Analyse one image (pure: returns records, stores nothing). Runs in worker threads."""
        pixels = self.read_pixels(job.image)
        known = self._real.get(self.key(job.image))
        if known is None or job.need_real:
            faces = self.pipeline.analyze(pixels).faces
            # The service's own first-frame rule picks the subject (the largest face).
            index = select_target([DetectedFace(box=f.detection.box, embedding=f.embedding) for f in faces])
            if index is None:
                return self._empty(), {}
            face = faces[index]
            real = ViewRecord(
                found=True,
                embedding=np.asarray(face.embedding, np.float32),
                pose=face.pose,
                landmarks=np.asarray(face.detection.landmarks, np.float32),
                det_score=float(face.detection.score),
                face_size=face_side(face.detection.box),
                quality=face.quality,
            )
        else:
            real = known
        if not real.found:
            return real, {}
        deltas = [delta_key(d) for d in job.deltas]
        if job.frontal:
            deltas.append(delta_key(-real.yaw))
        deltas = sorted(set(deltas))
        synth: dict[float, ViewRecord] = {}
        if deltas and self.synthesizer is not None:
            views = self.synthesizer.render_many(pixels, real.landmarks, deltas)
            ok = [(d, v) for d, v in zip(deltas, views, strict=True) if v.ok]
            if ok:
                # Exactly what the service does with a rendered view (service.next_move): align each
                # view on its rendered landmarks, embed all in one batch.
                embeddings = self.pipeline.embed_views(
                    [(v.image, np.asarray(v.landmarks, np.float32)) for _, v in ok]
                )
                h, w = pixels.shape[:2]
                for (d, v), emb in zip(ok, embeddings, strict=True):
                    lms = np.asarray(v.landmarks, np.float32)
                    synth[d] = ViewRecord(
                        found=True,
                        embedding=np.asarray(emb, np.float32),
                        pose=self.pipeline.pose.infer(lms, (w, h)),
                        landmarks=lms,
                        det_score=real.det_score,
                        face_size=real.face_size,
                        quality=real.quality,
                    )
        for d in deltas:
            synth.setdefault(d, self._empty())
        return (real if known is None or job.need_real else None), synth

    def _store(self, image: DatasetImage, result: tuple[ViewRecord | None, dict[float, ViewRecord]]) -> None:
        key = self.key(image)
        real, synth = result
        if real is not None:
            self._real[key] = real
        for d, record in synth.items():
            self._synth.setdefault(key, {})[d] = record
        self._dirty = True
        self.computed += 1

    def _missing(self, image: DatasetImage, deltas: Sequence[float], frontal: bool) -> _Job | None:
        key = self.key(image)
        real = self._real.get(key)
        if real is None:
            return _Job(image, tuple(deltas), frontal, need_real=True)
        if not real.found:
            return None
        wanted = [delta_key(d) for d in deltas] + ([delta_key(-real.yaw)] if frontal else [])
        have = self._synth.get(key, {})
        todo = tuple(d for d in wanted if d not in have)
        return _Job(image, todo, False, need_real=False) if todo else None

    def precompute(
        self,
        images: Iterable[DatasetImage],
        *,
        deltas: Sequence[float] = (),
        frontal: bool = False,
        threads: int = 1,
    ) -> int:
        """Fill the cache for ``images``: real views, synthesized views at ``deltas`` and, with
        ``frontal``, the view synthesized at Δ = -(estimated yaw). Returns how many images were analysed.
        """
        jobs = [job for img in dict.fromkeys(images) if (job := self._missing(img, deltas, frontal))]
        if not jobs:
            return 0
        started = time.perf_counter()
        logger.info(
            "analysing %d images at scale %g (deltas %s%s) with %d threads",
            len(jobs),
            self.scale,
            [float(d) for d in deltas],
            " + frontal" if frontal else "",
            threads,
        )
        step = max(1, len(jobs) // 10)
        if threads <= 1:
            for i, job in enumerate(jobs, 1):
                self._store(job.image, self._compute(job))
                if i % step == 0:
                    logger.info("  %d/%d images (%.0f s)", i, len(jobs), time.perf_counter() - started)
        else:
            # onnxruntime and OpenCV release the GIL, so a thread pool keeps every core busy.
            with ThreadPoolExecutor(max_workers=threads) as pool:
                for i, (job, result) in enumerate(zip(jobs, pool.map(self._compute, jobs), strict=True), 1):
                    self._store(job.image, result)
                    if i % step == 0:
                        logger.info("  %d/%d images (%.0f s)", i, len(jobs), time.perf_counter() - started)
        logger.info("analysed %d images in %.1f s", len(jobs), time.perf_counter() - started)
        return len(jobs)

    # -- reading -----------------------------------------------------------------------------------

    def real(self, image: DatasetImage) -> ViewRecord:
        """The real frame's record (computed now if missing)."""
        key = self.key(image)
        if key not in self._real:
            self._store(image, self._compute(_Job(image, (), False, need_real=True)))
        return self._real[key]

    def synth(self, image: DatasetImage, delta: float) -> ViewRecord:
        """The view synthesized from ``image`` at yaw change ``delta`` (computed now if missing)."""
        d = delta_key(delta)
        key = self.key(image)
        if d not in self._synth.get(key, {}):
            if not self.real(image).found:
                return self._empty()
            self._store(image, self._compute(_Job(image, (d,), False, need_real=False)))
        return self._synth[key][d]

    def stored(self, image: DatasetImage) -> list[tuple[float | None, ViewRecord]]:
        """Every record held for ``image``: ``(None, real)``, then ``(Δ, synthesized)``; computes nothing."""
        key = self.key(image)
        real = self._real.get(key)
        if real is None:
            return []
        return [(None, real), *self._synth.get(key, {}).items()]

    # -- persistence -------------------------------------------------------------------------------

    def save(self) -> None:
        """Write the cache file (atomically) if anything was computed since loading."""
        if self.cache_file is None or not self._dirty:
            return
        self.cache_file.parent.mkdir(parents=True, exist_ok=True)
        dim = self.pipeline.embedder.dim
        arrays: dict[str, np.ndarray] = {"version": np.array(CACHE_VERSION)}
        flat = [(key, d, r) for key, views in self._synth.items() for d, r in views.items()]
        for prefix, keys, records in (
            ("real", list(self._real), list(self._real.values())),
            ("synth", [k for k, _, _ in flat], [r for _, _, r in flat]),
        ):
            # Unicode (not object) arrays, so loading never needs pickle.
            arrays[f"{prefix}_keys"] = np.array(keys, dtype=str)
            arrays[f"{prefix}_found"] = np.array([r.found for r in records], bool)
            arrays[f"{prefix}_emb"] = (
                np.stack([r.embedding for r in records]) if records else np.zeros((0, dim), np.float32)
            )
            # float64: Δ = -yaw keys are derived from the yaw, so it must round-trip exactly.
            arrays[f"{prefix}_pose"] = np.array(
                [(r.pose.yaw, r.pose.pitch, r.pose.roll) for r in records], np.float64
            ).reshape(-1, 3)
            arrays[f"{prefix}_det"] = np.array(
                [(r.det_score, r.face_size, r.quality) for r in records], np.float64
            ).reshape(-1, 3)
            arrays[f"{prefix}_lms"] = (
                np.stack([r.landmarks for r in records]) if records else np.zeros((0, 5, 2), np.float32)
            )
        arrays["synth_deltas"] = np.array([d for _, d, _ in flat], np.float64)
        tmp = self.cache_file.with_name(self.cache_file.name + ".tmp.npz")
        np.savez_compressed(tmp, **arrays)  # type: ignore[arg-type]
        os.replace(tmp, self.cache_file)
        self._dirty = False
        logger.info(
            "saved %d real and %d synthesized records to %s",
            len(self._real),
            self.synth_count,
            self.cache_file,
        )

    def _load(self, path: Path) -> None:
        try:
            data = np.load(path, allow_pickle=False)
            if int(data["version"]) != CACHE_VERSION:
                logger.warning("ignoring %s: cache version %s", path, int(data["version"]))
                return
            for prefix in ("real", "synth"):
                keys, found, emb = data[f"{prefix}_keys"], data[f"{prefix}_found"], data[f"{prefix}_emb"]
                poses, lms, det = data[f"{prefix}_pose"], data[f"{prefix}_lms"], data[f"{prefix}_det"]
                deltas = data["synth_deltas"] if prefix == "synth" else None
                for i, key in enumerate(keys):
                    record = ViewRecord(
                        found=bool(found[i]),
                        embedding=emb[i].astype(np.float32),
                        pose=Pose(yaw=float(poses[i, 0]), pitch=float(poses[i, 1]), roll=float(poses[i, 2])),
                        landmarks=lms[i].astype(np.float32),
                        det_score=float(det[i, 0]),
                        face_size=float(det[i, 1]),
                        quality=float(det[i, 2]),
                    )
                    if deltas is None:
                        self._real[str(key)] = record
                    else:
                        self._synth.setdefault(str(key), {})[float(deltas[i])] = record
        except (OSError, KeyError, ValueError) as exc:
            # A corrupt or foreign file only costs a recomputation.
            logger.warning("ignoring unreadable cache %s: %s", path, exc)
            self._real.clear()
            self._synth.clear()
            return
        logger.info(
            "loaded %d real and %d synthesized records from %s", len(self._real), self.synth_count, path
        )
