"""Image changes a robot camera produces, applied to dataset frames before analysis.

Thresholds and fits are chosen on clean Pointing'04 series 1; every protocol is also reported under each
of these changes, so a choice that only holds on clean studio photos shows up as a defect.

Every entry of :data:`DEGRADATIONS` is a :class:`Degradation`: it takes a BGR ``uint8`` ``(H, W, 3)`` frame
and a :class:`numpy.random.Generator` and returns a new BGR ``uint8`` frame (the input is never changed).
The result depends only on the frame and the generator's state, so ``np.random.default_rng(seed)`` per
image makes a degraded copy of a dataset reproducible. Every degradation accepts the keyword ``box`` (the
face box ``(x, y, w, h)`` in pixels, e.g. from the detector or the dataset's labels); only ``tight_crop``
(and ``grey_tight``) and ``roll`` use it.

=============  ==========================================================================================
name           what it does
=============  ==========================================================================================
``clean``      an unchanged copy
``grey``       greyscale, kept as three equal BGR channels (a monochrome camera)
``tight_crop`` a square crop around the face box (or a centre crop), resized to 100 px, upscaled 2× and
               padded to a frame: the held-out multi-view set's recipe (100 px face crops seen by a camera)
``low_res``    ×4 downscale (a distant face): the frame itself gets 4× smaller
``blur``       Gaussian blur, σ = 2 px (defocus / motion at a robot's speeds)
``jpeg30``     JPEG re-encoding at quality 30 (a compressed video link)
``gamma``      random gamma in [0.6, 1.6] (log-uniform) and gain in [0.75, 1.25] (exposure, lighting)
``noise``      additive Gaussian sensor noise, σ = 10 grey levels per channel
``roll``       in-plane rotation by ±20° (random sign) about the face centre (a tilted camera or head)
``grey_tight`` ``tight_crop`` then ``grey``: the held-out multi-view set's full recipe (tight 100 px
               greyscale crops upscaled 2× and padded), the proxy for data we do not have
=============  ==========================================================================================

Usage::

    rng = np.random.default_rng(seed)
    degraded = DEGRADATIONS["jpeg30"](image, rng)
    cropped = DEGRADATIONS["tight_crop"](image, rng, box=(x, y, w, h))
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from types import MappingProxyType
from typing import Final, Protocol

import cv2
import numpy as np

__all__ = [
    "BLUR_SIGMA",
    "DEGRADATIONS",
    "LOW_RES_FACTOR",
    "NAMES",
    "NOISE_SIGMA",
    "ROLL_DEG",
    "TIGHT_CROP_PAD",
    "TIGHT_CROP_SIDE",
    "TIGHT_CROP_UPSCALE",
    "Box",
    "Degradation",
    "blur",
    "clean",
    "gamma",
    "grey",
    "grey_tight",
    "jpeg30",
    "low_res",
    "noise",
    "roll",
    "tight_crop",
]

#: A face box ``(x, y, w, h)`` in pixels.
Box = tuple[float, float, float, float]

#: ``tight_crop``: the crop is resized to this side, then upscaled by ``TIGHT_CROP_UPSCALE``.
TIGHT_CROP_SIDE: Final = 100
TIGHT_CROP_UPSCALE: Final = 2
#: ``tight_crop``: padding on each side, as a fraction of the upscaled crop's side, so the face fills
#: half the frame's width as a face at conversation distance does.
TIGHT_CROP_PAD: Final = 0.5
#: ``tight_crop`` without a box: the centre square's side as a fraction of the frame's shorter side.
CENTRE_CROP_FRACTION: Final = 0.5
LOW_RES_FACTOR: Final = 4
BLUR_SIGMA: Final = 2.0
JPEG_QUALITY: Final = 30
GAMMA_RANGE: Final = (0.6, 1.6)
GAIN_RANGE: Final = (0.75, 1.25)
NOISE_SIGMA: Final = 10.0
ROLL_DEG: Final = 20.0


class Degradation(Protocol):
    """``(image BGR uint8, rng, *, box=None) -> image BGR uint8``; deterministic given ``rng``'s state."""

    def __call__(
        self, image: np.ndarray, rng: np.random.Generator, /, *, box: Box | None = None
    ) -> np.ndarray: ...


def _check(image: np.ndarray) -> None:
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) uint8 BGR image, got {image.dtype} {image.shape}")


def _face_square(shape: tuple[int, ...], box: Box | None) -> tuple[float, float, float]:
    """Centre and side of the square the face occupies (the box's longer side), or of a centre square."""
    h, w = shape[:2]
    if box is None:
        return w / 2.0, h / 2.0, CENTRE_CROP_FRACTION * min(h, w)
    x, y, bw, bh = box
    if bw <= 0 or bh <= 0:
        raise ValueError(f"box must have a positive width and height, got {box}")
    return x + bw / 2.0, y + bh / 2.0, float(max(bw, bh))


def clean(image: np.ndarray, rng: np.random.Generator, /, *, box: Box | None = None) -> np.ndarray:
    """An unchanged copy."""
    _check(image)
    return image.copy()


def grey(image: np.ndarray, rng: np.random.Generator, /, *, box: Box | None = None) -> np.ndarray:
    """Greyscale in three equal channels (the models take BGR)."""
    _check(image)
    return cv2.cvtColor(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)


def tight_crop(image: np.ndarray, rng: np.random.Generator, /, *, box: Box | None = None) -> np.ndarray:
    """Square face crop → 100 px → upscaled 2× → zero-padded by half its side on every edge (400 × 400).

    The square is centred on the box with the box's longer side (a tight crop: forehead to chin, as
    100 px multi-view face sets are cut); without a box, the centre square of half the shorter side.
    Parts of the square outside the frame are filled by replicating the edge.
    """
    _check(image)
    cx, cy, side = _face_square(image.shape, box)
    # warpAffine samples the square in one step, with sub-pixel placement and edge replication.
    scale = TIGHT_CROP_SIDE / side
    matrix = np.array(
        [[scale, 0.0, TIGHT_CROP_SIDE / 2.0 - scale * cx], [0.0, scale, TIGHT_CROP_SIDE / 2.0 - scale * cy]]
    )
    if scale < 1.0:
        # warpAffine has no area averaging; pre-smooth so the downscale does not alias.
        image = cv2.GaussianBlur(image, (0, 0), sigmaX=0.5 / scale)
    crop = cv2.warpAffine(
        image,
        matrix,
        (TIGHT_CROP_SIDE, TIGHT_CROP_SIDE),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    up = TIGHT_CROP_SIDE * TIGHT_CROP_UPSCALE
    big = cv2.resize(crop, (up, up), interpolation=cv2.INTER_LINEAR)
    pad = round(TIGHT_CROP_PAD * up)
    return cv2.copyMakeBorder(big, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=(0, 0, 0))


def low_res(image: np.ndarray, rng: np.random.Generator, /, *, box: Box | None = None) -> np.ndarray:
    """The frame downscaled ×4 (area averaging, as a sensor integrates light)."""
    _check(image)
    h, w = image.shape[:2]
    size = (max(1, round(w / LOW_RES_FACTOR)), max(1, round(h / LOW_RES_FACTOR)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def blur(image: np.ndarray, rng: np.random.Generator, /, *, box: Box | None = None) -> np.ndarray:
    """Gaussian blur with σ = 2 px."""
    _check(image)
    return cv2.GaussianBlur(image, (0, 0), sigmaX=BLUR_SIGMA)


def jpeg30(image: np.ndarray, rng: np.random.Generator, /, *, box: Box | None = None) -> np.ndarray:
    """JPEG encode at quality 30 and decode."""
    _check(image)
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 BGR image
        raise RuntimeError("JPEG encoding failed")
    decoded = cv2.imdecode(data, cv2.IMREAD_COLOR)
    assert decoded is not None
    return decoded


def gamma(image: np.ndarray, rng: np.random.Generator, /, *, box: Box | None = None) -> np.ndarray:
    """``255 · gain · (I / 255) ** γ`` with γ log-uniform in [0.6, 1.6] and gain uniform in [0.75, 1.25]."""
    _check(image)
    g = math.exp(rng.uniform(math.log(GAMMA_RANGE[0]), math.log(GAMMA_RANGE[1])))
    gain = rng.uniform(*GAIN_RANGE)
    lut = np.clip(255.0 * gain * (np.arange(256) / 255.0) ** g + 0.5, 0, 255).astype(np.uint8)
    return cv2.LUT(image, lut)


def noise(image: np.ndarray, rng: np.random.Generator, /, *, box: Box | None = None) -> np.ndarray:
    """Additive Gaussian noise, σ = 10 grey levels, independent per pixel and channel."""
    _check(image)
    noisy = image.astype(np.float32) + rng.normal(0.0, NOISE_SIGMA, size=image.shape).astype(np.float32)
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)


def roll(image: np.ndarray, rng: np.random.Generator, /, *, box: Box | None = None) -> np.ndarray:
    """Rotate by +20° or −20° (random sign) about the face centre (frame centre without a box).

    The frame keeps its size; corners the rotation uncovers replicate the edge rather than turn black,
    closer to what a tilted camera sees than a black wedge.
    """
    _check(image)
    angle = ROLL_DEG if rng.random() < 0.5 else -ROLL_DEG
    cx, cy, _ = _face_square(image.shape, box)
    matrix = cv2.getRotationMatrix2D((cx, cy), angle, 1.0)
    h, w = image.shape[:2]
    return cv2.warpAffine(image, matrix, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def grey_tight(image: np.ndarray, rng: np.random.Generator, /, *, box: Box | None = None) -> np.ndarray:
    """:func:`tight_crop`, then :func:`grey`."""
    return grey(tight_crop(image, rng, box=box), rng)


#: The suite, in report order; ``clean`` first.
DEGRADATIONS: Final[Mapping[str, Degradation]] = MappingProxyType(
    {
        "clean": clean,
        "grey": grey,
        "tight_crop": tight_crop,
        "low_res": low_res,
        "blur": blur,
        "jpeg30": jpeg30,
        "gamma": gamma,
        "noise": noise,
        "roll": roll,
        "grey_tight": grey_tight,
    }
)
NAMES: Final[tuple[str, ...]] = tuple(DEGRADATIONS)
