from __future__ import annotations

import cv2
import numpy as np

from service.vision.align import TEMPLATE_112, align_face, similarity_transform
from service.vision.models import EMBEDDER, shipped_path
from service.vision.pipeline import VisionPipeline
from tests.conftest import fixture_image


def test_embedding_matches_opencv_run_of_shipped_file(
    pipeline: VisionPipeline, astronaut: np.ndarray
) -> None:
    face = pipeline.detector.infer(astronaut)[0]
    ours = pipeline.embed(astronaut, [face.landmarks])[0]
    recognizer = cv2.FaceRecognizerSF.create(str(shipped_path(EMBEDDER)), "")
    row = np.concatenate([np.array(face.box), face.landmarks.reshape(-1), [face.score]]).astype(np.float32)
    crop = recognizer.alignCrop(astronaut, row[None])
    ref = recognizer.feature(crop).ravel()
    ref /= np.linalg.norm(ref)
    assert float(ours @ ref) > 0.999
    assert np.linalg.norm(ours) == np.float32(1.0) or abs(np.linalg.norm(ours) - 1) < 1e-5


def test_batched_equals_single(pipeline: VisionPipeline) -> None:
    images = [cv2.imread(str(fixture_image(n))) for n in ("person01146+0+0.jpg", "person02146+0+0.jpg")]
    lms = [pipeline.detector.infer(im)[0].landmarks for im in images]
    crops = [align_face(im, lm) for im, lm in zip(images, lms, strict=True)]
    batch = pipeline.embedder.infer(crops)
    singles = np.concatenate([pipeline.embedder.infer([c]) for c in crops])
    np.testing.assert_allclose(batch, singles, atol=1e-5)
    assert pipeline.embedder.infer([]).shape == (0, 128)


def test_same_person_closer_than_other_person(pipeline: VisionPipeline) -> None:
    def emb(name: str) -> np.ndarray:
        image = cv2.imread(str(fixture_image(name)))
        return pipeline.analyze(image).faces[0].embedding

    a1, a2, b = emb("person01146+0+0.jpg"), emb("person01246+0+0.jpg"), emb("person02146+0+0.jpg")
    assert np.linalg.norm(a1 - a2) < 1.128 < np.linalg.norm(a1 - b)


def test_similarity_transform_recovers_known_transform() -> None:
    angle, scale, shift = np.deg2rad(20), 1.7, np.array([5.0, -3.0])
    rot = scale * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    src = TEMPLATE_112.astype(np.float64)
    dst = src @ rot.T + shift
    matrix = similarity_transform(src, dst)
    np.testing.assert_allclose(matrix[:, :2], rot, atol=1e-4)
    np.testing.assert_allclose(matrix[:, 2], shift, atol=1e-3)
    assert np.isfinite(similarity_transform(np.ones((5, 2)), TEMPLATE_112)).all()


def test_infer_with_norms_gives_unit_rows_and_raw_norms(pipeline: VisionPipeline) -> None:
    image = cv2.imread(str(fixture_image("person01146+0+0.jpg")))
    crop = align_face(image, pipeline.detector.infer(image)[0].landmarks)
    unit, norms = pipeline.embedder.infer_with_norms([crop, crop])
    assert unit.shape == (2, 128) and norms.shape == (2,) and norms.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(unit, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(unit, pipeline.embedder.infer([crop, crop]), atol=1e-6)
    assert norms[0] > 1.0  # SFace's raw outputs are far from unit length
    empty_unit, empty_norms = pipeline.embedder.infer_with_norms([])
    assert empty_unit.shape == (0, 128) and empty_norms.shape == (0,)
