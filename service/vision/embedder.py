"""SFace embedder: aligned 112×112 crops → L2-normalised 128-d embeddings, and its decision rule.

Model contract (any replacement ONNX embedder must keep it): one input ``[N, 3, 112, 112]`` float32,
RGB order, raw 0..255 values, dynamic ``N``; one output ``[N, D]``. Embeddings are compared by Euclidean
distance after L2 normalisation; the verification threshold on that distance is
:data:`common.recognition.SFACE_L2_THRESHOLD` (a replacement model must say its own).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from service.vision.runtime import create_session

__all__ = ["SFaceEmbedder"]


class SFaceEmbedder:
    """Embed aligned face crops.

    Usage::

        embedder = SFaceEmbedder(model_path)
        vectors = embedder.infer([align_face(image, face.landmarks)])  # (1, 128), unit rows

    Args:
        path: converted ONNX file with a dynamic batch axis.
        threads: onnxruntime intra-op threads (0 = onnxruntime's choice).
        max_batch: crops per forward pass; bigger batches are split so memory stays bounded.
    """

    name = "sface"

    def __init__(
        self, path: Path, *, threads: int = 0, max_batch: int = 32, source_digest: str | None = None
    ) -> None:
        self._path = path
        self.max_batch = max_batch
        # The embedding space is that of the SOURCE model: a faster conversion of the same weights
        # (same vectors to cosine 0.99999) must not force every gallery to be re-embedded. A file
        # given without its source digest is identified by its own bytes.
        digest = source_digest or hashlib.sha256(path.read_bytes()).hexdigest()
        self._source_digest = digest
        self.prepare(threads=threads)

    def prepare(self, *, threads: int = 0) -> None:
        """(Re)open the session; reads input name, size and output width from the model itself."""
        self._session = create_session(self._path, threads=threads)
        inp = self._session.get_inputs()[0]
        self._input_name = inp.name
        h, w = inp.shape[2], inp.shape[3]
        self.input_size = (int(w) if isinstance(w, int) else 112, int(h) if isinstance(h, int) else 112)
        out_dim = self._session.get_outputs()[0].shape[-1]
        self.dim = int(out_dim) if isinstance(out_dim, int) else 128
        # Identifies the embedding space: vectors under different fingerprints are not comparable.
        self.fingerprint = f"{self.name}-{self.dim}-{self._source_digest[:16]}"

    def _preprocess(self, crops: Sequence[np.ndarray]) -> np.ndarray:
        # BGR HWC uint8 → RGB NCHW float32 (SFace was trained on RGB; OpenCV swaps channels too).
        batch = np.stack(crops).astype(np.float32)[..., ::-1]
        return np.ascontiguousarray(batch.transpose(0, 3, 1, 2))

    def infer(self, crops: Sequence[np.ndarray]) -> np.ndarray:
        """Embed BGR uint8 crops of the model's input size; returns ``(len(crops), dim)`` unit rows."""
        return self.infer_with_norms(crops)[0]

    def infer_with_norms(self, crops: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`infer` plus each embedding's L2 norm before normalisation, ``(len(crops),)``.

        The norm is a face-quality estimate: margin-trained recognisers such as SFace give blurred,
        small or badly aligned crops shorter raw embeddings (the confidence model reads it).
        """
        if len(crops) == 0:
            return np.zeros((0, self.dim), dtype=np.float32), np.zeros(0, dtype=np.float32)
        parts: list[np.ndarray] = []
        for start in range(0, len(crops), self.max_batch):
            blob = self._preprocess(crops[start : start + self.max_batch])
            parts.append(np.asarray(self._session.run(None, {self._input_name: blob})[0]))
        vectors = np.concatenate(parts).astype(np.float32)
        norms = np.linalg.norm(vectors, axis=1)
        unit: np.ndarray = vectors / np.maximum(norms, 1e-12)[:, None]
        return unit, norms.astype(np.float32)
