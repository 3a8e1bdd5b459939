"""Head pose from the 5 YuNet landmarks: PnP against a generic 3D face, then a fitted yaw calibration.

Signs follow :mod:`service.vision.types`: yaw > 0 when the nose points to the image's right, pitch > 0
looking up, roll > 0 for a clockwise in-image tilt. Angles are measured relative to the *line of sight*
to the head, not the optical axis, so a frontal face near the image border still reads yaw ≈ 0 when it
looks straight at the camera (at 640 px and f ≈ w the border is ~27° off-axis).

The 5 model points come from the packaged MediaPipe mesh (:mod:`service.vision.mesh`; YuNet's nose
point is modelled 1.5 cm behind the tip, which makes raw PnP nearly unbiased up to ±45°). A plain
5-point PnP still saturates near ±55-60° for labelled pans beyond ±60° (the far eye is hidden and YuNet
places it on the visible edge), so :class:`PoseCalibration` maps the raw angles through monotone
piecewise-linear knots fitted on Pointing'04 (see ``bench/pose.py``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import cv2
import numpy as np

from common.pose import Pose
from service.vision.mesh import FaceMesh, load_face_mesh

__all__ = [
    "POINTING04_CALIBRATION",
    "UNCALIBRATED",
    "HeadFit",
    "HeadPoseEstimator",
    "PoseCalibration",
    "compose_rotation",
    "decompose_rotation",
    "line_of_sight_rotation",
]

logger = logging.getLogger(__name__)

_FRONTAL = Pose(yaw=0.0, pitch=0.0, roll=0.0)
# Landmark sets whose eyes are closer than this (px) carry no usable geometry.
_MIN_EYE_DISTANCE_PX = 2.0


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

    def apply(self, raw: Pose) -> Pose:
        return Pose(yaw=self.yaw(raw.yaw), pitch=self.pitch(raw.pitch), roll=raw.roll)


UNCALIBRATED = PoseCalibration()

# Fitted by `python bench/pose.py --fit` on Pointing'04 *series 1* only (series 2 is held out for the
# reported error), with YuNet landmarks from the shipped int8bq model and labels made signed by the
# manifest's `nose_points_to` column. Yaw (tilt -30..+30): one knot per labelled pan, (median |raw yaw|,
# |label|), +pan and -pan pooled so the map is odd; per-label means come out nearly unbiased. Raw PnP
# is already close to the labels up to 45° and saturates beyond (53/58/60° for 60/75/90°), which is
# what the last knots undo; on series 2 the mean abs error is 9.4° (raw 11.7°) over all pans, 8.1°
# (raw 7.0°) within ±60°: the stretch beyond 45° also stretches the noise there. Pitch (|pan| <= 45,
# tilt -60..+60): raw pitch is compressed ~3x and noisy, so it only gets a least-squares gain through 0
# (2.06), clamped at ±60° (20.9° vs 23.9° raw); inverting per-label medians would amplify the noise
# several-fold around frontal.
POINTING04_CALIBRATION = PoseCalibration(
    yaw_raw=(0.0, 12.1, 27.2, 43.0, 53.4, 58.3, 60.3),
    yaw_deg=(0.0, 15.0, 30.0, 45.0, 60.0, 75.0, 90.0),
    pitch_raw=(-29.1, 29.1),
    pitch_deg=(-60.0, 60.0),
)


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
        return self._calibration.apply(fit.raw_pose)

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
