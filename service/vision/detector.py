"""YuNet face detector: pre-processing, onnxruntime inference and the anchor-free decode, written here.

Model contract (any replacement ONNX detector must keep it): one input ``[1, 3, H, W]`` float32 in BGR
order with raw 0..255 values, ``H`` and ``W`` multiples of 32; twelve outputs ``cls_{s}``, ``obj_{s}``
``[1, A_s, 1]``, ``bbox_{s}`` ``[1, A_s, 4]``, ``kps_{s}`` ``[1, A_s, 10]`` for strides ``s`` in 8, 16, 32,
with ``A_s = (H / s) * (W / s)`` anchors in row-major order.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import get_args

import cv2
import numpy as np

from service.vision.runtime import create_session
from service.vision.types import Detection, DetectorView

__all__ = ["VIEWS", "View", "YuNetDetector", "consensus"]

_STRIDES = (8, 16, 32)

#: Extra views of a frame for the consensus pass (see :func:`consensus`): ``mirror`` flips it left to
#: right (YuNet's profile scores are not symmetric); ``pad`` adds a black border of ``PAD_FRACTION`` of
#: the long side, so a head cut by the frame edge or by a tight crop is no longer at the border;
#: ``upscale`` enlarges it ``UPSCALE`` times, so small faces meet the stride-8 anchors at a better size.
View = DetectorView
VIEWS: tuple[View, ...] = get_args(DetectorView)
PAD_FRACTION = 0.25
UPSCALE = 1.5
#: Boxes of two views overlapping at least this much are the same face.
MATCH_IOU = 0.4
#: Each view is decoded down to this score; a face missing from a view counts 0 there.
VIEW_FLOOR = 0.3
# Mirroring swaps image-left and image-right: right eye <-> left eye, right <-> left mouth corner.
_MIRRORED_LANDMARKS = [1, 0, 2, 4, 3]


def _iou(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> float:
    iw = max(0.0, min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = a[2] * a[3] + b[2] * b[3] - inter
    return inter / union if union > 0 else 0.0


def consensus(
    views: Sequence[Sequence[Detection]], *, threshold: float, nms_threshold: float = 0.3
) -> tuple[Detection, ...]:
    """Faces whose score averaged over every view (0 where a view misses them) is at least ``threshold``.

    ``views`` are the detections of the same frame seen several ways, all in the frame's pixels. A box
    of any view is a candidate; its score in another view is that view's best score on a box with IoU
    ≥ ``MATCH_IOU``. Averaging is what keeps false positives down: a face scores similarly in every view,
    while a face-like texture usually fires in one view only. Candidates are then suppressed by NMS on
    the averaged score (ties: the earlier view wins), and each keeps its own box and landmarks.
    """
    n = len(views)
    if n == 0:
        return ()
    candidates: list[Detection] = []
    for view in views:
        for face in view:
            per_view = (
                max((o.score for o in other if _iou(face.box, o.box) >= MATCH_IOU), default=0.0)
                for other in views
            )
            mean = sum(per_view) / n
            if mean >= threshold:
                candidates.append(Detection(box=face.box, landmarks=face.landmarks, score=mean))
    if not candidates:
        return ()
    picked = cv2.dnn.NMSBoxes(
        [list(c.box) for c in candidates], [c.score for c in candidates], threshold, nms_threshold
    )
    return tuple(candidates[i] for i in np.asarray(picked, dtype=np.int64).reshape(-1))


class YuNetDetector:
    """Detect faces with box, 5 landmarks and score.

    Usage::

        detector = YuNetDetector(model_path, score_threshold=0.75, fallback_threshold=0.55)
        detector.prepare(threads=1)
        faces = detector.infer(image_bgr)  # tuple[Detection, ...], largest first

    Args:
        path: converted ONNX file (see :mod:`service.vision.models`).
        score_threshold: minimum ``sqrt(cls * obj)`` score (no default: the service's one place for it is
            ``Settings.detector_score_threshold``).
        fallback_threshold: in a frame where no face reaches ``score_threshold``, the faces scoring at
            least this are returned instead (a second, lower-threshold pass; it costs no second
            inference). None or equal to ``score_threshold`` = one threshold. Choosing both from
            measured recall and false positives: ``bench/detector.py``.
        nms_threshold: IoU above which the lower-scoring box is suppressed.
        max_side: frames are resized so their long side is at most this many pixels before inference.
        min_face_size: faces whose shorter box side is below this (in original pixels) are dropped.
        max_faces: at most this many faces are returned (largest boxes win).
        extra_views: when no face reaches ``fallback_threshold``, the frame is also run as each of these
            views (:data:`VIEWS`) and the faces whose score averaged over the plain frame and every view
            reaches ``fallback_threshold`` are returned (:func:`consensus`; a third pass for hard views:
            profiles, tight crops, small faces). Empty = no such pass. It costs one inference per view,
            only on frames where the first pass finds nothing.
    """

    name = "yunet"

    def __init__(
        self,
        path: Path,
        *,
        score_threshold: float,
        fallback_threshold: float | None = None,
        nms_threshold: float = 0.3,
        max_side: int = 640,
        min_face_size: int = 16,
        max_faces: int = 16,
        extra_views: Sequence[View] = (),
        threads: int = 0,
    ) -> None:
        if not 0.0 <= score_threshold <= 1.0:
            raise ValueError("score_threshold must be in [0, 1]")
        if fallback_threshold is not None and not 0.0 <= fallback_threshold <= score_threshold:
            raise ValueError("fallback_threshold must be in [0, score_threshold]")
        if max_side < 32:
            raise ValueError("max_side must be at least 32")
        unknown = set(extra_views) - set(VIEWS)
        if unknown:
            raise ValueError(f"unknown extra_views {sorted(unknown)}; expected some of {VIEWS}")
        self._path = path
        self.score_threshold = score_threshold
        self.fallback_threshold = score_threshold if fallback_threshold is None else fallback_threshold
        self.nms_threshold = nms_threshold
        self.max_side = max_side
        self.min_face_size = min_face_size
        self.max_faces = max_faces
        self.extra_views: tuple[View, ...] = tuple(extra_views)
        self.prepare(threads=threads)

    def prepare(self, *, threads: int = 0) -> None:
        """(Re)open the session with ``threads`` intra-op threads (0 = onnxruntime's choice)."""
        self._session = create_session(self._path, threads=threads)
        self._input_name = self._session.get_inputs()[0].name
        self._output_names = [o.name for o in self._session.get_outputs()]
        expected = {f"{kind}_{s}" for kind in ("cls", "obj", "bbox", "kps") for s in _STRIDES}
        missing = expected - set(self._output_names)
        if missing:
            raise ValueError(
                f"{self._path} does not follow the YuNet output contract; missing {sorted(missing)}"
            )

    # -- steps ---------------------------------------------------------------------------------

    def _resize(self, image: np.ndarray) -> tuple[np.ndarray, float]:
        """Resize so the long side fits ``max_side``; returns the image and the scale applied."""
        h, w = image.shape[:2]
        scale = min(1.0, self.max_side / max(h, w))
        if scale < 1.0:
            image = cv2.resize(image, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
        return image, scale

    @staticmethod
    def _blob(image: np.ndarray) -> np.ndarray:
        """Zero-pad right/bottom to a multiple of 32, as ``[1, 3, H, W]`` float32."""
        rh, rw = image.shape[:2]
        ph, pw = -(-rh // 32) * 32, -(-rw // 32) * 32
        blob = np.zeros((1, 3, ph, pw), dtype=np.float32)
        blob[0, :, :rh, :rw] = image.transpose(2, 0, 1)
        return blob

    def _decode(self, image: np.ndarray, floor: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Run the model on ``image`` as is; boxes ``(n, 4)``, landmarks ``(n, 5, 2)`` in its pixels and
        scores ``(n,)`` of the faces scoring ≥ ``floor`` that survive NMS."""
        blob = self._blob(image)
        values = self._session.run(self._output_names, {self._input_name: blob})
        outputs = dict(zip(self._output_names, values, strict=True))
        cols_total = blob.shape[3]
        boxes, landmarks, scores = [], [], []
        for stride in _STRIDES:
            cols = cols_total // stride
            cls = np.clip(outputs[f"cls_{stride}"].reshape(-1), 0.0, 1.0)
            obj = np.clip(outputs[f"obj_{stride}"].reshape(-1), 0.0, 1.0)
            score = np.sqrt(cls * obj)
            keep = np.nonzero(score >= floor)[0]
            if keep.size == 0:
                continue
            bbox = outputs[f"bbox_{stride}"].reshape(-1, 4)[keep]
            kps = outputs[f"kps_{stride}"].reshape(-1, 5, 2)[keep]
            anchor = np.stack([keep % cols, keep // cols], axis=1).astype(np.float32)
            centre = (anchor + bbox[:, :2]) * stride
            size = np.exp(bbox[:, 2:4]) * stride
            boxes.append(np.concatenate([centre - size / 2, size], axis=1))
            landmarks.append((kps + anchor[:, None, :]) * stride)
            scores.append(score[keep])
        if not boxes:
            return np.zeros((0, 4), np.float32), np.zeros((0, 5, 2), np.float32), np.zeros(0, np.float32)
        all_boxes, all_lms, all_scores = (
            np.concatenate(boxes),
            np.concatenate(landmarks),
            np.concatenate(scores),
        )
        picked = np.asarray(
            cv2.dnn.NMSBoxes(all_boxes.tolist(), all_scores.tolist(), floor, self.nms_threshold),
            dtype=np.int64,
        ).reshape(-1)
        return all_boxes[picked], all_lms[picked], all_scores[picked]

    def _faces(self, boxes: np.ndarray, landmarks: np.ndarray, scores: np.ndarray) -> list[Detection]:
        """Detections (already in original pixels) of at least ``min_face_size``."""
        return [
            Detection(
                box=(float(b[0]), float(b[1]), float(b[2]), float(b[3])),
                landmarks=landmarks[i].astype(np.float32),
                score=float(scores[i]),
            )
            for i, b in enumerate(boxes)
            if min(b[2], b[3]) >= self.min_face_size
        ]

    def view_faces(self, image: np.ndarray, view: View | None, *, floor: float) -> list[Detection]:
        """Faces scoring ≥ ``floor`` in ``image`` seen as ``view`` (None = as is), in ``image``'s pixels."""
        resized, scale = self._resize(image)
        rh, rw = resized.shape[:2]
        if view is None:
            boxes, lms, scores = self._decode(resized, floor)
        elif view == "mirror":
            boxes, lms, scores = self._decode(np.ascontiguousarray(resized[:, ::-1]), floor)
            boxes[:, 0] = rw - boxes[:, 0] - boxes[:, 2]
            lms = lms[:, _MIRRORED_LANDMARKS]
            lms[:, :, 0] = rw - lms[:, :, 0]
        elif view == "pad":
            pad = round(PAD_FRACTION * max(rh, rw))
            padded = cv2.copyMakeBorder(resized, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=(0, 0, 0))
            boxes, lms, scores = self._decode(padded, floor)
            boxes[:, :2] -= pad
            lms -= pad
        elif view == "upscale":
            big = cv2.resize(
                resized, (round(rw * UPSCALE), round(rh * UPSCALE)), interpolation=cv2.INTER_LINEAR
            )
            boxes, lms, scores = self._decode(big, floor)
            boxes /= UPSCALE
            lms /= UPSCALE
        else:  # pragma: no cover - the constructor refuses unknown views
            raise ValueError(f"unknown view {view!r}")
        return self._faces(boxes / scale, lms / scale, scores)

    def _consensus_pass(
        self, image: np.ndarray, plain: list[Detection], floor: float
    ) -> tuple[Detection, ...]:
        """:func:`consensus` over the plain frame and every extra view, stopping as soon as no face can
        reach the threshold any more: views still to run add at most 1 each to a face's score sum, and
        a view run adds at most its best score. Exact, and it spares most face-free frames the larger
        (padded, upscaled) views."""
        n = 1 + len(self.extra_views)
        needed = n * self.fallback_threshold - 1e-9  # the mean is compared, not this sum: allow rounding
        views = [plain]
        best = max((f.score for f in plain), default=0.0)
        for k, view in enumerate(self.extra_views, start=1):
            if best + (n - k) < needed:
                return ()
            views.append(self.view_faces(image, view, floor=floor))
            best += max((f.score for f in views[-1]), default=0.0)
        if best < needed:
            return ()
        return consensus(views, threshold=self.fallback_threshold, nms_threshold=self.nms_threshold)

    def infer(self, image: np.ndarray) -> tuple[Detection, ...]:
        """Detect faces in a BGR uint8 image; returns faces sorted by box area, largest first."""
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"expected an (H, W, 3) BGR image, got shape {image.shape}")
        # Decode and suppress once at the lowest score any pass needs: greedy NMS only lets a
        # higher-scoring box suppress a lower one, so keeping the survivors >= a threshold afterwards
        # gives exactly what a pass at that threshold alone would.
        floor = min(self.fallback_threshold, VIEW_FLOOR) if self.extra_views else self.fallback_threshold
        plain = self.view_faces(image, None, floor=floor)
        faces = [f for f in plain if f.score >= self.score_threshold]
        if not faces:
            faces = [f for f in plain if f.score >= self.fallback_threshold]
        if not faces and self.extra_views:
            faces = list(self._consensus_pass(image, plain, floor))
        faces.sort(key=lambda f: f.area, reverse=True)
        return tuple(faces[: self.max_faces])
