"""YuNet face detector: pre-processing, onnxruntime inference and the anchor-free decode, written here.

Model contract (any replacement ONNX detector must keep it): one input ``[1, 3, H, W]`` float32 in BGR
order with raw 0..255 values, ``H`` and ``W`` multiples of 32; twelve outputs ``cls_{s}``, ``obj_{s}``
``[1, A_s, 1]``, ``bbox_{s}`` ``[1, A_s, 4]``, ``kps_{s}`` ``[1, A_s, 10]`` for strides ``s`` in 8, 16, 32,
with ``A_s = (H / s) * (W / s)`` anchors in row-major order.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from service.vision.runtime import create_session
from service.vision.types import Detection

__all__ = ["YuNetDetector"]

_STRIDES = (8, 16, 32)


class YuNetDetector:
    """Detect faces with box, 5 landmarks and score.

    Usage::

        detector = YuNetDetector(model_path, score_threshold=0.8, fallback_threshold=0.5)
        detector.prepare(threads=1)
        faces = detector.infer(image_bgr)  # tuple[Detection, ...], largest first

    Args:
        path: converted ONNX file (see :mod:`service.vision.models`).
        score_threshold: minimum ``sqrt(cls * obj)`` score.
        fallback_threshold: in a frame where no face reaches ``score_threshold``, the faces scoring at
            least this are returned instead (a second, lower-threshold pass; it costs no second
            inference). None or equal to ``score_threshold`` = one threshold. Choosing both from
            measured recall and false positives: ``bench/detector.py``.
        nms_threshold: IoU above which the lower-scoring box is suppressed.
        max_side: frames are resized so their long side is at most this many pixels before inference.
        min_face_size: faces whose shorter box side is below this (in original pixels) are dropped.
        max_faces: at most this many faces are returned (largest boxes win).
    """

    name = "yunet"

    def __init__(
        self,
        path: Path,
        *,
        score_threshold: float = 0.8,
        fallback_threshold: float | None = None,
        nms_threshold: float = 0.3,
        max_side: int = 640,
        min_face_size: int = 16,
        max_faces: int = 16,
        threads: int = 0,
    ) -> None:
        if not 0.0 <= score_threshold <= 1.0:
            raise ValueError("score_threshold must be in [0, 1]")
        if fallback_threshold is not None and not 0.0 <= fallback_threshold <= score_threshold:
            raise ValueError("fallback_threshold must be in [0, score_threshold]")
        if max_side < 32:
            raise ValueError("max_side must be at least 32")
        self._path = path
        self.score_threshold = score_threshold
        self.fallback_threshold = score_threshold if fallback_threshold is None else fallback_threshold
        self.nms_threshold = nms_threshold
        self.max_side = max_side
        self.min_face_size = min_face_size
        self.max_faces = max_faces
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

    def _preprocess(self, image: np.ndarray) -> tuple[np.ndarray, float]:
        """Resize so the long side fits ``max_side`` and zero-pad right/bottom to a multiple of 32."""
        h, w = image.shape[:2]
        scale = min(1.0, self.max_side / max(h, w))
        if scale < 1.0:
            image = cv2.resize(image, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
        rh, rw = image.shape[:2]
        ph, pw = -(-rh // 32) * 32, -(-rw // 32) * 32
        blob = np.zeros((1, 3, ph, pw), dtype=np.float32)
        blob[0, :, :rh, :rw] = image.transpose(2, 0, 1)
        return blob, scale

    def _postprocess(
        self, outputs: dict[str, np.ndarray], blob_width: int, scale: float
    ) -> tuple[Detection, ...]:
        pw = blob_width
        # Decode and suppress once at the lower threshold: greedy NMS only lets a higher-scoring box
        # suppress a lower one, so keeping the survivors >= score_threshold afterwards gives exactly
        # what a pass at score_threshold alone would.
        floor = self.fallback_threshold
        boxes, landmarks, scores = [], [], []
        for stride in _STRIDES:
            cols = pw // stride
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
            return ()
        all_boxes = np.concatenate(boxes) / scale
        all_lms = np.concatenate(landmarks) / scale
        all_scores = np.concatenate(scores)
        picked = cv2.dnn.NMSBoxes(all_boxes.tolist(), all_scores.tolist(), floor, self.nms_threshold)
        faces = [
            Detection(
                box=(float(b[0]), float(b[1]), float(b[2]), float(b[3])),
                landmarks=all_lms[i].astype(np.float32),
                score=float(all_scores[i]),
            )
            for i in np.asarray(picked, dtype=np.int64).reshape(-1)
            for b in (all_boxes[i],)
            if min(b[2], b[3]) >= self.min_face_size
        ]
        confident = [f for f in faces if f.score >= self.score_threshold]
        if confident:
            faces = confident
        faces.sort(key=lambda f: f.area, reverse=True)
        return tuple(faces[: self.max_faces])

    def infer(self, image: np.ndarray) -> tuple[Detection, ...]:
        """Detect faces in a BGR uint8 image; returns faces sorted by box area, largest first."""
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"expected an (H, W, 3) BGR image, got shape {image.shape}")
        blob, scale = self._preprocess(image)
        values = self._session.run(self._output_names, {self._input_name: blob})
        outputs = dict(zip(self._output_names, values, strict=True))
        return self._postprocess(outputs, blob.shape[3], scale)
