"""Refit the open-set model, and report the distance threshold, on an operator's labelled folder.

``activeface calibrate DIR [--background DIR2]`` analyses the largest face of every image in
``DIR/<person>/<image>`` with the service's pipeline and

* refits the open-set model (:mod:`service.calibration`) with the shipped procedure
  (:func:`service.calibration.fit.fit_model`) on galleries drawn from the folder
  (:mod:`evaluation.openset`: half of the people who have two or more photos enrolled, up to
  three photos each, every other photo queried, so the rest are strangers). The cohort background is
  ``--background`` (a folder of other people's photos, e.g. the site's visitors) when given, otherwise
  the shipped model's; the session table stays the shipped model's (a folder has no views to move
  between). It writes the model to ``--out`` (set ``ACTIVEFACE_CONFIDENCE_MODEL_PATH`` to it);
* reports the L2 distance threshold from all same-person (genuine) and different-person (impostor)
  pairs: the one maximising balanced accuracy or, with ``--target-far``, the largest whose false-accept
  rate stays at or below the target (``ACTIVEFACE_RECOGNITION_THRESHOLD``, the FRC's scale).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from evaluation.face_table import FaceTable
from evaluation.openset import draw_events, photo_split
from service.calibration import ConfidenceModel
from service.calibration.fit import Background, Event, background_statistics, fit_model

__all__ = ["Calibration", "choose_threshold", "pair_distances", "refit_model"]


@dataclass(frozen=True, slots=True)
class Calibration:
    threshold: float
    tar: float  # genuine pairs accepted (distance < threshold)
    far: float  # impostor pairs accepted
    balanced_accuracy: float
    eer: float
    genuine_pairs: int
    impostor_pairs: int


def refit_model(
    table: FaceTable, *, version: str, base: ConfidenceModel, background: FaceTable | None = None
) -> ConfidenceModel:
    """The open-set model refitted on an operator's ``table`` (see the module docstring)."""
    split = photo_split(table)
    eligible = len(
        np.intersect1d(np.unique(table.identities[split.enrol]), np.unique(table.identities[split.query]))
    )
    if eligible < 3:
        raise ValueError(
            f"{eligible} people have two or more photos with a face; the refit needs at least 3 "
            "(some enrolled, some strangers)"
        )
    size = max(2, eligible // 2)
    events: list[Event] = draw_events(table, table, split, size=size, rounds=8, seed=0)[0]
    people = len(np.unique(table.identities))
    if background is not None:
        stats: Background = background_statistics(background.embeddings, background.identities.tolist())
    else:
        stats = (np.asarray(base.background_mean), np.asarray(base.background_cov))
    return fit_model(
        events,
        background=stats,
        version=version,
        fitted_on=f"{len(table)} labelled faces of {people} people (operator folder)"
        + (f"; background: {len(background)} faces" if background is not None else ""),
        evidence_weight=base.evidence_weight,
        prior=base.prior,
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
