"""Read an image (and extra fields) from a request: multipart field ``image`` or JSON ``image_base64``."""

from __future__ import annotations

import base64
import binascii
import json
import math
from dataclasses import dataclass
from typing import Any

from fastapi import Request
from starlette.datastructures import UploadFile

from common.errors import InvalidImage, Unprocessable, UnsupportedMediaType

__all__ = [
    "FRAME_OPENAPI",
    "MAX_ANGLE_DEG",
    "Frame",
    "bool_field",
    "float_field",
    "float_list_field",
    "frame_openapi",
    "int_field",
    "read_extra_image",
    "read_frame",
    "str_field",
]


#: Bound on every angle a client sends (degrees of observed yaw): half a turn either way. Unbounded, two
#: moved_deg of 1.7e308 summed to inf in the session state, and every later frame failed.
MAX_ANGLE_DEG = 180.0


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
    """Parse the request body; raises 4xx service errors for every malformed shape.

    The body's size is bounded before this runs, as it arrives (service.api.middleware.RequestGuard:
    the upload limit plus base64 and multipart overhead); ``max_bytes`` bounds the image itself.
    """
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
        try:
            payload = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise Unprocessable("the body is not valid JSON") from exc
        except RecursionError as exc:  # nesting deeper than the interpreter's stack, ~1000 levels
            raise Unprocessable("the JSON body is nested too deeply") from exc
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


async def read_extra_image(request: Request, frame: Frame, name: str, *, max_bytes: int) -> Frame | None:
    """A second image of the same request (after :func:`read_frame`): multipart file ``name`` or JSON
    ``<name>_base64``; ``None`` when absent. Its bytes are decoded later, under the same limits."""
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if content_type == "multipart/form-data":
        upload = (await request.form()).get(name)  # starlette caches the form read_frame parsed
        if upload is None:
            return None
        if not isinstance(upload, UploadFile):
            raise Unprocessable(f"multipart field {name!r} must be a file")
        return Frame(data=await upload.read(max_bytes + 1), media_type=upload.content_type, fields={})
    encoded = frame.fields.get(f"{name}_base64")
    if encoded is None:
        return None
    if not isinstance(encoded, str) or not encoded:
        raise Unprocessable(f"field '{name}_base64' must be a non-empty string")
    try:
        return Frame(data=base64.b64decode(encoded, validate=True), media_type=None, fields={})
    except (binascii.Error, ValueError) as exc:
        raise InvalidImage(f"{name}_base64 is not valid base64") from exc


def _number(value: Any, name: str) -> float:
    # The one numeric parser: form strings and JSON numbers alike, refusing booleans, NaN, infinities
    # and integers beyond float range (float() raises OverflowError on those, which used to be a 500).
    if isinstance(value, bool):
        raise Unprocessable(f"field {name!r} must be a number, got {value!r}")
    try:
        number = float(value)
    except (TypeError, ValueError, OverflowError) as exc:
        raise Unprocessable(f"field {name!r} must be a finite number, got {_shown(value)}") from exc
    if not math.isfinite(number):
        raise Unprocessable(f"field {name!r} must be a finite number, got {_shown(value)}")
    return number


def _shown(value: Any) -> str:
    # A hostile value can be megabytes (or a 5000-digit integer, which repr refuses): keep it bounded.
    return repr(value[:40]) if isinstance(value, str) else f"a {type(value).__name__}"


def _check_range(number: float, name: str, ge: float | None, le: float | None) -> None:
    if (ge is not None and number < ge) or (le is not None and number > le):
        low = "-inf" if ge is None else f"{ge:g}"
        high = "inf" if le is None else f"{le:g}"
        raise Unprocessable(
            f"field {name!r} must be in [{low}, {high}], got {number:g}",
            detail={"field": name, "min": ge, "max": le},
        )


def float_field(
    fields: dict[str, Any],
    name: str,
    *,
    default: float | None = None,
    ge: float | None = None,
    le: float | None = None,
) -> float | None:
    """A numeric field from a form (string) or JSON (number); 422 when present but not a finite number
    in ``[ge, le]``."""
    value = fields.get(name)
    if value is None or value == "":
        return default
    number = _number(value, name)
    _check_range(number, name, ge, le)
    return number


def int_field(
    fields: dict[str, Any],
    name: str,
    *,
    default: int | None = None,
    ge: int | None = None,
    le: int | None = None,
) -> int | None:
    """An integer field (``3`` or ``3.0``); 422 when present but not an integer in ``[ge, le]``."""
    value = float_field(fields, name, ge=ge, le=le)
    if value is None:
        return default
    if value != int(value):
        raise Unprocessable(f"field {name!r} must be an integer, got {value:g}")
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


def str_field(fields: dict[str, Any], name: str, *, max_length: int = 256) -> str | None:
    """A short text field; 422 for non-strings, NUL, lone surrogates (not UTF-8) or more than
    ``max_length`` characters (every string field here is an id or a name from a small set)."""
    value = fields.get(name)
    if value is None or value == "":
        return None
    if not isinstance(value, str):
        raise Unprocessable(f"field {name!r} must be a string")
    if len(value) > max_length:
        raise Unprocessable(f"field {name!r} must be at most {max_length} characters")
    if "\x00" in value:
        raise Unprocessable(f"field {name!r} must not contain NUL characters")
    try:
        value.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise Unprocessable(f"field {name!r} must be valid Unicode (it holds a lone surrogate)") from exc
    return value


def float_list_field(
    fields: dict[str, Any],
    name: str,
    *,
    max_items: int = 16,
    ge: float | None = None,
    le: float | None = None,
) -> list[float] | None:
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
    numbers = [_number(v, name) for v in items]
    for number in numbers:
        _check_range(number, name, ge, le)
    return numbers
