"""Generate the SDK's response models (``clients/sdk/_schemas.py``) from the server's OpenAPI document.

The SDK must import without the server (no ``service``, onnxruntime, faiss or OpenCV), so it cannot reuse
``service.api.schemas``; it carries its own pydantic models, written by this generator from the OpenAPI
the running server publishes. ``tests/clients/test_sdk_standalone.py`` regenerates them and fails when the
committed file differs, so the SDK can never drift from the API. After changing a public schema, run::

    .venv/bin/python -m tests.clients.sdk_codegen --write
"""

from __future__ import annotations

import json
import keyword
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

# Schemas of FastAPI's own validation errors and of multipart bodies are not answers the SDK decodes.
_SKIP_PREFIXES = ("Body_", "HTTPValidationError", "ValidationError")

_HEADER = '''"""Request and response models of the ActiveFace API, generated from the server's OpenAPI.

Do not edit: regenerate with ``python -m tests.clients.sdk_codegen --write`` (a test
fails when this file and the server's OpenAPI disagree). Unknown fields in an answer are ignored, so an
older SDK keeps working against a newer server that adds fields.
"""

from __future__ import annotations

{imports}

from pydantic import BaseModel, ConfigDict, Field

__all__ = [{names}]


class _Model(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)
'''


def openapi_document() -> dict[str, Any]:
    """The OpenAPI document of an app built on defaults in a temporary folder (no models are loaded)."""
    import tempfile

    from service.app import create_app
    from service.config import Settings

    with tempfile.TemporaryDirectory() as tmp:
        return create_app(Settings(data_dir=Path(tmp))).openapi()


def _ref_name(ref: str) -> str:
    return ref.rsplit("/", 1)[-1]


def _type(schema: Mapping[str, Any]) -> str:
    if "$ref" in schema:
        return _ref_name(schema["$ref"])
    if "anyOf" in schema:
        parts = [_type(s) for s in schema["anyOf"]]
        return " | ".join(dict.fromkeys(parts))
    if "enum" in schema:
        return "Literal[" + ", ".join(repr(v) for v in schema["enum"]) + "]"
    if "const" in schema:
        return f"Literal[{schema['const']!r}]"
    kind = schema.get("type")
    if kind == "null":
        return "None"
    if kind == "string":
        return "datetime" if schema.get("format") == "date-time" else "str"
    if kind == "integer":
        return "int"
    if kind == "number":
        return "float"
    if kind == "boolean":
        return "bool"
    if kind == "array":
        if "prefixItems" in schema:
            return "tuple[" + ", ".join(_type(s) for s in schema["prefixItems"]) + "]"
        return f"list[{_type(schema.get('items', {}))}]"
    if kind == "object":
        extra = schema.get("additionalProperties")
        if isinstance(extra, Mapping) and extra:
            return f"dict[str, {_type(extra)}]"
        return "dict[str, Any]"
    return "Any"


#: JSON Schema bounds → pydantic Field arguments. Only request models carry them (see render): an
#: answer is decoded as it comes, so an SDK keeps working against a server whose bounds moved.
_BOUNDS = {
    "minLength": "min_length",
    "maxLength": "max_length",
    "pattern": "pattern",
    "minimum": "ge",
    "maximum": "le",
    "exclusiveMinimum": "gt",
    "exclusiveMaximum": "lt",
    "minItems": "min_length",
    "maxItems": "max_length",
}


def _bounds(schema: Mapping[str, Any]) -> list[str]:
    # An optional field is anyOf [its type, null]: the bounds are its type's.
    branches = [s for s in schema.get("anyOf", [schema]) if s.get("type") != "null"]
    return [
        f"{arg}={value!r}"
        for key, arg in _BOUNDS.items()
        for b in branches[:1]
        if (value := b.get(key)) is not None
    ]


def _field(name: str, schema: Mapping[str, Any], required: bool, *, bounded: bool = False) -> str:
    attr = name + "_" if keyword.iskeyword(name) else name
    annotation = _type(schema)
    args: list[str] = []
    if not required and "default" not in schema:
        # Optional without a default in the schema (a default factory on the server): absent → None.
        if "None" not in annotation.split(" | "):
            annotation += " | None"
        args.append("default=None")
    elif not required:
        default = schema.get("default")
        if isinstance(default, (list, dict)):
            args.append(f"default_factory=lambda: {default!r}")
        else:
            args.append(f"default={default!r}")
    if attr != name:
        args.append(f"alias={name!r}")
    if "description" in schema:
        args.append(f"description={schema['description']!r}")
    if bounded:
        args += _bounds(schema)
    if not args:
        return f"    {attr}: {annotation}"
    if len(args) == 1 and args[0].startswith("default=") and "description" not in schema:
        return f"    {attr}: {annotation} = {args[0].removeprefix('default=')}"
    return f"    {attr}: {annotation} = Field({', '.join(args)})"


def _docstring(schema: Mapping[str, Any]) -> str | None:
    """The first line of a schema's description, as a docstring; ``None`` without one."""
    description = (schema.get("description") or "").strip()
    if not description:
        return None
    first = description.splitlines()[0].replace('"""', "'''")
    return f'"""{first}"""'


def _class(name: str, schema: Mapping[str, Any], *, bounded: bool = False) -> str:
    lines = ["", "", f"class {name}(_Model):"]
    docstring = _docstring(schema)
    if docstring:
        lines += [f"    {docstring}", ""]
    required = set(schema.get("required", ()))
    props: Mapping[str, Any] = schema.get("properties", {})
    if not props:
        lines.append("    pass")
    for field_name, field_schema in props.items():
        lines.append(_field(field_name, field_schema, field_name in required, bounded=bounded))
    return "\n".join(lines)


def _alias(name: str, schema: Mapping[str, Any]) -> str:
    """An enum component (a core ``StrEnum``, e.g. ``Reason``) as a ``Literal`` type alias."""
    docstring = _docstring(schema)
    return "\n".join(["", "", f"{name}: TypeAlias = {_type(schema)}", *([docstring] if docstring else [])])


def _request_models(document: Mapping[str, Any]) -> set[str]:
    """Components that are a request body somewhere (``PersonCreate``, ``PersonUpdate``)."""
    return {
        _ref_name(media["schema"]["$ref"])
        for item in document["paths"].values()
        for operation in item.values()
        for media in operation.get("requestBody", {}).get("content", {}).values()
        if "$ref" in media.get("schema", {})
    }


def render(document: Mapping[str, Any]) -> str:
    schemas: Mapping[str, Any] = document["components"]["schemas"]
    names = sorted(n for n in schemas if not n.startswith(_SKIP_PREFIXES))
    # Aliases first: a class's annotation may name one (model_rebuild resolves classes, not aliases).
    aliases = [n for n in names if "enum" in schemas[n]]
    classes = "".join(_alias(name, schemas[name]) for name in aliases)
    requests = _request_models(document)
    classes += "".join(
        _class(name, schemas[name], bounded=name in requests) for name in names if name not in aliases
    )
    typing_names = [n for n in ("Any", "Literal", "TypeAlias") if f"{n}[" in classes or f" {n}" in classes]
    imports = "\n".join(
        (["from datetime import datetime"] if "datetime" in classes else [])
        + ([f"from typing import {', '.join(typing_names)}"] if typing_names else [])
    )
    body = _HEADER.format(names=", ".join(repr(n) for n in names), imports=imports) + classes
    body += "\n\n\n" + "\n".join(f"{n}.model_rebuild()" for n in names if n not in aliases) + "\n"
    return _ruff(body)


def _ruff(text: str) -> str:
    """Format the generated code as the repository's own code is (ruff is a dev dependency)."""
    ruff = str(Path(sys.executable).with_name("ruff"))
    config = str(Path(__file__).resolve().parents[2] / "pyproject.toml")
    name = "clients/sdk/_schemas.py"
    fixed = subprocess.run(
        [
            ruff,
            "check",
            "--config",
            config,
            "--fix",
            "--select",
            "I,F401",
            "--stdin-filename",
            name,
            "-q",
            "-",
        ],
        input=text,
        capture_output=True,
        text=True,
        check=False,
    ).stdout
    return subprocess.run(
        [ruff, "format", "--config", config, "--stdin-filename", name, "-"],
        input=fixed,
        capture_output=True,
        text=True,
        check=True,
    ).stdout


TARGET = Path(__file__).resolve().parents[2] / "clients" / "sdk" / "_schemas.py"


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--json":
        print(json.dumps(openapi_document(), indent=2))
        return
    text = render(openapi_document())  # raises before anything is written
    if len(sys.argv) > 1 and sys.argv[1] == "--write":
        TARGET.write_text(text)
    else:
        sys.stdout.write(text)


if __name__ == "__main__":
    main()
