"""HeadPoseEstimator: sign conventions, calibration, robustness, speed (and Pointing'04 signs if present)."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from common.pose import Pose
from service.vision.models import DETECTOR, shipped_path
from service.vision.pipeline import VisionPipeline
from service.vision.pose import (
    CALIBRATION_ASSET,
    POINTING04_CALIBRATION,
    UNCALIBRATED,
    HeadPoseEstimator,
    PoseCalibration,
    ProfileCalibration,
    ProfileFeatures,
    compose_rotation,
    decompose_rotation,
    line_of_sight_rotation,
    load_calibration,
    profile_features,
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


# -- the profile fit past the PnP saturation ----------------------------------------------------


def test_shipped_asset_is_the_default_and_round_trips() -> None:
    assert load_calibration(CALIBRATION_ASSET) == POINTING04_CALIBRATION
    assert POINTING04_CALIBRATION.profile is not None
    assert PoseCalibration.from_json(POINTING04_CALIBRATION.to_json()) == POINTING04_CALIBRATION
    assert HeadPoseEstimator().calibration == POINTING04_CALIBRATION


def test_load_calibration_refuses_other_json(tmp_path: Path) -> None:
    path = tmp_path / "x.json"
    path.write_text('{"yaw_raw": [0, 1]}')
    with pytest.raises(ValueError, match="not a pose calibration"):
        load_calibration(path)


def _features(abs_raw_yaw: float) -> ProfileFeatures:
    return ProfileFeatures(
        abs_raw_yaw=abs_raw_yaw, eye_width=0.5, mouth_width=0.4, nose_offset=0.2, residual=0.1
    )


# score = |raw yaw|; knots stretch 50 -> 70 and 60 -> 90.
_PROFILE = ProfileCalibration(
    weights=(1.0, 0.0, 0.0, 0.0, 0.0, 0.0), score_knots=(0.0, 50.0, 60.0), yaw_knots=(0.0, 70.0, 90.0)
)


def test_profile_blend_keeps_small_yaws_and_takes_over_past_the_blend_range() -> None:
    # max(calibrated, profile) below 40 -> the calibrated PnP yaw alone.
    assert _PROFILE.blend(20.0, _features(20.0)) == pytest.approx(20.0)
    # Both past 60 -> the profile estimate alone.
    assert _PROFILE.blend(62.0, _features(55.0)) == pytest.approx(80.0)
    # In between, a mix: weight (max(45, 63) - 40) / 20 = 1 -> 63; (max(30, 42) - 40) / 20 = 0.1.
    assert _PROFILE.blend(30.0, _features(30.0)) == pytest.approx(0.9 * 30.0 + 0.1 * 42.0)


def test_profile_applies_odd_symmetrically_and_only_with_features() -> None:
    cal = PoseCalibration(profile=_PROFILE)
    raw = Pose(yaw=55.0, pitch=4.0, roll=-2.0)
    mirrored = Pose(yaw=-55.0, pitch=4.0, roll=2.0)
    assert cal.apply(raw, _features(55.0)).yaw == pytest.approx(80.0)
    assert cal.apply(mirrored, _features(55.0)).yaw == pytest.approx(-80.0)
    assert cal.apply(raw).yaw == pytest.approx(55.0)  # no features: the knots alone (identity here)


def test_shipped_profile_is_monotone_in_its_score() -> None:
    profile = POINTING04_CALIBRATION.profile
    assert profile is not None
    scores = np.linspace(profile.score_knots[0] - 10, profile.score_knots[-1] + 10, 200)
    yaws = np.interp(scores, profile.score_knots, profile.yaw_knots)
    assert np.all(np.diff(yaws) >= 0) and yaws[0] == 0.0 and yaws[-1] == 90.0


@pytest.mark.parametrize(
    "kwargs",
    [
        {"weights": (1.0, 0.0), "score_knots": (0.0, 1.0), "yaw_knots": (0.0, 90.0)},
        {"weights": (1.0,) * 6, "score_knots": (0.0, 2.0, 1.0), "yaw_knots": (0.0, 45.0, 90.0)},
        {
            "weights": (1.0,) * 6,
            "score_knots": (0.0, 1.0),
            "yaw_knots": (0.0, 90.0),
            "blend_deg": (60.0, 40.0),
        },
        {"weights": (float("nan"),) * 6, "score_knots": (0.0, 1.0), "yaw_knots": (0.0, 90.0)},
    ],
)
def test_profile_rejects_bad_parameters(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        ProfileCalibration(**kwargs)  # type: ignore[arg-type]


def test_profile_features_ignore_size_and_roll(estimator: HeadPoseEstimator) -> None:
    points = _project(estimator, Pose(50.0, 0.0, 0.0))
    fit = estimator.fit(points, SIZE)
    assert fit is not None
    base = profile_features(points, fit)
    centre = points.mean(axis=0)
    angle = np.radians(15.0)
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    moved = (points - centre) @ rotation.T * 1.7 + centre
    other = profile_features(moved, fit)
    assert base is not None and other is not None
    assert other.eye_width == pytest.approx(base.eye_width, rel=1e-9)
    assert other.mouth_width == pytest.approx(base.mouth_width, rel=1e-9)
    assert other.nose_offset == pytest.approx(base.nose_offset, rel=1e-9)


def test_profile_features_refuse_collapsed_landmarks(estimator: HeadPoseEstimator) -> None:
    points = _project(estimator, Pose(10.0, 0.0, 0.0))
    fit = estimator.fit(points, SIZE)
    assert fit is not None
    flat = points.copy()
    flat[:, 1] = flat[0, 1]  # eyes, nose and mouth on one line: no eye-to-mouth axis
    flat[3:] = flat[:2]
    assert profile_features(flat, fit) is None


def test_mirrored_profile_landmarks_negate_yaw_exactly(estimator: HeadPoseEstimator) -> None:
    points = _project(estimator, Pose(70.0, 0.0, 0.0)) + np.random.default_rng(1).normal(0, 0.5, (5, 2))
    pose = estimator.infer(points, SIZE)
    assert pose.yaw > 45.0
    assert estimator.infer(_mirror(points, SIZE[0]), SIZE).yaw == pytest.approx(-pose.yaw, abs=1e-6)


@pytest.mark.dataset
def test_pointing04_profiles_read_larger_than_60_degrees(
    estimator: HeadPoseEstimator, pipeline: VisionPipeline
) -> None:
    # Issue 9's "pose past ±52°" on held-out series 2 (tilt 0 here, to keep it short; bench/pose.py has
    # the full table): mean |yaw| at true |yaw| 90 is well above that at 60.
    root = _pointing04()
    with (root / "manifest.csv").open(newline="") as fh:
        rows = [
            r
            for r in csv.DictReader(fh)
            if r["series"] == "2"
            and r["tilt_deg"] in ("-15", "0", "15")
            and abs(int(r["pan_deg"])) in (60, 90)
        ]
    estimates: dict[int, list[float]] = {60: [], 90: []}
    for row in rows:
        image = cv2.imread(str(root / row["path"]))
        faces = pipeline.detector.infer(image)
        if faces:
            yaw = estimator.infer(faces[0].landmarks, (image.shape[1], image.shape[0])).yaw
            estimates[abs(int(row["pan_deg"]))].append(abs(yaw))
    assert min(len(v) for v in estimates.values()) >= 80
    assert np.mean(estimates[90]) >= np.mean(estimates[60]) + 12.0
