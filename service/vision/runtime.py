"""onnxruntime session construction shared by every model wrapper."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import onnxruntime as ort

from common.errors import ModelError

__all__ = ["create_session"]


def create_session(
    path: Path, *, threads: int = 0, providers: Sequence[str] = ("CPUExecutionProvider",)
) -> ort.InferenceSession:
    """Open ``path`` with onnxruntime; ``threads=0`` lets onnxruntime pick (one per core).

    Raises:
        ModelError: the file is missing or onnxruntime cannot load it.
    """
    options = ort.SessionOptions()
    options.intra_op_num_threads = max(0, threads)
    # Requests already run concurrently in the API's threadpool; inter-op parallelism would oversubscribe.
    options.inter_op_num_threads = 1
    # Every session owns its intra-op pool, and by default those threads spin after each op waiting for
    # more work. With the detector and the embedder run back to back (and requests in parallel), one
    # session's spinning threads take the cores the other needs: on 2 cores SFace's median went from 11 to
    # 33 ms at default threads. Sleeping costs a few microseconds per parallel op instead.
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    available = set(ort.get_available_providers())
    chosen = [p for p in providers if p in available] or ["CPUExecutionProvider"]
    try:
        return ort.InferenceSession(str(path), sess_options=options, providers=chosen)
    except Exception as exc:  # onnxruntime raises several unrelated types for a bad file
        raise ModelError(f"onnxruntime could not load {path}: {exc}") from exc
