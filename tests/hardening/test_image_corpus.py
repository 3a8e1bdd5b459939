"""Every frame route against the image fuzz corpus: documented 4xx or a valid answer, never a 500.

The routes that take a frame (recognize, synthesize, next-move, enroll a face) share one decoder, so
each corpus entry must get the same outcome from all four: 400 ``invalid_image``, 413
``payload_too_large``, 415 ``unsupported_media_type``, "no face" (recognize: 200 with no faces,
next-move: 200 ``no_face_retry``, the others 422 ``no_face``), or a face (200 / 201). Then the whole
corpus goes through three times while the process RSS is watched, and the gallery must still
hold and recognize what was enrolled before.
"""

from __future__ import annotations

import base64
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from tests.conftest import fixture_image
from tests.hardening.conftest import FRONT_FACES, MAX_UPLOAD_BYTES, enroll
from tests.hardening.corpus import SOURCE_FACE, Entry, Expect, build_corpus

CORPUS = build_corpus(max_upload_bytes=MAX_UPLOAD_BYTES)
ROUNDS = 3
#: RSS the process may gain over three rounds of the corpus (onnxruntime arenas and allocator caches
#: settle in the warm-up round; a leak of one decoded frame per request would exceed this).
MAX_RSS_GROWTH_MB = 150.0


@dataclass(frozen=True, slots=True)
class FrameRoute:
    name: str
    url: str  # ``{person_id}`` is filled with the enrollment target

    def post(self, api: TestClient, person_id: str, **kwargs: Any) -> httpx.Response:
        response: httpx.Response = api.post(self.url.format(person_id=person_id), **kwargs)
        return response


RECOGNIZE = FrameRoute("recognize", "/v1/recognize")
ROUTES = (
    RECOGNIZE,
    FrameRoute("synthesize", "/v1/synthesize"),
    FrameRoute("next-move", "/v1/next-move"),
    FrameRoute("enroll", "/v1/persons/{person_id}/faces"),
)
_ERRORS = {
    (400, "invalid_image"): Expect.INVALID,
    (413, "payload_too_large"): Expect.TOO_LARGE,
    (415, "unsupported_media_type"): Expect.UNSUPPORTED,
    (422, "no_face"): Expect.NO_FACE,
}


def outcome(route: FrameRoute, response: httpx.Response) -> Expect:
    """Which documented outcome ``response`` is; fails the test on anything undocumented."""
    status, body = response.status_code, response.json()
    assert status < 500, f"{route.name}: server error {status}: {response.text}"
    if status >= 400:
        assert set(body) == {"error", "request_id"} and {"code", "message"} <= set(body["error"]), body
        found = _ERRORS.get((status, body["error"]["code"]))
        assert found is not None, f"{route.name}: undocumented error {status}: {response.text}"
        assert not (found is Expect.NO_FACE and route.name in ("recognize", "next-move")), response.text
        return found
    if route.name == "recognize":
        assert status == 200
        return Expect.FACE if body["faces"] else Expect.NO_FACE
    if route.name == "next-move":
        assert status == 200
        if body["face"] is None:
            assert body["reason"] == "no_face_retry" and body["faces_in_frame"] == 0, body
            return Expect.NO_FACE
        return Expect.FACE
    if route.name == "synthesize":
        assert status == 200 and body["views"] and all(view["ok"] for view in body["views"]), body
        return Expect.FACE
    assert status == 201 and body["person_id"], body
    return Expect.FACE


def allowed(entry: Entry) -> set[Expect]:
    return {entry.expect} | ({entry.alternative} if entry.alternative else set())


def multipart(entry: Entry) -> dict[str, Any]:
    return {"files": {"image": (entry.name, entry.data, entry.media_type)}}


def json_body(entry: Entry) -> dict[str, Any]:
    return {"json": {"image_base64": base64.b64encode(entry.data).decode()}}


def _source_size() -> list[int]:
    with Image.open(fixture_image(SOURCE_FACE)) as image:
        return list(image.size)


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("VmRSS missing from /proc/self/status")


@pytest.fixture
def target(api: TestClient) -> str:
    """An empty person that the corpus is enrolled into."""
    response = api.post("/v1/persons", json={"name": "Corpus Target"})
    assert response.status_code == 201
    return str(response.json()["id"])


def test_corpus_covers_every_outcome() -> None:
    assert {entry.expect for entry in CORPUS} == set(Expect)
    assert len({entry.name for entry in CORPUS}) == len(CORPUS)
    assert all(
        len(entry.data) < 64 * 1024 for entry in CORPUS if "bomb" in entry.name or "header" in entry.name
    )


@pytest.mark.parametrize("route", ROUTES, ids=[r.name for r in ROUTES])
@pytest.mark.parametrize("entry", CORPUS, ids=[e.name for e in CORPUS])
def test_multipart_upload_gets_its_documented_answer(
    entry: Entry, route: FrameRoute, api: TestClient, target: str
) -> None:
    response = route.post(api, target, **multipart(entry))
    assert outcome(route, response) in allowed(entry), f"{entry.name} → {route.name}: {response.text[:300]}"
    if route.name == "recognize" and response.status_code == 200 and response.json()["faces"]:
        # EXIF orientation applied (and nothing else resized): the frame has the source's upright size.
        assert response.json()["image_size"] == _source_size()


@pytest.mark.parametrize("entry", [e for e in CORPUS if not e.depends_on_declared_type], ids=lambda e: e.name)
def test_json_base64_upload_gets_its_documented_answer(entry: Entry, api: TestClient) -> None:
    response = RECOGNIZE.post(api, "", **json_body(entry))
    assert outcome(RECOGNIZE, response) in allowed(entry), f"{entry.name}: {response.text[:300]}"


def test_corpus_rounds_keep_memory_bounded_and_the_gallery_intact(api: TestClient, target: str) -> None:
    known = {
        enroll(api, name=f"Known {i}", image=image): image for i, image in enumerate(FRONT_FACES) if i != 1
    }
    persons_before = api.get("/v1/persons").json()["total"]

    def run_corpus(send: Callable[[FrameRoute, Entry], httpx.Response]) -> int:
        faces = 0
        for entry in CORPUS:
            for route in ROUTES:
                got = outcome(route, send(route, entry))
                assert got in allowed(entry), f"{entry.name} → {route.name}: {got}"
                faces += route.name == "enroll" and got is Expect.FACE
        return faces

    def clear_target() -> None:
        # The same image twice is refused as a duplicate (409) before decoding; each round starts from an
        # empty target so every round decodes and enrols the whole corpus again.
        for face in api.get(f"/v1/persons/{target}/faces").json()["items"]:
            assert api.delete(f"/v1/persons/{target}/faces/{face['id']}").status_code == 204

    # Warm-up round: model arenas, decoder and allocator caches reach their working size.
    run_corpus(lambda route, entry: route.post(api, target, **multipart(entry)))
    start = rss_mb()
    for _ in range(ROUNDS):
        clear_target()
        enrolled = run_corpus(lambda route, entry: route.post(api, target, **multipart(entry)))
    growth = rss_mb() - start
    assert growth < MAX_RSS_GROWTH_MB, f"RSS grew {growth:.1f} MB over {ROUNDS} rounds of the corpus"

    # Nothing stored before was lost or changed; the last round's corpus faces all landed on the target.
    assert api.get("/v1/persons").json()["total"] == persons_before
    assert api.get(f"/v1/persons/{target}").json()["face_count"] == enrolled
    for person_id, image in known.items():
        assert api.get(f"/v1/persons/{person_id}").json()["face_count"] == 1
        files = {"image": (image, fixture_image(image).read_bytes(), "image/jpeg")}
        faces = api.post("/v1/recognize", files=files).json()["faces"]
        assert faces and faces[0]["identity"] is not None, faces
        assert faces[0]["identity"]["person_id"] == person_id
