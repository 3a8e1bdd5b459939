"""Read an image (and extra fields) from a request: multipart field ``image`` or JSON ``image_base64``."""

from __future__ import annotations

import base64
import binascii
import json
from dataclasses import dataclass
from typing import Any

from fastapi import Request
from starlette.datastructures import UploadFile

from common.errors import InvalidImage, PayloadTooLarge, Unprocessable, UnsupportedMediaType

__all__ = [
    "FRAME_OPENAPI",
    "Frame",
    "bool_field",
    "float_field",
    "float_list_field",
    "frame_openapi",
    "int_field",
    "read_frame",
    "str_field",
]


@dataclass(frozen=True, slots=True)
class Frame:
    """The uploaded image bytes, the type the client declared, and the other request fields."""

    data: bytes
    media_type: str | None
    fields: dict[str, Any]


def frame_openapi(extra_fields: dict[str, Any] | None = None) -> dict[str, Any]:
    """OpenAPI ``requestBody`` for routes that take a frame either way."""
    extra = extra_fields or {}
    return {
        "requestBody": {
            "required": True,
            "content": {
                "multipart/form-data": {
                    "schema": {
                        "type": "object",
                        "required": ["image"],
                        "properties": {"image": {"type": "string", "format": "binary"}, **extra},
                    }
                },
                "application/json": {
                    "schema": {
                        "type": "object",
                        "required": ["image_base64"],
                        "properties": {"image_base64": {"type": "string"}, **extra},
                    }
                },
            },
        }
    }


FRAME_OPENAPI = frame_openapi()


async def read_frame(request: Request, *, max_bytes: int) -> Frame:
    """Parse the request body; raises 4xx service errors for every malformed shape."""
    declared = request.headers.get("content-length")
    # Base64 inflates by 4/3 and multipart adds headers; allow for both before refusing on length alone.
    if declared and declared.isdigit() and int(declared) > max_bytes * 4 // 3 + 64 * 1024:
        raise PayloadTooLarge(f"the request body is {declared} bytes; the limit is {max_bytes}")
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if content_type == "multipart/form-data":
        try:
            form = await request.form(max_files=4, max_fields=32, max_part_size=max_bytes)
        except Exception as exc:  # starlette raises its own MultiPartException / HTTPException variants
            raise InvalidImage(f"the multipart body could not be parsed: {exc}") from exc
        upload = form.get("image")
        if not isinstance(upload, UploadFile):
            raise Unprocessable(
                "multipart field 'image' (a file) is required", detail={"fields": sorted(form.keys())}
            )
        data = await upload.read(max_bytes + 1)
        fields = {k: v for k, v in form.items() if k != "image" and isinstance(v, str)}
        return Frame(data=data, media_type=upload.content_type, fields=fields)
    if content_type in ("application/json", ""):
        raw = await request.body()
        if len(raw) > max_bytes * 4 // 3 + 64 * 1024:
            raise PayloadTooLarge(f"the request body is {len(raw)} bytes; the limit is {max_bytes}")
        try:
            payload = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise Unprocessable("the body is not valid JSON") from exc
        if not isinstance(payload, dict) or not isinstance(payload.get("image_base64"), str):
            raise Unprocessable("JSON body must be an object with a string field 'image_base64'")
        try:
            data = base64.b64decode(payload["image_base64"], validate=True)
        except (binascii.Error, ValueError) as exc:
            raise InvalidImage("image_base64 is not valid base64") from exc
        fields = {k: v for k, v in payload.items() if k != "image_base64"}
        return Frame(data=data, media_type=None, fields=fields)
    raise UnsupportedMediaType(
        f"content type {content_type!r} is not accepted; send multipart/form-data or application/json",
        detail={"accepted": ["multipart/form-data", "application/json"]},
    )


def float_field(fields: dict[str, Any], name: str, *, default: float | None = None) -> float | None:
    """A numeric field from a form (string) or JSON (number); 422 when present but not a finite number."""
    value = fields.get(name)
    if value is None or value == "":
        return default
    try:
        number = float(value)
    except (TypeError, ValueError) as exc:
        raise Unprocessable(f"field {name!r} must be a number, got {value!r}") from exc
    if number != number or number in (float("inf"), float("-inf")):
        raise Unprocessable(f"field {name!r} must be finite")
    return number


def int_field(fields: dict[str, Any], name: str, *, default: int | None = None) -> int | None:
    value = float_field(fields, name)
    if value is None:
        return default
    if value != int(value):
        raise Unprocessable(f"field {name!r} must be an integer, got {value!r}")
    return int(value)


def bool_field(fields: dict[str, Any], name: str, *, default: bool = False) -> bool:
    value = fields.get(name)
    if value is None or value == "":
        return default
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text in ("true", "1", "yes"):
        return True
    if text in ("false", "0", "no"):
        return False
    raise Unprocessable(f"field {name!r} must be true or false, got {value!r}")


def str_field(fields: dict[str, Any], name: str) -> str | None:
    value = fields.get(name)
    if value is None or value == "":
        return None
    if not isinstance(value, str):
        raise Unprocessable(f"field {name!r} must be a string")
    return value


def float_list_field(fields: dict[str, Any], name: str, *, max_items: int = 16) -> list[float] | None:
    """A list of numbers: JSON array, or a form string like ``"-15,15"`` / ``"[-15, 15]"``."""
    value = fields.get(name)
    if value is None or value == "":
        return None
    if isinstance(value, str):
        text = value.strip().removeprefix("[").removesuffix("]")
        items: list[Any] = [v for v in text.split(",") if v.strip()]
    elif isinstance(value, list):
        items = value
    else:
        raise Unprocessable(f"field {name!r} must be a list of numbers")
    if not items or len(items) > max_items:
        raise Unprocessable(f"field {name!r} must hold 1 to {max_items} numbers")
    return [float_field({name: v}, name) or 0.0 for v in items]
