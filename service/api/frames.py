"""Frame requests: an image (multipart file ``image`` or JSON ``image_base64``) and typed fields.

Each frame route declares its non-image fields once, as a pydantic model (:class:`FrameFields`); a
:class:`FrameBody` built from that model is both the route's dependency (it reads the body by content
type and validates the fields through the model) and its OpenAPI ``requestBody`` (generated from the
model's JSON schema), so what is documented is what is parsed. FastAPI's own ``Form``/``Body``
parameters cannot serve here: one endpoint takes either content type, and FastAPI binds one.

The field types below keep the input rules every frame field had: form strings and JSON values are
coerced alike, and booleans for numbers, NaN, infinities, integers beyond ±2**53, NUL, lone
surrogates and over-long text are refused with 422 ``unprocessable`` (never a 500 further on).
"""

from __future__ import annotations

import base64
import binascii
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Annotated, Any, Generic, TypeVar, get_args

from fastapi import Request
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
)
from pydantic.json_schema import GenerateJsonSchema, JsonSchemaValue
from pydantic_core import CoreSchema
from starlette.datastructures import FormData, UploadFile

from common.errors import InvalidImage, Unprocessable, UnsupportedMediaType
from service.api.deps import CoreDep
from service.api.errors import validation_details

__all__ = [
    "MAX_ANGLE_DEG",
    "Angle",
    "Flag",
    "FormList",
    "Frame",
    "FrameBody",
    "FrameFields",
    "Integer",
    "Number",
    "NumberList",
    "Text",
    "Upload",
]


#: Bound on every angle a client sends (degrees of observed yaw): half a turn either way. Unbounded, two
#: moved_deg of 1.7e308 summed to inf in the session state, and every later frame failed.
MAX_ANGLE_DEG = 180.0


def _items(value: Any) -> Any:
    # A form carries a list as one string, "-15,15" or "[-15, 15]" (JSON may too); a JSON array passes.
    if isinstance(value, str):
        text = value.strip().removeprefix("[").removesuffix("]")
        return [v for v in text.split(",") if v.strip()]
    return value


# Constraints sit in the Annotated types and in each field's Field(); validators that wrap a number would
# hide its bounds from the JSON schema, which is why booleans are refused by FrameFields instead.

#: A finite number: form string or JSON number; never NaN, ±inf or an integer beyond float range.
Number = Annotated[float, Field(allow_inf_nan=False)]
#: An integer (``3``, ``"3"`` or ``3.0``) within ±2**53: a 400-digit seq or max_steps must not reach
#: storage (SQLite, Redis JSON), and 2**53 is where JSON numbers stop being exact in every client (and in
#: the OpenAPI document, which FastAPI writes as floats). A field's own bounds narrow these.
Integer = Annotated[int, Field(ge=-(2**53), le=2**53)]
#: An observed-yaw angle in degrees, within :data:`MAX_ANGLE_DEG` either way.
Angle = Annotated[Number, Field(ge=-MAX_ANGLE_DEG, le=MAX_ANGLE_DEG)]
#: A short text (every text field is an id or a name from a small set): no NUL, which no id or name holds
#: and PostgreSQL text cannot store (a pattern, so the schema says it); pydantic itself refuses a lone
#: surrogate (not UTF-8) as ``string_unicode``.
Text = Annotated[str, Field(max_length=256, pattern="^[^\\u0000]*$")]


def _flag(value: Any) -> Any:
    # The document's type is boolean: true or false (a form's text "true" / "false"). pydantic would also
    # take 0, 1, "yes", "off", ..., values the schema calls wrong, so a client could not tell which it sent.
    if isinstance(value, str) and value.strip().lower() in ("true", "false"):
        return value.strip().lower() == "true"
    if isinstance(value, bool):
        return value
    raise ValueError("must be true or false")


#: A boolean: JSON true/false, or in a form the text true/false (any case).
Flag = Annotated[bool, BeforeValidator(_flag)]
#: How a list field is read: a JSON array, or a comma-separated string (``Annotated[list[X], FormList]``).
FormList = BeforeValidator(_items)
#: 1 to 16 angles: a JSON array, or a comma-separated string.
NumberList = Annotated[list[Angle], FormList, Field(min_length=1, max_length=16)]


class FrameFields(BaseModel):
    """Base of every frame route's field model. A field that is absent, ``null`` or an empty string
    (a form's unfilled field) gets its default. Unknown fields are ignored, as before the models."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    @field_validator("*", mode="before")
    @classmethod
    def _no_booleans(cls, value: Any, info: ValidationInfo) -> Any:
        # pydantic reads true as 1; a JSON boolean where a number belongs is a client bug, not a 1
        # (a text or enum field refuses it anyway).
        name = info.field_name
        annotation = cls.model_fields[name].annotation if name is not None else None
        if bool in get_args(annotation) or annotation is bool:
            return value
        if isinstance(value, bool) or (isinstance(value, list) and any(isinstance(v, bool) for v in value)):
            raise ValueError("must not be a boolean")
        return value


F = TypeVar("F", bound=FrameFields)


@dataclass(frozen=True, slots=True)
class Upload:
    """An image's bytes and the content type its multipart part declared (``None`` from JSON)."""

    data: bytes
    media_type: str | None


@dataclass(frozen=True, slots=True)
class Frame(Generic[F]):
    """The uploaded image, the route's validated fields, and the optional further images it takes
    (only those the request carried). Image bytes are decoded later, under the decode limits."""

    data: bytes
    media_type: str | None
    fields: F
    images: Mapping[str, Upload] = field(default_factory=dict)


class _RequestSchema(GenerateJsonSchema):
    """A frame model's schema as a request body: no titles, and an optional field documented by its type
    (absent means its default; ``null`` is accepted but a multipart form has no null to send)."""

    def field_title_should_be_set(self, schema: Any) -> bool:
        return False

    def nullable_schema(self, schema: Any) -> JsonSchemaValue:
        return self.generate_inner(schema["schema"])

    def default_schema(self, schema: Any) -> JsonSchemaValue:
        out = super().default_schema(schema)
        if out.get("default", ...) is None:
            del out["default"]
        return out

    def generate(self, schema: CoreSchema, mode: Any = "validation") -> JsonSchemaValue:
        out = super().generate(schema, mode)
        if "$defs" in out:  # inlined into openapi_extra, a $ref would point nowhere
            raise TypeError("frame field models must not need $defs (use Literal, not Enum)")
        return out


def _media_type(request: Request) -> str:
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


class FrameBody(Generic[F]):
    """One frame route's body: ``Depends(body)`` reads it, ``openapi_extra=body.openapi`` documents it.

    Usage::

        _BODY = FrameBody(RecognizeFields)

        @router.post("/recognize", openapi_extra=_BODY.openapi)
        async def recognize(frame: Annotated[Frame[RecognizeFields], Depends(_BODY)]) -> ...:
            frame.data, frame.fields.k

    ``images`` names further optional images (multipart file ``name`` or JSON ``<name>_base64``) with
    their descriptions, e.g. ``{"image2": "The reference image."}``. ``exactly_one`` names fields or
    further images of which a request must give exactly one (documented as the schema's ``oneOf``).
    A rule over several fields of the model itself is documented by the model's ``json_schema_extra``.
    """

    def __init__(
        self,
        fields: type[F],
        *,
        images: Mapping[str, str] | None = None,
        exactly_one: tuple[str, ...] = (),
    ) -> None:
        self.fields = fields
        self.images = dict(images or {})
        self.exactly_one = exactly_one
        self.openapi = self._openapi()
        # The form fields and files this body reads; of these only an array takes one part per item
        # (OpenAPI's multipart encoding of an array). Other names are ignored, so repeating them is too.
        properties = self.openapi["requestBody"]["content"]["multipart/form-data"]["schema"]["properties"]
        self._read = frozenset(n for n, s in properties.items() if s.get("type") != "array")

    def _openapi(self) -> dict[str, Any]:
        schema = self.fields.model_json_schema(schema_generator=_RequestSchema)
        properties: dict[str, Any] = schema.pop("properties", {})
        required: list[str] = schema.pop("required", [])
        # What is left beyond the object itself: the model's rules over several fields (allOf, ...).
        rules = {k: v for k, v in schema.items() if k not in ("type", "title", "description")}

        def body(encoded: dict[str, Any], suffix: str) -> dict[str, Any]:
            # "image" + suffix is the frame; the further images follow, then the model's fields.
            extra = {f"{name}{suffix}": {**encoded, "description": d} for name, d in self.images.items()}
            # Each branch names its field and rules the others out (false: absent).
            names = [self._name(n, suffix) for n in self.exactly_one]
            one_of = [
                {"required": [name], "properties": {other: False for other in names if other != name}}
                for name in names
            ]
            return {
                "schema": {
                    "type": "object",
                    "required": [f"image{suffix}", *required],
                    "properties": {f"image{suffix}": encoded, **extra, **properties},
                    **rules,
                    **({"oneOf": one_of} if one_of else {}),
                }
            }

        # An empty image is refused (400 invalid_image): at least one byte, in either encoding.
        binary = {"type": "string", "format": "binary", "minLength": 1}
        return {
            "requestBody": {
                "required": True,
                "content": {
                    "multipart/form-data": body(binary, ""),
                    "application/json": body({"type": "string", "format": "byte", "minLength": 1}, "_base64"),
                },
            }
        }

    def _name(self, name: str, suffix: str) -> str:
        return f"{name}{suffix}" if name in self.images else name

    def _frame(self, data: bytes, media_type: str | None, fields: F, images: dict[str, Upload]) -> Frame[F]:
        if self.exactly_one:
            given = {
                n: (n in images if n in self.images else getattr(fields, n) is not None)
                for n in self.exactly_one
            }
            if sum(given.values()) != 1:
                names = " or ".join(repr(n) for n in self.exactly_one)
                raise Unprocessable(f"give exactly one of {names}", detail=given)
        return Frame(data=data, media_type=media_type, fields=fields, images=images)

    async def __call__(self, request: Request, core: CoreDep) -> Frame[F]:
        """Parse the request body; raises 4xx service errors for every malformed shape.

        The body's size is bounded before this runs, as it arrives (service.api.middleware.RequestGuard:
        the upload limit plus base64 and multipart overhead); the upload limit bounds each image itself.
        """
        max_bytes = core.settings.max_upload_bytes
        content_type = _media_type(request)
        if content_type == "multipart/form-data":
            return await self._multipart(request, max_bytes=max_bytes)
        if content_type in ("application/json", ""):
            return self._json(await request.body())
        raise UnsupportedMediaType(
            f"content type {content_type!r} is not accepted; send multipart/form-data or application/json",
            detail={"accepted": ["multipart/form-data", "application/json"]},
        )

    async def _multipart(self, request: Request, *, max_bytes: int) -> Frame[F]:
        try:
            form = await request.form(max_files=4, max_fields=32, max_part_size=max_bytes)
        except Exception as exc:  # starlette raises its own MultiPartException / HTTPException variants
            raise InvalidImage(f"the multipart body could not be parsed: {exc}") from exc
        _refuse_repeated(form, read=self._read)
        upload = form.get("image")
        if not isinstance(upload, UploadFile):
            raise Unprocessable(
                "multipart field 'image' (a file) is required", detail={"fields": sorted(form.keys())}
            )
        images: dict[str, Upload] = {}
        for name in self.images:
            other = form.get(name)
            if other is None:
                continue
            if not isinstance(other, UploadFile):
                raise Unprocessable(f"multipart field {name!r} must be a file")
            images[name] = Upload(await other.read(max_bytes + 1), other.content_type)
        return self._frame(
            await upload.read(max_bytes + 1), upload.content_type, self._validate(_form_fields(form)), images
        )

    def _json(self, raw: bytes) -> Frame[F]:
        try:
            payload = json.loads(raw, object_pairs_hook=_unique_keys)
        except _RepeatedKey as exc:
            raise Unprocessable(
                f"each field may be given once; repeated: {exc.name!r}", detail={"repeated": [exc.name]}
            ) from None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise Unprocessable("the body is not valid JSON") from exc
        except RecursionError as exc:  # nesting deeper than the interpreter's stack, ~1000 levels
            raise Unprocessable("the JSON body is nested too deeply") from exc
        if not isinstance(payload, dict) or not isinstance(payload.get("image_base64"), str):
            raise Unprocessable("JSON body must be an object with a string field 'image_base64'")
        images: dict[str, Upload] = {}
        for name in self.images:
            encoded = payload.get(f"{name}_base64")
            if encoded is None:
                continue
            if not isinstance(encoded, str) or not encoded:
                raise Unprocessable(f"field '{name}_base64' must be a non-empty string")
            images[name] = Upload(_base64(encoded, f"{name}_base64"), None)
        return self._frame(
            _base64(payload["image_base64"], "image_base64"), None, self._validate(payload), images
        )

    def _validate(self, values: Mapping[str, Any]) -> F:
        given = {k: v for k, v in values.items() if v is not None and v != ""}
        try:
            return self.fields.model_validate(given)
        except ValidationError as exc:
            details = validation_details(exc.errors(include_url=False, include_input=False))
            # "field 'seq': Input should be greater than or equal to 1"; a rule over two fields has no loc.
            message = "; ".join(
                f"field {'.'.join(map(str, d['loc']))!r}: {d['msg']}" if d["loc"] else d["msg"]
                for d in details[:4]
            )
            raise Unprocessable(message, detail={"errors": details}) from exc


def _refuse_repeated(form: FormData, *, read: frozenset[str]) -> None:
    # A field (or file) given twice would otherwise be read as one of them, silently: the server would
    # act on a value the client may not have meant.
    repeated = sorted(name for name in set(form.keys()) & read if len(form.getlist(name)) > 1)
    if repeated:
        names = ", ".join(repr(n) for n in repeated[:4])
        raise Unprocessable(
            f"each field may be given once; repeated: {names}", detail={"repeated": repeated[:16]}
        )


class _RepeatedKey(ValueError):
    def __init__(self, name: str) -> None:
        super().__init__(name)
        self.name = name


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    # json.loads keeps the last of repeated keys; like a repeated form field, that is refused instead.
    out: dict[str, Any] = {}
    for name, value in pairs:
        if name in out:
            raise _RepeatedKey(name[:64])
        out[name] = value
    return out


def _form_fields(form: FormData) -> dict[str, Any]:
    # An array field given as one part per item arrives as a list; files under other names are not fields.
    out: dict[str, Any] = {}
    for name in form:
        values = [v for v in form.getlist(name) if isinstance(v, str)]
        if values:
            out[name] = values[0] if len(values) == 1 else values
    return out


def _base64(encoded: str, name: str) -> bytes:
    try:
        return base64.b64decode(encoded, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise InvalidImage(f"{name} is not valid base64") from exc
