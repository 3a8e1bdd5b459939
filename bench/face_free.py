"""Write the face-free images of ``tests/fixtures/face_free`` (false-positive measurement for the detector).

    python bench/face_free.py            # (re)writes tests/fixtures/face_free/*.jpg

Three sources, every one free to redistribute (see the folder's README):

* ``skimage_*``: scikit-image's bundled sample photos whose docstrings state CC0 / public domain / no known
  copyright restrictions and which show no face (``camera``, ``astronaut`` and ``coins`` show faces and
  are left out; the cat ``chelsea`` is kept as a hard negative);
* ``p04bg_*``: background strips of Pointing'04 frames, cut beside the labelled head box with a margin;
* ``render_*``: procedural scenes drawn here from a fixed seed (textures, a room, shelves, stripes).

The script is deterministic: rerunning it rewrites identical files (same OpenCV/scikit-image versions).
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "tests" / "fixtures" / "face_free"

# scikit-image sample names (function in skimage.data) -> licence as its docstring states it.
SKIMAGE = {
    "brick": "CC0 (CC0Textures)",
    "cell": "CC0",
    "chelsea": "CC0 (photographer Stefan van der Walt)",
    "coffee": "CC0 (photographer Rachel Michetti)",
    "grass": "CC0 (DeviantArt linolafett)",
    "gravel": "CC0 (CC0Textures)",
    "horse": "CC0 (openclipart, Andreas Preuss)",
    "hubble_deep_field": "public domain (NASA)",
    "immunohistochemistry": "no known copyright restrictions",
    "rocket": "public domain (SpaceX)",
    "text": "public domain (Wikimedia File:Corner.png)",
    "retina": "CC0 1.0 (Wikimedia, Häggström)",
    "clock": "public domain (photographer Stefan van der Walt)",
    "microaneurysms": "CC0 (Andreas Maier)",
}
# Pointing'04 frames (series 1, pan 0, tilt 0) whose background strips are cut out.
P04_PEOPLE = ("person02", "person06", "person09", "person13")
P04_MARGIN = 30  # px kept clear of the labelled head box (hair and ears reach past it)
JPEG_QUALITY = 92
LONG_SIDE = 512  # photos are stored downscaled to this long side: the detector sees ≤ 640 anyway


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], octaves: int = 5) -> np.ndarray:
    """Multi-octave value noise in [0, 1] (clouds, plaster, wood when warped)."""
    h, w = shape
    out = np.zeros((h, w), np.float32)
    for octave in range(octaves):
        cells = 2 ** (octave + 2)
        grid = rng.random((cells + 1, cells + 1)).astype(np.float32)
        out += cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC) / 2**octave
    out -= out.min()
    return out / max(float(out.max()), 1e-6)


def _colourize(value: np.ndarray, low: tuple[int, int, int], high: tuple[int, int, int]) -> np.ndarray:
    lo, hi = np.array(low, np.float32), np.array(high, np.float32)
    return np.clip(lo + value[..., None] * (hi - lo), 0, 255).astype(np.uint8)


def render_clouds(rng: np.random.Generator) -> np.ndarray:
    return _colourize(_smooth_noise(rng, (360, 480)), (200, 120, 60), (250, 240, 235))


def render_plaster(rng: np.random.Generator) -> np.ndarray:
    value = _smooth_noise(rng, (360, 480), octaves=7) ** 0.7
    image = _colourize(value, (150, 160, 170), (215, 225, 230)).astype(np.float32)
    image += rng.normal(0, 4, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8)


def render_wood(rng: np.random.Generator) -> np.ndarray:
    h, w = 360, 480
    warp = _smooth_noise(rng, (h, w), octaves=3) * 12.0
    x = np.arange(w, dtype=np.float32)[None, :] + warp * 6.0
    rings = 0.5 + 0.5 * np.sin(x / 7.0 + warp)
    return _colourize(rings.astype(np.float32), (30, 60, 110), (90, 150, 205))


def render_room(rng: np.random.Generator) -> np.ndarray:
    """A corner of a room: two shaded walls, a floor, a door, a window and boxes of furniture."""
    h, w = 360, 480
    image = np.zeros((h, w, 3), np.uint8)
    horizon = int(h * 0.68)
    corner = int(w * rng.uniform(0.35, 0.65))
    left = np.linspace(0.75, 1.0, corner, dtype=np.float32)[None, :, None]
    right = np.linspace(0.95, 0.7, w - corner, dtype=np.float32)[None, :, None]
    wall = np.array([190, 205, 215], np.float32)
    image[:horizon, :corner] = (wall * left).astype(np.uint8)
    image[:horizon, corner:] = (wall * right).astype(np.uint8)
    floor = _colourize(_smooth_noise(rng, (h - horizon, w), 6), (40, 70, 100), (80, 120, 150))
    image[horizon:] = floor
    x0 = int(rng.integers(20, max(21, corner - 120)))
    cv2.rectangle(image, (x0, 60), (x0 + 90, horizon), (60, 90, 130), -1)  # door
    cv2.circle(image, (x0 + 78, horizon - 110), 5, (40, 200, 220), -1)  # handle
    wx = int(rng.integers(corner + 30, w - 140))
    cv2.rectangle(image, (wx, 50), (wx + 110, 150), (235, 215, 170), -1)  # window
    cv2.line(image, (wx + 55, 50), (wx + 55, 150), (90, 90, 90), 4)
    cv2.line(image, (wx, 100), (wx + 110, 100), (90, 90, 90), 4)
    for _ in range(4):
        bw, bh = int(rng.integers(40, 130)), int(rng.integers(30, 110))
        bx, by = int(rng.integers(0, w - bw)), int(rng.integers(horizon - bh // 2, h - bh))
        colour = tuple(int(c) for c in rng.integers(30, 220, 3))
        cv2.rectangle(image, (bx, by), (bx + bw, by + bh), colour, -1)
        cv2.rectangle(image, (bx, by), (bx + bw, by + bh), (20, 20, 20), 2)
    return cv2.GaussianBlur(image, (0, 0), 0.8)


def render_shelves(rng: np.random.Generator) -> np.ndarray:
    """Store shelves: rows of boxes and bottles with labels."""
    h, w = 360, 480
    image = np.full((h, w, 3), 70, np.uint8)
    for row in range(4):
        y1 = 20 + row * 85
        cv2.rectangle(image, (0, y1 + 70), (w, y1 + 80), (150, 150, 160), -1)
        x = 5
        while x < w - 20:
            bw = int(rng.integers(18, 60))
            bh = int(rng.integers(30, 68))
            colour = tuple(int(c) for c in rng.integers(20, 250, 3))
            top = y1 + 70 - bh
            if rng.random() < 0.3:
                cv2.ellipse(image, (x + bw // 2, top + 8), (bw // 2, 8), 0, 0, 360, colour, -1)
                cv2.rectangle(image, (x, top + 8), (x + bw, y1 + 70), colour, -1)
            else:
                cv2.rectangle(image, (x, top), (x + bw, y1 + 70), colour, -1)
            label = tuple(int(255 - c) for c in colour)
            cv2.rectangle(image, (x + 3, top + bh // 3), (x + bw - 3, top + bh // 3 + 10), label, -1)
            x += bw + int(rng.integers(2, 8))
    return image


def render_stripes(rng: np.random.Generator) -> np.ndarray:
    """Stripes and a checkerboard in perspective (fences, tiles)."""
    h, w = 360, 480
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    stripes = (np.sin(xx / 6.0 + yy / 23.0) > 0).astype(np.float32)
    image = _colourize(stripes, (40, 40, 40), (210, 210, 200))
    board = np.kron((np.indices((8, 8)).sum(axis=0) % 2).astype(np.uint8) * 255, np.ones((24, 24), np.uint8))
    src = np.float32([[0, 0], [191, 0], [191, 191], [0, 191]])
    dst = np.float32([[240, 150], [440, 170], [470, 340], [210, 330]])
    warped = cv2.warpPerspective(
        cv2.cvtColor(board, cv2.COLOR_GRAY2BGR), cv2.getPerspectiveTransform(src, dst), (w, h)
    )
    mask = cv2.warpPerspective(np.full_like(board, 255), cv2.getPerspectiveTransform(src, dst), (w, h)) > 0
    image[mask] = warped[mask]
    return image


def render_blobs(rng: np.random.Generator) -> np.ndarray:
    """Overlapping soft ellipses and rings on a gradient (round, skin-coloured shapes among them)."""
    h, w = 360, 480
    image = _colourize(
        np.linspace(0, 1, w, dtype=np.float32)[None, :].repeat(h, 0), (90, 60, 40), (160, 170, 180)
    )
    for _ in range(18):
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (int(rng.integers(10, 70)), int(rng.integers(10, 70)))
        skin = rng.random() < 0.4
        colour = (
            (int(rng.integers(90, 140)), int(rng.integers(130, 170)), int(rng.integers(180, 230)))
            if skin
            else tuple(int(c) for c in rng.integers(0, 255, 3))
        )
        thickness = -1 if rng.random() < 0.7 else int(rng.integers(2, 8))
        cv2.ellipse(image, centre, axes, float(rng.uniform(0, 180)), 0, 360, colour, thickness)
    return cv2.GaussianBlur(image, (0, 0), 2.0)


def render_foliage(rng: np.random.Generator) -> np.ndarray:
    """Leaves: many small dark/light green ellipses (a textured, high-frequency outdoor background)."""
    h, w = 360, 480
    image = np.full((h, w, 3), (30, 70, 40), np.uint8)
    for _ in range(900):
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (int(rng.integers(3, 14)), int(rng.integers(2, 7)))
        g = int(rng.integers(60, 200))
        colour = (int(rng.integers(10, 60)), g, int(rng.integers(20, g // 2 + 21)))
        cv2.ellipse(image, centre, axes, float(rng.uniform(0, 180)), 0, 360, colour, -1)
    return cv2.GaussianBlur(image, (0, 0), 0.7)


RENDERERS: dict[str, Callable[[np.random.Generator], np.ndarray]] = {
    "clouds": render_clouds,
    "plaster": render_plaster,
    "wood": render_wood,
    "room": render_room,
    "shelves": render_shelves,
    "stripes": render_stripes,
    "blobs": render_blobs,
    "foliage": render_foliage,
}


def _fit(image: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    scale = LONG_SIDE / max(h, w)
    if scale >= 1.0:
        return image
    return cv2.resize(image, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)


def skimage_images() -> dict[str, np.ndarray]:
    from skimage import data

    out = {}
    for name in SKIMAGE:
        pixels = np.asarray(getattr(data, name)())
        if pixels.ndim == 2:
            pixels = cv2.cvtColor(pixels.astype(np.uint8), cv2.COLOR_GRAY2BGR)
        else:
            pixels = cv2.cvtColor(pixels[..., :3].astype(np.uint8), cv2.COLOR_RGB2BGR)
        out[f"skimage_{name}"] = _fit(pixels)
    return out


def p04_background_strips(root: Path) -> dict[str, np.ndarray]:
    """The wider strip beside the head in one frontal frame per chosen person."""
    with (root / "manifest.csv").open(newline="") as fh:
        rows = {
            r["identity"]: r
            for r in csv.DictReader(fh)
            if r["series"] == "1" and r["pan_deg"] == "0" and r["tilt_deg"] == "0"
        }
    out = {}
    for person in P04_PEOPLE:
        row = rows[person]
        image = cv2.imread(str(root / row["path"]), cv2.IMREAD_COLOR)
        assert image is not None
        cx, width = int(row["face_center_x"]), int(row["face_width"])
        left_end = cx - width // 2 - P04_MARGIN
        right_start = cx + width // 2 + P04_MARGIN
        strip = image[:, :left_end] if left_end >= image.shape[1] - right_start else image[:, right_start:]
        out[f"p04bg_{person}"] = strip.copy()
    return out


def rendered_images(seed: int = 2026) -> dict[str, np.ndarray]:
    return {
        f"render_{name}": fn(np.random.default_rng([seed, i]))
        for i, (name, fn) in enumerate(RENDERERS.items())
    }


def main() -> None:
    # --help only prints the docstring: without a parser it would have rewritten the fixtures.
    argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    ).parse_args()
    base = Path(os.environ.get("ACTIVEFACE_DATASETS", REPO.parent / "shared" / "datasets"))
    root = base / "pointing04"
    if not (root / "manifest.csv").is_file():
        sys.exit(f"Pointing'04 not found at {root} (set ACTIVEFACE_DATASETS)")
    OUT.mkdir(parents=True, exist_ok=True)
    images = {**skimage_images(), **p04_background_strips(root), **rendered_images()}
    for name, image in images.items():
        cv2.imwrite(str(OUT / f"{name}.jpg"), image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    print(f"wrote {len(images)} images to {OUT}")


if __name__ == "__main__":
    main()
