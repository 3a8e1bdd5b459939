"""service.api.frames: one model per frame route parses multipart and JSON alike and documents itself.

Each input rule the hand-written coercion had is kept, through the same field types the routes use; a
small app (no models, no gallery) serves one FrameBody so every rule is checked over HTTP both ways.
"""

from __future__ import annotations

import base64
import json
from types import SimpleNamespace
from typing import Annotated, Any, get_args

import pytest
from fastapi import Depends, FastAPI
from fastapi.testclient import TestClient
from pydantic import Field

from service.active import (
    MAX_MAX_STEPS,
    MAX_STEP_DEG,
    MIN_STEP_DEG,
    POLICIES,
    Action,
    Axes,
    Fusion,
    PolicyName,
    Reason,
    Side,
    Stop,
)
from service.api.deps import get_core
from service.api.errors import install_error_handlers
from service.api.frames import (
    MAX_ANGLE_DEG,
    Angle,
    Flag,
    Frame,
    FrameBody,
    FrameFields,
    Integer,
    Number,
    NumberList,
    Text,
)
from service.api.schemas import (
    EnrollFields,
    NextMoveFields,
    RecognizeFields,
    SynthesizeFields,
    VerifyFields,
)
from service.app import create_app
from service.config import Settings
from service.synthesize import MAX_ABS_DELTA

IMAGE = b"\xff\xd8not-decoded-here\xff\xd9"


class Fields(FrameFields):
    number: Number | None = None
    angle: Angle | None = None
    count: Integer | None = Field(None, ge=1, le=10)
    flag: Flag = False
    name: Text | None = None
    angles: NumberList | None = None


_BODY = FrameBody(Fields, images={"second": "Another image."})
_NEXT_MOVE = FrameBody(NextMoveFields)


@pytest.fixture(scope="module")
def api() -> TestClient:
    app = FastAPI()
    install_error_handlers(app)
    app.dependency_overrides[get_core] = lambda: SimpleNamespace(settings=Settings(max_upload_bytes=65536))

    @app.post("/frame", openapi_extra=_BODY.openapi)
    async def frame(frame: Annotated[Frame[Fields], Depends(_BODY)]) -> dict[str, Any]:
        images = {name: len(upload.data) for name, upload in frame.images.items()}
        return {"fields": frame.fields.model_dump(), "bytes": len(frame.data), "images": images}

    @app.post("/next-move", openapi_extra=_NEXT_MOVE.openapi)
    async def next_move(frame: Annotated[Frame[NextMoveFields], Depends(_NEXT_MOVE)]) -> dict[str, Any]:
        return frame.fields.model_dump()

    return TestClient(app)


def _form(api: TestClient, **fields: str | bytes) -> Any:
    return api.post("/frame", files={"image": ("f.jpg", IMAGE, "image/jpeg")}, data=fields)


def _json(api: TestClient, raw_fields: str = "") -> Any:
    body = '{"image_base64": "' + base64.b64encode(IMAGE).decode() + '"' + raw_fields + "}"
    return api.post("/frame", content=body.encode(), headers={"content-type": "application/json"})


ACCEPTED = {
    "number-string": ({"number": "1.5"}, ', "number": 1.5', {"number": 1.5}),
    "integer-as-float": ({"count": "3.0"}, ', "count": 3.0', {"count": 3}),
    "bool-words": ({"flag": "True"}, ', "flag": true', {"flag": True}),
    "empty-is-default": ({"count": "", "name": ""}, ', "count": null, "name": ""', {"count": None}),
    "comma-list": ({"angles": "-15,15"}, ', "angles": "-15,15"', {"angles": [-15.0, 15.0]}),
    "bracket-list": ({"angles": "[-15, 15]"}, ', "angles": [-15, 15]', {"angles": [-15.0, 15.0]}),
    "angle-at-limit": ({"angle": "180"}, ', "angle": -180', {}),
    "unknown-fields-ignored": ({"other": "x"}, ', "other": {"deep": [1]}', {}),
}


@pytest.mark.parametrize(("form", "raw", "expect"), ACCEPTED.values(), ids=list(ACCEPTED))
def test_form_strings_and_json_values_parse_alike(
    api: TestClient, form: dict[str, str], raw: str, expect: dict[str, Any]
) -> None:
    for response in (_form(api, **form), _json(api, raw)):
        assert response.status_code == 200, response.text
        assert expect.items() <= response.json()["fields"].items()
        assert response.json()["bytes"] == len(IMAGE)


REFUSED_JSON = {
    "boolean-for-number": ', "number": true',
    "boolean-in-list": ', "angles": [true]',
    "nan": ', "number": NaN',
    "infinity": ', "number": Infinity',
    "string-inf": ', "number": "inf"',
    "huge-int-for-number": ', "number": 1' + "0" * 400,
    "huge-int-for-integer": ', "count": 1' + "0" * 400,
    "fraction-for-integer": ', "count": 3.5',
    "integer-out-of-range": ', "count": 11',
    "angle-beyond-half-turn": f', "angle": {MAX_ANGLE_DEG + 1}',
    "list-item-out-of-range": ', "angles": [1e308]',
    "too-many-items": ', "angles": [' + ",".join(["1"] * 17) + "]",
    "empty-list": ', "angles": "[]"',
    "not-a-list": ', "angles": {"a": 1}',
    "number-for-text": ', "name": 5',
    "nul": ', "name": "a\\u0000b"',
    "lone-surrogate": ', "name": "\\udc00"',
    "long-text": ', "name": "' + "x" * 257 + '"',
    "maybe-for-bool": ', "flag": "maybe"',
    # The document's type is boolean: pydantic's other spellings are refused (the schema calls them wrong).
    "yes-for-bool": ', "flag": "yes"',
    "one-for-bool": ', "flag": 1',
    "zero-string-for-bool": ', "flag": "0"',
}


@pytest.mark.parametrize("raw", REFUSED_JSON.values(), ids=list(REFUSED_JSON))
def test_every_hostile_json_value_is_422_unprocessable(api: TestClient, raw: str) -> None:
    response = _json(api, raw)
    assert response.status_code == 422, response.text
    error = response.json()["error"]
    assert error["code"] == "unprocessable"
    assert error["message"].startswith("field '") and error["detail"]["errors"][0]["loc"]
    assert "Value error" not in error["message"]


REFUSED_FORM = {
    "nan": {"number": "nan"},
    "inf": {"number": "-inf"},
    "overflow": {"number": "1e400"},
    "huge-int": {"count": "1" + "0" * 400},
    "nul": {"name": "a\x00b"},
    "long": {"name": "x" * 10_000},
    "brackets": {"angles": "[" * 5000},
    "maybe": {"flag": "maybe"},
    "zero": {"flag": "0"},
    "on": {"flag": "on"},
}


@pytest.mark.parametrize("form", REFUSED_FORM.values(), ids=list(REFUSED_FORM))
def test_every_hostile_form_value_is_422_unprocessable(api: TestClient, form: dict[str, str]) -> None:
    response = _form(api, **form)
    assert response.status_code == 422, response.text
    assert response.json()["error"]["code"] == "unprocessable"


def test_a_list_field_repeated_in_a_form_is_one_list(api: TestClient) -> None:
    files = [("image", ("f.jpg", IMAGE, "image/jpeg")), ("angles", (None, b"-15")), ("angles", (None, b"15"))]
    response = api.post("/frame", files=files)
    assert response.status_code == 200, response.text
    assert response.json()["fields"]["angles"] == [-15.0, 15.0]


REPEATED = {
    "image": [("image", ("g.jpg", IMAGE, "image/jpeg"))],
    "further-image": [("second", ("s.jpg", b"1", "image/jpeg")), ("second", ("t.jpg", b"2", "image/jpeg"))],
    "number": [("number", (None, b"1")), ("number", (None, b"2"))],
    "same-value": [("name", (None, b"a")), ("name", (None, b"a"))],
    "flag": [("flag", (None, b"true")), ("flag", (None, b"false"))],
}


@pytest.mark.parametrize("parts", REPEATED.values(), ids=list(REPEATED))
def test_a_repeated_form_field_or_file_is_422_naming_it(api: TestClient, parts: list[Any]) -> None:
    # Issue 20 #12: the last of two images (or of two values) was used silently.
    files = [("image", ("f.jpg", IMAGE, "image/jpeg")), *parts]
    response = api.post("/frame", files=files)
    assert response.status_code == 422, response.text
    error = response.json()["error"]
    name = parts[-1][0]
    assert error["code"] == "unprocessable" and error["detail"] == {"repeated": [name]}
    assert repr(name) in error["message"]


def test_a_repeated_json_key_is_422_naming_it(api: TestClient) -> None:
    for raw in (', "number": 1, "number": 2', ', "image_base64": "AAAA"'):
        response = _json(api, raw)
        assert response.status_code == 422, response.text
        assert response.json()["error"]["code"] == "unprocessable"
        assert len(response.json()["error"]["detail"]["repeated"]) == 1


def test_body_shapes_keep_their_codes(api: TestClient) -> None:
    def code(response: Any) -> tuple[int, str]:
        return response.status_code, response.json()["error"]["code"]

    json_headers = {"content-type": "application/json"}
    assert code(api.post("/frame", content=b"{not json", headers=json_headers)) == (422, "unprocessable")
    deep = b'{"image_base64": "", "x": ' + b"[" * 100_000 + b"]" * 100_000 + b"}"
    assert code(api.post("/frame", content=deep, headers=json_headers)) == (422, "unprocessable")
    assert code(api.post("/frame", json=[1])) == (422, "unprocessable")
    assert code(api.post("/frame", json={"image_base64": 5})) == (422, "unprocessable")
    assert code(api.post("/frame", json={"image_base64": "%%%"})) == (400, "invalid_image")
    assert code(api.post("/frame", content=b"x", headers={"content-type": "text/plain"})) == (
        415,
        "unsupported_media_type",
    )
    assert code(api.post("/frame", files={"other": ("f.jpg", IMAGE, "image/jpeg")})) == (422, "unprocessable")


def test_a_further_image_is_read_both_ways(api: TestClient) -> None:
    files = {"image": ("f.jpg", IMAGE, "image/jpeg"), "second": ("s.jpg", b"12345", "image/jpeg")}
    assert api.post("/frame", files=files).json()["images"] == {"second": 5}
    assert _form(api).json()["images"] == {}
    assert _form(api, second="not a file").status_code == 422
    encoded = base64.b64encode(b"12345").decode()
    assert _json(api, f', "second_base64": "{encoded}"').json()["images"] == {"second": 5}
    assert _json(api, ', "second_base64": ""').status_code == 422
    assert _json(api, ', "second_base64": "%%%"').json()["error"]["code"] == "invalid_image"


def test_a_rule_over_two_fields_is_stated_without_a_field_name(api: TestClient) -> None:
    image = {"image": ("f.jpg", IMAGE, "image/jpeg")}
    refused = api.post("/next-move", files=image, data={"moved": "false", "moved_deg": "15"})
    assert refused.status_code == 422
    assert refused.json()["error"]["message"] == (
        "moved=false means the robot stayed where it was; moved_deg must then be 0 or absent"
    )
    stayed = api.post("/next-move", files=image, data={"moved": "false", "moved_deg": "0"})
    assert stayed.status_code == 200 and stayed.json()["moved"] is False


# --- the OpenAPI document comes from the same models --------------------------------------------------

ROUTES = {
    ("/v1/recognize", "post"): (RecognizeFields, ()),
    ("/v1/verify", "post"): (VerifyFields, ("image2",)),
    ("/v1/synthesize", "post"): (SynthesizeFields, ()),
    ("/v1/next-move", "post"): (NextMoveFields, ()),
    ("/v1/persons/{person_id}/faces", "post"): (EnrollFields, ()),
}


@pytest.fixture(scope="module")
def document(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    app = create_app(Settings(data_dir=tmp_path_factory.mktemp("openapi")))
    return app.openapi()


@pytest.mark.parametrize(("path", "method"), list(ROUTES), ids=[p for p, _ in ROUTES])
def test_each_frame_body_is_its_model_plus_the_images(
    document: dict[str, Any], path: str, method: str
) -> None:
    model, images = ROUTES[(path, method)]
    content = document["paths"][path][method]["requestBody"]["content"]
    multipart = content["multipart/form-data"]["schema"]["properties"]
    as_json = content["application/json"]["schema"]["properties"]
    fields = list(model.model_fields)
    assert list(multipart) == ["image", *images, *fields]
    assert list(as_json) == ["image_base64", *(f"{i}_base64" for i in images), *fields]
    assert multipart["image"] == {"type": "string", "format": "binary", "minLength": 1}
    assert as_json["image_base64"] == {"type": "string", "format": "byte", "minLength": 1}
    for name, field in model.model_fields.items():
        assert multipart[name] == as_json[name]
        assert multipart[name].get("description") == field.description
        assert "anyOf" not in multipart[name] and "title" not in multipart[name]


def test_bounds_in_the_document_are_the_models(document: dict[str, Any]) -> None:
    props = document["paths"]["/v1/next-move"]["post"]["requestBody"]["content"]["application/json"]
    fields = props["schema"]["properties"]
    assert (fields["moved_deg"]["minimum"], fields["moved_deg"]["maximum"]) == (-MAX_ANGLE_DEG, MAX_ANGLE_DEG)
    assert (fields["seq"]["minimum"], fields["seq"]["maximum"]) == (1, 2**31)
    assert fields["moved"]["default"] is True
    # Issue 20 #6, issue 26: the bounds PolicyConfig enforces are the schema's (none learned from a 422).
    for name in ("theta_deg", "pitch_theta_deg"):
        assert (fields[name]["minimum"], fields[name]["maximum"]) == (MIN_STEP_DEG, MAX_STEP_DEG)
    assert (fields["max_steps"]["minimum"], fields["max_steps"]["maximum"]) == (0, MAX_MAX_STEPS)
    for name in ("threshold_t", "unknown_below"):
        assert (fields[name]["minimum"], fields[name]["maximum"]) == (0, 1)
    for name, kind in {
        "policy": PolicyName,
        "fusion": Fusion,
        "side": Side,
        "stop": Stop,
        "axes": Axes,
    }.items():
        assert fields[name]["enum"] == list(get_args(kind))
    assert set(get_args(PolicyName)) == set(POLICIES)
    synthesize = document["paths"]["/v1/synthesize"]["post"]["requestBody"]["content"]["application/json"]
    deltas = synthesize["schema"]["properties"]["yaw_deltas"]
    assert (deltas["minItems"], deltas["maxItems"]) == (1, 16)
    assert (deltas["items"]["minimum"], deltas["items"]["maximum"]) == (-MAX_ABS_DELTA, MAX_ABS_DELTA)
    verify = document["paths"]["/v1/verify"]["post"]["requestBody"]["content"]
    assert verify["application/json"]["schema"]["oneOf"] == [
        {"required": ["image2_base64"], "properties": {"person_id": False}},
        {"required": ["person_id"], "properties": {"image2_base64": False}},
    ]
    assert [b["required"] for b in verify["multipart/form-data"]["schema"]["oneOf"]] == [
        ["image2"],
        ["person_id"],
    ]


def test_rules_over_several_next_move_fields_are_in_the_document_and_enforced(
    document: dict[str, Any], api: TestClient
) -> None:
    schema = document["paths"]["/v1/next-move"]["post"]["requestBody"]["content"]["multipart/form-data"][
        "schema"
    ]
    stayed, no_move_yet = (rule["anyOf"] for rule in schema["allOf"])
    assert no_move_yet == [
        {"required": ["session_id"]},
        {"properties": {"moved_deg": False, "moved_pitch_deg": False}},
    ]
    assert stayed[0] == {"properties": {"moved": {"const": True}}}
    assert set(stayed[1]["properties"]) == {"moved_deg", "moved_pitch_deg"}
    image = {"image": ("f.jpg", IMAGE, "image/jpeg")}
    response = api.post(
        "/next-move", files=image, data={"session_id": "s", "moved": "false", "moved_deg": "3"}
    )
    assert response.status_code == 422, response.text
    # Session settings with a session_id are the session's business (tests/service/api/test_active_routes.py):
    # whether they equal the first frame's depends on stored state, which no schema can state.
    data = {"session_id": "s", "k": "2", "seq": "2", "policy": "random", "theta_deg": "10"}
    assert api.post("/next-move", files=image, data=data).status_code == 200


def _literal_values(kind: Any) -> list[Any]:
    # Action is a Literal, or (with more axes) a union of Literals: its values, in order.
    args = get_args(kind)
    return [v for a in args for v in _literal_values(a)] if args and get_args(args[0]) else list(args)


def test_action_and_reason_enums_are_the_cores(document: dict[str, Any]) -> None:
    schemas = document["components"]["schemas"]
    action = schemas["NextMoveResponse"]["properties"]["action"]
    assert action["enum"] == _literal_values(Action)
    assert schemas["NextMoveResponse"]["properties"]["reason"]["$ref"].endswith("/Reason")
    assert schemas["Reason"]["enum"] == [r.value for r in Reason]


def test_the_sdk_types_action_and_reason_from_the_document() -> None:
    from clients.sdk import _schemas

    assert _literal_values(_schemas.NextMoveResponse.model_fields["action"].annotation) == _literal_values(
        Action
    )
    assert get_args(_schemas.Reason) == tuple(r.value for r in Reason)
    json.dumps(get_args(_schemas.Reason))  # plain strings, no server type leaked into the SDK
