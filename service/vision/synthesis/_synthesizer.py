"""The view synthesizer: fit once per frame, then render any number of yaw/pitch changes."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from common.pose import Pose
from service.vision.mesh import FaceMesh, load_face_mesh
from service.vision.pose import (
    HeadPoseEstimator,
    compose_rotation,
    decompose_rotation,
    line_of_sight_rotation,
)
from service.vision.synthesis._proxy import HeadProxy
from service.vision.synthesis._raster import rasterize, region_grid, vertex_facing
from service.vision.synthesis._texture import SourceView, TextureSampler, zbuffer_visibility
from service.vision.synthesis._warp import blend_displacement, inpaint_holes, remap_region

__all__ = ["SynthesizedView", "ViewSynthesizer"]

logger = logging.getLogger(__name__)

#: Bump whenever a change alters the pixels rendered for the same input: galleries holding synthetic
#: samples record :attr:`ViewSynthesizer.fingerprint`, and their views must be rendered again.
RENDERER_VERSION = 1

_FALLBACK_POSE = Pose(yaw=0.0, pitch=0.0, roll=0.0)
_REGION_MARGIN = 0.08  # of the head's extent, around the union of source and target head outlines
_PROXY_COARSENING = 4  # the ellipsoid's displacement is smooth: evaluate it on a 4x coarser grid


@dataclass(frozen=True, slots=True, eq=False)
class SynthesizedView:
    """One synthesized view.

    ``image`` has the input's shape (uint8 BGR); ``landmarks`` (5, 2) float32 are where the 5 landmarks
    of the rendered face are (YuNet order). When ``ok`` is false, ``image`` is a copy of the input,
    ``landmarks`` the input landmarks (zeros if those were not finite) and ``reason`` says why
    (``"cannot synthesize: ..."``). ``source_pose`` is the calibrated pose of the input face;
    ``yaw_delta``/``pitch_delta`` the change that was asked for (degrees, :mod:`service.vision.types`
    signs).
    """

    image: np.ndarray
    landmarks: np.ndarray
    ok: bool
    reason: str | None
    source_pose: Pose
    yaw_delta: float
    pitch_delta: float


class ViewSynthesizer:
    """Render a face rotated by Δ yaw (and optionally pitch) from a single frame and its 5 landmarks.

    Example::

        synthesizer = ViewSynthesizer()
        left, right = synthesizer.render_many(frame, detection.landmarks, [-15.0, 15.0])
        if right.ok:
            cv2.imwrite("right.png", right.image)  # the nose has moved towards the image's right

    Parameters:
        mesh: the 3D face (default: the packaged MediaPipe canonical mesh).
        pose_estimator: fits the mesh and reports ``source_pose`` (default: a calibrated
            :class:`HeadPoseEstimator` on the same mesh).
        max_source_yaw: inputs whose calibrated |yaw| is at least this are refused (near-profile
            landmarks do not pin the mesh down, and half the face has no texture).
        max_target_yaw: a view whose |source yaw + Δ| exceeds this is refused.
        max_residual: a fit whose RMS landmark error exceeds this fraction of the eye distance is
            refused (the landmarks do not look like a face).
        work_size: maps are computed on a grid at most this many pixels across the head region and
            upsampled; the texture itself is always sampled from the full-resolution frame.
        symmetry: fill surface the z-buffer hid in the source with its mirror image (soft symmetry,
            weighted by how well the mirror was seen) before inpainting the rest. Off by default: on
            Pointing'04 contact sheets (turned faces rendered ±15°) a generic mesh puts the mirrored
            features (eye corner, brow, nasolabial shadow) a few pixels off and under other light, which
            reads as a streak, while inpainting those small holes reads as a soft contour.

    Δ is a rigid turn of the fitted head about its vertical axis through the pivot ~10 cm behind the
    nose, in the line-of-sight frame, so the geometric yaw of the fit changes by exactly Δ; the
    calibrated yaw the pose estimator reports changes by about Δ up to ±45° (its knots are near 1:1
    there) and more beyond.
    """

    def __init__(
        self,
        mesh: FaceMesh | None = None,
        *,
        pose_estimator: HeadPoseEstimator | None = None,
        max_source_yaw: float = 75.0,
        max_target_yaw: float = 90.0,
        max_residual: float = 0.25,
        work_size: int = 160,
        symmetry: bool = False,
    ) -> None:
        if work_size < 32:
            raise ValueError("work_size must be at least 32")
        if not 0 < max_source_yaw <= 90 or not 0 < max_target_yaw <= 180:
            raise ValueError("max_source_yaw must be in (0, 90] and max_target_yaw in (0, 180]")
        self._mesh = mesh if mesh is not None else load_face_mesh()
        self._estimator = pose_estimator if pose_estimator is not None else HeadPoseEstimator(mesh=self._mesh)
        self._vertices = self._mesh.vertices.astype(np.float64)
        self._triangles = self._mesh.triangles.astype(np.int64)
        self._landmarks_3d = self._mesh.landmarks_3d
        self._proxy = HeadProxy()
        self._proxy_points = self._proxy.surface_points()
        self._sampler = TextureSampler(self._mesh)
        self._max_source_yaw = float(max_source_yaw)
        self._max_target_yaw = float(max_target_yaw)
        self._max_residual = float(max_residual)
        self._work_size = int(work_size)
        self._symmetry = bool(symmetry)

    @property
    def name(self) -> str:
        return "mesh-warp-mediapipe468"

    @property
    def fingerprint(self) -> str:
        """Identifies what this renderer draws: name, version and the options that change pixels.

        The source-yaw limit is left out: it only decides which faces are refused, not how views look.
        """
        return f"{self.name}-r{RENDERER_VERSION}-w{self._work_size}" + ("-sym" if self._symmetry else "")

    @property
    def mesh(self) -> FaceMesh:
        return self._mesh

    @property
    def pose_estimator(self) -> HeadPoseEstimator:
        return self._estimator

    def render(
        self, image: np.ndarray, landmarks: np.ndarray, yaw_delta_deg: float, pitch_delta_deg: float = 0.0
    ) -> SynthesizedView:
        """One view with the observed yaw changed by ``yaw_delta_deg`` (> 0: nose towards image right)."""
        return self.render_many(image, landmarks, [yaw_delta_deg], pitch_delta_deg)[0]

    def render_many(
        self,
        image: np.ndarray,
        landmarks: np.ndarray,
        deltas: Sequence[float],
        pitch_delta_deg: float = 0.0,
    ) -> list[SynthesizedView]:
        """Views for several yaw deltas (all with ``pitch_delta_deg``), sharing the fit and texture
        analysis of the frame. Raises ``ValueError`` only for an image that is not (H, W, 3) uint8;
        bad landmarks or poses come back as ``ok=False`` views."""
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"expected an (H, W, 3) uint8 BGR image, got {image.dtype} {image.shape}")
        points = np.asarray(landmarks, np.float64)
        source, pose, reason = self._analyse(image, points)
        pitch_delta = float(pitch_delta_deg)
        views = []
        for delta in deltas:
            yaw_delta = float(delta)
            if source is None:
                views.append(_refusal(image, points, pose, yaw_delta, pitch_delta, reason))
                continue
            view, why = self._render_checked(image, source, yaw_delta, pitch_delta)
            views.append(
                view
                if view is not None
                else _refusal(image, points, source.pose, yaw_delta, pitch_delta, why)
            )
        return views

    # -- steps ---------------------------------------------------------------------------------

    def _analyse(self, image: np.ndarray, points: np.ndarray) -> tuple[SourceView | None, Pose, str]:
        """Fit the mesh to the frame and measure what the source camera saw of it.

        Returns the source (``None`` if it cannot be rendered from), its calibrated pose (frontal when
        there is no fit) and the reason for a refusal.
        """
        h, w = image.shape[:2]
        fit = self._estimator.fit(points, (w, h), fit_scale=True)
        if fit is None:
            return None, _FALLBACK_POSE, "cannot synthesize: landmarks are degenerate"
        pose = self._estimator.calibration.apply(fit.raw_pose)
        if fit.residual > self._max_residual:
            why = f"cannot synthesize: 3D fit does not match the landmarks (residual {fit.residual:.2f})"
            return None, pose, why
        if abs(pose.yaw) >= self._max_source_yaw:
            return None, pose, f"cannot synthesize: source yaw too extreme ({pose.yaw:+.0f}°)"
        uv, depth = fit.project(self._vertices)
        if np.any(depth <= 0) or not np.all(np.isfinite(uv)):
            return None, pose, "cannot synthesize: the fitted face is behind the camera"
        camera_vertices = (self._vertices * fit.scale) @ fit.rotation.T + fit.translation
        los = line_of_sight_rotation(fit.translation)
        source = SourceView(
            fit=fit,
            pose=pose,
            geometric=decompose_rotation(los.T @ fit.rotation),
            line_of_sight=los,
            uv=uv,
            camera_vertices=camera_vertices,
            visible=zbuffer_visibility(uv, depth, self._triangles, (w, h)),
            facing=vertex_facing(camera_vertices, self._triangles),
        )
        return source, pose, ""

    def _render_checked(
        self, image: np.ndarray, source: SourceView, yaw_delta: float, pitch_delta: float
    ) -> tuple[SynthesizedView | None, str]:
        if not (np.isfinite(yaw_delta) and np.isfinite(pitch_delta)):
            return None, "cannot synthesize: non-finite delta"
        target_yaw = source.pose.yaw + yaw_delta
        if abs(target_yaw) > self._max_target_yaw:
            return (
                None,
                f"cannot synthesize: target yaw {target_yaw:+.0f}° beyond ±{self._max_target_yaw:.0f}°",
            )
        try:
            return self._render(image, source, yaw_delta, pitch_delta)
        except (cv2.error, ValueError, np.linalg.LinAlgError) as exc:
            # Geometry can still degenerate in ways the checks do not foresee; the contract is a
            # refusal, never an exception.
            logger.warning("view synthesis failed: %s", exc)
            return None, "cannot synthesize: rendering failed"

    def _render(
        self, image: np.ndarray, source: SourceView, yaw_delta: float, pitch_delta: float
    ) -> tuple[SynthesizedView | None, str]:
        h, w = image.shape[:2]
        g = source.geometric
        rotation = source.line_of_sight @ compose_rotation(
            Pose(yaw=g.yaw + yaw_delta, pitch=g.pitch + pitch_delta, roll=g.roll)
        )
        fit = source.fit
        uv, depth = fit.project(self._vertices, rotation)
        landmarks, landmark_depth = fit.project(self._landmarks_3d, rotation)
        proxy_src, _ = fit.project(self._proxy_points)
        proxy_tgt, proxy_depth = fit.project(self._proxy_points, rotation)
        if min(depth.min(), landmark_depth.min(), proxy_depth.min()) <= 0 or not np.all(np.isfinite(uv)):
            return None, "cannot synthesize: the rotated head reaches behind the camera"
        # Render only the head's region: the union of source and target outlines (ellipsoid included).
        grid = region_grid(
            np.concatenate([uv, source.uv, proxy_src, proxy_tgt]),
            (w, h),
            margin=_REGION_MARGIN,
            work_size=self._work_size,
        )
        if grid is None:
            return None, "cannot synthesize: the face is outside the image"

        ids = rasterize(grid.to_grid(uv), depth, self._triangles, (grid.grid_h, grid.grid_w))
        maps = self._sampler.maps(grid, ids, uv, source, rotation, symmetry=self._symmetry)
        proxy = cv2.resize(
            self._proxy.displacement(grid.coarser(_PROXY_COARSENING), fit, rotation),
            (grid.grid_w, grid.grid_h),
            interpolation=cv2.INTER_LINEAR,
        )
        region = remap_region(image, grid, blend_displacement(grid, maps.own, maps.inside, proxy))
        if maps.mirror_weight.max() > 0.02:
            mirrored = remap_region(image, grid, maps.mirror)
            alpha = grid.upsample(maps.mirror_weight)[:, :, None]
            region = (region * (1.0 - alpha) + mirrored * alpha + 0.5).astype(np.uint8)
        region = inpaint_holes(region, grid, maps.unknown)

        out = image.copy()
        out[grid.y0 : grid.y0 + grid.height, grid.x0 : grid.x0 + grid.width] = region
        view = SynthesizedView(
            image=out,
            landmarks=landmarks.astype(np.float32),
            ok=True,
            reason=None,
            source_pose=source.pose,
            yaw_delta=yaw_delta,
            pitch_delta=pitch_delta,
        )
        return view, ""


def _refusal(
    image: np.ndarray, points: np.ndarray, pose: Pose, yaw_delta: float, pitch_delta: float, reason: str
) -> SynthesizedView:
    landmarks = points if points.shape == (5, 2) and np.all(np.isfinite(points)) else np.zeros((5, 2))
    return SynthesizedView(
        image=image.copy(),
        landmarks=landmarks.astype(np.float32),
        ok=False,
        reason=reason,
        source_pose=pose,
        yaw_delta=yaw_delta,
        pitch_delta=pitch_delta,
    )
