"""Whole-gallery export / import through the HTTP API: round trip, resumption, other model, hostile input."""

from __future__ import annotations

import base64
import datetime as dt
import hashlib
import io
import json
import tarfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from gallery.models import Person, Pose
from service.config import Settings
from service.core import Core
from service.gallery_transfer import ArchiveFace, ArchivePerson, write_archive
from service.vision.pipeline import VisionPipeline
from tests.conftest import app_client, fixture_image

TAR = {"content-type": "application/x-tar"}
ENROLL = {
    "ada": (["person01146+0+0.jpg", "person01145+0-15.jpg"], {"badge": 7, "team": ["qa", "ops"]}),
    "bob": (["person02146+0+0.jpg"], {}),
    "Ünïcode name": (["person03146+0+0.jpg"], {"note": "ß ∑"}),
}


def _enrol(client: TestClient) -> None:
    for name, (photos, metadata) in ENROLL.items():
        person = client.post("/v1/persons", json={"name": name, "metadata": metadata}).json()
        for photo in photos:
            with fixture_image(photo).open("rb") as f:
                answer = client.post(
                    f"/v1/persons/{person['id']}/faces", files={"image": (photo, f, "image/jpeg")}
                )
            assert answer.status_code == 201, answer.text
    # A person with no sample travels too.
    assert client.post("/v1/persons", json={"name": "nobody yet"}).status_code == 201


def _export(client: TestClient) -> bytes:
    answer = client.get("/v1/gallery/export")
    assert answer.status_code == 200 and answer.headers["content-type"] == "application/x-tar"
    return answer.content


def _members(archive: bytes) -> list[tuple[str, bytes]]:
    with tarfile.open(fileobj=io.BytesIO(archive), mode="r:") as tar:
        return [(m.name, tar.extractfile(m).read()) for m in tar.getmembers()]  # type: ignore[union-attr]


def _tar(members: list[tuple[str, bytes]], *, fmt: int = tarfile.USTAR_FORMAT) -> bytes:
    out = io.BytesIO()
    with tarfile.open(fileobj=out, mode="w", format=fmt) as tar:
        for name, data in members:
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return out.getvalue()


def _state(client: TestClient) -> dict[str, Any]:
    """Every person and real sample as the API shows them, by id and image digest, photos included."""
    persons = client.get("/v1/persons", params={"limit": 500}).json()["items"]
    state = {}
    for person in persons:
        faces = client.get(f"/v1/persons/{person['id']}/faces").json()["items"]
        samples = {}
        for face in faces:
            image = client.get(f"/v1/persons/{person['id']}/faces/{face['id']}/image")
            samples[face["image_digest"]] = (
                tuple(round(face["pose"][k], 6) for k in ("yaw", "pitch", "roll")),
                image.content if image.status_code == 200 else None,
            )
        state[person["id"]] = (person["name"], person["metadata"], person["face_count"], samples)
    return state


def _embeddings(archive: bytes) -> dict[tuple[str, str], np.ndarray]:
    out = {}
    for name, data in _members(archive):
        if name.endswith("person.json"):
            record = json.loads(data)
            for face in record["faces"]:
                vector = np.frombuffer(base64.b64decode(face["embedding"]), "<f4")
                out[(record["id"], face["image_digest"])] = vector
    return out


@pytest.fixture
def target(tmp_path: Path, model_cache: Path, pipeline: VisionPipeline) -> Iterator[TestClient]:
    """A second, fresh installation (its own data dir and gallery)."""
    settings = Settings(data_dir=tmp_path / "target", model_cache_dir=model_cache, threads=1)
    with app_client(settings, pipeline) as (client, _):
        yield client


def test_round_trip_copies_every_person_and_sample_and_a_second_import_skips_all(
    client: TestClient, target: TestClient
) -> None:
    _enrol(client)
    archive = _export(client)
    names = [name for name, _ in _members(archive)]
    assert names[0] == "manifest.json" and names[-1] == "end.json"

    answer = target.post("/v1/gallery/import", content=archive, headers=TAR)
    assert answer.status_code == 200, answer.text
    report = answer.json()
    assert (report["persons"], report["persons_created"], report["faces"], report["faces_imported"]) == (
        4,
        4,
        4,
        4,
    )
    assert not report["reembedded"] and report["faces_refused"] == 0 and report["archive_version"] == 1

    # Every person (same id, name, metadata) and sample (digest, pose, photo), and the same embeddings.
    source_state = _state(client)
    assert _state(target) == source_state
    assert len(source_state) == 4
    again = _export(target)
    source_vectors, target_vectors = _embeddings(archive), _embeddings(again)
    assert source_vectors.keys() == target_vectors.keys() and len(source_vectors) == 4
    for key, vector in source_vectors.items():
        np.testing.assert_array_equal(target_vectors[key], vector)
    # The target recognizes the imported people with its own index.
    with fixture_image("person01244+0-30.jpg").open("rb") as f:
        faces = target.post("/v1/recognize", files={"image": ("q.jpg", f, "image/jpeg")}).json()["faces"]
    assert faces[0]["identity"]["name"] == "ada"

    # Importing the same archive again adds nothing: everything is already there.
    report = target.post("/v1/gallery/import", content=archive, headers=TAR).json()
    assert (report["persons_created"], report["persons_existing"]) == (0, 4)
    assert (report["faces_imported"], report["faces_skipped"]) == (0, 4)
    assert _state(target) == source_state


def test_an_existing_person_keeps_its_name_and_gets_only_the_samples_it_lacks(
    client: TestClient, target: TestClient
) -> None:
    _enrol(client)
    archive = _export(client)
    ada = next(p for p in client.get("/v1/persons").json()["items"] if p["name"] == "ada")
    # An interrupted import: the target has ada with one of her two samples, renamed since.
    partial = [
        (n, d) for n, d in _members(archive) if n.startswith(f"persons/{ada['id']}/") or n == "manifest.json"
    ]
    record = json.loads(partial[1][1])
    record["faces"] = record["faces"][:1]
    partial = [partial[0], (partial[1][0], json.dumps(record).encode()), partial[2]]
    partial.append(("end.json", json.dumps({"persons": 1, "faces": 1}).encode()))
    assert target.post("/v1/gallery/import", content=_tar(partial), headers=TAR).status_code == 200
    target.patch(f"/v1/persons/{ada['id']}", json={"name": "Ada L."})

    report = target.post("/v1/gallery/import", content=archive, headers=TAR).json()
    assert (report["persons_created"], report["persons_existing"]) == (3, 1)
    assert (report["faces_imported"], report["faces_skipped"]) == (3, 1)
    kept = target.get(f"/v1/persons/{ada['id']}").json()
    assert (kept["name"], kept["face_count"]) == ("Ada L.", 2), "nothing stored is changed"


def _rewritten(archive: bytes, *, embedder: str, scramble: bool) -> bytes:
    rng = np.random.default_rng(3)
    members = []
    for name, data in _members(archive):
        if name == "manifest.json":
            manifest = json.loads(data)
            manifest["embedder_fingerprint"] = embedder
            data = json.dumps(manifest).encode()
        elif name.endswith("person.json") and scramble:
            record = json.loads(data)
            for face in record["faces"]:
                vector = rng.normal(size=128).astype("<f4")
                face["embedding"] = base64.b64encode(
                    (vector / np.linalg.norm(vector)).astype("<f4").tobytes()
                ).decode()
            data = json.dumps(record).encode()
        members.append((name, data))
    return _tar(members)


def test_an_archive_from_another_model_is_re_embedded_from_its_photos(
    client: TestClient, target: TestClient
) -> None:
    _enrol(client)
    archive = _export(client)
    # Another model's embeddings: random vectors under another fingerprint. The target must not store
    # them, but embed every photo with its own model.
    foreign = _rewritten(archive, embedder="other-model:sha256=00ff", scramble=True)
    answer = target.post("/v1/gallery/import", content=foreign, headers=TAR)
    assert answer.status_code == 200, answer.text
    report = answer.json()
    assert report["reembedded"] and report["archive_embedder"] == "other-model:sha256=00ff"
    assert (report["faces_imported"], report["faces_refused"]) == (4, 0)
    assert _state(target) == _state(client)
    source_vectors, target_vectors = _embeddings(archive), _embeddings(_export(target))
    for key, vector in source_vectors.items():
        # The target runs the same model, so its own embedding of each photo is the source's.
        assert float(np.dot(target_vectors[key], vector)) > 0.9999


def test_a_photo_the_target_model_refuses_is_reported_not_fatal(target: TestClient, core: Core) -> None:
    blank = fixture_image("person01146+0+0.jpg").read_bytes()
    face_free = (
        Path(__file__).resolve().parents[2] / "fixtures" / "face_free" / "render_wood.jpg"
    ).read_bytes()
    archive = _synthetic_archive([("p1", "one", [blank, face_free])], embedder="another-model", dim=128)
    report = target.post("/v1/gallery/import", content=archive, headers=TAR).json()
    assert (report["faces_imported"], report["faces_refused"]) == (1, 1)
    assert report["refused"] == [
        {
            "person_id": "p1",
            "image_digest": hashlib.sha256(face_free).hexdigest(),
            "code": "no_face",
            "message": report["refused"][0]["message"],
        }
    ]


@pytest.fixture
def source_without_photos(
    tmp_path: Path, model_cache: Path, pipeline: VisionPipeline
) -> Iterator[TestClient]:
    settings = Settings(
        data_dir=tmp_path / "nophotos", model_cache_dir=model_cache, threads=1, store_face_images=False
    )
    with app_client(settings, pipeline) as (client, _):
        yield client


def test_samples_without_photos_travel_with_their_embeddings_but_not_to_another_model(
    source_without_photos: TestClient, target: TestClient
) -> None:
    _enrol(source_without_photos)
    archive = _export(source_without_photos)
    assert not any(name.endswith(".img") for name, _ in _members(archive))
    assert target.post("/v1/persons", json={"name": "already here"}).status_code == 201
    before = _state(target)

    foreign = _rewritten(archive, embedder="other-model", scramble=False)
    answer = target.post("/v1/gallery/import", content=foreign, headers=TAR)
    assert answer.status_code == 409 and answer.json()["error"]["code"] == "archive_not_reembeddable"
    assert answer.json()["error"]["detail"]["faces_without_photo"] == 4
    assert _state(target) == before, "a refused import stores nothing"

    # The same model: the embeddings are enough (the samples have no photo here either).
    report = target.post("/v1/gallery/import", content=archive, headers=TAR).json()
    assert report["faces_imported"] == 4
    assert _state(target) == {**before, **_state(source_without_photos)}


def _synthetic_archive(
    persons: list[tuple[str, str, list[bytes]]], *, embedder: str, dim: int = 128
) -> bytes:
    rng = np.random.default_rng(0)
    now = dt.datetime.now(dt.UTC)
    entries = []
    for person_id, name, photos in persons:
        faces = []
        for photo in photos:
            vector = rng.normal(size=dim).astype(np.float32)
            faces.append(
                ArchiveFace(
                    embedding=vector / np.linalg.norm(vector),
                    pose=Pose(yaw=0.0, pitch=0.0, roll=0.0),
                    image_digest=hashlib.sha256(photo).hexdigest(),
                    image=photo,
                )
            )
        person = Person(id=person_id, name=name, metadata={}, created_at=now, updated_at=now)
        entries.append(ArchivePerson(person=person, faces=faces))
    return b"".join(write_archive(entries, embedder_fingerprint=embedder, dim=dim))


def _hostile_archives(fingerprint: str) -> dict[str, bytes]:
    photo = fixture_image("person02146+0+0.jpg").read_bytes()
    good = _members(_synthetic_archive([("p1", "one", [photo])], embedder=fingerprint))
    manifest, person, image, end = good
    record = json.loads(person[1])

    def with_record(**changes: Any) -> bytes:
        return _tar([manifest, (person[0], json.dumps({**record, **changes}).encode()), image, end])

    face = record["faces"][0]
    pax = io.BytesIO()
    with tarfile.open(fileobj=pax, mode="w", format=tarfile.PAX_FORMAT) as tar:
        for name, data in [manifest, (f"persons/p1/{'x' * 120}", b"x")]:
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    symlink = io.BytesIO()
    with tarfile.open(fileobj=symlink, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        info = tarfile.TarInfo(manifest[0])
        info.size = len(manifest[1])
        tar.addfile(info, io.BytesIO(manifest[1]))
        link = tarfile.TarInfo("persons/p1/person.json")
        link.type, link.linkname = tarfile.SYMTYPE, "/etc/passwd"
        tar.addfile(link)
    return {
        "not a tar": b"this is not an archive at all, just text" * 20,
        "empty": b"",
        "path traversal": _tar([manifest, ("../../etc/passwd", b"root:x:0:0")]),
        "traversal inside persons": _tar([manifest, ("persons/../../x/person.json", person[1])]),
        "absolute path": _tar([manifest, ("/persons/p1/person.json", person[1])]),
        "symlink": symlink.getvalue(),
        "pax header": pax.getvalue(),
        "manifest not first": _tar([person, manifest, image, end]),
        "bad json": _tar([manifest, (person[0], b"{not json"), image, end]),
        "json list": _tar([manifest, (person[0], b"[1, 2]"), image, end]),
        "wrong version": _tar(
            [
                ("manifest.json", json.dumps({**json.loads(manifest[1]), "version": 2}).encode()),
                person,
                image,
                end,
            ]
        ),
        "another format": _tar([("manifest.json", b'{"format": "zip"}'), person, image, end]),
        "truncated: no end": _tar([manifest, person, image]),
        "cut inside a member": _tar([manifest, person, image, end])[: 1536 + 700],
        "end counts differ": _tar([manifest, person, image, ("end.json", b'{"persons": 2, "faces": 1}')]),
        "member after end": _tar([manifest, person, image, end, person]),
        "photo missing": _tar([manifest, person, end]),
        "photo of no face": _tar([manifest, person, image, ("persons/p1/5.img", image[1]), end]),
        "photo digest differs": _tar([manifest, person, (image[0], image[1][:-10] + b"0123456789"), end]),
        "person twice": _tar([manifest, person, image, person, image, end]),
        "id not its folder's": with_record(id="p2"),
        "embedding not base64": with_record(faces=[{**face, "embedding": "!!!"}]),
        "embedding wrong length": with_record(
            faces=[{**face, "embedding": base64.b64encode(b"\0" * 12).decode()}]
        ),
        "embedding NaN": with_record(
            faces=[{**face, "embedding": base64.b64encode(np.full(128, np.nan, "<f4").tobytes()).decode()}]
        ),
        "pose not finite": with_record(faces=[{**face, "pose": {"yaw": "Infinity", "pitch": 0, "roll": 0}}]),
        "blank name": with_record(name="\u200b"),
        "unknown field": with_record(admin=True),
        "huge person record": _tar([manifest, (person[0], b" " * (8 * 1024 * 1024 + 1)), image, end]),
    }


HOSTILE = list(_hostile_archives("fp").keys())


@pytest.mark.parametrize("case", HOSTILE)
def test_a_hostile_archive_is_a_clear_400_and_stores_nothing(
    client: TestClient, core: Core, case: str
) -> None:
    assert client.post("/v1/persons", json={"name": "already here"}).status_code == 201
    before = client.get("/v1/persons").json()
    archive = _hostile_archives(core.pipeline.embedder.fingerprint)[case]
    answer = client.post("/v1/gallery/import", content=archive, headers=TAR)
    assert answer.status_code == 400, answer.text
    error = answer.json()["error"]
    assert error["code"] == "invalid_archive" and error["message"]
    assert client.get("/v1/persons").json() == before


def test_an_archive_over_the_import_limit_is_413(
    tmp_path: Path, model_cache: Path, pipeline: VisionPipeline
) -> None:
    settings = Settings(
        data_dir=tmp_path / "d", model_cache_dir=model_cache, threads=1, max_import_bytes=1024 * 1024
    )
    with app_client(settings, pipeline) as (client, _):
        answer = client.post("/v1/gallery/import", content=b"\0" * (1024 * 1024 + 1), headers=TAR)
        assert answer.status_code == 413 and answer.json()["error"]["code"] == "payload_too_large"

        def chunks() -> Iterator[bytes]:  # no Content-Length: counted as it arrives
            for _ in range(3):
                yield b"\0" * 400_000

        answer = client.post("/v1/gallery/import", content=chunks(), headers=TAR)
        assert answer.status_code == 413


@pytest.fixture
def postgres_target(
    needs_postgres: str, tmp_path: Path, model_cache: Path, pipeline: VisionPipeline
) -> Iterator[TestClient]:
    """A fresh installation whose gallery is a PostgreSQL schema of its own (dropped afterwards)."""
    import uuid

    import psycopg
    from psycopg import sql

    schema = f"activeface_test_transfer_{uuid.uuid4().hex[:12]}"
    settings = Settings(
        data_dir=tmp_path / "pg-target",
        model_cache_dir=model_cache,
        threads=1,
        gallery_url=f"{needs_postgres}?schema={schema}",
    )
    try:
        with app_client(settings, pipeline) as (client, _):
            yield client
    finally:
        with psycopg.connect(needs_postgres, autocommit=True) as conn:
            conn.execute(sql.SQL("DROP SCHEMA IF EXISTS {} CASCADE").format(sql.Identifier(schema)))


def test_round_trip_through_a_postgresql_gallery(
    client: TestClient, postgres_target: TestClient, target: TestClient
) -> None:
    _enrol(client)
    archive = _export(client)
    report = postgres_target.post("/v1/gallery/import", content=archive, headers=TAR).json()
    assert (report["persons_created"], report["faces_imported"]) == (4, 4)
    assert _state(postgres_target) == _state(client)
    # ... and out of PostgreSQL into a SQLite installation: the same persons, samples and embeddings.
    from_postgres = _export(postgres_target)
    assert target.post("/v1/gallery/import", content=from_postgres, headers=TAR).status_code == 200
    assert _state(target) == _state(client)
    source_vectors, final_vectors = _embeddings(archive), _embeddings(_export(target))
    assert source_vectors.keys() == final_vectors.keys()
    for key, vector in source_vectors.items():
        np.testing.assert_array_equal(final_vectors[key], vector)
