"""Synthesize views of one face of a frame (and optionally recognize them): the core of /v1/synthesize."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

from common.errors import NoFace, Unprocessable
from service.active import Identity, ViewScore
from service.core import Core
from service.vision.pipeline import AnalyzedFace
from service.vision.synthesis import SynthesizedView

__all__ = ["MAX_ABS_DELTA", "SynthesisResult", "synthesize_frame"]

# Beyond a quarter turn the far side of the head has no texture at all.
MAX_ABS_DELTA = 90.0


@dataclass(frozen=True, slots=True)
class SynthesisResult:
    face: AnalyzedFace
    face_index: int
    views: tuple[SynthesizedView, ...]
    scores: tuple[ViewScore | None, ...]  # per view; None when not recognized (or not rendered)
    identities: tuple[Identity | None, ...]  # per view: who it names at the operating point
    timings_ms: dict[str, float]


def synthesize_frame(
    core: Core,
    *,
    data: bytes,
    media_type: str | None,
    deltas: Sequence[float],
    face_index: int = 0,
    recognize: bool = False,
) -> SynthesisResult:
    """Decode, detect, render ``deltas`` for face ``face_index`` (largest first), optionally score them.

    Raises:
        Unprocessable: a delta beyond ±90° or a face index out of range (422).
        NoFace: no face in the frame (422); image errors as :func:`decode_image`.
    """
    if not deltas or any(abs(d) > MAX_ABS_DELTA for d in deltas):
        raise Unprocessable(
            f"yaw_deltas must be 1..16 values within ±{MAX_ABS_DELTA:.0f}°",
            detail={"yaw_deltas": list(deltas)},
        )
    t0 = time.perf_counter()
    image = core.decode(data, media_type=media_type)
    analysis = core.pipeline.analyze(image.pixels)
    if not analysis.faces:
        raise NoFace("no face was found to synthesize from", detail={"faces_found": 0})
    if not 0 <= face_index < len(analysis.faces):
        raise Unprocessable(
            f"face_index {face_index} is out of range", detail={"faces_found": len(analysis.faces)}
        )
    face = analysis.faces[face_index]
    t1 = time.perf_counter()
    views = tuple(core.synthesizer.render_many(image.pixels, face.detection.landmarks, list(deltas)))
    t2 = time.perf_counter()
    scores: list[ViewScore | None] = [None] * len(views)
    if recognize:
        rendered = [i for i, v in enumerate(views) if v.ok]
        batch = [(views[i].image, views[i].landmarks) for i in rendered]
        for i, score in zip(rendered, core.recognizer.score_rendered(face, batch), strict=True):
            scores[i] = score
    timings = {"decode_analyze": (t1 - t0) * 1e3, "synthesize": (t2 - t1) * 1e3}
    if recognize:
        timings["score"] = (time.perf_counter() - t2) * 1e3
    return SynthesisResult(
        face=face,
        face_index=face_index,
        views=views,
        scores=tuple(scores),
        identities=tuple(core.recognizer.named(s) if s else None for s in scores),
        timings_ms=timings,
    )
