"""Real SFace embeddings of Pointing'04, made once with the service's own pipeline and cached.

Used by ``bench/gallery_scale.py``: the service's detector, aligner and embedder (``build_pipeline``) run on
every image of ``$ACTIVEFACE_DATASETS/pointing04``; the largest detected face of each image is kept (images
where YuNet finds no face, mostly extreme poses, are skipped). The cache is keyed by the embedder's
fingerprint, so a new model re-embeds.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from evaluation.datasets import load_dataset
from service.config import Settings
from service.core import build_pipeline

__all__ = ["RealEmbeddings", "pointing04_embeddings"]


@dataclass(frozen=True, slots=True)
class RealEmbeddings:
    """One row per image with a detected face: its unit embedding, identity and series."""

    vectors: npt.NDArray[np.float32]
    identities: npt.NDArray[np.str_]
    series: npt.NDArray[np.str_]


def pointing04_embeddings(*, cache_dir: Path, data_dir: Path) -> RealEmbeddings:
    """Embed Pointing'04 (about a minute on one core), or read the cached result."""
    pipeline = build_pipeline(Settings(data_dir=data_dir, threads=1))
    fingerprint = pipeline.embedder.fingerprint
    cache = cache_dir / f"pointing04_sface_{_slug(fingerprint)}.npz"
    if cache.is_file():
        data = np.load(cache)
        return RealEmbeddings(data["vectors"], data["identities"], data["series"])
    dataset = load_dataset("pointing04")
    vectors, identities, series = [], [], []
    for image in dataset:
        frame = cv2.imread(str(image.path))
        if frame is None:
            continue
        faces = pipeline.analyze(frame).faces
        if not faces:
            continue
        face = max(faces, key=lambda f: f.detection.area)
        vectors.append(face.embedding / np.linalg.norm(face.embedding))
        identities.append(image.identity)
        series.append(image.series)
    result = RealEmbeddings(np.asarray(vectors, dtype=np.float32), np.asarray(identities), np.asarray(series))
    cache_dir.mkdir(parents=True, exist_ok=True)
    np.savez(cache, vectors=result.vectors, identities=result.identities, series=result.series)
    return result


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in text)[:80]
