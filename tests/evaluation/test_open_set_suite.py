"""Active never names more strangers than static: protocols (e)/(f) on the fixture under every degradation.

The 24-image Pointing'04 fixture (person01 and person03 enrolled, person02 a stranger) is evaluated
in-process with the service's defaults (evidence fusion, settled stop, FAR 1 %); the gallery stays clean
and the query frames (and the robot's later frames) are degraded, as ``activeface eval --degradation``
does. The full table on the whole dataset is in docs/results/open-set.md.
"""

from __future__ import annotations

import pytest

from evaluation.analysis import AnalysisCache
from evaluation.datasets import Dataset, load_manifest
from evaluation.degradations import DEGRADATIONS
from evaluation.protocols import PROTOCOLS, select
from evaluation.runner import evaluate_split, prepare
from evaluation.specs import DEFAULT_POLICIES, EvalConfig
from service.config import Settings
from service.vision.pipeline import VisionPipeline
from tests.conftest import P04_FIXTURE

MOVING = ("static", "random", "frontal-jump", "pose-steps", "learned")


@pytest.fixture(scope="module")
def dataset() -> Dataset:
    return load_manifest(P04_FIXTURE / "manifest.csv")


@pytest.fixture(scope="module")
def clean(pipeline: VisionPipeline, dataset: Dataset) -> AnalysisCache:
    return AnalysisCache(pipeline=pipeline, root=dataset.root)


@pytest.mark.parametrize("degradation", list(DEGRADATIONS))
def test_active_names_no_more_strangers_than_static(
    pipeline: VisionPipeline, dataset: Dataset, clean: AnalysisCache, degradation: str
) -> None:
    config = EvalConfig(
        theta=15.0,
        steps=(2,),
        threads=1,
        policies=tuple(s for s in DEFAULT_POLICIES if s.name in MOVING),
        settings=Settings(),
    )
    splits = [select(PROTOCOLS[k], dataset) for k in "ef"]
    caches = {1.0: AnalysisCache(pipeline=pipeline, root=dataset.root, degradation=degradation)}
    prepare(dataset, splits, caches, config, gallery_cache=clean)
    for split in splits:
        result = evaluate_split(dataset, split, caches, config, gallery_cache=clean)
        static = result.row("static", None)
        assert static is not None and static.open_set.strangers > 0 and static.open_set.enrolled > 0
        for row in result.rows:
            assert row.open_set.strangers_named <= static.open_set.strangers_named, (
                degradation,
                split.protocol.key,
                row.spec.label,
            )
            assert row.open_set.enrolled_named_wrong == 0.0, (degradation, split.protocol.key, row.spec.label)
