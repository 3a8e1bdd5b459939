"""Robot-centric names for a yaw or pitch change: which way the robot moves around the person.

The policy reasons in *observed yaw* (see :mod:`service.vision.types`: yaw > 0 when the nose points
towards the image's right side). A robot only understands "walk to my left / my right" while it
circles the person with its camera kept on the face. This module is the one place that maps one to
the other, so the sign is decided (and tested) once.

Why "right" makes the observed yaw smaller::

    seen from above; R = robot, camera looking up at the person P

                     P      the person's nose points down-right: towards the robot
                     O      and to the robot's right, i.e. to the IMAGE's right,
                      \\     so the observed yaw is > 0
                       v
        left  <------  R  ------>  right     (the robot's own left / right)

    A camera's right is its image's right (raw frames are not mirrored). Walking to its right,
    the robot walks towards where the nose points and ends up more in front of the face: the
    observed yaw goes down by about the orbit angle. Walking left, it goes up.

So a yaw change ``Δ < 0`` is ``"right"``, ``Δ > 0`` is ``"left"`` and ``Δ == 0`` is ``"stay"``.

Pitch, the same reasoning seen from the side (``pose.pitch`` > 0 when the face looks up)::

                  ^ up              the person's face P looks up (pitch > 0): towards
                  |                 where the camera goes when it rises. Rising on a
             R'  ·                  circle around the head by φ, the camera R' sees the
                   ·                face from φ higher, so the observed pitch goes down
           P  >     R  camera       by about φ: the view becomes more frontal.
                  |
                  v down

So a pitch change ``Δp < 0`` is ``"up"`` (the camera rises), ``Δp > 0`` is ``"down"``. One answer
moves one axis, so ``action`` is one of stay / left / right / up / down.
"""

from __future__ import annotations

from typing import Literal, get_args

__all__ = ["ACTIONS", "Action", "action_for", "pitch_action_for", "pitch_change_sign", "yaw_change_sign"]

Action = Literal["stay", "left", "right", "up", "down"]
ACTIONS: tuple[str, ...] = get_args(Action)


def action_for(yaw_change_deg: float) -> Action:
    """The robot's move that changes the observed yaw by ``yaw_change_deg`` (degrees).

    >>> action_for(-15.0), action_for(15.0), action_for(0.0)
    ('right', 'left', 'stay')
    """
    if yaw_change_deg < 0:
        return "right"
    if yaw_change_deg > 0:
        return "left"
    return "stay"


def yaw_change_sign(action: Action) -> int:
    """The sign of the observed-yaw change a move makes: ``"right"`` → -1, ``"left"`` → +1, ``"stay"`` → 0."""
    if action == "right":
        return -1
    if action == "left":
        return 1
    if action == "stay":
        return 0
    raise ValueError(f"unknown action {action!r}; expected 'stay', 'left' or 'right'")


def pitch_action_for(pitch_change_deg: float) -> Action:
    """The camera's move that changes the observed pitch by ``pitch_change_deg`` (degrees).

    >>> pitch_action_for(-15.0), pitch_action_for(15.0), pitch_action_for(0.0)
    ('up', 'down', 'stay')
    """
    if pitch_change_deg < 0:
        return "up"
    if pitch_change_deg > 0:
        return "down"
    return "stay"


def pitch_change_sign(action: Action) -> int:
    """The sign of the observed-pitch change a move makes: ``"up"`` → -1, ``"down"`` → +1, ``"stay"`` → 0."""
    if action == "up":
        return -1
    if action == "down":
        return 1
    if action == "stay":
        return 0
    raise ValueError(f"unknown pitch action {action!r}; expected 'stay', 'up' or 'down'")
