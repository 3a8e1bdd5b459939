"""HeadPoseEstimator: sign conventions, calibration, robustness, speed (and Pointing'04 signs if present)."""

from __future__ import annotations

import csv
import os
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.pose import Pose
from service.vision.models import DETECTOR, shipped_path
from service.vision.pose import (
    POINTING04_CALIBRATION,
    UNCALIBRATED,
    HeadPoseEstimator,
    PoseCalibration,
    compose_rotation,
    decompose_rotation,
    line_of_sight_rotation,
)

REPO = Path(__file__).resolve().parents[3]
SIZE = (640, 480)


def _yunet_file() -> Path:
    # The detector runs through OpenCV here, so these tests do not depend on our own YuNet wrapper.
    return shipped_path(DETECTOR)


def _detect(detector: cv2.FaceDetectorYN, image: np.ndarray) -> np.ndarray:
    detector.setInputSize((image.shape[1], image.shape[0]))
    faces = detector.detect(image)[1]
    assert faces is not None and len(faces), "YuNet found no face"
    return faces[int(np.argmax(faces[:, 2] * faces[:, 3])), 4:14].reshape(5, 2).astype(np.float64)


@pytest.fixture(scope="module")
def estimator() -> HeadPoseEstimator:
    return HeadPoseEstimator()


@pytest.fixture(scope="module")
def yunet() -> cv2.FaceDetectorYN:
    return cv2.FaceDetectorYN.create(str(_yunet_file()), "", (320, 320))


@pytest.fixture(scope="module")
def astronaut() -> np.ndarray:
    from skimage import data

    return cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)


def _project(
    estimator: HeadPoseEstimator, pose: Pose, *, depth: float = 60.0, offset: float = 0.0
) -> np.ndarray:
    """The 5 model points of a head at ``pose`` (relative to the line of sight), in pixels."""
    translation = np.array([offset, 0.0, depth])
    rotation = line_of_sight_rotation(translation) @ compose_rotation(pose)
    k = estimator.camera_matrix(SIZE)
    cam = estimator.model_points @ rotation.T + translation
    return np.stack(
        [k[0, 0] * cam[:, 0] / cam[:, 2] + k[0, 2], k[1, 1] * cam[:, 1] / cam[:, 2] + k[1, 2]], axis=1
    )


def _mirror(landmarks: np.ndarray, width: int) -> np.ndarray:
    """Landmarks of the horizontally flipped image, in YuNet order (image-left eye first)."""
    flipped = landmarks.copy()
    flipped[:, 0] = width - 1 - flipped[:, 0]
    return flipped[[1, 0, 2, 4, 3]]


@pytest.mark.parametrize(
    "pose", [Pose(0.0, 0.0, 0.0), Pose(30.0, 0.0, 0.0), Pose(-40.0, 10.0, 5.0), Pose(15.0, -20.0, -10.0)]
)
def test_rotation_round_trip(pose: Pose) -> None:
    back = decompose_rotation(compose_rotation(pose))
    assert (back.yaw, back.pitch, back.roll) == pytest.approx((pose.yaw, pose.pitch, pose.roll), abs=1e-9)


def test_positive_yaw_moves_the_nose_to_the_image_right(estimator: HeadPoseEstimator) -> None:
    # types.py: yaw > 0 when the nose points towards the image's right.
    frontal = _project(estimator, Pose(0.0, 0.0, 0.0))
    turned = _project(estimator, Pose(30.0, 0.0, 0.0))
    nose_offset = lambda p: p[2, 0] - (p[0, 0] + p[1, 0]) / 2  # noqa: E731
    assert nose_offset(turned) > nose_offset(frontal) + 5


@pytest.mark.parametrize(
    "pose", [Pose(0.0, 0.0, 0.0), Pose(25.0, 0.0, 0.0), Pose(-35.0, 10.0, 0.0), Pose(10.0, -15.0, 12.0)]
)
@pytest.mark.parametrize("offset", [0.0, 25.0])
def test_raw_pnp_recovers_exact_poses(estimator: HeadPoseEstimator, pose: Pose, offset: float) -> None:
    # With noise-free points the uncalibrated fit is exact, also off the optical axis (offset cm
    # sideways): angles are relative to the line of sight.
    raw = HeadPoseEstimator(calibration=UNCALIBRATED).infer(_project(estimator, pose, offset=offset), SIZE)
    assert (raw.yaw, raw.pitch, raw.roll) == pytest.approx((pose.yaw, pose.pitch, pose.roll), abs=0.5)


def test_calibration_is_odd_and_monotone() -> None:
    cal = POINTING04_CALIBRATION
    raws = np.linspace(-80, 80, 161)
    yaws = np.array([cal.yaw(r) for r in raws])
    assert np.all(np.diff(yaws) >= 0)
    assert np.allclose(yaws, -yaws[::-1])
    assert cal.yaw(0.0) == 0.0
    assert cal.yaw(200.0) == 90.0  # clamped at the last knot


def test_calibration_rejects_bad_knots() -> None:
    with pytest.raises(ValueError):
        PoseCalibration(yaw_raw=(0.0, 20.0, 10.0), yaw_deg=(0.0, 30.0, 40.0))
    with pytest.raises(ValueError):
        PoseCalibration(yaw_raw=(5.0, 20.0), yaw_deg=(0.0, 30.0))


def test_flipping_landmarks_negates_yaw_exactly(estimator: HeadPoseEstimator) -> None:
    points = _project(estimator, Pose(22.0, 5.0, 3.0)) + np.random.default_rng(0).normal(0, 1.0, (5, 2))
    pose = estimator.infer(points, SIZE)
    mirrored = estimator.infer(_mirror(points, SIZE[0]), SIZE)
    assert mirrored.yaw == pytest.approx(-pose.yaw, abs=1e-6)
    assert mirrored.roll == pytest.approx(-pose.roll, abs=1e-6)
    assert mirrored.pitch == pytest.approx(pose.pitch, abs=1e-6)


def test_flipping_the_image_flips_the_sign_of_yaw(
    estimator: HeadPoseEstimator, yunet: cv2.FaceDetectorYN, astronaut: np.ndarray
) -> None:
    from service.vision.synthesis import ViewSynthesizer

    h, w = astronaut.shape[:2]
    pose = estimator.infer(_detect(yunet, astronaut), (w, h))
    flipped = estimator.infer(_detect(yunet, cv2.flip(astronaut, 1)), (w, h))
    # The astronaut looks nearly at the camera and YuNet is not exactly mirror-symmetric, so here the
    # flipped yaw is only close to the opposite.
    assert abs(pose.yaw) < 25 and abs(pose.yaw + flipped.yaw) < 10
    # Clearly turned versions of the same real face (rendered ±30°) flip sign under a mirror.
    synthesizer = ViewSynthesizer(pose_estimator=estimator)
    for view in synthesizer.render_many(astronaut, _detect(yunet, astronaut), [-30.0, 30.0]):
        yaw = estimator.infer(_detect(yunet, view.image), (w, h)).yaw
        mirrored = estimator.infer(_detect(yunet, cv2.flip(view.image, 1)), (w, h)).yaw
        assert np.sign(yaw) == np.sign(view.yaw_delta) and abs(yaw) > 8
        assert np.sign(mirrored) == -np.sign(yaw)
        # Approximately opposite: YuNet's landmarks on a mirrored image are not exact mirrors.
        assert abs(yaw + mirrored) < 0.5 * max(abs(yaw), abs(mirrored))


@pytest.mark.parametrize(
    "landmarks",
    [
        np.full((5, 2), np.nan),
        np.zeros((5, 2)),
        np.full((5, 2), 100.0),
        np.array([[100, 100], [100.5, 100], [300, 100], [100, 100], [101, 100]], float),
        np.array([[0, 0], [50, 0], [100, 0], [150, 0], [200, 0]], float),  # collinear
        np.array([[100, 200], [160, 200], [130, 170], [110, 140], [150, 140]], float),  # upside down
        np.full((5, 2), 1e12),
        np.zeros((4, 2)),
        np.array([[1, 2, 3]], float),
    ],
)
def test_degenerate_landmarks_give_a_finite_pose(estimator: HeadPoseEstimator, landmarks: np.ndarray) -> None:
    pose = estimator.infer(landmarks, SIZE)
    assert isinstance(pose, Pose)
    assert all(np.isfinite([pose.yaw, pose.pitch, pose.roll]))


def test_degenerate_image_size_gives_a_finite_pose(estimator: HeadPoseEstimator) -> None:
    points = _project(estimator, Pose(10.0, 0.0, 0.0))
    assert estimator.infer(points, (0, 0)) == Pose(0.0, 0.0, 0.0)


def test_fit_reports_a_small_residual_for_a_real_face(
    estimator: HeadPoseEstimator, yunet: cv2.FaceDetectorYN, astronaut: np.ndarray
) -> None:
    h, w = astronaut.shape[:2]
    fit = estimator.fit(_detect(yunet, astronaut), (w, h), fit_scale=True)
    assert fit is not None
    assert fit.residual < 0.15
    assert np.all(np.abs(np.log(fit.scale)) <= 0.2 + 1e-9)


def test_infer_is_fast(estimator: HeadPoseEstimator) -> None:
    points = _project(estimator, Pose(20.0, 5.0, 0.0))
    for _ in range(20):
        estimator.infer(points, SIZE)
    runs = []
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(100):
            estimator.infer(points, SIZE)
        runs.append((time.perf_counter() - t) / 100)
    assert min(runs) < 1e-3


def _pointing04() -> Path:
    base = Path(os.environ.get("ACTIVEFACE_DATASETS", REPO.parent / "shared" / "datasets"))
    root = base / "pointing04"
    if not (root / "manifest.csv").is_file():
        pytest.skip(f"Pointing'04 not found at {root} (set ACTIVEFACE_DATASETS)")
    return root


@pytest.mark.dataset
def test_pointing04_yaw_signs_follow_nose_points_to(
    estimator: HeadPoseEstimator, yunet: cv2.FaceDetectorYN
) -> None:
    root = _pointing04()
    with (root / "manifest.csv").open(newline="") as fh:
        rows = [
            r
            for r in csv.DictReader(fh)
            if r["series"] == "2" and r["tilt_deg"] == "0" and abs(int(r["pan_deg"])) in (30, 45, 60)
        ]
    agree = total = 0
    for row in rows[::3]:
        image = cv2.imread(str(root / row["path"]))
        yunet.setInputSize((image.shape[1], image.shape[0]))
        faces = yunet.detect(image)[1]
        if faces is None or not len(faces):
            continue
        yaw = estimator.infer(faces[0, 4:14].reshape(5, 2), (image.shape[1], image.shape[0])).yaw
        expected = 1 if row["nose_points_to"] == "image_right" else -1
        agree += int(np.sign(yaw) == expected)
        total += 1
    assert total >= 20
    assert agree / total >= 0.95
