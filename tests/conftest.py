"""Shared fixtures: converted models (once per run), settings on tmp_path, the app and its client."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.config import Settings
from service.core import Core, build_core, build_pipeline
from service.vision.pipeline import VisionPipeline

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "tests" / "fixtures"
P04_FIXTURE = FIXTURES / "pointing04"


def backend_missing(what: str, reason: str) -> None:
    """Skip (or, with ACTIVEFACE_TEST_REQUIRE_BACKENDS=1, fail) because ``what`` is not reachable."""
    message = f"{what} not reachable ({reason}); set the URL with its ACTIVEFACE_TEST_*_URL variable"
    if os.environ.get("ACTIVEFACE_TEST_REQUIRE_BACKENDS") == "1":
        pytest.fail(message)
    pytest.skip(message)


@pytest.fixture(scope="session")
def needs_postgres() -> str:
    """The test PostgreSQL URL, once it answered (skip or fail otherwise, see :func:`backend_missing`)."""
    from tests.scaleout.harness import POSTGRES_URL, BackendMissing, check_postgres

    try:
        check_postgres(POSTGRES_URL)
    except BackendMissing as exc:
        backend_missing("PostgreSQL", str(exc))
    return POSTGRES_URL


@pytest.fixture(scope="session")
def needs_redis() -> str:
    """The test Redis URL, once it answered (skip or fail otherwise, see :func:`backend_missing`)."""
    from tests.scaleout.harness import REDIS_URL, BackendMissing, check_redis

    try:
        check_redis(REDIS_URL)
    except BackendMissing as exc:
        backend_missing("Redis", str(exc))
    return REDIS_URL


def datasets_root() -> Path:
    return Path(os.environ.get("ACTIVEFACE_DATASETS", REPO.parent / "shared" / "datasets"))


@pytest.fixture(scope="session")
def model_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("models")


@pytest.fixture(scope="session")
def pipeline(model_cache: Path) -> VisionPipeline:
    # Converting the shipped models takes ~1 s; share one pipeline (read-only models) across tests.
    return build_pipeline(
        Settings(data_dir=model_cache.parent / "unused", model_cache_dir=model_cache, threads=1)
    )


@pytest.fixture
def settings(tmp_path: Path, model_cache: Path) -> Settings:
    return Settings(data_dir=tmp_path / "data", model_cache_dir=model_cache, threads=1)


@pytest.fixture
def core(settings: Settings, pipeline: VisionPipeline) -> Iterator[Core]:
    built = build_core(settings, pipeline=pipeline)
    yield built
    built.close()


@pytest.fixture
def client(settings: Settings, core: Core) -> Iterator[TestClient]:
    with TestClient(create_app(settings, core=core)) as test_client:
        yield test_client


@contextmanager
def app_client(settings: Settings, pipeline: VisionPipeline) -> Iterator[tuple[TestClient, Core]]:
    """An in-process app on ``settings`` (its own core, closed afterwards) for tests whose settings differ
    from the ``settings`` fixture's."""
    built = build_core(settings, pipeline=pipeline)
    try:
        with TestClient(create_app(settings, core=built)) as test_client:
            yield test_client, built
    finally:
        built.close()


@pytest.fixture(scope="session")
def astronaut() -> np.ndarray:
    from skimage import data

    return cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)


def fixture_image(name: str) -> Path:
    """Path of a Pointing'04 fixture image by file name, e.g. ``person01146+0+0.jpg``."""
    matches = list(P04_FIXTURE.glob(f"*/{name}"))
    assert matches, f"fixture {name} missing"
    return matches[0]


@pytest.fixture(scope="session")
def pointing04_dir() -> Path:
    root = datasets_root() / "pointing04"
    if not (root / "manifest.csv").is_file():
        pytest.skip(f"Pointing'04 not found at {root} (set ACTIVEFACE_DATASETS)")
    return root
