"""Where each rendered pixel takes its texture from: the source view, its mirror image, or nobody."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from common.pose import Pose
from service.vision.mesh import FaceMesh
from service.vision.pose import HeadFit
from service.vision.synthesis._raster import (
    Grid,
    barycentric,
    front_facing,
    point_weights,
    rasterize,
    region_grid,
    vertex_facing,
)

__all__ = ["SourceView", "TextureMaps", "TextureSampler", "zbuffer_visibility"]

# Texture-quality ramps: smoothstep from the first value to the second (see TextureSampler.maps).
_OWN_STRETCH = (0.25, 0.5)  # source cosine / target cosine
_MIRROR_STRETCH = (0.5, 0.8)
_MIRROR_COSINE = (0.3, 0.5)  # the mirror vertex must have been seen squarely
_EDGE_ON_COSINE = (0.15, 0.35)  # source cosine below which a vertex was seen edge-on ...
_EDGE_ON_TURN = (0.1, 0.25)  # ... and the rise in cosine that exposes it in the target
_FAR_SIDE_YAW = (25.0, 45.0)  # source yaw over which the far half of the face stops being trusted
_FAR_SIDE_TURN = (0.05, 0.15)
_MIRROR_RINGS = 5  # mirror texture only from this many edge rings inside the mesh outline
_VISIBILITY_GRID = 100  # px across the face for the source z-buffer: enough to resolve the nose
_DEPTH_SLACK = 0.5  # cm: a neighbouring triangle on a curved surface is not an occluder


@dataclass(frozen=True, slots=True, eq=False)
class SourceView:
    """The input frame's fit and per-vertex texture facts, shared by every view rendered from it."""

    fit: HeadFit
    pose: Pose  # calibrated, reported as ``source_pose``
    geometric: Pose  # the fitted rotation relative to the line of sight, uncalibrated
    line_of_sight: np.ndarray  # (3, 3)
    uv: np.ndarray  # (N, 2) source pixel of every vertex
    camera_vertices: np.ndarray  # (N, 3)
    visible: np.ndarray  # (N,) 1 where the source z-buffer saw the vertex
    facing: np.ndarray  # (N,) cosine between outward normal and the direction to the camera


@dataclass(frozen=True, slots=True, eq=False)
class TextureMaps:
    """Per grid pixel; displacements (H, W, 2) are target→source pixel offsets."""

    own: np.ndarray
    mirror: np.ndarray
    mirror_weight: np.ndarray  # (H, W) share of the mirrored texture
    unknown: np.ndarray  # (H, W) 1 where neither the surface nor its mirror was seen well
    inside: np.ndarray  # (H, W) 1 on the rendered mesh


def zbuffer_visibility(
    uv: np.ndarray, depth: np.ndarray, triangles: np.ndarray, image_size: tuple[int, int]
) -> np.ndarray:
    """1.0 for vertices the camera sees, 0.0 for those hidden behind other parts of the face."""
    n = len(uv)
    grid = region_grid(uv, image_size, margin=0.05, work_size=_VISIBILITY_GRID)
    if grid is None:
        return np.ones(n)
    q = grid.to_grid(uv)
    ids = rasterize(q, depth, triangles, (grid.grid_h, grid.grid_w))
    col = np.clip(np.round(q[:, 0]).astype(np.int64), 0, grid.grid_w - 1)
    row = np.clip(np.round(q[:, 1]).astype(np.int64), 0, grid.grid_h - 1)
    hit = ids[row, col]
    # Depth of the triangle drawn at each vertex's pixel, evaluated at the vertex's own position.
    tri = triangles[np.maximum(hit, 0)]
    hit_depth = np.sum(point_weights(q, tri, q) * depth[tri], axis=1)
    occluded = (hit >= 0) & (hit_depth < depth - _DEPTH_SLACK)
    # A vertex no drawn triangle covers sits on the silhouette or in a back-facing patch; it is seen
    # only if one of its own triangles faces the camera.
    front = front_facing(uv, triangles)
    front_count = np.bincount(triangles.reshape(-1), weights=np.repeat(front, 3), minlength=n)
    uncovered_hidden = (hit < 0) & (front_count == 0)
    return np.asarray(~occluded & ~uncovered_hidden, np.float64)


class TextureSampler:
    """Decides, per rendered pixel, which source pixel shows it and how far to trust that.

    Example::

        sampler = TextureSampler(mesh)
        maps = sampler.maps(grid, ids, target_uv, source, rotation, symmetry=True)
    """

    def __init__(self, mesh: FaceMesh) -> None:
        self._triangles = mesh.triangles.astype(np.int64)
        self._symmetry = mesh.symmetry.astype(np.int64)
        self._lateral = mesh.vertices[:, 0].astype(np.float64)
        # The mesh's outer rings cover hair and ears: mirrored onto a cheek they make dark streaks.
        self._interior = _interior_weight(mesh, rings=_MIRROR_RINGS)

    def maps(
        self,
        grid: Grid,
        ids: np.ndarray,
        target_uv: np.ndarray,
        source: SourceView,
        rotation: np.ndarray,
        *,
        symmetry: bool,
    ) -> TextureMaps:
        """Maps for the target view (mesh at ``rotation``, rasterized into ``ids`` on ``grid``)."""
        own_quality, mirror_quality = self._vertex_quality(source, rotation)
        if not symmetry:
            mirror_quality = np.zeros_like(mirror_quality)
        flat, tri, weights = barycentric(grid.to_grid(target_uv), ids, self._triangles)
        # One gather and one interpolation for every per-vertex attribute.
        attributes = np.column_stack(
            [source.uv, source.uv[self._symmetry], own_quality, (1.0 - source.visible) * mirror_quality]
        )
        values = np.einsum("pk,pkd->pd", weights, attributes[tri])
        base = grid.frame_xy(flat)
        n_pix = grid.grid_h * grid.grid_w
        own = np.zeros((n_pix, 2), np.float32)
        mirror = np.zeros((n_pix, 2), np.float32)
        weight = np.zeros(n_pix, np.float32)
        unknown = np.zeros(n_pix, np.float32)
        inside = np.zeros(n_pix, np.float32)
        own[flat] = values[:, 0:2] - base
        mirror[flat] = values[:, 2:4] - base
        weight[flat] = values[:, 5]
        unknown[flat] = (1.0 - values[:, 4]) * (1.0 - values[:, 5])
        inside[flat] = 1.0
        shape = (grid.grid_h, grid.grid_w)
        inside_map = inside.reshape(shape)
        return TextureMaps(
            own=own.reshape(*shape, 2),
            mirror=mirror.reshape(*shape, 2),
            mirror_weight=cv2.GaussianBlur(weight.reshape(shape), (0, 0), 1.0) * inside_map,
            unknown=unknown.reshape(shape),
            inside=inside_map,
        )

    def _vertex_quality(self, source: SourceView, rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """How usable each vertex's own texture is in the target, and its mirror vertex's, in [0, 1].

        The source saw a vertex at cosine c_s, the target shows it at c_t, so its texels are stretched
        by c_t / c_s. Own texture counts as not seen where the z-buffer hid it, where the stretch is
        large, or where the source saw it nearly edge-on and the target turns it towards the camera:
        there a generic mesh's far cheek often overhangs onto hair or wall. At Δ = 0, c_t = c_s, so the
        source's own texture is always kept.
        """
        fit = source.fit
        relative = rotation @ fit.rotation.T
        target_cam = (source.camera_vertices - fit.translation) @ relative.T + fit.translation
        c_t = np.maximum(vertex_facing(target_cam, self._triangles), 0.05)
        c_s = np.maximum(source.facing, 0.0)
        turn = c_t - c_s
        edge_on = (1.0 - _smoothstep(c_s, *_EDGE_ON_COSINE)) * _smoothstep(turn, *_EDGE_ON_TURN)
        # Beyond ~30° of source yaw the far half of a generic mesh is unreliable as a whole: the real
        # nose and cheekbone hide more of it than the mesh predicts, so the mesh "sees" wall there.
        yaw = source.geometric.yaw
        far = np.clip((self._lateral * np.sign(yaw) - 0.5) / 2.0, 0.0, 1.0)
        far_unreliable = far * _smoothstep(abs(yaw), *_FAR_SIDE_YAW) * _smoothstep(turn, *_FAR_SIDE_TURN)
        own = (
            source.visible * _smoothstep(c_s / c_t, *_OWN_STRETCH) * (1.0 - edge_on) * (1.0 - far_unreliable)
        )
        # Soft symmetry, used only where the z-buffer hid the surface (the far side of the nose, the
        # cheek behind it) and only from well inside the mesh, where the mirror vertex was seen
        # squarely. Mirroring more (foreshortened cheeks, the outer rings) was tried on Pointing'04:
        # lighting differences and the hair under the outer rings made streaks inpainting avoids.
        sym = self._symmetry
        mirror = (
            source.visible[sym]
            * _smoothstep(c_s[sym] / c_t, *_MIRROR_STRETCH)
            * _smoothstep(c_s[sym], *_MIRROR_COSINE)
            * self._interior[sym]
        )
        return own, mirror


def _smoothstep(x: np.ndarray | float, lo: float, hi: float) -> np.ndarray:
    t = np.clip((np.asarray(x, np.float64) - lo) / (hi - lo), 0.0, 1.0)
    result: np.ndarray = t * t * (3.0 - 2.0 * t)
    return result


def _interior_weight(mesh: FaceMesh, rings: int) -> np.ndarray:
    """0 on the mesh outline rising to 1 ``rings`` edges inside it (graph distance from the outline)."""
    tri = mesh.triangles
    edges = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    edges = np.concatenate([edges, edges[:, ::-1]])
    dist = np.full(mesh.n_vertices, float(rings))
    dist[mesh.boundary] = 0.0
    for ring in range(1, rings):
        frontier = np.zeros(mesh.n_vertices, bool)
        frontier[edges[dist[edges[:, 0]] == ring - 1, 1]] = True
        dist[frontier & (dist > ring)] = ring
    return dist / rings
