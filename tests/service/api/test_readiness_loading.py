"""While the gallery loads, /readyz says how far (503 "loading n / N"); with serve_while_loading the
app listens at once and becomes ready when the load ends."""

from __future__ import annotations

import time
from pathlib import Path

from fastapi.testclient import TestClient

from service.app import create_app
from service.config import Settings
from service.core import GalleryLoading


def test_readyz_reports_gallery_loading_progress(settings: Settings) -> None:
    app = create_app(settings)
    client = TestClient(app)  # no lifespan: nothing is built, the state below is what readyz sees
    app.state.loading = GalleryLoading(loaded=250_000, total=1_000_000, started=True)

    answer = client.get("/readyz")

    assert answer.status_code == 503
    assert answer.json() == {
        "status": "not_ready",
        "checks": {"models": "ok", "index": "loading 250000 / 1000000"},
    }
    app.state.loading = GalleryLoading()
    assert client.get("/readyz").json()["checks"] == {"models": "loading"}


def test_serve_while_loading_answers_before_the_core_is_built(tmp_path: Path, model_cache: Path) -> None:
    settings = Settings(
        data_dir=tmp_path / "data", model_cache_dir=model_cache, threads=1, serve_while_loading=True
    )
    with TestClient(create_app(settings)) as client:
        first = client.get("/readyz")  # answered even though the models may still be loading
        assert first.status_code in (200, 503)
        deadline = time.monotonic() + 60
        while client.get("/readyz").status_code != 200:
            assert time.monotonic() < deadline, "never became ready"
            time.sleep(0.05)
        assert client.get("/v1/persons").status_code == 200
