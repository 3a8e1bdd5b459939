"""Bad image bytes get a specific 4xx error; odd but valid images decode to BGR uint8."""

from __future__ import annotations

import io
import struct
import zlib

import cv2
import numpy as np
import pytest
from PIL import Image

from common.errors import InvalidImage, PayloadTooLarge, UnsupportedMediaType
from service.vision.image import decode_image

LIMITS = {"max_bytes": 2_000_000, "max_pixels": 4_000_000}


def _png_header_bomb(width: int, height: int) -> bytes:
    # A valid PNG signature + IHDR announcing a huge image, followed by a tiny IDAT and IEND.
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\0" * 10))
        + chunk(b"IEND", b"")
    )


def _encode(image: Image.Image, fmt: str, **kw: object) -> bytes:
    buf = io.BytesIO()
    image.save(buf, format=fmt, **kw)
    return buf.getvalue()


@pytest.fixture(scope="module")
def jpeg(astronaut: np.ndarray) -> bytes:
    return cv2.imencode(".jpg", astronaut)[1].tobytes()


def test_valid_jpeg(jpeg: bytes) -> None:
    out = decode_image(jpeg, **LIMITS)
    assert out.pixels.shape == (512, 512, 3) and out.pixels.dtype == np.uint8 and out.format == "JPEG"
    assert len(out.sha256) == 64


@pytest.mark.parametrize(
    "data, error",
    [
        (b"", InvalidImage),
        (b"\x00" * 100, InvalidImage),
        (np.random.default_rng(1).bytes(5000), InvalidImage),
    ],
)
def test_garbage(data: bytes, error: type[Exception]) -> None:
    with pytest.raises(error):
        decode_image(data, **LIMITS)


def test_truncated_jpeg_and_png(jpeg: bytes, astronaut: np.ndarray) -> None:
    with pytest.raises(InvalidImage):
        decode_image(jpeg[: len(jpeg) // 2], **LIMITS)
    png = cv2.imencode(".png", astronaut)[1].tobytes()
    with pytest.raises(InvalidImage):
        decode_image(png[: len(png) // 2], **LIMITS)


def test_pixel_bomb_refused_before_decoding() -> None:
    with pytest.raises(PayloadTooLarge):
        decode_image(_png_header_bomb(30000, 30000), **LIMITS)


def test_too_many_bytes(jpeg: bytes) -> None:
    with pytest.raises(PayloadTooLarge):
        decode_image(jpeg, max_bytes=1000, max_pixels=10**8)


def test_unsupported_format_and_declared_type() -> None:
    gif = _encode(Image.new("RGB", (10, 10)), "GIF")
    with pytest.raises(UnsupportedMediaType):
        decode_image(gif, **LIMITS)
    png = _encode(Image.new("RGB", (10, 10)), "PNG")
    with pytest.raises(UnsupportedMediaType):
        decode_image(png, media_type="application/pdf", **LIMITS)
    assert decode_image(png, media_type="image/png", **LIMITS).pixels.shape == (10, 10, 3)


@pytest.mark.parametrize(
    "image, fmt",
    [
        (Image.new("L", (20, 10), 128), "PNG"),
        (Image.new("RGBA", (20, 10), (1, 2, 3, 4)), "PNG"),
        (Image.new("CMYK", (20, 10)), "JPEG"),
        (Image.new("I;16", (20, 10)), "PNG"),
        (Image.new("RGB", (1, 1)), "PNG"),
        (Image.new("RGB", (20, 10)), "BMP"),
        (Image.new("RGB", (20, 10)), "WEBP"),
    ],
)
def test_odd_but_valid_images_decode(image: Image.Image, fmt: str) -> None:
    out = decode_image(_encode(image, fmt), **LIMITS)
    assert out.pixels.ndim == 3 and out.pixels.shape[2] == 3 and out.pixels.dtype == np.uint8


def test_exif_rotation_is_applied() -> None:
    image = Image.new("RGB", (40, 20), (255, 0, 0))
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90° clockwise on display
    data = _encode(image, "JPEG", exif=exif.tobytes())
    assert decode_image(data, **LIMITS).pixels.shape[:2] == (40, 20)


def test_jpeg_with_appended_data_is_accepted_but_cut_jpeg_is_not(jpeg: bytes) -> None:
    # Phones append motion clips after the image's EOI; that is not truncation.
    assert decode_image(jpeg + b"\x00ftypmp42" + b"\x01" * 4096, **LIMITS).pixels.shape == (512, 512, 3)
    with pytest.raises(InvalidImage, match="truncated"):
        decode_image(jpeg[: len(jpeg) * 3 // 4], **LIMITS)
