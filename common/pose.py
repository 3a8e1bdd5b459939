"""Head pose: the one value type for a face's orientation, shared by vision, gallery and policy.

``yaw`` is in degrees, **positive when the nose points towards the image's right side**, 0 frontal.
``pitch`` is positive when the face looks up, ``roll`` positive for a clockwise in-image tilt. A yaw
change ``Δ`` (synthesis, policy moves) is a change of this observed yaw.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Pose"]


@dataclass(frozen=True, slots=True)
class Pose:
    """Head pose in degrees (see the module docstring for signs)."""

    yaw: float
    pitch: float
    roll: float
