"""Head pose from the 5 YuNet landmarks: PnP against a generic 3D face, then a fitted yaw calibration.

Signs follow :mod:`service.vision.types`: yaw > 0 when the nose points to the image's right, pitch > 0
looking up, roll > 0 for a clockwise in-image tilt. Angles are measured relative to the *line of sight*
to the head, not the optical axis, so a frontal face near the image border still reads yaw ≈ 0 when it
looks straight at the camera (at 640 px and f ≈ w the border is ~27° off-axis).

The 5 model points come from the packaged MediaPipe mesh (:mod:`service.vision.mesh`; YuNet's nose
point is modelled 1.5 cm behind the tip, which makes raw PnP nearly unbiased up to ±45°). A plain
5-point PnP still saturates near ±52-60° for labelled pans beyond ±60° (the far eye is hidden and YuNet
places it on the visible edge), so :class:`PoseCalibration` maps the raw angles through monotone
piecewise-linear knots, and past ~45° blends in :class:`ProfileCalibration`: a score from landmark
geometry that keeps growing after PnP has saturated (the eye and mouth widths across the face shrink
towards a profile, the PnP residual grows), mapped to |yaw| by monotone knots. Both are fitted on
Pointing'04 series 1 by ``bench/pose.py --fit`` and shipped as ``assets/pose_calibration.json``.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from common.pose import Pose
from service.vision.mesh import FaceMesh, load_face_mesh

__all__ = [
    "CALIBRATION_ASSET",
    "POINTING04_CALIBRATION",
    "UNCALIBRATED",
    "HeadFit",
    "HeadPoseEstimator",
    "PoseCalibration",
    "ProfileCalibration",
    "ProfileFeatures",
    "compose_rotation",
    "decompose_rotation",
    "line_of_sight_rotation",
    "load_calibration",
    "profile_features",
]

logger = logging.getLogger(__name__)

_FRONTAL = Pose(yaw=0.0, pitch=0.0, roll=0.0)
# Landmark sets whose eyes are closer than this (px) carry no usable geometry.
_MIN_EYE_DISTANCE_PX = 2.0
_N_PROFILE_WEIGHTS = 6  # len(ProfileFeatures.vector())


@dataclass(frozen=True, slots=True)
class ProfileFeatures:
    """Landmark geometry that still changes past the yaw where 5-point PnP saturates.

    Widths are measured across the face (perpendicular to the eye-midpoint → mouth-midpoint axis) and
    divided by that axis' length, so they do not depend on the face's size or in-plane roll.
    """

    abs_raw_yaw: float  # |raw PnP yaw|, degrees
    eye_width: float  # eye-to-eye distance across the face / eye-to-mouth distance
    mouth_width: float  # mouth-corner distance across the face / eye-to-mouth distance
    nose_offset: float  # |nose tip - eye midpoint| across the face / eye-to-mouth distance
    residual: float  # PnP reprojection error / eye distance (HeadFit.residual)

    def vector(self) -> np.ndarray:
        """The regressors of :class:`ProfileCalibration`, in the order of its ``weights`` (1 = bias)."""
        return np.array(
            [self.abs_raw_yaw, self.eye_width, self.mouth_width, self.nose_offset, self.residual, 1.0]
        )


def profile_features(landmarks: np.ndarray, fit: HeadFit) -> ProfileFeatures | None:
    """The :class:`ProfileFeatures` of 5 YuNet landmarks and their PnP fit; None when degenerate."""
    points = np.asarray(landmarks, np.float64)
    eye_mid = (points[0] + points[1]) / 2.0
    mouth_mid = (points[3] + points[4]) / 2.0
    axis = mouth_mid - eye_mid
    height = float(np.linalg.norm(axis))
    if not np.isfinite(height) or height < _MIN_EYE_DISTANCE_PX:
        return None
    across = np.array([axis[1], -axis[0]]) / height
    return ProfileFeatures(
        abs_raw_yaw=abs(fit.raw_pose.yaw),
        eye_width=abs(float((points[1] - points[0]) @ across)) / height,
        mouth_width=abs(float((points[4] - points[3]) @ across)) / height,
        nose_offset=abs(float((points[2] - eye_mid) @ across)) / height,
        residual=fit.residual,
    )


@dataclass(frozen=True, slots=True)
class ProfileCalibration:
    """|yaw| from :class:`ProfileFeatures` where PnP saturates, blended in above ``blend_deg[0]``.

    ``score = weights · ProfileFeatures.vector()`` (a least-squares fit of |yaw| on series 1 faces with
    |yaw| ≥ 45), then monotone knots ``score_knots → yaw_knots`` (the
    median score per labelled |yaw|), clamped at the ends. The calibrated PnP |yaw| ``p`` and this
    estimate ``g`` are mixed with weight ``clip((max(p, g) - lo) / (hi - lo), 0, 1)`` on ``g``: below
    ``lo`` the PnP calibration alone decides (it is the more accurate there), above ``hi`` the profile
    estimate alone.
    """

    weights: tuple[float, ...]
    score_knots: tuple[float, ...]
    yaw_knots: tuple[float, ...]
    blend_deg: tuple[float, float] = (40.0, 60.0)

    def __post_init__(self) -> None:
        if len(self.weights) != _N_PROFILE_WEIGHTS or not all(np.isfinite(self.weights)):
            raise ValueError(f"profile weights need {_N_PROFILE_WEIGHTS} finite values")
        if len(self.score_knots) != len(self.yaw_knots) or len(self.score_knots) < 2:
            raise ValueError("profile knots need matching tuples of length >= 2")
        if np.any(np.diff(self.score_knots) <= 0) or np.any(np.diff(self.yaw_knots) < 0):
            raise ValueError("profile knots must be increasing (the map is monotone)")
        if not 0.0 <= self.blend_deg[0] < self.blend_deg[1] <= 90.0:
            raise ValueError("blend_deg must be 0 <= lo < hi <= 90")

    def abs_yaw(self, features: ProfileFeatures) -> float:
        score = float(np.dot(self.weights, features.vector()))
        return float(np.interp(score, self.score_knots, self.yaw_knots))

    def blend(self, calibrated_abs_yaw: float, features: ProfileFeatures) -> float:
        profile = self.abs_yaw(features)
        lo, hi = self.blend_deg
        weight = float(np.clip((max(calibrated_abs_yaw, profile) - lo) / (hi - lo), 0.0, 1.0))
        return (1.0 - weight) * calibrated_abs_yaw + weight * profile


@dataclass(frozen=True, slots=True)
class PoseCalibration:
    """Monotone piecewise-linear maps from raw PnP angles to calibrated angles (degrees).

    ``yaw_raw``/``yaw_deg`` are knots on ``|yaw|`` (the map is applied odd-symmetrically, so a mirrored
    face gets exactly the opposite yaw); ``pitch_raw``/``pitch_deg`` are signed knots. Beyond the end
    knots the value is clamped to the last calibrated angle.

    Example::

        calibration = PoseCalibration(yaw_raw=(0.0, 50.0), yaw_deg=(0.0, 60.0))
        calibration.apply(Pose(yaw=-25.0, pitch=0.0, roll=3.0))  # Pose(yaw=-30.0, pitch=0.0, roll=3.0)
    """

    yaw_raw: tuple[float, ...] = (0.0, 90.0)
    yaw_deg: tuple[float, ...] = (0.0, 90.0)
    pitch_raw: tuple[float, ...] = (-90.0, 90.0)
    pitch_deg: tuple[float, ...] = (-90.0, 90.0)
    profile: ProfileCalibration | None = field(default=None, compare=True)

    def __post_init__(self) -> None:
        for raw, deg in ((self.yaw_raw, self.yaw_deg), (self.pitch_raw, self.pitch_deg)):
            if len(raw) != len(deg) or len(raw) < 2:
                raise ValueError("calibration knots need matching raw/calibrated tuples of length >= 2")
            if np.any(np.diff(raw) <= 0) or np.any(np.diff(deg) < 0):
                raise ValueError("calibration knots must be increasing (the map is monotone)")
        if self.yaw_raw[0] != 0.0 or self.yaw_deg[0] != 0.0:
            raise ValueError("the yaw map is odd-symmetric: its first knot must be (0, 0)")

    def yaw(self, raw_yaw: float) -> float:
        return float(np.sign(raw_yaw) * np.interp(abs(raw_yaw), self.yaw_raw, self.yaw_deg))

    def pitch(self, raw_pitch: float) -> float:
        return float(np.interp(raw_pitch, self.pitch_raw, self.pitch_deg))

    def apply(self, raw: Pose, features: ProfileFeatures | None = None) -> Pose:
        """Calibrated pose; with ``features`` (and a ``profile``) |yaw| past ~45° uses the profile fit."""
        yaw = self.yaw(raw.yaw)
        if self.profile is not None and features is not None:
            yaw = float(np.sign(raw.yaw)) * self.profile.blend(abs(yaw), features)
        return Pose(yaw=yaw, pitch=self.pitch(raw.pitch), roll=raw.roll)

    def to_json(self) -> dict[str, object]:
        out: dict[str, object] = {
            "yaw_raw": list(self.yaw_raw),
            "yaw_deg": list(self.yaw_deg),
            "pitch_raw": list(self.pitch_raw),
            "pitch_deg": list(self.pitch_deg),
        }
        if self.profile is not None:
            out["profile"] = {
                "weights": list(self.profile.weights),
                "score_knots": list(self.profile.score_knots),
                "yaw_knots": list(self.profile.yaw_knots),
                "blend_deg": list(self.profile.blend_deg),
            }
        return out

    @classmethod
    def from_json(cls, data: dict[str, object]) -> PoseCalibration:
        def floats(value: object) -> tuple[float, ...]:
            if not isinstance(value, list):
                raise ValueError(f"expected a list of numbers, got {value!r}")
            return tuple(float(v) for v in value)

        profile = data.get("profile")
        parsed = None
        if profile is not None:
            if not isinstance(profile, dict):
                raise ValueError("profile must be an object")
            weights = floats(profile["weights"])
            blend = floats(profile.get("blend_deg", [40.0, 60.0]))
            if len(blend) != 2:
                raise ValueError("profile needs 2 blend_deg values")
            parsed = ProfileCalibration(
                weights=weights,
                score_knots=floats(profile["score_knots"]),
                yaw_knots=floats(profile["yaw_knots"]),
                blend_deg=(blend[0], blend[1]),
            )
        return cls(
            yaw_raw=floats(data["yaw_raw"]),
            yaw_deg=floats(data["yaw_deg"]),
            pitch_raw=floats(data["pitch_raw"]),
            pitch_deg=floats(data["pitch_deg"]),
            profile=parsed,
        )


UNCALIBRATED = PoseCalibration()

#: The shipped calibration; ``bench/pose.py --fit --write`` rewrites it (fit on Pointing'04 series 1).
CALIBRATION_ASSET = Path(__file__).resolve().parent / "assets" / "pose_calibration.json"


def load_calibration(path: Path = CALIBRATION_ASSET) -> PoseCalibration:
    """Read a calibration written by ``bench/pose.py --fit --write`` (keys as in :meth:`to_json`)."""
    data = json.loads(path.read_text(encoding="utf-8"))
    if not isinstance(data, dict) or "calibration" not in data:
        raise ValueError(f"{path} is not a pose calibration file")
    return PoseCalibration.from_json(data["calibration"])


# Fitted by `python bench/pose.py --fit --write` on Pointing'04 *series 1* only (series 2 is held out
# for the reported error), with the service's own detector on the shipped model; the asset records
# how (see its "fit" entry) and docs/results/vision.md has the tables. Yaw knots: one per labelled
# pan, (median |raw yaw|, |label|), +pan and -pan pooled so the map is odd. Pitch: raw pitch is
# compressed ~3x and noisy, so it only gets a least-squares gain through 0, clamped at ±60°.
POINTING04_CALIBRATION = load_calibration()


def _rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def compose_rotation(pose: Pose) -> np.ndarray:
    """Model→camera rotation of a head with ``pose`` (OpenCV camera axes, model frame of the mesh).

    ``R = Ry(-yaw) · Rx(-pitch) · Rz(roll)``: the minus signs turn OpenCV's right-handed rotations
    (about y pointing down, x pointing right) into the sign convention of :mod:`service.vision.types`.
    """
    rotation: np.ndarray = (
        _rot_y(np.radians(-pose.yaw)) @ _rot_x(np.radians(-pose.pitch)) @ _rot_z(np.radians(pose.roll))
    )
    return rotation


def decompose_rotation(rotation: np.ndarray) -> Pose:
    """Inverse of :func:`compose_rotation`."""
    r = np.asarray(rotation, np.float64)
    minus_pitch = np.arcsin(np.clip(-r[1, 2], -1.0, 1.0))
    minus_yaw = np.arctan2(r[0, 2], r[2, 2])
    roll = np.arctan2(r[1, 0], r[1, 1])
    return Pose(
        yaw=float(np.degrees(-minus_yaw)), pitch=float(np.degrees(-minus_pitch)), roll=float(np.degrees(roll))
    )


def line_of_sight_rotation(translation: np.ndarray) -> np.ndarray:
    """Rotation taking the optical axis onto the ray from the camera to ``translation``."""
    t = np.asarray(translation, np.float64)
    azimuth = np.arctan2(t[0], t[2])
    elevation = np.arcsin(np.clip(t[1] / max(float(np.linalg.norm(t)), 1e-12), -1.0, 1.0))
    rotation: np.ndarray = _rot_y(azimuth) @ _rot_x(-elevation)
    return rotation


@dataclass(frozen=True, slots=True, eq=False)
class HeadFit:
    """A rigid (optionally anisotropically scaled) placement of the 3D face that explains 5 landmarks.

    ``camera_point = rotation @ (scale * model_point) + translation``; pixels are
    ``camera_matrix @ camera_point`` divided by depth. ``raw_pose`` is the rotation relative to the line
    of sight, uncalibrated; ``residual`` the RMS reprojection error over the landmarks divided by the
    eye distance (a fit worse than ~0.2 does not describe a face).
    """

    rotation: np.ndarray
    translation: np.ndarray
    camera_matrix: np.ndarray
    scale: np.ndarray
    raw_pose: Pose
    residual: float

    def project(
        self, model_points: np.ndarray, rotation: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) and depths (N,) of model points, at this fit or with another ``rotation``."""
        r = self.rotation if rotation is None else rotation
        cam = (np.asarray(model_points, np.float64) * self.scale) @ r.T + self.translation
        depth = cam[:, 2]
        safe = np.where(np.abs(depth) < 1e-9, 1e-9, depth)
        k = self.camera_matrix
        uv = np.stack([k[0, 0] * cam[:, 0] / safe + k[0, 2], k[1, 1] * cam[:, 1] / safe + k[1, 2]], axis=1)
        return uv, depth


@dataclass(frozen=True, slots=True)
class _ScaleFitConfig:
    # Gauss-Newton on (log sx, log sy) with a Gaussian prior: 5 landmarks barely constrain face shape,
    # so the prior keeps a noisy point from turning the face into a caricature.
    prior_sigma: float = 0.08
    # Expected landmark noise as a fraction of the eye distance; sets how much data beats the prior.
    landmark_noise: float = 0.05
    max_log_scale: float = 0.2
    rounds: int = 3


class HeadPoseEstimator:
    """Estimate yaw/pitch/roll of a face from its 5 YuNet landmarks.

    Example::

        estimator = HeadPoseEstimator()
        pose = estimator.infer(detection.landmarks, (width, height))
        if pose.yaw > 20: ...  # the nose points towards the image's right

    Parameters: ``mesh`` provides the 5 model points (default: the packaged MediaPipe mesh);
    ``focal_scale`` sets the assumed focal length as a multiple of the image width (robot webcams are
    50-65° wide, i.e. 0.8-1.1); ``calibration`` maps raw PnP angles (default: fitted on Pointing'04).
    Degenerate landmarks (non-finite, coincident eyes, failed PnP) give a frontal ``Pose(0, 0, 0)``,
    never an exception.
    """

    def __init__(
        self,
        *,
        mesh: FaceMesh | None = None,
        focal_scale: float = 1.0,
        calibration: PoseCalibration = POINTING04_CALIBRATION,
    ) -> None:
        if not focal_scale > 0:
            raise ValueError("focal_scale must be positive")
        face = mesh if mesh is not None else load_face_mesh()
        self._model_points = face.landmarks_3d
        self._focal_scale = float(focal_scale)
        self._calibration = calibration
        self._scale_fit = _ScaleFitConfig()

    @property
    def name(self) -> str:
        return "pnp5-calibrated"

    @property
    def calibration(self) -> PoseCalibration:
        return self._calibration

    @property
    def model_points(self) -> np.ndarray:
        """The 5 model points (5, 3) in the mesh frame, YuNet order."""
        return self._model_points.copy()

    def camera_matrix(self, image_size: tuple[int, int]) -> np.ndarray:
        """Pinhole intrinsics for an image of ``(width, height)``: f = focal_scale·width, centred.

        The principal point is the centre of the pixel grid, ((w - 1) / 2, (h - 1) / 2), so mirroring
        landmarks as x → w - 1 - x mirrors the pose exactly.
        """
        w, h = image_size
        f = self._focal_scale * float(w)
        return np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])

    def infer(self, landmarks: np.ndarray, image_size: tuple[int, int]) -> Pose:
        """Calibrated head pose; frontal ``Pose(0, 0, 0)`` when the landmarks are degenerate."""
        fit = self.fit(landmarks, image_size)
        if fit is None:
            return _FRONTAL
        return self._calibration.apply(fit.raw_pose, profile_features(landmarks, fit))

    def fit(
        self, landmarks: np.ndarray, image_size: tuple[int, int], *, fit_scale: bool = False
    ) -> HeadFit | None:
        """Place the 3D face to explain ``landmarks``; ``None`` when they are degenerate.

        With ``fit_scale`` the model's width and height are also fitted (within ±20 %, pulled towards
        1): view synthesis wants the mesh to hug the face, pose reporting does not need it.
        """
        points = np.asarray(landmarks, np.float64)
        if points.shape != (5, 2) or not np.all(np.isfinite(points)):
            return None
        if np.linalg.norm(points[1] - points[0]) < _MIN_EYE_DISTANCE_PX:
            return None
        w, h = image_size
        if w <= 0 or h <= 0:
            return None
        k = self.camera_matrix((int(w), int(h)))
        scale = np.ones(3)
        solved = self._solve_pnp(self._model_points, points, k)
        if solved is None:
            return None
        rotation, translation = solved
        if fit_scale:
            for _ in range(self._scale_fit.rounds):
                scale = self._fit_scale(points, k, rotation, translation)
                solved = self._solve_pnp(self._model_points * scale, points, k)
                if solved is None:
                    return None
                rotation, translation = solved
        if translation[2] <= 0:
            return None
        raw_pose = decompose_rotation(line_of_sight_rotation(translation).T @ rotation)
        fit = HeadFit(
            rotation=rotation,
            translation=translation,
            camera_matrix=k,
            scale=scale,
            raw_pose=raw_pose,
            residual=0.0,  # filled in below, once the fit can project
        )
        projected, _ = fit.project(self._model_points)
        eye_distance = float(np.linalg.norm(points[1] - points[0]))
        residual = float(np.sqrt(np.mean(np.sum((projected - points) ** 2, axis=1)))) / eye_distance
        if not (np.isfinite(residual) and all(np.isfinite([raw_pose.yaw, raw_pose.pitch, raw_pose.roll]))):
            return None
        return replace(fit, residual=residual)

    @staticmethod
    def _solve_pnp(
        model: np.ndarray, points: np.ndarray, k: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray] | None:
        # SQPnP is globally optimal for the (nearly planar) 5-point set, needs no initial guess and
        # takes ~60 µs; the iterative solver with a frontal guess gave the same yaw on Pointing'04.
        try:
            ok, rvec, tvec = cv2.solvePnP(model, points, k, None, flags=cv2.SOLVEPNP_SQPNP)
        except cv2.error as exc:
            logger.debug("solvePnP failed: %s", exc)
            return None
        if not ok or not np.all(np.isfinite(rvec)) or not np.all(np.isfinite(tvec)):
            return None
        rotation, _ = cv2.Rodrigues(rvec)
        return rotation, tvec.reshape(3)

    def _fit_scale(
        self, points: np.ndarray, k: np.ndarray, rotation: np.ndarray, translation: np.ndarray
    ) -> np.ndarray:
        """Gauss-Newton for the model's (x, y) scale with the pose held fixed."""
        cfg = self._scale_fit
        log_s = np.zeros(2)
        f = np.array([k[0, 0], k[1, 1]])
        centre = k[:2, 2]
        model = self._model_points
        for _ in range(5):
            s = np.array([np.exp(log_s[0]), np.exp(log_s[1]), 1.0])
            cam = (model * s) @ rotation.T + translation
            z = cam[:, 2:3]
            uv = f * cam[:, :2] / z + centre
            # d cam / d log s_j = rotation[:, j] * model[:, j] * s_j
            jac = np.empty((5, 2, 2))
            for j in range(2):
                dcam = np.outer(model[:, j] * s[j], rotation[:, j])
                jac[:, :, j] = f * (dcam[:, :2] * z - cam[:, :2] * dcam[:, 2:3]) / z**2
            residual = (uv - points).reshape(-1)
            jm = jac.reshape(10, 2)
            # Cost |r|² + (noise_px / prior_sigma)² |log s|²: residuals in px against a prior in log-scale.
            noise_px = cfg.landmark_noise * float(np.linalg.norm(points[1] - points[0]))
            weight = (noise_px / cfg.prior_sigma) ** 2
            lhs = jm.T @ jm + weight * np.eye(2)
            rhs = jm.T @ residual + weight * log_s
            step = np.linalg.solve(lhs, rhs)
            log_s = np.clip(log_s - step, -cfg.max_log_scale, cfg.max_log_scale)
            if np.max(np.abs(step)) < 1e-4:
                break
        return np.array([np.exp(log_s[0]), np.exp(log_s[1]), 1.0])
