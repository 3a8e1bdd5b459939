"""The recognition threshold's one home.

SFace's published L2 threshold for unit embeddings (OpenCV Zoo): a nearest distance at or beyond it is
not the same person. ``Settings.recognition_threshold`` defaults to it; everything else reads the
setting, not this constant.
"""

from __future__ import annotations

__all__ = ["SFACE_L2_THRESHOLD"]

SFACE_L2_THRESHOLD = 1.128
