"""ViewSynthesizer and the packaged mesh: identity at Δ = 0, direction, detectability, refusals, shapes."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from bench.build_mesh_asset import build_mesh_from_obj
from common.pose import Pose
from service.vision.mesh import load_face_mesh
from service.vision.models import DETECTOR, shipped_path
from service.vision.synthesis import SynthesizedView, ViewSynthesizer

REPO = Path(__file__).resolve().parents[3]


def _yunet_file() -> Path:
    # The detector runs through OpenCV here, so these tests do not depend on our own YuNet wrapper.
    return shipped_path(DETECTOR)


@pytest.fixture(scope="module")
def yunet() -> cv2.FaceDetectorYN:
    return cv2.FaceDetectorYN.create(str(_yunet_file()), "", (320, 320))


def _faces(detector: cv2.FaceDetectorYN, image: np.ndarray) -> np.ndarray:
    detector.setInputSize((image.shape[1], image.shape[0]))
    faces = detector.detect(image)[1]
    return np.zeros((0, 15), np.float32) if faces is None else faces


@pytest.fixture(scope="module")
def astronaut() -> np.ndarray:
    from skimage import data

    return cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)


@pytest.fixture(scope="module")
def face(yunet: cv2.FaceDetectorYN, astronaut: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(box, landmarks) of the astronaut's face."""
    faces = _faces(yunet, astronaut)
    assert len(faces), "YuNet found no face in astronaut()"
    best = faces[int(np.argmax(faces[:, 2] * faces[:, 3]))]
    return best[:4].astype(np.float64), best[4:14].reshape(5, 2).astype(np.float64)


@pytest.fixture(scope="module")
def synthesizer() -> ViewSynthesizer:
    return ViewSynthesizer()


@pytest.fixture(scope="module")
def views(
    synthesizer: ViewSynthesizer, astronaut: np.ndarray, face: tuple[np.ndarray, np.ndarray]
) -> dict[float, SynthesizedView]:
    deltas = (-15.0, 0.0, 15.0)
    return dict(zip(deltas, synthesizer.render_many(astronaut, face[1], deltas), strict=True))


def _nose_offset(landmarks: np.ndarray) -> float:
    return float(landmarks[2, 0] - (landmarks[0, 0] + landmarks[1, 0]) / 2)


# -- the mesh asset ---------------------------------------------------------------------------


def test_mesh_asset_loads_with_its_invariants() -> None:
    mesh = load_face_mesh()
    assert mesh.vertices.shape == (468, 3) and mesh.vertices.dtype == np.float32
    assert mesh.triangles.shape == (898, 3)
    assert np.array_equal(mesh.symmetry[mesh.symmetry], np.arange(468))
    mirrored = mesh.vertices[mesh.symmetry] * np.array([-1.0, 1.0, 1.0])
    assert np.allclose(mirrored, mesh.vertices, atol=1e-3)
    points = mesh.landmarks_3d
    assert points.shape == (5, 3)
    assert points[0, 0] < 0 < points[1, 0], "YuNet order: the image-left eye first"
    assert points[3, 0] < 0 < points[4, 0]
    assert points[2, 2] < points[0, 2], "the nose is nearer the camera than the eyes"
    assert len(mesh.boundary) == 36


def test_mesh_asset_rebuilds_from_the_obj(tmp_path: Path) -> None:
    base = Path(os.environ.get("ACTIVEFACE_DATASETS", REPO.parent / "shared" / "datasets"))
    obj = base / "face_models" / "mediapipe_canonical" / "canonical_face_model.obj"
    if not obj.is_file():
        pytest.skip(f"MediaPipe canonical mesh not found at {obj} (set ACTIVEFACE_DATASETS)")
    rebuilt = build_mesh_from_obj(obj)
    shipped = load_face_mesh()
    for name in ("vertices", "triangles", "landmark_weights", "landmark_offsets", "symmetry", "boundary"):
        assert np.array_equal(getattr(rebuilt, name), getattr(shipped, name)), name


# -- rendering --------------------------------------------------------------------------------


def test_outputs_have_the_input_shape_and_types(
    views: dict[float, SynthesizedView], astronaut: np.ndarray
) -> None:
    for delta, view in views.items():
        assert view.ok, view.reason
        assert view.reason is None
        assert view.image.shape == astronaut.shape and view.image.dtype == np.uint8
        assert view.landmarks.shape == (5, 2) and view.landmarks.dtype == np.float32
        assert np.all(np.isfinite(view.landmarks))
        assert isinstance(view.source_pose, Pose)
        assert view.yaw_delta == delta and view.pitch_delta == 0.0
    assert views[0.0].image is not astronaut


def test_zero_delta_reproduces_the_face(
    views: dict[float, SynthesizedView], astronaut: np.ndarray, face: tuple[np.ndarray, np.ndarray]
) -> None:
    x, y, w, h = (round(float(v)) for v in face[0])
    original = astronaut[y : y + h, x : x + w].astype(np.float64)
    rendered = views[0.0].image[y : y + h, x : x + w].astype(np.float64)
    psnr = 10 * np.log10(255.0**2 / max(float(np.mean((original - rendered) ** 2)), 1e-12))
    assert psnr >= 25.0
    assert np.allclose(views[0.0].landmarks, face[1], atol=0.25 * np.linalg.norm(face[1][1] - face[1][0]))


def test_positive_delta_moves_the_nose_to_the_image_right(views: dict[float, SynthesizedView]) -> None:
    minus, zero, plus = (_nose_offset(views[d].landmarks) for d in (-15.0, 0.0, 15.0))
    assert minus < zero - 2 < plus - 4


def test_rotated_views_still_contain_the_face(
    yunet: cv2.FaceDetectorYN, views: dict[float, SynthesizedView], face: tuple[np.ndarray, np.ndarray]
) -> None:
    eye_distance = float(np.linalg.norm(face[1][1] - face[1][0]))
    detected: dict[float, np.ndarray] = {}
    for delta in (-15.0, 15.0):
        view = views[delta]
        faces = _faces(yunet, view.image)
        assert len(faces), f"no face detected at Δ={delta}"
        errors = [np.linalg.norm(f[4:14].reshape(5, 2) - view.landmarks, axis=1).mean() for f in faces]
        best = int(np.argmin(errors))
        assert errors[best] < 0.3 * eye_distance, (
            f"detected landmarks far from the rendered ones at Δ={delta}"
        )
        detected[delta] = faces[best, 4:14].reshape(5, 2)
    # The detector sees the turn too: its nose sits further right at +15 than at -15. (On Pointing'04,
    # YuNet + HeadPoseEstimator measure synthesized ±15° views as turned by 13-18°; bench/synthesis.py.)
    assert _nose_offset(detected[15.0]) > _nose_offset(detected[-15.0]) + 2


def test_pixels_far_from_the_face_are_untouched(
    views: dict[float, SynthesizedView], astronaut: np.ndarray, face: tuple[np.ndarray, np.ndarray]
) -> None:
    x, y, w, h = face[0]
    far = np.ones(astronaut.shape[:2], bool)
    far[max(0, int(y - 1.5 * h)) : int(y + 2.5 * h), max(0, int(x - 1.5 * w)) : int(x + 2.5 * w)] = False
    assert far.any()
    for view in views.values():
        assert np.array_equal(view.image[far], astronaut[far])


def test_render_matches_render_many(
    synthesizer: ViewSynthesizer,
    views: dict[float, SynthesizedView],
    astronaut: np.ndarray,
    face: tuple[np.ndarray, np.ndarray],
) -> None:
    single = synthesizer.render(astronaut, face[1], 15.0)
    assert np.array_equal(single.image, views[15.0].image)
    assert np.array_equal(single.landmarks, views[15.0].landmarks)


def test_pitch_delta_moves_the_landmarks_vertically(
    synthesizer: ViewSynthesizer, astronaut: np.ndarray, face: tuple[np.ndarray, np.ndarray]
) -> None:
    up = synthesizer.render(astronaut, face[1], 0.0, pitch_delta_deg=15.0)
    down = synthesizer.render(astronaut, face[1], 0.0, pitch_delta_deg=-15.0)
    assert up.ok and down.ok

    # Looking up (pitch > 0) the nose tip, in front of the pivot, rises towards the eyes.
    def nose_below_eyes(view: SynthesizedView) -> float:
        return float(view.landmarks[2, 1] - (view.landmarks[0, 1] + view.landmarks[1, 1]) / 2)

    assert nose_below_eyes(up) < nose_below_eyes(down) - 3


def test_large_deltas_stay_finite_or_are_refused(
    synthesizer: ViewSynthesizer, astronaut: np.ndarray, face: tuple[np.ndarray, np.ndarray]
) -> None:
    for view in synthesizer.render_many(astronaut, face[1], [-60.0, 60.0, 120.0, float("nan")]):
        assert view.image.shape == astronaut.shape and view.image.dtype == np.uint8
        assert np.all(np.isfinite(view.landmarks))
        if not view.ok:
            assert view.reason and view.reason.startswith("cannot synthesize")
    refused = synthesizer.render(astronaut, face[1], 120.0)
    assert not refused.ok and "target yaw" in (refused.reason or "")


@pytest.mark.parametrize(
    "landmarks",
    [
        # A profile as YuNet reports one: both eyes bunched on one side, the nose far out.
        np.array([[250, 100], [258, 101], [300, 125], [248, 145], [255, 146]], float),
        np.full((5, 2), np.nan),
        np.zeros((5, 2)),
        np.array([[100, 200], [160, 200], [130, 170], [110, 140], [150, 140]], float),  # upside down
        np.array([[0, 0], [50, 0], [100, 0], [150, 0], [200, 0]], float),  # collinear
        np.array([[-900, -900], [-860, -900], [-880, -880], [-895, -860], [-865, -860]], float),  # off frame
        np.array([[200, 100], [202, 100], [201, 101], [200, 102], [202, 102]], float),  # 2 px face
        np.zeros((3, 2)),
    ],
)
def test_profile_and_degenerate_landmarks_never_raise(
    synthesizer: ViewSynthesizer, astronaut: np.ndarray, landmarks: np.ndarray
) -> None:
    for view in synthesizer.render_many(astronaut, landmarks, [-15.0, 15.0]):
        assert view.image.shape == astronaut.shape and view.image.dtype == np.uint8
        assert view.landmarks.shape == (5, 2) and np.all(np.isfinite(view.landmarks))
        assert all(np.isfinite([view.source_pose.yaw, view.source_pose.pitch, view.source_pose.roll]))
        if not view.ok:
            assert view.reason and view.reason.startswith("cannot synthesize")
            assert np.array_equal(view.image, astronaut)


def test_profile_source_is_refused(synthesizer: ViewSynthesizer, astronaut: np.ndarray) -> None:
    # Landmarks of a head turned ~80° (projected from the mesh itself), so the fit is exact.
    estimator = synthesizer.pose_estimator
    h, w = astronaut.shape[:2]
    from service.vision.pose import compose_rotation

    translation = np.array([0.0, 0.0, 80.0])
    cam = estimator.model_points @ compose_rotation(Pose(80.0, 0.0, 0.0)).T + translation
    k = estimator.camera_matrix((w, h))
    points = np.stack(
        [k[0, 0] * cam[:, 0] / cam[:, 2] + k[0, 2], k[1, 1] * cam[:, 1] / cam[:, 2] + k[1, 2]], 1
    )
    view = synthesizer.render(astronaut, points, -15.0)
    assert not view.ok
    assert view.reason is not None and "too extreme" in view.reason
    assert view.source_pose.yaw > 75


def test_rejects_images_that_are_not_bgr_uint8(
    synthesizer: ViewSynthesizer, face: tuple[np.ndarray, np.ndarray]
) -> None:
    with pytest.raises(ValueError):
        synthesizer.render(np.zeros((64, 64), np.uint8), face[1], 15.0)
    with pytest.raises(ValueError):
        synthesizer.render(np.zeros((64, 64, 3), np.float32), face[1], 15.0)
