"""One row per detected face of a dataset, under one image condition, for open-set fits and checks.

The open-set model (:mod:`service.calibration`) is fitted and checked across datasets (Pointing'04 and
LFW), image conditions (:mod:`evaluation.degradations`) and gallery sizes. All of that only
needs, per image, the subject's unit embedding and what the service knows about the face (pose,
detector score, face size, the embedding's raw norm), so the vision models run once per image and
condition and the rest is numpy. Rows are made with the service's own pipeline; the file cache is keyed
by the dataset, the condition and :func:`evaluation.analysis.vision_key` (the vision code and
settings), so a model or code change never reuses stale rows.

Which face: Pointing'04 shows one person (the largest face, as a first frame is read); LFW labels the
face at the image centre (its README), so the detection nearest the centre is its subject.

Usage::

    table = face_table(pipeline, "lfw_deepfunneled", "grey_tight", cache_dir=Path("out/cache"))
    table.embeddings[table.identities == "AJ_Cook"]
"""

from __future__ import annotations

import csv
import hashlib
import logging
import zlib
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from evaluation.analysis import labelled_box, vision_key
from evaluation.datasets import dataset_root, load_dataset
from evaluation.degradations import DEGRADATIONS
from service.recognition import face_side
from service.vision.align import align_face
from service.vision.pipeline import VisionPipeline

__all__ = ["IMAGE_SUFFIXES", "LFW", "POINTING04", "FaceTable", "face_table", "folder_table", "lfw_sample"]

logger = logging.getLogger(__name__)

#: Image files an operator's folder may hold (``activeface calibrate``).
IMAGE_SUFFIXES = frozenset({".jpg", ".jpeg", ".png", ".bmp", ".webp"})
POINTING04 = "pointing04"
LFW = "lfw_deepfunneled"
_TABLE_VERSION = 1


@dataclass(frozen=True, slots=True)
class FaceTable:
    """Column arrays, one row per image whose subject was found.

    ``series`` is Pointing'04's recording series ("1"/"2"; "" for LFW); ``tilt``/``pan`` its labels
    (NaN for LFW); ``norm`` the embedding's length before normalisation (a quality estimate).
    """

    dataset: str
    condition: str
    keys: npt.NDArray[np.str_]
    identities: npt.NDArray[np.str_]
    series: npt.NDArray[np.str_]
    tilt: npt.NDArray[np.float64]
    pan: npt.NDArray[np.float64]
    embeddings: npt.NDArray[np.float32]
    norm: npt.NDArray[np.float64]
    det_score: npt.NDArray[np.float64]
    face_size: npt.NDArray[np.float64]
    yaw: npt.NDArray[np.float64]
    pitch: npt.NDArray[np.float64]
    images: int  # images read, found or not

    def __len__(self) -> int:
        return len(self.keys)

    def select(self, mask: npt.NDArray[np.bool_]) -> FaceTable:
        """The rows where ``mask`` is true."""
        return FaceTable(
            dataset=self.dataset,
            condition=self.condition,
            keys=self.keys[mask],
            identities=self.identities[mask],
            series=self.series[mask],
            tilt=self.tilt[mask],
            pan=self.pan[mask],
            embeddings=self.embeddings[mask],
            norm=self.norm[mask],
            det_score=self.det_score[mask],
            face_size=self.face_size[mask],
            yaw=self.yaw[mask],
            pitch=self.pitch[mask],
            images=int(mask.sum()),
        )


@dataclass(frozen=True, slots=True)
class _Image:
    path: Path
    key: str
    identity: str
    series: str
    tilt: float
    pan: float
    box: tuple[int, int, int, int] | None


def lfw_sample(
    root: Path, *, per_person: int = 4, singles: int = 2000, seed: int = 0
) -> list[tuple[str, str]]:
    """``(relative path, identity)`` of an LFW sample: up to ``per_person`` photos of every person with
    two or more (sorted, first ones), and ``singles`` people with exactly one (seeded), who can only
    ever be strangers. Sampling per person keeps a few politicians from dominating (LFW's README)."""
    rows: dict[str, list[str]] = {}
    with (root / "manifest.csv").open(newline="", encoding="utf-8") as fh:
        for row in csv.DictReader(fh):
            rows.setdefault(row["identity"], []).append(row["path"])
    multi = sorted(p for p, paths in rows.items() if len(paths) >= 2)
    single = sorted(p for p, paths in rows.items() if len(paths) == 1)
    rng = np.random.default_rng(seed)
    chosen_single = sorted(rng.choice(single, size=min(singles, len(single)), replace=False).tolist())
    out = [(path, p) for p in multi for path in sorted(rows[p])[:per_person]]
    out += [(rows[p][0], p) for p in chosen_single]
    return out


def _images(dataset: str, root: Path) -> list[_Image]:
    if dataset == POINTING04:
        ds = load_dataset(POINTING04, root=root.parent)
        return [
            _Image(
                path=img.path,
                key=img.path.relative_to(root).as_posix(),
                identity=img.identity,
                series=img.series,
                tilt=float(img.tilt_deg),
                pan=float(img.yaw_deg),
                box=labelled_box(img),
            )
            for img in ds.images
        ]
    if dataset == LFW:
        return [
            _Image(root / rel, rel, ident, "", float("nan"), float("nan"), None)
            for rel, ident in lfw_sample(root)
        ]
    raise ValueError(f"unknown dataset {dataset!r}; known: {POINTING04}, {LFW}")


#: One analysed face: unit embedding, raw norm, detector score, face side, yaw, pitch.
_Analysis = tuple[np.ndarray, float, float, float, float, float]


def _analyse(pipeline: VisionPipeline, image: _Image, condition: str, centre: bool) -> _Analysis | None:
    pixels = cv2.imread(str(image.path), cv2.IMREAD_COLOR)
    if pixels is None:
        return None
    if condition != "clean":
        rng = np.random.default_rng(zlib.crc32(f"{condition}|{image.key}".encode()))
        pixels = DEGRADATIONS[condition](pixels, rng, box=image.box)
    detections = pipeline.detector.infer(pixels)
    if not detections:
        return None
    h, w = pixels.shape[:2]
    if centre:
        d = min(
            detections,
            key=lambda d: (d.box[0] + d.box[2] / 2 - w / 2) ** 2 + (d.box[1] + d.box[3] / 2 - h / 2) ** 2,
        )
    else:
        d = max(detections, key=lambda d: d.area)
    crop = align_face(pixels, d.landmarks, size=pipeline.embedder.input_size[0])
    unit, norms = pipeline.embedder.infer_with_norms([crop])
    pose = pipeline.pose.infer(d.landmarks, (w, h))
    return unit[0], float(norms[0]), float(d.score), face_side(d.box), pose.yaw, pose.pitch


def face_table(
    pipeline: VisionPipeline,
    dataset: str,
    condition: str = "clean",
    *,
    cache_dir: Path | None = None,
    datasets_root: Path | None = None,
    threads: int = 1,
) -> FaceTable:
    """Analyse every image of ``dataset`` (LFW: :func:`lfw_sample`) under ``condition``, or read the
    cached table. About 40 ms an image on one core."""
    if condition not in DEGRADATIONS:
        raise ValueError(f"unknown condition {condition!r}; known: {', '.join(DEGRADATIONS)}")
    base = datasets_root or dataset_root()
    root = base / dataset
    digest = hashlib.sha256(
        f"{_TABLE_VERSION}|{dataset}|{vision_key(pipeline, condition)}".encode()
    ).hexdigest()[:12]
    cache = None if cache_dir is None else cache_dir / f"faces-{dataset}-{condition}-{digest}.npz"
    if cache is not None and cache.is_file():
        data = np.load(cache, allow_pickle=False)
        return FaceTable(
            dataset=dataset,
            condition=condition,
            images=int(data["images"]),
            **{k: data[k] for k in data.files if k != "images"},
        )
    images = _images(dataset, root)
    logger.info("analysing %d %s images (%s)", len(images), dataset, condition)
    table = _table(pipeline, dataset, condition, images, centre=dataset == LFW, threads=threads)
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache.with_suffix(".tmp.npz")
        np.savez(tmp, images=np.array(table.images), **{k: getattr(table, k) for k in _COLUMNS})
        tmp.replace(cache)
    return table


def folder_table(pipeline: VisionPipeline, root: Path, *, threads: int = 1) -> tuple[FaceTable, list[Path]]:
    """An operator's labelled folder ``root/<person>/<image>`` as a table (the largest face of each
    image, the service's first-frame rule), and the images where no face was found."""
    images = [
        _Image(path, path.relative_to(root).as_posix(), folder.name, "", float("nan"), float("nan"), None)
        for folder in sorted(p for p in root.iterdir() if p.is_dir())
        for path in sorted(folder.iterdir())
        if path.suffix.lower() in IMAGE_SUFFIXES
    ]
    table = _table(pipeline, root.name, "clean", images, centre=False, threads=threads)
    found = set(table.keys.tolist())
    return table, [im.path for im in images if im.key not in found]


_COLUMNS = (
    "keys",
    "identities",
    "series",
    "tilt",
    "pan",
    "embeddings",
    "norm",
    "det_score",
    "face_size",
    "yaw",
    "pitch",
)


def _table(
    pipeline: VisionPipeline,
    dataset: str,
    condition: str,
    images: Sequence[_Image],
    *,
    centre: bool,
    threads: int,
) -> FaceTable:
    with ThreadPoolExecutor(max_workers=max(1, threads)) as pool:
        results = list(pool.map(lambda im: _analyse(pipeline, im, condition, centre), images))
    found = [(im, r) for im, r in zip(images, results, strict=True) if r is not None]
    dim = pipeline.embedder.dim
    arrays = {
        "keys": np.array([im.key for im, _ in found], dtype=np.str_),
        "identities": np.array([im.identity for im, _ in found], dtype=np.str_),
        "series": np.array([im.series for im, _ in found], dtype=np.str_),
        "tilt": np.array([im.tilt for im, _ in found], dtype=np.float64),
        "pan": np.array([im.pan for im, _ in found], dtype=np.float64),
        "embeddings": np.array([r[0] for _, r in found], dtype=np.float32).reshape(-1, dim),
        "norm": np.array([r[1] for _, r in found], dtype=np.float64),
        "det_score": np.array([r[2] for _, r in found], dtype=np.float64),
        "face_size": np.array([r[3] for _, r in found], dtype=np.float64),
        "yaw": np.array([r[4] for _, r in found], dtype=np.float64),
        "pitch": np.array([r[5] for _, r in found], dtype=np.float64),
    }
    return FaceTable(dataset=dataset, condition=condition, images=len(images), **arrays)  # type: ignore[arg-type]
