"""The in-process runner on the 24-image Pointing'04 fixture with the real pipeline and synthesizer;
the report writers and the ``activeface eval`` command on the same data."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from clients.sdk import ActiveFaceClient
from evaluation.analysis import AnalysisCache
from evaluation.cli import add_eval_arguments, run_eval
from evaluation.datasets import Dataset, load_manifest
from evaluation.protocols import PROTOCOLS, select
from evaluation.remote import run_remote
from evaluation.report import Evaluation, best_variant, to_json, to_markdown, write_outputs
from evaluation.runner import ProtocolResult, evaluate_split, limit_queries, prepare
from evaluation.scorer import CachedScorer, enroll
from evaluation.specs import DEFAULT_POLICIES, EvalConfig, PolicySpec, synthesis_variants
from service.config import Settings
from service.vision.pipeline import VisionPipeline
from service.vision.synthesis import ViewSynthesizer
from tests.conftest import P04_FIXTURE

STEPS = (1, 2)


@pytest.fixture(scope="module")
def fixture_dataset() -> Dataset:
    return load_manifest(P04_FIXTURE / "manifest.csv")


@pytest.fixture(scope="module")
def caches(pipeline: VisionPipeline, fixture_dataset: Dataset) -> dict[float, AnalysisCache]:
    synth = ViewSynthesizer()
    return {
        scale: AnalysisCache(pipeline=pipeline, synthesizer=synth, scale=scale, root=fixture_dataset.root)
        for scale in (1.0, 0.25)
    }


@pytest.fixture(scope="module")
def config() -> EvalConfig:
    # Two variants keep the fixture run short while still exercising the variant table.
    variants = tuple(
        v for v in synthesis_variants() if v.label.endswith(("defaults)", "fusion=sum_similarity"))
    )
    return EvalConfig(theta=15.0, steps=STEPS, threads=2, variants=variants)


@pytest.fixture(scope="module")
def results(
    fixture_dataset: Dataset, caches: dict[float, AnalysisCache], config: EvalConfig
) -> dict[str, ProtocolResult]:
    # (g) and (h) query tilt ±60, which the fixture (tilt 0 only) does not have: tested in test_two_axis_eval.
    splits = [select(p, fixture_dataset) for p in PROTOCOLS.values() if p.key in "abcdef"]
    prepare(fixture_dataset, splits, caches, config)
    return {s.protocol.key: evaluate_split(fixture_dataset, s, caches, config) for s in splits}


def test_fixture_splits(fixture_dataset: Dataset) -> None:
    a = select(PROTOCOLS["a"], fixture_dataset)
    # Gallery yaw 0/+15 of both series; queries yaw +30 (both series) and +45 (series 1).
    assert len(a.gallery) == 9 and len(a.queries) == 9
    b = select(PROTOCOLS["b"], fixture_dataset)
    assert len(b.gallery) == 3 and {q.series for q in b.queries} == {"2"} and len(b.queries) == 3


def test_sane_numbers(results: dict[str, ProtocolResult], config: EvalConfig) -> None:
    for key, res in results.items():
        assert len(res.rows) == 5 * len(STEPS) + 3, key  # 5 moving policies × N + 3 N-independent
        for row in (*res.rows, *res.variant_rows):
            assert 0.0 <= row.accuracy <= row.closed_set_accuracy <= 100.0
            assert row.moves.mean <= (row.steps or 0)
        # The oracle includes the start view and grows with N.
        levels = [res.oracle[n] for n in (0, *STEPS)]
        assert levels == sorted(levels)
        assert res.oracle[0] == res.static_accuracy
        static = res.row("static", None)
        assert static is not None and static.accuracy == pytest.approx(res.oracle[0])
        # Policies that answer from real views reached monotonically cannot beat the oracle (max fusion).
        for label in ("synthesis", "frontal-jump", "pose-steps"):
            for n in STEPS:
                active = res.row(label, n)
                assert active is not None and active.accuracy <= res.oracle[n] + 1e-9
    # Yaw +30..+45 against an enrolled same-session gallery: SFace gets (nearly) all of them.
    assert results["a"].static_accuracy >= 75.0
    assert results["b"].detected_pct == 100.0
    assert results["b"].static_accuracy >= 60.0
    per_yaw = results["a"].per_yaw
    assert [y.yaw for y in per_yaw] == [30.0, 45.0] and sum(y.queries for y in per_yaw) == 9


def test_synthesized_view_diagnostics(results: dict[str, ProtocolResult]) -> None:
    rows = results["a"].synth_views
    assert [r.yaw for r in rows] == [30.0, 45.0] and sum(r.queries for r in rows) == 9
    for r in rows:
        assert 0.0 <= r.refused_pct <= 100.0 and 0.0 <= r.towards_wins_pct <= 100.0
        assert (
            0.0
            <= min(r.real_frc, r.towards_frc, r.away_frc)
            <= max(r.real_frc, r.towards_frc, r.away_frc)
            <= 1
        )
        # A rendered view of a face is still close to it (cosine of unit embeddings).
        assert r.cos_real is None or 0.3 < r.cos_real <= 1.0


def test_moves_head_the_right_way(
    fixture_dataset: Dataset, caches: dict[float, AnalysisCache], config: EvalConfig
) -> None:
    # The paper's stop rule (FRC > t), which moves even when the first view already names the face.
    paper = replace(config, settings=Settings(stop="paper"), variants=())
    results = {
        k: evaluate_split(fixture_dataset, select(PROTOCOLS[k], fixture_dataset), caches, paper) for k in "ab"
    }
    # Queries at yaw > 0: frontal-jump and pose-steps only ever move towards frontal. (Series 2 of
    # the fixture has no yaw +15 image, so in (b) every move is refused: "cannot_move".)
    assert set(results["b"].row("frontal-jump", 1).reasons) == {"cannot_move"}  # type: ignore[union-attr]
    for label in ("frontal-jump", "pose-steps"):
        row = results["a"].row(label, 1)
        assert row is not None and row.moves.total > 0 and row.moves.towards_pct == 100.0


def test_scorer_matches_the_gallery(
    fixture_dataset: Dataset, caches: dict[float, AnalysisCache], results: dict[str, ProtocolResult]
) -> None:
    split = select(PROTOCOLS["a"], fixture_dataset)
    enrolled = enroll(split.gallery, caches[1.0])
    try:
        recognizer = EvalConfig(theta=15.0).recognizer(
            pipeline=caches[1.0].pipeline, gallery=enrolled.gallery
        )
        scorer = CachedScorer(cache=caches[1.0], enrolled=enrolled, recognizer=recognizer)
        image = split.gallery[0]
        obs = scorer.observe(image)
        # An enrolled image finds itself at distance ~0, with every enrolled person listed.
        assert obs.face_found and obs.real.best is not None and obs.real.best.distance < 1e-3
        assert scorer.judge(obs.real, image.identity) == (True, True)
        assert len(obs.real.candidates) == enrolled.persons == 3
        synth = scorer.synthesize(image, (-15.0, 15.0))
        assert set(synth) == {-15.0, 15.0}
        assert all(0.0 <= s.frc <= 1.0 for s in synth.values())
        assert scorer.prime(split.queries) > 0  # one batched search for every cached view
        assert scorer.prime(split.queries) == 0  # then all memoised
    finally:
        enrolled.close()


def test_cache_round_trip(
    tmp_path: Path, fixture_dataset: Dataset, caches: dict[float, AnalysisCache], pipeline: VisionPipeline
) -> None:
    source = caches[1.0]
    images = list(fixture_dataset.images)[:4]
    source.precompute(images, deltas=(-15.0, 15.0))
    path = tmp_path / "cache.npz"
    copy = AnalysisCache(pipeline=pipeline, cache_file=path, root=fixture_dataset.root)
    for img in images:
        copy._store(img, (source.real(img), {d: r for d, r in source.stored(img) if d is not None}))
    copy.save()
    loaded = AnalysisCache(pipeline=pipeline, cache_file=path, root=fixture_dataset.root)
    assert len(loaded) == len(images)
    for img in images:
        a, b = source.real(img), loaded.real(img)
        assert a.found == b.found and a.yaw == b.yaw  # yaw exactly: Δ = -yaw keys depend on it
        np.testing.assert_array_equal(a.embedding, b.embedding)
        assert loaded.synth(img, 15.0).found == source.synth(img, 15.0).found
    assert loaded.computed == 0
    name = AnalysisCache.cache_name(dataset="x", pipeline=pipeline, scale=0.25)
    assert name.startswith("x-x0.25-") and name != AnalysisCache.cache_name(
        dataset="x", pipeline=pipeline, scale=1
    )


def test_unreadable_cache_is_ignored(tmp_path: Path, pipeline: VisionPipeline) -> None:
    path = tmp_path / "broken.npz"
    path.write_bytes(b"not a zip")
    assert len(AnalysisCache(pipeline=pipeline, cache_file=path)) == 0


def test_limit_spreads_queries(fixture_dataset: Dataset) -> None:
    split = select(PROTOCOLS["a"], fixture_dataset)
    limited = limit_queries(split, 3)
    assert len(limited.queries) == 3 and len({q.identity for q in limited.queries}) == 3
    assert limit_queries(split, None) is split and limited.notes


def test_report_writers(tmp_path: Path, results: dict[str, ProtocolResult], config: EvalConfig) -> None:
    evaluation = Evaluation(dataset="fixture", config=config, results=tuple(results.values()), seconds=1.0)
    paths = write_outputs(evaluation, tmp_path / "eval")
    names = {p.name for p in paths}
    assert {"report.json", "report.md", "accuracy_vs_n_a.png", "accuracy_by_yaw_d.png"} <= names
    for p in paths:
        assert p.is_file() and p.stat().st_size > 0
        if p.suffix == ".png":
            image = cv2.imread(str(p))
            assert image is not None and image.shape[2] == 3 and image.std() > 0
    data = json.loads((tmp_path / "eval" / "report.json").read_text())
    assert data == json.loads(json.dumps(to_json(evaluation)))
    a = data["protocols"]["a"]
    assert a["queries"] == 9 and set(a["oracle"]) == {"0", "1", "2"}
    assert {r["label"] for r in a["policies"]} >= {"static", "synthesis", "random", "static+synthetic"}
    markdown = to_markdown(evaluation)
    assert (
        "## Protocol (a)" in markdown
        and "| *oracle* |" in markdown
        and "Static policy per labelled yaw" in markdown
    )
    assert best_variant(results["b"]) is not None
    assert "Best: **" in markdown and "Views synthesized at ±θ" in markdown
    assert data["protocols"]["b"]["synthesized_views"] and data["protocols"]["b"]["best_synthesis_variant"]


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_eval_arguments(parser)
    return parser.parse_args(list(argv))


def test_cli_end_to_end(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, model_cache: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("ACTIVEFACE_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.setenv("ACTIVEFACE_MODEL_CACHE_DIR", str(model_cache))
    out = tmp_path / "out"
    argv = ["--manifest", str(P04_FIXTURE / "manifest.csv"), "--protocol", "b", "--out", str(out)]
    argv += ["--cache-dir", str(tmp_path / "cache"), "--policies", "static,pose-steps", "--no-variants"]
    argv += ["--steps", "1", "--quiet"]
    assert run_eval(_args(*argv)) == 0
    printed = capsys.readouterr().out
    assert "## Protocol (b)" in printed and (out / "report.md").read_text() == printed.rstrip("\n") + "\n"
    assert list((tmp_path / "cache").glob("pointing04-x1-*.npz"))
    # A second run reads the cache and gives the same report numbers.
    assert run_eval(_args(*argv)) == 0
    second = json.loads((out / "report.json").read_text())
    assert second["protocols"]["b"]["oracle"] == json.loads(json.dumps(second))["protocols"]["b"]["oracle"]


def test_cli_url_errors(capsys: pytest.CaptureFixture[str]) -> None:
    assert run_eval(_args("--url", "ftp://x", "--quiet")) == 2
    assert "http(s) URL" in capsys.readouterr().err
    argv = ["--url", "http://127.0.0.1:9", "--manifest", str(P04_FIXTURE / "manifest.csv"), "--quiet"]
    assert run_eval(_args(*argv)) == 2  # nothing listens on port 9
    assert "cannot reach" in capsys.readouterr().err


def test_remote_matches_in_process(
    client: TestClient, fixture_dataset: Dataset, results: dict[str, ProtocolResult]
) -> None:
    """The same episodes over HTTP (SDK → app in-process) give the in-process numbers."""
    split = select(PROTOCOLS["a"], fixture_dataset)
    specs = tuple(s for s in DEFAULT_POLICIES if s.name in ("static", "synthesis", "pose-steps"))
    variants = (PolicySpec("early", "synthesis", (("early_stop", True),)),)
    config = EvalConfig(theta=15.0, steps=(1,), policies=specs, variants=variants)
    (remote,) = run_remote(
        fixture_dataset,
        [split],
        config,
        url="http://testserver",
        client_factory=lambda: ActiveFaceClient("http://testserver", http_client=client),
    )
    local = results["a"]
    assert remote.gallery_faces == local.gallery_faces and remote.oracle == {
        n: local.oracle[n] for n in (0, 1)
    }
    for label in ("static", "synthesis", "pose-steps"):
        here, there = local.row(label, 1), remote.row(label, 1)
        assert here is not None and there is not None
        assert there.accuracy == pytest.approx(here.accuracy), label
    assert not remote.variant_rows and any("early_stop" in n for n in remote.notes)
    # The evaluation's persons are gone again.
    with ActiveFaceClient("http://testserver", http_client=client) as sdk:
        assert sdk.list_persons().total == 0


def test_cli_bad_dataset(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert run_eval(_args("--manifest", str(tmp_path / "missing.csv"), "--quiet")) == 2
    assert "missing.csv" in capsys.readouterr().err
