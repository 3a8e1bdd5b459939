"""Decode untrusted image bytes into a BGR array, refusing bad input with a specific error.

The order of checks matters: size in bytes, then format and pixel count read from the *header* (Pillow
parses headers lazily, so a 30000×30000 PNG bomb is refused before a single pixel is allocated), then a
cheap truncation check, then the actual decode with OpenCV (faster than Pillow; applies EXIF rotation).
"""

from __future__ import annotations

import hashlib
import io
import warnings
from dataclasses import dataclass

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

from common.errors import InvalidImage, PayloadTooLarge, UnsupportedMediaType

__all__ = ["SUPPORTED_FORMATS", "DecodedImage", "decode_image"]

SUPPORTED_FORMATS = frozenset({"JPEG", "PNG", "WEBP", "BMP", "TIFF"})
_IMAGE_MEDIA_PREFIX = "image/"


@dataclass(frozen=True, slots=True)
class DecodedImage:
    """A decoded frame: ``pixels`` is BGR uint8 ``(H, W, 3)``; ``sha256`` digests the original bytes."""

    pixels: np.ndarray
    format: str
    sha256: str


def _looks_truncated(data: bytes, fmt: str) -> bool:
    """OpenCV silently decodes a truncated JPEG/PNG (grey bottom rows), so look before decoding."""
    if fmt == "JPEG":
        if b"\xff\xd9" in data[-64:]:
            return False  # ends with EOI (a little padding after it is common): the fast path
        # No EOI at the end: truncated, or data appended after the image (phones append motion clips).
        # A 1/8-scale Pillow decode reads every entropy-coded segment cheaply and fails if one is cut.
        try:
            with warnings.catch_warnings(), Image.open(io.BytesIO(data)) as image:
                warnings.simplefilter("ignore")
                image.draft("RGB", (max(1, image.width // 8), max(1, image.height // 8)))
                image.load()
        except Exception:  # Pillow reports truncation as OSError, corrupt markers as others
            return True
        return False
    if fmt == "PNG":
        return b"IEND" not in data[-16:]
    return False


def decode_image(
    data: bytes,
    *,
    max_bytes: int,
    max_pixels: int,
    media_type: str | None = None,
) -> DecodedImage:
    """Decode ``data`` (JPEG, PNG, WebP, BMP or TIFF) into BGR uint8.

    Args:
        data: the raw upload.
        max_bytes: larger uploads raise :class:`PayloadTooLarge`.
        max_pixels: images whose header announces more pixels raise :class:`PayloadTooLarge`.
        media_type: the declared content type, if any; a declared non-image type is refused (415).

    Raises:
        InvalidImage: empty, unidentifiable, truncated or undecodable bytes (400).
        UnsupportedMediaType: a declared non-image type, or an image format we do not decode (415).
        PayloadTooLarge: too many bytes or pixels (413).
    """
    if len(data) == 0:
        raise InvalidImage("the image is empty (0 bytes)")
    if len(data) > max_bytes:
        raise PayloadTooLarge(
            f"the image is {len(data)} bytes; the limit is {max_bytes}",
            detail={"bytes": len(data), "max_bytes": max_bytes},
        )
    declared = (media_type or "").split(";")[0].strip().lower()
    if declared and declared != "application/octet-stream" and not declared.startswith(_IMAGE_MEDIA_PREFIX):
        raise UnsupportedMediaType(
            f"content type {declared!r} is not an image", detail={"supported": sorted(SUPPORTED_FORMATS)}
        )
    try:
        with warnings.catch_warnings():
            # Pillow warns (DecompressionBombWarning) on big headers; our own limit below decides.
            warnings.simplefilter("ignore")
            with Image.open(io.BytesIO(data)) as header:
                fmt = str(header.format)
                width, height = header.size
    except UnidentifiedImageError as exc:
        raise InvalidImage("the bytes are not a recognisable image") from exc
    except Image.DecompressionBombError as exc:
        raise PayloadTooLarge(f"the image has too many pixels: {exc}") from exc
    except Exception as exc:  # a corrupt header can raise nearly anything inside a decoder plugin
        raise InvalidImage(f"the image header could not be read: {exc}") from exc
    if fmt not in SUPPORTED_FORMATS:
        raise UnsupportedMediaType(
            f"image format {fmt} is not supported", detail={"supported": sorted(SUPPORTED_FORMATS)}
        )
    if width * height > max_pixels:
        raise PayloadTooLarge(
            f"the image is {width}×{height} = {width * height} pixels; the limit is {max_pixels}",
            detail={"width": width, "height": height, "max_pixels": max_pixels},
        )
    if width < 1 or height < 1 or _looks_truncated(data, fmt):
        raise InvalidImage(f"the {fmt} data is truncated or has no pixels")
    # IMREAD_COLOR converts grey/alpha/CMYK/16-bit to 8-bit BGR and applies the EXIF orientation.
    pixels = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if pixels is None or pixels.size == 0:
        raise InvalidImage(f"the {fmt} data could not be decoded")
    return DecodedImage(pixels=pixels, format=fmt, sha256=hashlib.sha256(data).hexdigest())
