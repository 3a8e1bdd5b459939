"""``/metrics`` stays bounded whatever keyless clients send: no label takes raw client input."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.auth import generate_key, hash_key_line
from service.config import Settings
from service.core import Core

ADMIN = generate_key()


@pytest.fixture
def keyed(settings: Settings, core: Core) -> Iterator[TestClient]:
    keys = [hash_key_line(key_id="admin", role="admin", key=ADMIN)]
    with TestClient(create_app(settings.model_copy(update={"api_keys": keys}), core=core)) as client:
        yield client


def _series(client: TestClient) -> int:
    scrape = client.get("/metrics", headers={"X-API-Key": ADMIN})
    assert scrape.status_code == 200
    return sum(1 for line in scrape.text.splitlines() if line and not line.startswith("#"))


def _probe(client: TestClient, i: int) -> None:
    # Made-up methods on open routes (405), protected templates (401) and unknown paths (404).
    client.request(f"FOOBAR{i}", "/healthz")
    client.request(f"X{i}" * 50, f"/v1/persons/p{i}")
    client.request("GET", f"/v1/persons/{i}/faces/{i}")
    client.request(f"M{i}", f"/nowhere/{i}")


def test_a_thousand_distinct_methods_and_paths_add_no_series(keyed: TestClient) -> None:
    for i in range(3):
        _probe(keyed, i)
    _series(keyed)  # the scrape's own series exist from the second scrape on
    before = _series(keyed)

    for i in range(3, 1003):
        _probe(keyed, i)

    assert _series(keyed) == before
    scrape = keyed.get("/metrics", headers={"X-API-Key": ADMIN}).text
    assert "FOOBAR" not in scrape and 'method="other"' in scrape
