"""Presentation attacks for the liveness bench: one photo shown to the virtual robot as a flat print, a bent
print, a screen, or a print the attacker turns to follow the robot (issue 22).

Geometry (exact perspective, no approximation): a pinhole camera with focal length :data:`FOCAL_PX`
looks at the photo from :data:`DISTANCE_M`; the photo is printed life-size (one photo pixel is
``DISTANCE_M / FOCAL_PX`` metres, so seen square-on it fills the frame exactly as the original photo
did). The robot circling the photo by an observed-yaw change Δ is the photo turning by Δ about the
vertical axis through the point it looks at, the way a head turns: its normal swings towards the image's
right for Δ > 0 (the pose convention: yaw > 0 when the nose points to the image's right). Every output
pixel's ray is intersected with the photo's surface (a plane, or a cylinder for the bent print) and the
photo is sampled there (bilinear); rays that miss the print see a grey wall.

Attack kinds (:data:`ATTACKS`):

* ``flat``: a flat print turned by the robot's total move;
* ``bent``: the print bent around a vertical cylinder of radius :data:`BEND_RADIUS_M`, bulging towards
  the camera (a hand-held sheet), turned likewise;
* ``screen``: a flat tablet showing the photo inside a black bezel, with moiré (the camera sampling the
  screen's pixel grid: a fine interference pattern) and gloss (a specular highlight that slides across
  the glass as the view angle changes), turned likewise;
* ``follow``: a flat print the attacker keeps square-on to the robot: every frame is the first one.

Usage::

    frame = render_attack(photo, "flat", yaw_change_deg=15.0)
"""

from __future__ import annotations

import math
from typing import Literal, get_args

import cv2
import numpy as np

__all__ = [
    "ATTACKS",
    "BEND_RADIUS_M",
    "DISTANCE_M",
    "FOCAL_PX",
    "AttackKind",
    "render_attack",
    "render_print",
]

AttackKind = Literal["flat", "bent", "screen", "follow"]
ATTACKS: tuple[AttackKind, ...] = get_args(AttackKind)

FOCAL_PX = 500.0  # ~42° horizontal field of view on Pointing'04's 384 px frames
DISTANCE_M = 1.0  # robot to photo
BEND_RADIUS_M = 0.2  # the bent print's cylinder (the face, ~0.2 m wide, spans ~60° of it)
_WALL = 128  # grey level seen where a ray misses the print
_BEZEL = 0.08  # screen: black border, share of each side
_MOIRE_PERIOD_PX = 3.1  # screen: beat period of the pixel grid in the camera image
_MOIRE_DEPTH = 0.10  # ±10 % brightness
_GLOSS_PEAK = 70.0  # grey levels added at the highlight's centre
_GLOSS_SIGMA = 0.18  # highlight radius, share of the frame width
_GLOSS_SLIDE = 2.0  # highlight moves this many frame widths per radian of turn


def render_print(
    photo: np.ndarray,
    yaw_change_deg: float,
    *,
    bend_radius_m: float | None = None,
    focal_px: float = FOCAL_PX,
    distance_m: float = DISTANCE_M,
) -> np.ndarray:
    """``photo`` printed life-size (flat, or bent around a vertical cylinder of ``bend_radius_m``) and seen
    after the robot's observed-yaw change ``yaw_change_deg``; same size as ``photo``."""
    h, w = photo.shape[:2]
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    metres_per_px = distance_m / focal_px
    # The print turns by -Δ about the camera's y axis (y points down): for Δ > 0 its normal, which faces
    # the camera, swings towards +x, the image's right, as a head's nose does.
    a = math.radians(-yaw_change_deg)
    rot = np.array([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]])
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(xs - cx) / focal_px, (ys - cy) / focal_px, np.ones_like(xs)], axis=-1)
    # In the print's frame: the point looked at is the origin, the surface's front at z = 0.
    origin = rot.T @ np.array([0.0, 0.0, -distance_m])
    d = rays @ rot  # == (rot.T @ ray) per pixel
    if bend_radius_m is None:
        t = -origin[2] / d[..., 2]
        px, py = origin[0] + t * d[..., 0], origin[1] + t * d[..., 1]
        u, v, hit = px, py, t > 0
    else:
        r = bend_radius_m
        # |(p_x, p_z - r)| = r, nearest root: the side that bulges towards the camera.
        oz = origin[2] - r
        qa = d[..., 0] ** 2 + d[..., 2] ** 2
        qb = 2.0 * (origin[0] * d[..., 0] + oz * d[..., 2])
        qc = origin[0] ** 2 + oz**2 - r * r
        disc = qb * qb - 4.0 * qa * qc
        t = (-qb - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * qa)
        px, py, pz = origin[0] + t * d[..., 0], origin[1] + t * d[..., 1], origin[2] + t * d[..., 2]
        angle = np.arctan2(px, r - pz)
        u, v = r * angle, py  # unrolled: arc length across, height along the axis
        hit = (disc >= 0) & (t > 0) & (np.abs(angle) < math.pi / 2)
    map_x = (u / metres_per_px + cx).astype(np.float32)
    map_y = (v / metres_per_px + cy).astype(np.float32)
    map_x[~hit] = -1e4  # outside the photo: the border value
    return cv2.remap(
        photo,
        map_x,
        map_y,
        interpolation=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(_WALL, _WALL, _WALL),
    )


def _screen_content(photo: np.ndarray) -> np.ndarray:
    """The photo as a tablet shows it: shrunk inside a black bezel."""
    h, w = photo.shape[:2]
    bx, by = round(w * _BEZEL), round(h * _BEZEL)
    screen = np.zeros_like(photo)
    inner = cv2.resize(photo, (w - 2 * bx, h - 2 * by), interpolation=cv2.INTER_AREA)
    screen[by : h - by, bx : w - bx] = inner
    return screen


def _moire_and_gloss(frame: np.ndarray, yaw_change_deg: float) -> np.ndarray:
    h, w = frame.shape[:2]
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    # A slanted beat pattern whose angle shifts with the view, as the grid's aliasing does.
    slant = math.radians(20.0 + yaw_change_deg)
    phase = 2.0 * math.pi * (xs * math.cos(slant) + ys * math.sin(slant)) / _MOIRE_PERIOD_PX
    moire = 1.0 + _MOIRE_DEPTH * np.sin(phase)
    gx = w * (0.35 + _GLOSS_SLIDE * math.radians(yaw_change_deg))
    gy = h * 0.3
    sigma = _GLOSS_SIGMA * w
    gloss = _GLOSS_PEAK * np.exp(-((xs - gx) ** 2 + (ys - gy) ** 2) / (2.0 * sigma * sigma))
    out = frame.astype(np.float64) * moire[..., None] + gloss[..., None]
    return np.asarray(np.clip(out, 0, 255), np.uint8)


def render_attack(photo: np.ndarray, kind: AttackKind, *, yaw_change_deg: float) -> np.ndarray:
    """The frame the robot sees of attack ``kind`` made with ``photo`` after its total observed-yaw change
    ``yaw_change_deg`` since the first frame (BGR uint8, the photo's size)."""
    if kind == "flat":
        return render_print(photo, yaw_change_deg)
    if kind == "bent":
        return render_print(photo, yaw_change_deg, bend_radius_m=BEND_RADIUS_M)
    if kind == "screen":
        return _moire_and_gloss(render_print(_screen_content(photo), yaw_change_deg), yaw_change_deg)
    if kind == "follow":
        return render_print(photo, 0.0)
    raise ValueError(f"unknown attack kind {kind!r}; choose one of {', '.join(ATTACKS)}")
