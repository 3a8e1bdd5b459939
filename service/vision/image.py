"""Decode untrusted image bytes into a BGR array, refusing bad input with a specific error.

The order of checks matters: size in bytes, then format and pixel count read from the *header* (Pillow
parses headers lazily, so a 30000×30000 PNG bomb is refused before a single pixel is allocated), then a
cheap truncation check, then a reservation from the replica's decode memory budget
(:class:`DecodeBudget`), then the actual decode with OpenCV (faster than Pillow; applies EXIF rotation).
"""

from __future__ import annotations

import hashlib
import io
import threading
import time
import warnings
import weakref
from dataclasses import dataclass

import cv2
import numpy as np
import simplejpeg
from PIL import Image, UnidentifiedImageError

from common.errors import InvalidImage, Overloaded, PayloadTooLarge, UnsupportedMediaType

__all__ = ["SUPPORTED_FORMATS", "DecodeBudget", "DecodedImage", "decode_image", "media_type_of"]

#: Bytes a decode holds per pixel: the BGR result, plus the decoder's own copy for formats OpenCV
#: converts after decoding (16-bit, alpha, palette): budget for the worse case.
_BYTES_PER_PIXEL = 6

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
        # libjpeg-turbo in strict mode fails on any corrupt or cut entropy-coded segment, including a
        # truncated scan with an EOI marker appended (which an "ends with FF D9" check accepts). Decoding
        # at the smallest DCT scale reads every segment for a fraction of a full decode (~0.2 ms at 384×288).
        try:
            header = simplejpeg.decode_jpeg_header(data)
            colorspace = {"Gray": "GRAY", "CMYK": "CMYK"}.get(str(header[2]), "RGB")
            simplejpeg.decode_jpeg(
                data, colorspace=colorspace, min_height=1, min_width=1, min_factor=8, strict=True
            )
        except (ValueError, RuntimeError):
            return True
        return False
    if fmt == "PNG":
        return b"IEND" not in data[-16:]
    return False


_TEXT_CONTROL = frozenset(b"\t\n\r\f")


def _looks_like_text(data: bytes) -> bool:
    """UTF-8 with no control characters but whitespace in its first 4 KiB (no image format starts so)."""
    head = data[:4096]
    try:
        head.decode("utf-8")
    except UnicodeDecodeError as exc:
        # A multi-byte character cut by the 4 KiB window is still text.
        if len(data) <= len(head) or exc.start < len(head) - 3:
            return False
    return not any(byte < 0x20 and byte not in _TEXT_CONTROL for byte in head) and 0x7F not in head


class DecodeBudget:
    """Decoded pixels held at once by every request of one replica, in bytes. Thread-safe.

    A decode reserves its size before it starts and the reservation ends when the decoded array is
    freed (a ``weakref.finalize`` on it), so the budget counts what is really held, however long a
    request keeps its frame. A decode that does not fit waits up to ``wait_s`` for others to finish,
    then raises :class:`~common.errors.Overloaded` (503): eight concurrent 36 MP decodes used to take
    a replica from 0.4 to 1.8 GB.

    Usage::

        budget = DecodeBudget(limit_bytes=512 << 20, wait_s=2.0)
        image = decode_image(data, max_bytes=..., max_pixels=..., budget=budget)
    """

    def __init__(self, *, limit_bytes: int, wait_s: float) -> None:
        if limit_bytes <= 0:
            raise ValueError("limit_bytes must be positive")
        self.limit_bytes = limit_bytes
        self.wait_s = wait_s
        self._used = 0
        self._cond = threading.Condition()

    @property
    def used_bytes(self) -> int:
        with self._cond:
            return self._used

    def reserve(self, nbytes: int) -> None:
        """Take ``nbytes`` (at most the whole budget); waits, then raises ``Overloaded``."""
        nbytes = min(nbytes, self.limit_bytes)  # one image larger than the budget runs alone
        deadline = time.monotonic() + self.wait_s
        with self._cond:
            while self._used + nbytes > self.limit_bytes:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise Overloaded(
                        "too many large images are being decoded at once; retry shortly",
                        detail={"needed_bytes": nbytes, "budget_bytes": self.limit_bytes},
                    )
                self._cond.wait(remaining)
            self._used += nbytes

    def release(self, nbytes: int) -> None:
        nbytes = min(nbytes, self.limit_bytes)
        with self._cond:
            self._used -= nbytes
            self._cond.notify_all()

    def hold(self, pixels: np.ndarray, nbytes: int) -> None:
        """Release ``nbytes`` when ``pixels`` (and every view of it) is freed."""
        weakref.finalize(pixels, self.release, nbytes)


def decode_image(
    data: bytes,
    *,
    max_bytes: int,
    max_pixels: int,
    media_type: str | None = None,
    budget: DecodeBudget | None = None,
) -> DecodedImage:
    """Decode ``data`` (JPEG, PNG, WebP, BMP or TIFF) into BGR uint8.

    Args:
        data: the raw upload.
        max_bytes: larger uploads raise :class:`PayloadTooLarge`.
        max_pixels: images whose header announces more pixels raise :class:`PayloadTooLarge`.
        media_type: the declared content type, if any; a declared non-image type is refused (415).
        budget: the replica's decode memory budget; ``None`` decodes without one (tools, tests).

    Raises:
        InvalidImage: empty, unidentifiable, truncated or undecodable bytes (400).
        UnsupportedMediaType: a declared non-image type, text, or an image format we do not decode (415).
        PayloadTooLarge: too many bytes or pixels (413).
        Overloaded: the budget stayed full for its whole wait (503).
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
        if _looks_like_text(data):
            # A text file (a wrong path, an HTML error page saved as .jpg) is the wrong media type, not a
            # damaged image: 415, as documented, even when the client declared no type.
            raise UnsupportedMediaType(
                "the upload is text, not an image", detail={"supported": sorted(SUPPORTED_FORMATS)}
            ) from exc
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
    cost = width * height * _BYTES_PER_PIXEL
    if budget is not None:
        budget.reserve(cost)
    try:
        # IMREAD_COLOR converts grey/alpha/CMYK/16-bit to 8-bit BGR and applies the EXIF orientation.
        pixels = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    except BaseException:
        if budget is not None:
            budget.release(cost)
        raise
    if pixels is None or pixels.size == 0:
        if budget is not None:
            budget.release(cost)
        raise InvalidImage(f"the {fmt} data could not be decoded")
    if budget is not None:
        budget.hold(pixels, cost)
    return DecodedImage(pixels=pixels, format=fmt, sha256=hashlib.sha256(data).hexdigest())


def media_type_of(data: bytes) -> str:
    """The ``image/…`` type of already-accepted image bytes (e.g. a stored sample), from its header."""
    try:
        with warnings.catch_warnings(), Image.open(io.BytesIO(data)) as header:
            warnings.simplefilter("ignore")
            return Image.MIME.get(str(header.format), "application/octet-stream")
    except Exception:  # bytes stored before validation existed: let the client sniff them
        return "application/octet-stream"
