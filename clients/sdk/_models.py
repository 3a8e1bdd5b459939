"""SDK-side input types. Responses are the models in ``clients.sdk._schemas`` (generated from the OpenAPI).

An image is given as one of three things, all normalised to encoded bytes by :func:`image_upload`:

- a :class:`os.PathLike` (``pathlib.Path``) to an image file, sent as is;
- ``bytes`` of an encoded image (JPEG, PNG, WebP, BMP, TIFF), sent as is;
- a numpy ``uint8`` BGR array ``(H, W, 3)`` (or grey ``(H, W)``) as OpenCV returns it, JPEG-encoded.

A plain ``str`` is refused on purpose: it could as well be base64 or a URL, and guessing is how
``"frame.jpg"`` ends up uploaded as nine bytes of text.
"""

from __future__ import annotations

import mimetypes
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeAlias

import numpy as np
from numpy.typing import NDArray

__all__ = ["ImageInput"]

# NDArray[Any], not NDArray[np.uint8], so OpenCV frames (typed MatLike) type-check; the dtype is checked
# at run time by image_upload.
ImageInput: TypeAlias = os.PathLike[str] | bytes | NDArray[Any]

# Camera frames are already lossy; JPEG at 95 keeps recognition unaffected while being ~5-10× smaller
# than PNG, which matters for robots on Wi-Fi.
_JPEG_QUALITY = 95


@dataclass(frozen=True, slots=True)
class ImageUpload:
    """One image ready for a multipart ``image`` field."""

    data: bytes
    filename: str
    media_type: str


def _sniff(data: bytes) -> str:
    # The service sniffs the format itself; the declared type only has to not be a non-image type.
    if data.startswith(b"\xff\xd8"):
        return "image/jpeg"
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return "image/png"
    return "application/octet-stream"


def image_upload(image: ImageInput) -> ImageUpload:
    """Normalise any :data:`ImageInput` into bytes with a filename and media type."""
    if isinstance(image, bytes):
        return ImageUpload(data=image, filename="image", media_type=_sniff(image))
    if isinstance(image, np.ndarray):
        return _encode_array(image)
    if isinstance(image, str):
        raise TypeError("a str image is ambiguous; pass pathlib.Path(...) for a file, or the encoded bytes")
    if isinstance(image, os.PathLike):
        path = Path(image)
        data = path.read_bytes()
        guessed = mimetypes.guess_type(path.name)[0]
        return ImageUpload(data=data, filename=path.name, media_type=guessed or _sniff(data))
    raise TypeError(f"unsupported image type {type(image).__name__}; expected a path, bytes or a numpy array")


def _encode_array(array: NDArray[Any]) -> ImageUpload:
    if (
        array.dtype != np.uint8
        or array.ndim not in (2, 3)
        or (array.ndim == 3 and array.shape[2] not in (1, 3))
    ):
        raise TypeError(
            f"expected a uint8 BGR (H, W, 3) or grey (H, W) array, got {array.dtype} {array.shape}"
        )
    # Imported here so sending files or bytes never needs OpenCV.
    import cv2

    ok, encoded = cv2.imencode(".jpg", array, [cv2.IMWRITE_JPEG_QUALITY, _JPEG_QUALITY])
    if not ok:
        raise TypeError(f"OpenCV could not encode an array of shape {array.shape}")
    return ImageUpload(data=encoded.tobytes(), filename="frame.jpg", media_type="image/jpeg")
