"""Refit the confidence model, and report the distance threshold, on an operator's labelled folder.

``activeface calibrate DIR`` analyses the largest face of every image in ``DIR/<person>/<image>`` with
the service's pipeline and

* refits the calibrated confidence model (:mod:`service.calibration`) on open-set events drawn from the
  folder (:func:`clients.evaluation.calibration.build_events`: random halves of the people enrolled,
  every face queried), keeping the shipped model's weights for poses the folder does not cover, and
  writes it to ``--out`` (set ``ACTIVEFACE_CONFIDENCE_MODEL_PATH`` to it);
* reports the L2 distance threshold from all same-person (genuine) and different-person (impostor)
  pairs: the one maximising balanced accuracy or, with ``--target-far``, the largest whose false-accept
  rate stays at or below the target (``ACTIVEFACE_RECOGNITION_THRESHOLD``, the FRC's scale).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from clients.evaluation.calibration import LabelledFace, build_events
from service.active import DetectedFace, select_target
from service.calibration import ConfidenceModel
from service.calibration.fit import fit_model
from service.recognition import face_context
from service.vision.pipeline import VisionPipeline

__all__ = [
    "Calibration",
    "choose_threshold",
    "embed_folder",
    "labelled_faces",
    "pair_distances",
    "refit_model",
]

IMAGE_SUFFIXES = frozenset({".jpg", ".jpeg", ".png", ".bmp", ".webp"})


@dataclass(frozen=True, slots=True)
class Calibration:
    threshold: float
    tar: float  # genuine pairs accepted (distance < threshold)
    far: float  # impostor pairs accepted
    balanced_accuracy: float
    eer: float
    genuine_pairs: int
    impostor_pairs: int


def labelled_faces(pipeline: VisionPipeline, root: Path) -> tuple[list[LabelledFace], list[Path]]:
    """The subject's face (the service's first-frame rule) of every image under ``root/<label>/``,
    and the images without a face."""
    faces_out: list[LabelledFace] = []
    skipped: list[Path] = []
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        for path in sorted(folder.iterdir()):
            if path.suffix.lower() not in IMAGE_SUFFIXES:
                continue
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            faces = pipeline.analyze(image).faces if image is not None else ()
            index = select_target([DetectedFace(box=f.detection.box, embedding=f.embedding) for f in faces])
            if index is None:
                skipped.append(path)
                continue
            face = faces[index]
            faces_out.append(LabelledFace(folder.name, face.embedding, face_context(face), str(path)))
    return faces_out, skipped


def embed_folder(pipeline: VisionPipeline, root: Path) -> tuple[np.ndarray, list[str], list[Path]]:
    """Embed the subject's face of every image under ``root/<label>/``; images with no face are skipped."""
    faces, skipped = labelled_faces(pipeline, root)
    dim = pipeline.embedder.dim
    vectors = np.stack([f.embedding for f in faces]) if faces else np.zeros((0, dim), np.float32)
    return vectors, [f.identity for f in faces], skipped


def refit_model(faces: list[LabelledFace], *, version: str, base: ConfidenceModel) -> ConfidenceModel:
    """The confidence model refitted on ``faces`` (see the module docstring)."""
    events = build_events(faces, faces)
    people = len({f.identity for f in faces})
    return fit_model(
        events,
        version=version,
        fitted_on=f"{len(faces)} labelled faces of {people} people (operator folder)",
        yaw_edges=base.yaw_edges,
        evidence_weight=base.evidence_weight,
        fallback=base,
    )


def pair_distances(vectors: np.ndarray, labels: Iterable[str]) -> tuple[np.ndarray, np.ndarray]:
    """All unordered pairs' L2 distances, split into (genuine, impostor)."""
    label_arr = np.asarray(list(labels))
    gram = np.clip(vectors @ vectors.T, -1.0, 1.0)
    dist = np.sqrt(np.maximum(0.0, 2.0 - 2.0 * gram))
    upper = np.triu_indices(len(vectors), k=1)
    same = label_arr[upper[0]] == label_arr[upper[1]]
    values = dist[upper]
    return values[same], values[~same]


def choose_threshold(
    genuine: np.ndarray, impostor: np.ndarray, *, target_far: float | None = None
) -> Calibration:
    """Threshold on L2 distance from the pair distances (see the module docstring)."""
    if len(genuine) == 0 or len(impostor) == 0:
        raise ValueError(
            "calibration needs at least one genuine and one impostor pair (≥ 2 people, one with ≥ 2 images)"
        )
    candidates = np.unique(np.concatenate([genuine, impostor, [0.0, 2.0]]))
    # Midpoints between observed distances: the decision `distance < threshold` is then unambiguous.
    candidates = np.concatenate([(candidates[:-1] + candidates[1:]) / 2, [2.0]])
    g_sorted, i_sorted = np.sort(genuine), np.sort(impostor)
    tar = np.searchsorted(g_sorted, candidates, side="left") / len(g_sorted)
    far = np.searchsorted(i_sorted, candidates, side="left") / len(i_sorted)
    balanced = (tar + (1.0 - far)) / 2.0
    if target_far is None:
        best = int(np.argmax(balanced))
    else:
        allowed = np.nonzero(far <= target_far)[0]
        if allowed.size == 0:
            raise ValueError(f"no threshold reaches FAR ≤ {target_far}")
        best = int(allowed[-1])
    eer_index = int(np.argmin(np.abs((1.0 - tar) - far)))
    return Calibration(
        threshold=float(candidates[best]),
        tar=float(tar[best]),
        far=float(far[best]),
        balanced_accuracy=float(balanced[best]),
        eer=float(((1.0 - tar[eer_index]) + far[eer_index]) / 2.0),
        genuine_pairs=len(genuine),
        impostor_pairs=len(impostor),
    )
