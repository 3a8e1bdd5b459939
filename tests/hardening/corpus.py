"""An image fuzz corpus built in memory from one fixture face: every way an upload can be odd.

Nothing is stored: each entry is generated (Pillow, OpenCV, hand-built headers) from
``person02146+0+0.jpg`` with a seeded generator, so the corpus is the same on every run.

Each entry names the outcome the API documents for it (:class:`Expect`); the test maps an outcome to
the status and error code every frame route must answer.
"""

from __future__ import annotations

import enum
import io
import struct
import zlib
from dataclasses import dataclass

import cv2
import numpy as np
from PIL import Image

from tests.conftest import fixture_image

__all__ = ["SOURCE_FACE", "Entry", "Expect", "build_corpus", "png_chunk"]

SOURCE_FACE = "person02146+0+0.jpg"
_EXIF_ORIENTATION = 0x0112
_ROTATE_90_CW_TO_DISPLAY = 6


class Expect(enum.Enum):
    """What the service documents for an upload (see ``service.vision.image.decode_image``)."""

    FACE = "face"  # decodable, one face: 200 / 201
    NO_FACE = "no_face"  # decodable, no face: recognize 200 with no faces, others 422 no_face (next-move 200)
    INVALID = "invalid"  # 400 invalid_image
    TOO_LARGE = "too_large"  # 413 payload_too_large
    UNSUPPORTED = "unsupported"  # 415 unsupported_media_type


@dataclass(frozen=True, slots=True)
class Entry:
    """One upload: the bytes, the part's declared content type, and what the service must answer."""

    name: str
    data: bytes
    media_type: str
    expect: Expect
    #: A second documented answer, where the API allows two.
    alternative: Expect | None = None

    @property
    def depends_on_declared_type(self) -> bool:
        """True when the outcome comes from the part's content type (JSON bodies declare none)."""
        return not self.media_type.startswith("image/") and self.media_type != "application/octet-stream"


def png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _png_with_header(width: int, height: int) -> bytes:
    """A tiny PNG whose IHDR announces ``width``×``height`` RGB pixels, whatever its data holds."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + png_chunk(b"IHDR", ihdr)
        + png_chunk(b"IDAT", zlib.compress(b"\0" * 64))
        + png_chunk(b"IEND", b"")
    )


def _jpeg_with_dimensions(jpeg: bytes, *, width: int, height: int) -> bytes:
    """``jpeg`` with its SOF marker rewritten to announce ``width``×``height`` (the scan stays small)."""
    out = bytearray(jpeg)
    i = 2
    while i + 9 < len(out):
        if out[i] != 0xFF:
            raise ValueError("not a JPEG marker stream")
        marker = out[i + 1]
        length = struct.unpack(">H", out[i + 2 : i + 4])[0]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            out[i + 5 : i + 9] = struct.pack(">HH", height, width)
            return bytes(out)
        i += 2 + length
    raise ValueError("no SOF marker found")


def _pil(image: Image.Image, fmt: str, **params: object) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, format=fmt, **params)
    return buffer.getvalue()


def build_corpus(*, max_upload_bytes: int, seed: int = 20240611) -> list[Entry]:
    """Every corpus entry; ``max_upload_bytes`` is the service's limit, for the oversized upload."""
    rng = np.random.default_rng(seed)
    jpeg = fixture_image(SOURCE_FACE).read_bytes()
    rgb = Image.open(io.BytesIO(jpeg)).convert("RGB")
    bgr = cv2.cvtColor(np.asarray(rgb), cv2.COLOR_RGB2BGR)
    png = cv2.imencode(".png", bgr)[1].tobytes()
    grey16 = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.uint16) * 257
    exif = Image.Exif()
    exif[_EXIF_ORIENTATION] = _ROTATE_90_CW_TO_DISPLAY
    rgba = rgb.copy()
    rgba.putalpha(Image.linear_gradient("L").resize(rgb.size).point(lambda v: 128 + v // 2))

    def entry(
        name: str, media_type: str, expect: Expect, data: bytes, alternative: Expect | None = None
    ) -> Entry:
        return Entry(name=name, data=data, media_type=media_type, expect=expect, alternative=alternative)

    return [
        entry("zero-bytes", "image/jpeg", Expect.INVALID, b""),
        entry("random-bytes", "image/jpeg", Expect.INVALID, rng.bytes(4096)),
        entry("random-bytes-octet-stream", "application/octet-stream", Expect.INVALID, rng.bytes(777)),
        entry("jpeg-magic-only", "image/jpeg", Expect.INVALID, b"\xff\xd8\xff"),
        entry("truncated-jpeg", "image/jpeg", Expect.INVALID, jpeg[: len(jpeg) // 2]),
        # Cut mid-scan, then an EOI appended: ends like a whole JPEG, decodes silently with grey rows.
        entry(
            "truncated-jpeg-eoi-appended", "image/jpeg", Expect.INVALID, jpeg[: len(jpeg) // 2] + b"\xff\xd9"
        ),
        entry("truncated-png", "image/png", Expect.INVALID, png[: len(png) // 2]),
        entry("png-header-only", "image/png", Expect.INVALID, png[:33]),
        entry("1x1-png", "image/png", Expect.NO_FACE, _pil(Image.new("RGB", (1, 1), (90, 60, 30)), "PNG")),
        entry("1x1-grey-jpeg", "image/jpeg", Expect.NO_FACE, _pil(Image.new("L", (1, 1), 7), "JPEG")),
        entry("png-zero-width", "image/png", Expect.INVALID, _png_with_header(0, 288)),
        # Decoding would need 2.7 GB: refused from the header, before any pixel is allocated.
        entry("png-bomb-30000x30000", "image/png", Expect.TOO_LARGE, _png_with_header(30000, 30000)),
        entry(
            "jpeg-header-60000x60000",
            "image/jpeg",
            Expect.TOO_LARGE,
            _jpeg_with_dimensions(jpeg, width=60000, height=60000),
        ),
        entry("oversized-upload", "image/jpeg", Expect.TOO_LARGE, jpeg + rng.bytes(2 * max_upload_bytes)),
        entry("jpeg", "image/jpeg", Expect.FACE, jpeg),
        entry("cmyk-jpeg", "image/jpeg", Expect.FACE, _pil(rgb.convert("CMYK"), "JPEG", quality=95)),
        entry("greyscale-jpeg", "image/jpeg", Expect.FACE, _pil(rgb.convert("L"), "JPEG", quality=95)),
        entry(
            "16-bit-png",
            "image/png",
            Expect.FACE,
            cv2.imencode(".png", bgr.astype(np.uint16) * 257)[1].tobytes(),
        ),
        entry("16-bit-grey-png", "image/png", Expect.FACE, cv2.imencode(".png", grey16)[1].tobytes()),
        entry("rgba-png", "image/png", Expect.FACE, _pil(rgba, "PNG")),
        entry(
            "palette-png",
            "image/png",
            Expect.FACE,
            _pil(rgb.convert("P", palette=Image.Palette.ADAPTIVE), "PNG"),
        ),
        # Stored turned a quarter left and tagged "rotate 90° clockwise to display": upright once decoded.
        entry(
            "exif-rotated-jpeg",
            "image/jpeg",
            Expect.FACE,
            _pil(rgb.transpose(Image.Transpose.ROTATE_90), "JPEG", quality=95, exif=exif.tobytes()),
        ),
        # Padding after EOI is what some encoders write; it must be accepted.
        entry("jpeg-trailing-padding", "image/jpeg", Expect.FACE, jpeg + b"\0" * 32),
        # Longer trailing data (e.g. a phone's embedded motion clip) hides the EOI from the cheap
        # truncation check, so 400 invalid_image is an accepted answer too.
        entry("jpeg-trailing-garbage", "image/jpeg", Expect.FACE, jpeg + rng.bytes(1024), Expect.INVALID),
        entry("webp", "image/webp", Expect.FACE, _pil(rgb, "WEBP", quality=90)),
        entry("tiff", "image/tiff", Expect.FACE, _pil(rgb, "TIFF")),
        entry("bmp", "image/bmp", Expect.FACE, _pil(rgb, "BMP")),
        entry("gif", "image/gif", Expect.UNSUPPORTED, _pil(rgb.convert("P"), "GIF")),
        entry("jpeg-declared-text", "text/plain", Expect.UNSUPPORTED, jpeg),
    ]
