"""Our YuNet decode against OpenCV's own FaceDetectorYN on the shipped model file; the two-pass
operating point; the consensus pass for hard views (issue 19)."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest

from evaluation.degradations import (
    DEGRADATIONS,
    LOW_RES_FACTOR,
    TIGHT_CROP_SIDE,
    TIGHT_CROP_UPSCALE,
)
from service.config import Settings
from service.vision.detector import VIEW_FLOOR, VIEWS, View, YuNetDetector, consensus
from service.vision.models import DETECTOR, prepare_model, shipped_path
from service.vision.pipeline import VisionPipeline
from service.vision.types import Detection
from tests.conftest import FIXTURES, P04_FIXTURE

FACE_FREE = FIXTURES / "face_free"


def _iou(a: tuple[float, ...], b: np.ndarray) -> float:
    ax2, ay2, bx2, by2 = a[0] + a[2], a[1] + a[3], b[0] + b[2], b[1] + b[3]
    iw = max(0.0, min(ax2, bx2) - max(a[0], b[0]))
    ih = max(0.0, min(ay2, by2) - max(a[1], b[1]))
    inter = iw * ih
    return inter / (a[2] * a[3] + b[2] * b[3] - inter)


def _opencv_faces(image: np.ndarray, detector: YuNetDetector) -> np.ndarray:
    """OpenCV's detections at the size and operating point our detector runs at, in original pixels.

    The operating point: the faces scoring >= the primary threshold, or, if there are none, those
    scoring >= the fallback.
    """
    h, w = image.shape[:2]
    scale = min(1.0, detector.max_side / max(h, w))
    if scale < 1.0:
        image = cv2.resize(image, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
    h, w = image.shape[:2]
    det = cv2.FaceDetectorYN.create(
        str(shipped_path(DETECTOR)), "", (w, h), detector.fallback_threshold, 0.3, 5000
    )
    _, faces = det.detect(image)
    if faces is None:
        return np.zeros((0, 15), np.float32)
    faces[:, :14] /= scale
    confident = faces[faces[:, 14] >= detector.score_threshold]
    return confident if len(confident) else faces


def _images(astronaut: np.ndarray) -> list[np.ndarray]:
    images = [astronaut]
    images += [cv2.imread(str(p)) for p in sorted(P04_FIXTURE.glob("*/*.jpg"))[:12]]
    # Several faces in one frame, and a frame whose size is not a multiple of 32.
    images.append(np.hstack([images[1], images[2]]))
    images.append(cv2.resize(images[3], (301, 227)))
    return images


def test_matches_opencv_on_real_images(pipeline: VisionPipeline, astronaut: np.ndarray) -> None:
    compared = 0
    for image in _images(astronaut):
        ours = pipeline.detector.infer(image)
        ref = _opencv_faces(image, pipeline.detector)
        assert len(ours) == len(ref)
        for row in ref:
            best = max(ours, key=lambda f: _iou(f.box, row[:4]))
            assert _iou(best.box, row[:4]) >= 0.9
            assert np.abs(best.landmarks - row[4:14].reshape(5, 2)).max() <= 2.0
            assert best.score == pytest.approx(float(row[14]), abs=0.02)
            compared += 1
    assert compared >= 14


def test_no_face_gives_empty_tuple(pipeline: VisionPipeline) -> None:
    blank = np.full((240, 320, 3), 127, np.uint8)
    assert pipeline.detector.infer(blank) == ()


def test_large_frames_are_resized_and_coordinates_scaled_back(
    pipeline: VisionPipeline, astronaut: np.ndarray
) -> None:
    small = pipeline.detector.infer(astronaut)[0]
    big = cv2.resize(astronaut, (1536, 1536))
    face = pipeline.detector.infer(big)[0]
    # The runs see the face at different sizes (640/1536·3 = 1.25× the 512 run): allow 7 % of its width.
    tol = 0.07 * small.box[2]
    assert np.allclose(np.array(face.box) / 3.0, small.box, atol=tol)
    assert np.abs(face.landmarks / 3.0 - small.landmarks).max() < tol


def test_faces_sorted_largest_first_and_capped(pipeline: VisionPipeline) -> None:
    a = cv2.imread(str(sorted(P04_FIXTURE.glob("*/*+0+0.jpg"))[0]))
    canvas = np.zeros((288, 576, 3), np.uint8)
    canvas[:, :384] = a
    canvas[:144, 384:] = cv2.resize(a, (192, 144))
    faces = pipeline.detector.infer(canvas)
    assert len(faces) == 2
    assert faces[0].area > faces[1].area


def test_rejects_wrong_shape(pipeline: VisionPipeline) -> None:
    with pytest.raises(ValueError):
        pipeline.detector.infer(np.zeros((10, 10), np.uint8))


@pytest.fixture(scope="module")
def model_file(model_cache: Path) -> Path:
    return prepare_model(DETECTOR, cache_dir=model_cache)


def _faint(image: np.ndarray) -> np.ndarray:
    """A low-contrast, blurred copy: the face is still there but scores lower."""
    faint = cv2.GaussianBlur(image, (0, 0), 4.0).astype(np.float32) * 0.25 + 100.0
    return faint.astype(np.uint8)


def _fixture_images() -> list[np.ndarray]:
    return [cv2.imread(str(p)) for p in sorted(P04_FIXTURE.glob("*/*.jpg"))[:8]]


def _frames() -> list[np.ndarray]:
    images = _fixture_images()
    frames = [*images, *(_faint(im) for im in images)]
    frames.append(np.hstack([images[0], _faint(images[7])]))  # a clear and a faint face together
    return frames


def test_two_pass_equals_primary_else_fallback(model_file: Path) -> None:
    two_pass = YuNetDetector(model_file, score_threshold=0.85, fallback_threshold=0.25, threads=1)
    primary = YuNetDetector(model_file, score_threshold=0.85, threads=1)
    fallback = YuNetDetector(model_file, score_threshold=0.25, threads=1)
    used_fallback = used_primary = 0
    for frame in _frames():
        got = two_pass.infer(frame)
        first = primary.infer(frame)
        expected = first if first else fallback.infer(frame)
        used_primary += bool(first)
        used_fallback += bool(not first and expected)
        assert [f.box for f in got] == [f.box for f in expected]
        assert [f.score for f in got] == [f.score for f in expected]
    # The fixture frames exercise both branches.
    assert used_primary >= 3 and used_fallback >= 1


def test_fallback_does_not_add_faint_faces_next_to_a_confident_one(model_file: Path) -> None:
    images = _fixture_images()
    frame = np.hstack([images[0], _faint(images[7])])
    low = YuNetDetector(model_file, score_threshold=0.25, threads=1).infer(frame)
    detector = YuNetDetector(model_file, score_threshold=0.85, fallback_threshold=0.25, threads=1)
    two_pass = detector.infer(frame)
    assert len(low) > len(two_pass) >= 1
    assert all(f.score >= 0.85 for f in two_pass)


def test_fallback_above_primary_is_refused(model_file: Path) -> None:
    with pytest.raises(ValueError, match="fallback_threshold"):
        YuNetDetector(model_file, score_threshold=0.5, fallback_threshold=0.6)
    # In Settings a fallback above the score threshold means one pass at the score threshold.
    assert Settings(detector_score_threshold=0.5, detector_fallback_threshold=0.6).detector_fallback == 0.5
    assert Settings(detector_score_threshold=0.9, detector_fallback_threshold=0.6).detector_fallback == 0.6


def test_shipped_operating_point_finds_few_faces_in_face_free_images(pipeline: VisionPipeline) -> None:
    # tests/fixtures/face_free: 26 images with no face (README there). bench/detector.py measures the
    # rate over crops and degradations; here the whole images at the shipped Settings: one (handwriting
    # that looks like a face) is allowed.
    paths = sorted(FACE_FREE.glob("*.jpg"))
    assert len(paths) >= 20
    hits = [p.name for p in paths if pipeline.detector.infer(cv2.imread(str(p)))]
    assert len(hits) <= 1, hits


# -- issue 19: the consensus pass for hard views --------------------------------------------------

PROFILES = FIXTURES / "pointing04_profiles"
# Profile fixtures and the degradation under which only the extra views find them (README there).
HARD_VIEWS = {
    "person01191+60+90.jpg": "grey_tight",
    "person07101-60-90.jpg": "grey_tight",
    "person08113-60+90.jpg": "low_res",
}


def _hard_frames() -> list[tuple[str, np.ndarray, tuple[float, float, float]]]:
    """``(name, degraded frame, (centre x, centre y, size) of the head in it)`` per profile fixture."""
    out = []
    with (PROFILES / "manifest.csv").open(newline="") as fh:
        for row in csv.DictReader(fh):
            image = cv2.imread(str(PROFILES / row["path"]))
            w, h = float(row["face_width"]), float(row["face_height"])
            cx, cy = float(row["face_center_x"]), float(row["face_center_y"])
            condition = HARD_VIEWS[Path(row["path"]).name]
            frame = DEGRADATIONS[condition](
                image, np.random.default_rng(0), box=(cx - w / 2, cy - h / 2, w, h)
            )
            if condition == "low_res":
                head = (cx / LOW_RES_FACTOR, cy / LOW_RES_FACTOR, max(w, h) / LOW_RES_FACTOR)
            else:  # the tight crop puts the head's square in the middle of the frame
                head = (frame.shape[1] / 2, frame.shape[0] / 2, TIGHT_CROP_SIDE * TIGHT_CROP_UPSCALE)
            out.append((Path(row["path"]).name, frame, head))
    return out


def _on_head(face: Detection, head: tuple[float, float, float]) -> bool:
    x, y, w, h = face.box
    cx, cy, size = head
    return bool(np.hypot(x + w / 2 - cx, y + h / 2 - cy) <= size / 2 and 0.5 <= max(w, h) / size <= 2)


def _shipped(model_file: Path, **overrides: object) -> YuNetDetector:
    settings = Settings()
    options: dict[str, object] = {
        "score_threshold": settings.detector_score_threshold,
        "fallback_threshold": settings.detector_fallback,
        "extra_views": settings.detector_extra_views,
        "threads": 1,
        **overrides,
    }
    return YuNetDetector(model_file, **options)  # type: ignore[arg-type]


def test_extra_views_find_profiles_the_plain_pass_misses(model_file: Path) -> None:
    assert Settings().detector_extra_views, "the shipped default runs the consensus pass"
    plain = _shipped(model_file, extra_views=())
    views = _shipped(model_file)
    frames = _hard_frames()
    assert len(frames) == len(HARD_VIEWS)
    for name, frame, head in frames:
        assert not plain.infer(frame), name
        found = views.infer(frame)
        assert len(found) == 1 and _on_head(found[0], head), (name, found)
        # The consensus score is the mean over the plain frame and every view, at least the fallback.
        assert views.fallback_threshold <= found[0].score < 1.0


def test_extra_views_add_no_detection_in_face_free_images(model_file: Path) -> None:
    plain = _shipped(model_file, extra_views=())
    views = _shipped(model_file)
    for path in sorted(FACE_FREE.glob("*.jpg")):
        image = cv2.imread(str(path))
        assert len(views.infer(image)) == len(plain.infer(image)), path.name


def test_extra_views_leave_frames_with_a_face_unchanged(model_file: Path) -> None:
    # The pass runs only where the plain frame shows nothing at the fallback: elsewhere, same output.
    plain = _shipped(model_file, extra_views=())
    views = _shipped(model_file)
    for frame in _frames():
        first = plain.infer(frame)
        if first:
            assert [f.box for f in views.infer(frame)] == [f.box for f in first]


def test_consensus_pass_stops_early_only_when_nothing_can_pass(model_file: Path) -> None:
    # infer() skips the remaining views once no face can reach the mean; the result must be what the
    # consensus over every view gives.
    detector = _shipped(model_file)
    frames = [frame for _, frame, _ in _hard_frames()] + [
        cv2.imread(str(p)) for p in sorted(FACE_FREE.glob("*.jpg"))
    ]
    frames += [_faint(im) for im in _fixture_images()]
    for frame in frames:
        plain = detector.view_faces(frame, None, floor=VIEW_FLOOR)
        if any(f.score >= detector.fallback_threshold for f in plain):
            continue
        views = [plain, *(detector.view_faces(frame, v, floor=VIEW_FLOOR) for v in detector.extra_views)]
        full = consensus(views, threshold=detector.fallback_threshold)
        assert [f.box for f in detector.infer(frame)] == [f.box for f in sorted(full, key=lambda f: -f.area)]


@pytest.mark.parametrize("view", VIEWS)
def test_each_view_maps_faces_back_to_frame_pixels(model_file: Path, view: View) -> None:
    detector = _shipped(model_file, extra_views=())
    image = cv2.imread(str(sorted(P04_FIXTURE.glob("*/*+0+0.jpg"))[0]))
    plain = detector.view_faces(image, None, floor=0.5)
    seen = detector.view_faces(image, view, floor=0.5)
    assert len(plain) == len(seen) == 1
    assert _iou(plain[0].box, np.array(seen[0].box)) >= 0.8
    # Same landmark order as the plain frame (mirroring swaps the eyes and mouth corners back).
    assert np.abs(plain[0].landmarks - seen[0].landmarks).max() <= 0.1 * plain[0].box[2]


def _det(x: float, score: float) -> Detection:
    return Detection(box=(x, 10.0, 50.0, 60.0), landmarks=np.zeros((5, 2), np.float32), score=score)


def test_consensus_averages_over_views_and_drops_one_view_hits() -> None:
    face = [_det(100, 0.5), _det(102, 0.8), _det(99, 0.6)]  # one face, seen in all three views
    texture = _det(300, 0.9)  # strong, but in one view only
    kept = consensus([[face[0]], [face[1], texture], [face[2]]], threshold=0.55)
    assert len(kept) == 1
    assert kept[0].score == pytest.approx((0.5 + 0.8 + 0.6) / 3)
    # The three candidates are one face with one mean: NMS keeps one, the earliest view's box on a tie.
    assert kept[0].box == face[0].box
    # A face missing from a view counts 0 there.
    assert consensus([[face[0]], [face[1]], []], threshold=0.55) == ()
    assert consensus([], threshold=0.5) == ()


def test_unknown_extra_view_is_refused(model_file: Path) -> None:
    with pytest.raises(ValueError, match="extra_views"):
        YuNetDetector(model_file, score_threshold=0.5, extra_views=("sideways",))  # type: ignore[arg-type]
