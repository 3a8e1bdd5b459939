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

import numpy as np

__all__ = ["Detection"]


@dataclass(frozen=True, slots=True)
class Detection:
    """One detected face: ``box`` is ``(x, y, w, h)`` in pixels, ``landmarks`` a ``(5, 2)`` float32 array."""

    box: tuple[float, float, float, float]
    landmarks: np.ndarray
    score: float

    @property
    def area(self) -> float:
        return self.box[2] * self.box[3]
