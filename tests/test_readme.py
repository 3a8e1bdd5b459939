"""The README says what the code does: its settings table and its error list are checked against the code."""

from __future__ import annotations

import importlib.util
import re
from collections.abc import Callable
from types import ModuleType

import httpx
import pytest
from fastapi.testclient import TestClient

import common.errors as errors_module
from common.errors import ServiceError
from service.api.errors import _HTTP_CODES
from tests.conftest import REPO, fixture_image

README = (REPO / "README.md").read_text(encoding="utf-8")


def _settings_table() -> ModuleType:
    spec = importlib.util.spec_from_file_location("settings_table", REPO / "docs" / "settings_table.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_settings_table_is_generated_from_settings() -> None:
    generator = _settings_table()
    assert generator.readme_with_table(README) == README, (
        "run: .venv/bin/python docs/settings_table.py --write"
    )
    from service.config import Settings

    for name in Settings.model_fields:
        assert f"`ACTIVEFACE_{name.upper()}`" in README


def _readme_errors() -> dict[str, int]:
    section = README.split("### Errors", 1)[1].split("\n#", 1)[0]
    rows = re.findall(r"^\| (\d{3}) \| `([a-z_]+)` \|", section, flags=re.MULTILINE)
    codes = {code: int(status) for status, code in rows}
    assert len(codes) == len(rows), "a code is listed twice"
    return codes


def _service_codes() -> dict[str, int]:
    tree = {
        value.code: value.status_code
        for value in vars(errors_module).values()
        if isinstance(value, type) and issubclass(value, ServiceError) and value is not ServiceError
    }
    # Answered by the handlers in service/api/errors.py rather than raised as ServiceError subclasses.
    handlers = {code: status for status, code in _HTTP_CODES.items()} | {"internal_error": 500}
    return tree | handlers


def test_readme_lists_every_error_code_with_its_status() -> None:
    assert _readme_errors() == _service_codes()


JPEG = fixture_image("person01146+0+0.jpg").read_bytes()


def _image(data: bytes = JPEG, media: str = "image/jpeg") -> dict[str, tuple[str, bytes, str]]:
    return {"image": ("a.jpg", data, media)}


def _person(client: TestClient) -> str:
    person_id: str = client.post("/v1/persons", json={"name": "p"}).json()["id"]
    return person_id


# How to make the service answer each code it is cheap to provoke in-process.
TRIGGERS: dict[str, Callable[[TestClient], httpx.Response]] = {
    "invalid_image": lambda c: c.post("/v1/recognize", files=_image(JPEG[: len(JPEG) // 2])),
    "not_found": lambda c: c.get("/no/such/route"),
    "identity_not_found": lambda c: c.get("/v1/persons/nobody"),
    "face_not_found": lambda c: c.delete(f"/v1/persons/{_person(c)}/faces/none"),
    "session_expired": lambda c: c.get("/v1/sessions/none"),
    "correction_not_found": lambda c: c.delete("/v1/corrections/none"),
    "method_not_allowed": lambda c: c.put("/v1/recognize"),
    "duplicate_face": lambda c: (
        lambda pid: (
            c.post(f"/v1/persons/{pid}/faces", files=_image()),
            c.post(f"/v1/persons/{pid}/faces", files=_image()),
        )[1]
    )(_person(c)),
    "unsupported_media_type": lambda c: c.post("/v1/recognize", files=_image(b"a text file\n", "text/plain")),
    "validation_error": lambda c: c.post("/v1/persons", json={"name": ""}),
    "unprocessable": lambda c: c.post("/v1/next-move", files=_image(), data={"moved_deg": "abc"}),
    "no_face": lambda c: c.post("/v1/synthesize", files=_image(fixture_blank())),
}


def fixture_blank() -> bytes:
    import cv2
    import numpy as np

    return bytes(cv2.imencode(".jpg", np.full((120, 120, 3), 90, np.uint8))[1].tobytes())


@pytest.mark.parametrize("code", sorted(TRIGGERS))
def test_documented_codes_are_the_real_answers(client: TestClient, code: str) -> None:
    response = TRIGGERS[code](client)
    assert (response.status_code, response.json()["error"]["code"]) == (_readme_errors()[code], code)


def _layout() -> dict[str, str]:
    """The README's layout block as {top-level folder: its description}."""
    block = README.split("## Layout", 1)[1].split("```", 2)[1]
    sections: dict[str, str] = {}
    current = ""
    for line in block.splitlines():
        head = re.match(r"^([a-z_]+)/\s+(.*)$", line)
        if head:
            current = head.group(1)
            sections[current] = head.group(2)
        elif current and line.strip():
            sections[current] += " " + line.strip()
    return sections


def test_readme_layout_matches_the_tree() -> None:
    import subprocess

    tracked = subprocess.run(
        ["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True
    ).stdout.splitlines()
    folders = {path.split("/", 1)[0] for path in tracked if "/" in path and not path.startswith(".")}
    layout = _layout()
    assert set(layout) == folders, "the README's layout lists other top-level folders than git tracks"
    for folder, text in layout.items():
        below = [path.split("/", 1)[1] for path in tracked if path.startswith(folder + "/")]
        for token in re.findall(r"[a-z_][a-z0-9_./]*(?:\.py|/[a-z0-9_./]*)", text):
            token = token.rstrip("./")
            top = token.split("/", 1)[0]
            if top in folders:  # a path from the top ("tests/fixtures/face_free") or a sibling folder
                assert any(p == token or p.startswith(token + "/") for p in tracked), (
                    f"README layout names {token}, which is not in the tree"
                )
                continue
            assert any(f"/{token}/" in f"/{p}/" for p in below), (
                f"README layout names {folder}/…/{token}, which is not in the tree"
            )
    scripts = {p.split("/", 1)[1][:-3] for p in tracked if re.fullmatch(r"bench/[a-z][a-z0-9_]*\.py", p)}
    words = set(re.findall(r"[a-z_][a-z0-9_]*\*?", layout["bench"]))
    for script in scripts:
        assert script in words or any(w.endswith("*") and script.startswith(w[:-1]) for w in words), (
            f"bench/{script}.py is missing from the README's layout"
        )
