"""Offline: rebuild the packaged face-mesh asset from MediaPipe's ``canonical_face_model.obj``.

    python bench/build_mesh_asset.py canonical_face_model.obj service/vision/assets/face_mesh.npz

The runtime package only reads the asset (:func:`service.vision.mesh.load_face_mesh`); this script holds
the OBJ parsing and the vertex choices (which vertices stand for YuNet's five landmarks, the pivot), so
none of it is loaded by the server. ``tests/service/vision/test_synthesis.py`` rebuilds the asset from the
OBJ in ``../shared/datasets`` and checks it equals the shipped one.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np

from service.vision.mesh import FaceMesh, validate_mesh

__all__ = ["LANDMARK_OFFSETS", "LANDMARK_VERTEX_GROUPS", "build_mesh_from_obj", "main", "save_face_mesh"]

logger = logging.getLogger(__name__)

# MediaPipe Face Mesh vertex indices of the five YuNet landmarks, in YuNet's order (image-left eye,
# image-right eye, nose tip, image-left mouth corner, image-right mouth corner). Checked by drawing the
# labelled mesh: YuNet marks eye *centres*, which are not vertices, so an eye is the centroid of its
# 16-vertex lid contour; the nose is vertex 1 (tip, where YuNet's nose point sits vertically: on
# frontal Pointing'04 faces it lies 0.55 of the way from the eye line to the mouth line, vertex 1 gives
# 0.54 and the more anterior vertex 4 gives 0.44); mouth corners are the outer lip corners 61 and 291.
_RIGHT_EYE_RING = (33, 7, 163, 144, 145, 153, 154, 155, 133, 173, 157, 158, 159, 160, 161, 246)
_LEFT_EYE_RING = (263, 249, 390, 373, 374, 380, 381, 382, 362, 398, 384, 385, 386, 387, 388, 466)
LANDMARK_VERTEX_GROUPS: tuple[tuple[int, ...], ...] = (
    _RIGHT_EYE_RING,  # the subject's right eye is on the image's left
    _LEFT_EYE_RING,
    (1,),
    (61,),
    (291,),
)
# Where YuNet's points sit relative to those vertices, in model units (cm; +z is away from the camera).
# YuNet's nose point is not the anatomical tip: with the tip itself, PnP reads Pointing'04's labelled
# yaws of 15/30/45° as 10/22/38° (series 1 medians) and the fitted mesh overhangs the far cheek onto the
# background; 1.5 cm behind the tip gives 12/27/43° and the projected mesh outline follows the real
# face outline on both sides (checked by drawing the fitted mesh on series 1 images at 30° and 45°).
LANDMARK_OFFSETS: tuple[tuple[float, float, float], ...] = (
    (0.0, 0.0, 0.0),
    (0.0, 0.0, 0.0),
    (0.0, 0.0, 1.5),
    (0.0, 0.0, 0.0),
    (0.0, 0.0, 0.0),
)
# Lateral extremes of the mesh, just in front of the ears: their midpoint is the head's pivot.
_PIVOT_VERTICES = (234, 454)
_EXPECTED_VERTICES = 468


def save_face_mesh(mesh: FaceMesh, path: Path) -> None:
    """Write ``mesh`` as a compressed ``.npz`` asset."""
    validate_mesh(mesh)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as fh:
        np.savez_compressed(
            fh,
            vertices=mesh.vertices,
            triangles=mesh.triangles,
            landmark_weights=mesh.landmark_weights,
            landmark_offsets=mesh.landmark_offsets,
            symmetry=mesh.symmetry,
            boundary=mesh.boundary,
        )


def _parse_obj(text: str) -> tuple[np.ndarray, np.ndarray]:
    vertices: list[list[float]] = []
    faces: list[list[int]] = []
    for line in text.splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            vertices.append([float(p) for p in parts[1:4]])
        elif parts[0] == "f":
            if len(parts) != 4:
                raise ValueError(f"only triangular faces are supported, got: {line!r}")
            # 'f v/vt' entries; OBJ indices are 1-based.
            faces.append([int(p.split("/")[0]) - 1 for p in parts[1:]])
    return np.asarray(vertices, np.float64), np.asarray(faces, np.int64)


def _mirror_pairs(vertices: np.ndarray) -> np.ndarray:
    """Index of the nearest vertex to each vertex mirrored in the midline plane x = 0."""
    mirrored = vertices * np.array([-1.0, 1.0, 1.0])
    dist = np.linalg.norm(mirrored[:, None, :] - vertices[None, :, :], axis=2)
    pairs = np.argmin(dist, axis=1)
    worst = float(dist[np.arange(len(vertices)), pairs].max())
    if worst > 1e-3:
        logger.warning("mesh is not exactly symmetric: worst mirror mismatch %.4f", worst)
    if not np.array_equal(pairs[pairs], np.arange(len(vertices))):
        raise ValueError("mirror matching is not an involution; the mesh is not left/right symmetric")
    return np.asarray(pairs, np.int64)


def _boundary_loop(triangles: np.ndarray) -> np.ndarray:
    """Vertices of the mesh's single open boundary, in loop order."""
    edges = np.sort(
        np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1
    )
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    border = unique[counts == 1]
    neighbours: dict[int, list[int]] = {}
    for a, b in border.tolist():
        neighbours.setdefault(a, []).append(b)
        neighbours.setdefault(b, []).append(a)
    start = int(border[0, 0])
    loop, previous, current = [start], -1, start
    while True:
        nxt = next(v for v in neighbours[current] if v != previous)
        if nxt == start:
            break
        loop.append(nxt)
        previous, current = current, nxt
    if len(loop) != len(neighbours):
        raise ValueError("the mesh outline is not a single loop")
    return np.asarray(loop, np.int32)


def build_mesh_from_obj(obj_path: Path) -> FaceMesh:
    """Convert MediaPipe's ``canonical_face_model.obj`` into a :class:`FaceMesh`."""
    raw, faces = _parse_obj(obj_path.read_text(encoding="utf-8"))
    if raw.shape[0] != _EXPECTED_VERTICES:
        raise ValueError(
            f"expected the {_EXPECTED_VERTICES}-vertex MediaPipe mesh, got {raw.shape[0]} vertices"
        )
    # MediaPipe: x towards the subject's left (= the image's right for a frontal face), y up, z towards
    # the viewer. Rotating 180° about x gives OpenCV's camera axes (y down, z forward) with det +1, so
    # the surface keeps its orientation.
    vertices = raw * np.array([1.0, -1.0, -1.0])
    pivot = vertices[list(_PIVOT_VERTICES)].mean(axis=0)
    pivot[0] = 0.0
    vertices = vertices - pivot

    # The OBJ is consistently wound with outward normals (b - a) x (c - a). Reverse every triangle so
    # that a camera-facing triangle has a positive signed area in pixel coordinates (x right, y down):
    # the rasterizer culls back faces by that sign. (Ten lip/nostril triangles face away at the
    # frontal pose; they are genuinely back-facing, not mis-wound.)
    faces = faces[:, [0, 2, 1]]

    weights = np.zeros((5, raw.shape[0]), np.float32)
    for row, group in enumerate(LANDMARK_VERTEX_GROUPS):
        weights[row, list(group)] = 1.0 / len(group)

    return FaceMesh(
        vertices=vertices.astype(np.float32),
        triangles=faces.astype(np.int32),
        landmark_weights=weights,
        landmark_offsets=np.asarray(LANDMARK_OFFSETS, np.float32),
        symmetry=_mirror_pairs(vertices).astype(np.int32),
        boundary=_boundary_loop(faces),
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description="Convert MediaPipe's canonical face OBJ into the mesh asset."
    )
    parser.add_argument("obj", type=Path, help="canonical_face_model.obj")
    parser.add_argument("out", type=Path, help="output .npz, e.g. service/vision/assets/face_mesh.npz")
    args = parser.parse_args(argv)
    mesh = build_mesh_from_obj(args.obj)
    save_face_mesh(mesh, args.out)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logger.info(
        "wrote %s: %d vertices, %d triangles, %d outline vertices, %d midline vertices",
        args.out,
        mesh.n_vertices,
        mesh.n_triangles,
        len(mesh.boundary),
        int(np.sum(mesh.symmetry == np.arange(mesh.n_vertices))),
    )


if __name__ == "__main__":
    main()
