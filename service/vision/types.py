"""Value types that cross the vision modules (detector → align/embedder/pose/synthesis → pipeline).

Conventions used everywhere in ActiveFace:

* Images are ``numpy.uint8`` arrays in OpenCV's BGR order, shape ``(H, W, 3)``.
* Pixel coordinates are ``(x, y)`` with the origin at the top-left corner.
* The 5 landmarks are, in order: right eye, left eye (as seen in the image: the eye on the image's
  left comes first), nose tip, right mouth corner, left mouth corner — YuNet's order.
* Head pose: see :mod:`common.pose`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

__all__ = ["Detection", "DetectorView"]

#: An extra way the detector can see a frame when the plain frame shows no face (``YuNetDetector``):
#: mirrored left to right, padded with a black border, or upscaled.
DetectorView = Literal["mirror", "pad", "upscale"]


@dataclass(frozen=True, slots=True)
class Detection:
    """One detected face: ``box`` is ``(x, y, w, h)`` in pixels, ``landmarks`` a ``(5, 2)`` float32 array."""

    box: tuple[float, float, float, float]
    landmarks: np.ndarray
    score: float

    @property
    def area(self) -> float:
        return self.box[2] * self.box[3]
