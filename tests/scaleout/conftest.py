"""Fixtures for the scale-out tests: converted models, the fixture dataset, backend checks, run dirs.

The scenarios themselves live in :mod:`tests.scaleout.scenarios` (``python -m bench.scaleout`` runs them
in full); these tests run them small. Tests needing PostgreSQL / Redis are marked and skipped when the
server does not answer — unless ``ACTIVEFACE_TEST_REQUIRE_BACKENDS=1`` (CI), which turns the skip into a
failure.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from evaluation.datasets import Dataset
from tests.scaleout import scenarios as sc
from tests.scaleout.fleet import RobotSpec, Step, load_fixture_dataset
from tests.scaleout.harness import (
    prepare_models,
)


@pytest.fixture(scope="session")
def scaleout_models(model_cache: Path) -> Path:
    """The shipped models converted once; every replica process reads them from here."""
    return prepare_models(model_cache)


@pytest.fixture(scope="session")
def fixture_dataset() -> Dataset:
    return load_fixture_dataset()


@pytest.fixture(scope="module")
def expected(
    tmp_path_factory: pytest.TempPathFactory,
    scaleout_models: Path,
    fixture_dataset: Dataset,
    specs: list[RobotSpec],
) -> dict[str, tuple[Step, ...]]:
    """The decisions of one embedded process (SQLite, in-memory sessions) for every spec of the module
    (each module defines its own ``specs``)."""
    return sc.baseline(
        run_dir=tmp_path_factory.mktemp("single"),
        models_dir=scaleout_models,
        dataset=fixture_dataset,
        specs=specs,
    )


@pytest.fixture(scope="module")
def cluster(
    tmp_path_factory: pytest.TempPathFactory,
    scaleout_models: Path,
    fixture_dataset: Dataset,
    needs_postgres: str,
    needs_redis: str,
) -> Iterator[sc.Cluster]:
    """Three replicas sharing PostgreSQL and Redis, for the module's tests."""
    with sc.start_cluster(
        run_dir=tmp_path_factory.mktemp("cluster"),
        models_dir=scaleout_models,
        replicas=3,
        dataset=fixture_dataset,
        postgres_url=needs_postgres,
        redis_url=needs_redis,
    ) as started:
        yield started
