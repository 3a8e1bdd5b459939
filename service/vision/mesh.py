"""The generic 3D face used by pose estimation and view synthesis (MediaPipe's canonical face mesh).

The package ships the mesh as ``assets/face_mesh.npz`` (see ``assets/NOTICE``: Google MediaPipe,
Apache-2.0) and only ever reads that file at run time. The asset is rebuilt from MediaPipe's
``canonical_face_model.obj`` with::

    python bench/build_mesh_asset.py canonical_face_model.obj service/vision/assets/face_mesh.npz

(an offline step: the OBJ parsing and vertex choices live in that script, not in the runtime package).

Model frame of the stored vertices (chosen so that the identity rotation is a frontal face in OpenCV's
camera frame): ``x`` towards the image's right, ``y`` down, ``z`` away from the camera; units are
roughly centimetres (eye centres 6.3 apart). The origin is the head's rotation centre: on the midline,
at the depth and height of the mesh's lateral extremes in front of the ears (MediaPipe vertices 234
and 454), i.e. about 10 cm behind the nose tip, which is where a turning head pivots.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

__all__ = ["ASSET_NAME", "FaceMesh", "load_face_mesh", "validate_mesh"]

ASSET_NAME = "face_mesh.npz"


@dataclass(frozen=True, slots=True, eq=False)
class FaceMesh:
    """A triangle mesh of the face with the extra data view synthesis needs.

    ``vertices`` (N, 3) float32 in the model frame described in the module docstring; ``triangles``
    (M, 3) int32, wound so that a camera-facing triangle has a positive signed area
    ``(b - a) × (c - a)`` in pixel coordinates;
    ``landmark_weights`` (5, N) float32 rows that average vertices into the 5 YuNet landmarks and
    ``landmark_offsets`` (5, 3) float32 shifts from those averages to where YuNet puts its points;
    ``symmetry`` (N,) int32, the index of each vertex's mirror image (midline vertices map to
    themselves); ``boundary`` the vertex indices of the open outline, in loop order.

    Example::

        mesh = load_face_mesh()
        points = mesh.landmarks_3d  # (5, 3), YuNet order
    """

    vertices: np.ndarray
    triangles: np.ndarray
    landmark_weights: np.ndarray
    landmark_offsets: np.ndarray
    symmetry: np.ndarray
    boundary: np.ndarray

    @property
    def landmarks_3d(self) -> np.ndarray:
        """The 5 landmark points, (5, 3) float64, in YuNet order."""
        averaged = self.landmark_weights.astype(np.float64) @ self.vertices.astype(np.float64)
        return averaged + self.landmark_offsets.astype(np.float64)

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_triangles(self) -> int:
        return int(self.triangles.shape[0])


def load_face_mesh(path: Path | None = None) -> FaceMesh:
    """Load the mesh asset; with no ``path``, the copy packaged in ``service/vision/assets``."""
    if path is None:
        with resources.as_file(resources.files("service.vision") / "assets" / ASSET_NAME) as asset:
            return _read_npz(asset)
    return _read_npz(path)


def _read_npz(path: Path) -> FaceMesh:
    with np.load(path, allow_pickle=False) as data:
        mesh = FaceMesh(
            vertices=data["vertices"].astype(np.float32),
            triangles=data["triangles"].astype(np.int32),
            landmark_weights=data["landmark_weights"].astype(np.float32),
            landmark_offsets=data["landmark_offsets"].astype(np.float32),
            symmetry=data["symmetry"].astype(np.int32),
            boundary=data["boundary"].astype(np.int32),
        )
    validate_mesh(mesh)
    return mesh


def validate_mesh(mesh: FaceMesh) -> None:
    """Raise ValueError unless ``mesh``'s arrays have the shapes and index ranges the renderer relies on."""
    n = mesh.n_vertices
    if mesh.vertices.shape != (n, 3) or not np.all(np.isfinite(mesh.vertices)):
        raise ValueError("mesh vertices must be a finite (N, 3) array")
    if mesh.triangles.ndim != 2 or mesh.triangles.shape[1] != 3:
        raise ValueError("mesh triangles must be (M, 3)")
    if mesh.triangles.min() < 0 or mesh.triangles.max() >= n:
        raise ValueError("mesh triangles index outside the vertex array")
    if mesh.landmark_weights.shape != (5, n):
        raise ValueError("landmark_weights must be (5, N)")
    if mesh.landmark_offsets.shape != (5, 3):
        raise ValueError("landmark_offsets must be (5, 3)")
    if mesh.symmetry.shape != (n,) or mesh.symmetry.min() < 0 or mesh.symmetry.max() >= n:
        raise ValueError("symmetry must be (N,) vertex indices")
