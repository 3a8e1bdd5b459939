"""``clients.folder_import`` through the HTTP API (the app in-process): resumable, concurrent, reported."""

from __future__ import annotations

import io
import shutil
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

from clients.folder_import import import_folder
from clients.progress import ProgressBar
from clients.sdk import ActiveFaceClient
from tests.conftest import P04_FIXTURE

PHOTOS = {
    "Person01": ["person01146+0+0.jpg", "person01145+0-15.jpg", "person01147+0+15.jpg"],
    "Person02": ["person02146+0+0.jpg", "person02147+0+15.jpg"],
    "Person03": ["person03146+0+0.jpg", "person03145+0-15.jpg"],
}


@pytest.fixture
def people(tmp_path: Path) -> Path:
    root = tmp_path / "people"
    for person, names in PHOTOS.items():
        (root / person).mkdir(parents=True)
        for name in names:
            shutil.copy(P04_FIXTURE / person / name, root / person / name)
    return root


def _uploads(client: TestClient) -> list[str]:
    """Record the path of every enrolment POST the client sends."""
    sent: list[str] = []

    def record(request: httpx.Request) -> None:
        if request.method == "POST" and request.url.path.endswith("/faces"):
            sent.append(request.url.path)

    client.event_hooks["request"] = [record]
    return sent


def test_an_interrupted_import_resumes_uploading_only_what_is_missing(
    client: TestClient, people: Path
) -> None:
    uploads = _uploads(client)
    with ActiveFaceClient("http://testserver", http_client=client) as sdk:
        # The "interrupted" first run got through Person01 and one photo of Person02.
        partial = [
            ("Person01", sorted((people / "Person01").iterdir())),
            ("Person02", [people / "Person02" / PHOTOS["Person02"][0]]),
        ]
        first = import_folder(sdk, people, folders=partial)
        assert (first.imported, first.skipped, len(first.refused)) == (4, 0, 0)
        uploads.clear()

        bar_out = io.StringIO()
        bar = ProgressBar(total=7, unit="photos", stream=bar_out, every=100)
        second = import_folder(sdk, people, progress=bar)
        bar.close()
    assert (second.imported, second.skipped, len(second.refused)) == (3, 4, 0)
    assert [(p.name, p.status, p.imported, p.skipped) for p in second.persons] == [
        ("Person01", "found", 0, 3),
        ("Person02", "found", 1, 1),
        ("Person03", "created", 2, 0),
    ]
    assert len(uploads) == 3, "photos already enrolled are skipped by their digest, never uploaded"
    # Outcomes are counted in the order they first happened: Person01's photos were all skipped.
    assert "[########################] 7/7 photos  skipped 4  imported 3  " in bar_out.getvalue()
    persons = client.get("/v1/persons").json()["items"]
    assert sorted((p["name"], p["face_count"]) for p in persons) == [
        ("Person01", 3),
        ("Person02", 2),
        ("Person03", 2),
    ]


def test_the_same_photo_twice_in_a_folder_is_stored_once(client: TestClient, people: Path) -> None:
    shutil.copy(people / "Person03" / PHOTOS["Person03"][0], people / "Person03" / "copy.jpg")
    with ActiveFaceClient("http://testserver", http_client=client) as sdk:
        report = import_folder(sdk, people, folders=[("Person03", sorted((people / "Person03").iterdir()))])
    # The service answers the second upload 409 duplicate_face: skipped, not refused.
    assert (report.imported, report.skipped, len(report.refused)) == (2, 1, 0)


def test_concurrent_import_stores_the_same_gallery(client: TestClient, people: Path) -> None:
    (people / "Person02" / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    with ActiveFaceClient("http://testserver", http_client=client) as sdk:
        report = import_folder(sdk, people, concurrency=3)
    assert (report.imported, report.skipped) == (7, 0)
    assert [(r.photo, r.code) for r in report.refused] == [("Person02/broken.jpg", "invalid_image")]
    assert [p.name for p in report.persons] == ["Person01", "Person02", "Person03"], (
        "reported in folder order"
    )
    persons = client.get("/v1/persons").json()["items"]
    assert sorted((p["name"], p["face_count"]) for p in persons) == [
        ("Person01", 3),
        ("Person02", 2),
        ("Person03", 2),
    ]


def test_a_name_found_only_as_a_substring_is_a_new_person(client: TestClient, people: Path) -> None:
    # ?name= matches substrings ignoring case: "person01x" and "PERSON01" are not the folder's person.
    for name in ("person01x", "PERSON01"):
        assert client.post("/v1/persons", json={"name": name}).status_code == 201
    with ActiveFaceClient("http://testserver", http_client=client) as sdk:
        report = import_folder(sdk, people, folders=[("Person01", sorted((people / "Person01").iterdir()))])
    assert [(p.name, p.status) for p in report.persons] == [("Person01", "created")]


def test_a_refusal_that_hits_every_photo_stops_the_run(client: TestClient, people: Path) -> None:
    def refuse_writes(request: httpx.Request) -> httpx.Response:
        body = {"error": {"code": "backend_unavailable", "message": "down", "detail": {}}, "request_id": "x"}
        return httpx.Response(503, json=body)

    from clients.sdk import RetryPolicy

    sdk = ActiveFaceClient(
        "http://testserver", transport=httpx.MockTransport(refuse_writes), retry=RetryPolicy(attempts=1)
    )
    with sdk:
        report = import_folder(sdk, people)
    assert report.aborted is not None and "503" in report.aborted
    assert report.imported == 0 and not report.refused


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_the_bar_redraws_in_place_on_a_terminal_and_shows_bytes_as_mib() -> None:
    screen = _Terminal()
    bar = ProgressBar(total=4 * 2**20, unit="MiB sent", stream=screen, scale=2**20)
    bar.advance("sent", 2**20)
    bar.close()
    text = screen.getvalue()
    assert text.startswith("\r\x1b[2K[######------------------] 1.0/4.0 MiB sent") and text.endswith("\n")
    assert "ETA" in text and "sent 1.0" not in text, "one outcome in bytes: the bar says it all"
    lines = io.StringIO()
    unknown = ProgressBar(total=None, unit="photos", stream=lines, every=2)
    for outcome in ("imported", "refused", "imported"):
        unknown.advance(outcome)
    unknown.close()
    assert lines.getvalue().splitlines()[0].startswith("2 photos  imported 1  refused 1  ")
    assert lines.getvalue().count("\n") == 2 and "\r" not in lines.getvalue()
