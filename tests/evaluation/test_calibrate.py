"""Threshold calibration from genuine/impostor pairs, and the offline re-embed command."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from clients.cli import main
from common.errors import EmbedderMismatch
from evaluation.calibrate import choose_threshold, pair_distances, refit_model
from evaluation.face_table import folder_table
from gallery.service import Gallery
from gallery.store import open_store
from service.calibration import FaceContext, load_model
from service.config import Settings
from service.core import build_core
from service.enrollment import enroll_face
from service.vision.pipeline import VisionPipeline
from tests.conftest import P04_FIXTURE


def test_choose_threshold_separates_clean_distributions() -> None:
    genuine = np.array([0.5, 0.6, 0.7, 0.8])
    impostor = np.array([1.2, 1.3, 1.4])
    result = choose_threshold(genuine, impostor)
    assert 0.8 < result.threshold < 1.2
    assert result.tar == 1.0 and result.far == 0.0 and result.eer == 0.0
    assert (result.genuine_pairs, result.impostor_pairs) == (4, 3)


def test_target_far_picks_the_largest_allowed_threshold() -> None:
    genuine = np.array([0.5, 0.9, 1.1])
    impostor = np.array([1.0, 1.2, 1.3, 1.4])
    strict = choose_threshold(genuine, impostor, target_far=0.0)
    assert strict.far == 0.0 and strict.threshold <= 1.0
    loose = choose_threshold(genuine, impostor, target_far=0.25)
    assert loose.far <= 0.25 and loose.threshold > strict.threshold
    with pytest.raises(ValueError):
        choose_threshold(genuine, np.array([]))


def test_calibrate_on_real_faces(pipeline: VisionPipeline, tmp_path: Path) -> None:
    for person in ("Person01", "Person02", "Person03"):
        (tmp_path / person).mkdir()
        for image in sorted((P04_FIXTURE / person).glob("*+0+0.jpg")):
            shutil.copy(image, tmp_path / person / image.name)
    table, skipped = folder_table(pipeline, tmp_path)
    assert len(table) == 6 and not skipped
    assert (table.norm > 0).all()  # the quality feature is measured
    genuine, impostor = pair_distances(table.embeddings, table.identities.tolist())
    assert len(genuine) == 3 and len(impostor) == 12
    result = choose_threshold(genuine, impostor)
    assert result.balanced_accuracy == 1.0
    assert genuine.max() < result.threshold < impostor.min()


def test_refit_on_a_folder_keeps_the_procedure_and_its_guarantees(
    pipeline: VisionPipeline, tmp_path: Path
) -> None:
    for person in sorted(p.name for p in P04_FIXTURE.iterdir() if p.is_dir()):
        (tmp_path / person).mkdir()
        for image in sorted((P04_FIXTURE / person).glob("*.jpg")):
            shutil.copy(image, tmp_path / person / image.name)
    table, _ = folder_table(pipeline, tmp_path)
    base = load_model()
    model = refit_model(table, version="test", base=base)
    assert model.version == "test" and "operator folder" in model.fitted_on
    # The shipped background and session table are kept when the folder brings none.
    assert model.background_mean == base.background_mean
    assert model.session_min_confidence(0.01) >= model.min_confidence(0.01)
    # A background population replaces the cohort statistics.
    with_background = refit_model(table, version="test", base=base, background=table)
    assert with_background.background_mean != base.background_mean
    # The refitted posterior still sums to 1 with "nobody".
    confidences, nobody = model.posterior([0.6, 1.2], FaceContext(0.0, 0.0, 0.9, 90.0), enrolled=3)
    assert sum(confidences) + nobody == pytest.approx(1.0)


def test_reembed_command_rebuilds_a_gallery_of_another_embedder(
    settings: Settings,
    pipeline: VisionPipeline,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    core = build_core(settings, pipeline=pipeline)
    person = core.gallery.create_person(name="carol")
    data = (P04_FIXTURE / "Person03" / "person03146+0+0.jpg").read_bytes()
    enroll_face(core, person_id=person.id, data=data)
    core.close()
    # Pretend the gallery was written by another embedder.
    store = open_store(settings.resolved_gallery_url)
    store.set_fingerprint(fingerprint="sface-128-0000000000000000")
    store.close()
    with pytest.raises(EmbedderMismatch):
        build_core(settings, pipeline=pipeline)
    monkeypatch.setenv("ACTIVEFACE_DATA_DIR", str(settings.data_dir))
    monkeypatch.setenv("ACTIVEFACE_MODEL_CACHE_DIR", str(settings.models_dir))
    assert main(["reembed"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["reembedded"] == 1 and report["fingerprint"].startswith(pipeline.embedder.fingerprint)
    # Synthetic samples are rendered again from the re-embedded image (none: views are off by default).
    assert report["synthetic_samples"] == len(settings.enrollment_view_yaws) == 0
    reopened = build_core(settings, pipeline=pipeline)
    assert isinstance(reopened.gallery, Gallery) and reopened.gallery.count_faces(synthetic=False) == 1
    assert reopened.gallery.count_faces(synthetic=True) == report["synthetic_samples"]
    reopened.close()


def test_calibrate_command_refits_the_confidence_model(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, model_cache: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / "photos"
    for person in ("Person01", "Person02", "Person03"):
        (folder / person).mkdir(parents=True)
        for image in sorted((P04_FIXTURE / person).glob("*.jpg")):
            shutil.copy(image, folder / person / image.name)
    monkeypatch.setenv("ACTIVEFACE_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.setenv("ACTIVEFACE_MODEL_CACHE_DIR", str(model_cache))
    out = tmp_path / "confidence.json"
    assert main(["calibrate", str(folder), "--out", str(out)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["confidence_model"] == str(out) and 0.0 < report["min_confidence_at_target_far"] <= 1.0
    refitted = load_model(out)
    shipped = load_model()
    assert refitted.version.startswith("operator-") and refitted.background_mean == shipped.background_mean
    # The evidence is refitted on the folder; without --background the shipped cohort is kept.
    assert refitted.weights != shipped.weights
    # The refitted model is what the service loads when pointed at it.
    settings = Settings(data_dir=tmp_path / "data", model_cache_dir=model_cache, confidence_model_path=out)
    assert load_model(settings.confidence_model_path).to_dict() == refitted.to_dict()
