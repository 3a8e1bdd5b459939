"""SFace embedder: aligned 112×112 crops → L2-normalised 128-d embeddings, and its decision rule.

Model contract (any replacement ONNX embedder must keep it): one input ``[N, 3, 112, 112]`` float32,
RGB order, raw 0..255 values, dynamic ``N``; one output ``[N, D]``. Embeddings are compared by Euclidean
distance after L2 normalisation; the verification threshold on that distance is
:data:`common.recognition.SFACE_L2_THRESHOLD` (a replacement model must say its own).
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt

from service.vision.batching import BatchRunner
from service.vision.runtime import create_session

__all__ = ["SFaceEmbedder"]


class SFaceEmbedder:
    """Embed aligned face crops.

    Usage::

        embedder = SFaceEmbedder(model_path)
        vectors = embedder.infer([align_face(image, face.landmarks)])  # (1, 128), unit rows

    Calls from several threads (concurrent requests) share forward passes: see
    :mod:`service.vision.batching`. A lone caller runs at once, as if unbatched.

    Args:
        path: converted ONNX file with a dynamic batch axis.
        threads: onnxruntime intra-op threads (0 = onnxruntime's choice).
        max_batch: crops per forward pass; bigger batches are split so memory stays bounded.
        source_digest: SHA-256 of the source model whose embedding space this file computes.
        batching: share forward passes between concurrent callers (False: each call runs its own).
        shared_batch: most faces in one shared pass. Small on purpose: on the 2-core AVX2 machine SFace
            costs the same per face at batch 1 and 8 and more at 32 (64 concurrent one-face calls: 2.9 s
            in passes of 32, 2.1 s in passes of 4), and every caller of a pass waits for all of it.
        batch_wait_s: how long a pass waits for more faces when another one is running.
        max_queue: faces waiting for a pass at most (back-pressure: more wait, then 503 overloaded).
        queue_wait_s: how long a caller waits for room in that queue.
    """

    name = "sface"

    def __init__(
        self,
        path: Path,
        *,
        threads: int = 0,
        max_batch: int = 32,
        source_digest: str | None = None,
        batching: bool = True,
        shared_batch: int = 4,
        batch_wait_s: float = 0.002,
        max_queue: int = 256,
        queue_wait_s: float = 2.0,
    ) -> None:
        self._path = path
        self.max_batch = max_batch
        self._batching = batching
        self._shared_batch = max(1, min(shared_batch, max_batch))
        self._batch_wait_s, self._max_queue, self._queue_wait_s = batch_wait_s, max_queue, queue_wait_s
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
        # One pass per core at one onnxruntime thread each; with more threads a pass already uses every
        # core, and two at once would only take turns.
        cores = os.cpu_count() or 1
        concurrency = max(1, cores // threads) if threads > 0 else 1
        self.batcher: BatchRunner | None = (
            BatchRunner(
                self._forward,
                max_batch=self._shared_batch,
                concurrency=concurrency,
                max_wait_s=self._batch_wait_s,
                max_queue=max(self._max_queue, self._shared_batch),
                queue_wait_s=self._queue_wait_s,
            )
            if self._batching
            else None
        )

    def _preprocess(self, crops: Sequence[np.ndarray]) -> np.ndarray:
        # BGR HWC uint8 → RGB NCHW float32 (SFace was trained on RGB; OpenCV swaps channels too).
        batch = np.stack(crops).astype(np.float32)[..., ::-1]
        return np.ascontiguousarray(batch.transpose(0, 3, 1, 2))

    def _forward(self, blob: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        return np.asarray(self._session.run(None, {self._input_name: blob})[0], dtype=np.float32)

    def _raw(self, crops: Sequence[np.ndarray]) -> npt.NDArray[np.float32]:
        """The model's output rows (not normalised), through the shared batches when batching."""
        parts: list[npt.NDArray[np.float32]] = []
        for start in range(0, len(crops), self.max_batch):
            blob = self._preprocess(crops[start : start + self.max_batch])
            parts.append(self._forward(blob) if self.batcher is None else self.batcher.run(blob))
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    def infer_with_norms(self, crops: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Unit rows ``(len(crops), dim)`` and the raw embeddings' L2 norms ``(len(crops),)``.

        The norm is a face-quality estimate: margin-trained recognisers such as SFace give blurred,
        small or badly aligned crops shorter raw embeddings.
        """
        if len(crops) == 0:
            return np.zeros((0, self.dim), dtype=np.float32), np.zeros(0, dtype=np.float32)
        vectors = self._raw(crops)
        norms = np.linalg.norm(vectors, axis=1).astype(np.float32)
        unit: np.ndarray = (vectors / np.maximum(norms, 1e-12)[:, None]).astype(np.float32)
        return unit, norms

    def infer(self, crops: Sequence[np.ndarray]) -> np.ndarray:
        """Embed BGR uint8 crops of the model's input size; returns ``(len(crops), dim)`` unit rows."""
        return self.infer_with_norms(crops)[0]
