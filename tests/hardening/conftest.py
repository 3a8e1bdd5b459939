"""Fixtures for hardening tests: the app under test and a person enrolled through the API."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from service.app import create_app
from service.config import Settings
from service.core import Core
from service.vision.pipeline import VisionPipeline
from tests.conftest import app_client, fixture_image

#: One front-facing frame per fixture person (Pointing'04 series 1, yaw 0, pitch 0).
FRONT_FACES = ("person01146+0+0.jpg", "person02146+0+0.jpg", "person03146+0+0.jpg")
#: Upload limit of the app under test: small, so an oversized upload costs little to build and send.
MAX_UPLOAD_BYTES = 1 << 20


@pytest.fixture
def settings(tmp_path: Path, model_cache: Path) -> Settings:
    """The suite's settings (``tests/conftest.py``) with a 1 MiB upload limit."""
    return Settings(
        data_dir=tmp_path / "data", model_cache_dir=model_cache, threads=1, max_upload_bytes=MAX_UPLOAD_BYTES
    )


@pytest.fixture
def app(settings: Settings, core: Core) -> FastAPI:
    return create_app(settings, core=core)


@pytest.fixture
def api(app: FastAPI) -> Iterator[TestClient]:
    with TestClient(app) as test_client:
        yield test_client


def enroll(api: TestClient, *, name: str, image: str) -> str:
    """Create ``name`` with one face from the fixture ``image``; returns the person id."""
    person = api.post("/v1/persons", json={"name": name})
    assert person.status_code == 201, person.text
    person_id = str(person.json()["id"])
    face = api.post(
        f"/v1/persons/{person_id}/faces",
        files={"image": (image, fixture_image(image).read_bytes(), "image/jpeg")},
    )
    assert face.status_code == 201, face.text
    return person_id


#: The gallery stores an API test can run on (the in-memory store is covered by tests/gallery).
GALLERY_BACKENDS = [
    pytest.param("sqlite", id="sqlite"),
    pytest.param("postgres", id="postgres", marks=pytest.mark.postgres),
]


@pytest.fixture
def gallery_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """A fresh gallery per test: a SQLite file, or a PostgreSQL schema of its own dropped afterwards."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'gallery.db'}"
        return
    import uuid

    import psycopg
    from psycopg import sql

    from tests.conftest import backend_missing
    from tests.gallery.conftest import POSTGRES_URL

    try:
        psycopg.connect(POSTGRES_URL, connect_timeout=3).close()
    except psycopg.OperationalError as exc:
        backend_missing("PostgreSQL", str(exc).strip().splitlines()[0] if str(exc).strip() else "no answer")
    schema = f"activeface_test_{uuid.uuid4().hex[:16]}"
    yield f"{POSTGRES_URL}?schema={schema}"
    with psycopg.connect(POSTGRES_URL, autocommit=True) as conn:
        conn.execute(sql.SQL("DROP SCHEMA IF EXISTS {} CASCADE").format(sql.Identifier(schema)))


@pytest.fixture
def backend_api(
    gallery_url: str, tmp_path: Path, model_cache: Path, pipeline: VisionPipeline
) -> Iterator[TestClient]:
    """The API over the ``gallery_url`` backend (parametrize ``gallery_url`` indirectly)."""

    settings = Settings(
        data_dir=tmp_path / "data",
        model_cache_dir=model_cache,
        threads=1,
        max_upload_bytes=MAX_UPLOAD_BYTES,
        gallery_url=gallery_url,
    )
    with app_client(settings, pipeline) as (test_client, _):
        yield test_client


SESSION_BACKENDS = [
    pytest.param("memory", id="memory"),
    pytest.param("redis", id="redis", marks=pytest.mark.redis),
]


@pytest.fixture
def sessions_url(request: pytest.FixtureRequest) -> Iterator[tuple[str | None, str]]:
    """(sessions URL, key prefix): in-process, or the test Redis under a prefix deleted afterwards."""
    import uuid

    prefix = f"activeface-test:{uuid.uuid4().hex}:"
    if request.param == "memory":
        yield None, prefix
        return
    import redis

    from tests.service.sessions.conftest import REDIS_URL

    client = redis.Redis.from_url(REDIS_URL, socket_connect_timeout=2, socket_timeout=2)
    try:
        client.ping()
    except redis.exceptions.RedisError as exc:
        from tests.conftest import backend_missing

        backend_missing("Redis", str(exc))
    yield REDIS_URL, prefix
    keys = list(client.scan_iter(match=prefix + "*", count=1000))
    if keys:
        client.delete(*keys)
    client.close()
