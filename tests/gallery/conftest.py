"""Fixtures for the gallery tests: one ``backend`` parameter per store implementation.

Adding a store means adding one ``pytest.param`` to ``BACKENDS`` and one branch to ``_opener``; every
contract test then runs against it. PostgreSQL tests connect to ``ACTIVEFACE_TEST_POSTGRES_URL`` (default
the loopback server), each in a schema of its own that is dropped afterwards, and are skipped when no
server answers — unless ``ACTIVEFACE_TEST_REQUIRE_BACKENDS=1`` (set it in CI), which turns the skip into a
failure so a broken CI service cannot pass silently.
"""

from __future__ import annotations

import functools
import os
import uuid
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

import gallery.index
import gallery.service
from gallery.index_config import IndexConfig
from gallery.store import GalleryStore, MemoryStore, SqliteStore
from tests.conftest import backend_missing

BACKENDS = [
    pytest.param("memory", id="memory"),
    pytest.param("sqlite", id="sqlite"),
    pytest.param("postgres", id="postgres", marks=pytest.mark.postgres),
]

POSTGRES_URL = os.environ.get("ACTIVEFACE_TEST_POSTGRES_URL", "postgresql://postgres@127.0.0.1:5432/test")


@pytest.fixture(params=["exact", "hnsw"])
def index_kind(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Run a test with each index kind forced, whatever the gallery's size (modules opt in with
    ``pytestmark = pytest.mark.usefixtures("index_kind")``): the approximate index must keep every
    contract of the exact one at test sizes, where HNSW with these settings finds every true neighbour."""
    forced = functools.partial(IndexConfig, kind=request.param)
    monkeypatch.setattr(gallery.index, "IndexConfig", forced)
    monkeypatch.setattr(gallery.service, "IndexConfig", forced)
    return str(request.param)


@pytest.fixture(scope="session")
def postgres_url() -> str:
    """The test server's URL, after checking once per run that it answers."""
    import psycopg

    try:
        psycopg.connect(POSTGRES_URL, connect_timeout=3).close()
    except psycopg.OperationalError as exc:
        backend_missing("PostgreSQL", str(exc).strip().splitlines()[0] if str(exc).strip() else "no answer")
    return POSTGRES_URL


@pytest.fixture
def postgres_schema(postgres_url: str) -> Iterator[str]:
    """A schema name unique to this test; the schema (created by the store) is dropped afterwards."""
    import psycopg
    from psycopg import sql

    name = f"activeface_test_{uuid.uuid4().hex[:16]}"
    yield name
    with psycopg.connect(postgres_url, autocommit=True) as conn:
        conn.execute(sql.SQL("DROP SCHEMA IF EXISTS {} CASCADE").format(sql.Identifier(name)))


@dataclass
class Backend:
    """Opens stores of one kind. ``reopen()`` opens the *same* data again (persistent backends only)."""

    name: str
    persistent: bool
    _open: Callable[[], GalleryStore]
    _opened: list[GalleryStore] = field(default_factory=list)

    def open(self) -> GalleryStore:
        store = self._open()
        self._opened.append(store)
        return store

    def reopen(self) -> GalleryStore:
        if not self.persistent:
            pytest.skip(f"{self.name} store does not persist across reopen")
        return self.open()

    def close_all(self) -> None:
        for store in self._opened:
            store.close()


def _opener(
    name: str, tmp_path: Path, request: pytest.FixtureRequest
) -> tuple[bool, Callable[[], GalleryStore]]:
    if name == "memory":
        return False, MemoryStore
    if name == "sqlite":
        return True, lambda: SqliteStore(tmp_path / "gallery.db")
    if name == "postgres":
        from gallery.store.postgres import PostgresStore

        url: str = request.getfixturevalue("postgres_url")
        schema: str = request.getfixturevalue("postgres_schema")
        return True, lambda: PostgresStore(url, schema=schema)
    raise AssertionError(name)


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Backend]:
    persistent, opener = _opener(request.param, tmp_path, request)
    b = Backend(name=request.param, persistent=persistent, _open=opener)
    yield b
    b.close_all()


@pytest.fixture
def store(backend: Backend) -> GalleryStore:
    return backend.open()


@pytest.fixture
def rng(request: pytest.FixtureRequest) -> np.random.Generator:
    # Seeded from the test id (crc32, not hash(): str hashes change per process): reproducible runs,
    # different data per test.
    return np.random.default_rng(zlib.crc32(request.node.nodeid.encode()))
