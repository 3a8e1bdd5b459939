"""A restart over a damaged index snapshot: the service starts, says ready, and answers from the store.

Each damage used to stop the service from starting (meta.json not an object, float synthetic labels),
answer ready and then 500 on every recognize (an index of another dimension), or name person01's photo
as person02 at confidence 1.0 (person ids swapped in persons.npy).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import faiss
import numpy as np
import pytest

from service.config import Settings
from service.vision.pipeline import VisionPipeline
from tests.conftest import app_client, fixture_image
from tests.hardening.conftest import enroll

PROBE = "person01147+0+15.jpg"


def _swap_persons(snap: Path) -> None:
    persons = np.load(snap / "persons.npy")
    np.save(snap / "persons.npy", persons[::-1].copy())


DAMAGES: dict[str, Callable[[Path], None]] = {
    "meta-list": lambda snap: (snap / "meta.json").write_text("[]"),
    "meta-null": lambda snap: (snap / "meta.json").write_text("null"),
    "meta-string": lambda snap: (snap / "meta.json").write_text('"x"'),
    "synthetic-float": lambda snap: np.save(snap / "synthetic.npy", np.array([0.5])),
    "other-dimension": lambda snap: faiss.write_index(
        faiss.IndexIDMap2(faiss.IndexFlatL2(64)), str(snap / "index.faiss")
    ),
    "swapped-person-ids": _swap_persons,
}


@pytest.mark.parametrize("damage", DAMAGES.values(), ids=DAMAGES.keys())
def test_a_restart_over_a_damaged_snapshot_answers_from_the_store(
    damage: Callable[[Path], None], settings: Settings, pipeline: VisionPipeline
) -> None:
    with app_client(settings, pipeline) as (api, _):
        first = enroll(api, name="person01", image="person01146+0+0.jpg")
        second = enroll(api, name="person02", image="person02146+0+0.jpg")
    snap = settings.index_snapshot_path
    assert snap is not None and (snap / "meta.json").is_file()  # saved when the core closed
    damage(snap)

    with app_client(settings, pipeline) as (api, _):
        ready = api.get("/readyz")
        assert ready.status_code == 200 and ready.json()["checks"]["index"] == "ok (2 faces)", ready.text
        answer = api.post(
            "/v1/recognize", files={"image": (PROBE, fixture_image(PROBE).read_bytes(), "image/jpeg")}
        )
        assert answer.status_code == 200, answer.text
        identity = answer.json()["faces"][0]["identity"]
        assert identity is not None and identity["person_id"] == first != second, answer.text
