"""Validation shared by every store and by :class:`gallery.service.Gallery`, so each rule has one definition.

Rule for which error: values a client can send (name, id, metadata, paging) raise ``Unprocessable`` so the
API answers 422 even if a route forgets to validate; values the pipeline produces (embeddings, poses,
digests) raise ``ValueError``, because a bad one is a bug, not a client mistake.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np
import numpy.typing as npt

from common.errors import Unprocessable
from common.pose import Pose
from gallery.models import NAME_MAX_LENGTH, PERSON_ID_PATTERN

_PERSON_ID_RE = re.compile(PERSON_ID_PATTERN)
_DIGEST_RE = re.compile(r"^[0-9a-f]{64}$")


def check_person_id(person_id: str) -> str:
    if not _PERSON_ID_RE.fullmatch(person_id):
        raise Unprocessable(
            "person id must be 1-64 characters of A-Z, a-z, 0-9, '_' or '-'",
            detail={"person_id": person_id[:80]},
        )
    return person_id


def check_name(name: str) -> str:
    if not name.strip():
        raise Unprocessable("person name must not be empty")
    if len(name) > NAME_MAX_LENGTH:
        raise Unprocessable(
            f"person name must be at most {NAME_MAX_LENGTH} characters", detail={"length": len(name)}
        )
    return name


def copy_metadata(metadata: Mapping[str, Any]) -> dict[str, Any]:
    """Deep-copy ``metadata`` through JSON: proves it is storable and detaches it from the caller's dict."""
    try:
        # allow_nan=False: NaN/Infinity are not JSON; storing them would make the API emit invalid JSON.
        text = json.dumps(dict(metadata), allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise Unprocessable(f"person metadata must be JSON-serialisable: {exc}") from exc
    copied: dict[str, Any] = json.loads(text)
    return copied


def check_paging(*, offset: int, limit: int) -> None:
    if offset < 0 or limit < 0:
        raise Unprocessable("offset and limit must be >= 0", detail={"offset": offset, "limit": limit})


def check_digest(image_digest: str) -> str:
    if not _DIGEST_RE.fullmatch(image_digest):
        raise ValueError(f"image_digest must be 64 lowercase hex characters (sha256), got {image_digest!r}")
    return image_digest


def check_pose(pose: Pose) -> Pose:
    values = (pose.yaw, pose.pitch, pose.roll)
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"pose angles must be finite, got {values}")
    # Normalise to a plain Pose of floats so stores round-trip exactly what they were given.
    return Pose(yaw=float(pose.yaw), pitch=float(pose.pitch), roll=float(pose.roll))


def frozen_vector(vector: npt.ArrayLike) -> npt.NDArray[np.float32]:
    """A private, read-only float32 copy, so a stored sample cannot be changed through a returned array."""
    out = np.array(vector, dtype=np.float32, copy=True)
    out.setflags(write=False)
    return out


def unit_rows(vectors: npt.ArrayLike, *, dim: int, what: str = "embeddings") -> npt.NDArray[np.float32]:
    """Validate an ``(n, dim)`` batch and scale each row to unit length (float32, C-contiguous).

    SFace outputs are not unit length; distances are only comparable (and thresholds only meaningful)
    between unit vectors, so every vector entering or querying the gallery goes through here.
    """
    array = np.asarray(vectors)
    if array.ndim != 2 or array.shape[1] != dim:
        raise ValueError(f"{what} must have shape (n, {dim}), got {array.shape}")
    if not np.issubdtype(array.dtype, np.number) or np.iscomplexobj(array):
        raise ValueError(f"{what} must be real numbers, got dtype {array.dtype}")
    # Normalise in float64: float32 squares of large SFace activations lose precision.
    wide = array.astype(np.float64)
    if not np.all(np.isfinite(wide)):
        raise ValueError(f"{what} contain NaN or infinite values")
    norms = np.linalg.norm(wide, axis=1, keepdims=True)
    if np.any(norms < 1e-12):
        raise ValueError(f"{what} contain a zero vector, which has no direction to compare")
    return np.ascontiguousarray(wide / norms, dtype=np.float32)


def unit_vector(vector: npt.ArrayLike, *, dim: int) -> npt.NDArray[np.float32]:
    """Validate one ``(dim,)`` embedding and return it unit length, read-only."""
    array = np.asarray(vector)
    if array.shape != (dim,):
        raise ValueError(f"embedding must have shape ({dim},), got {array.shape}")
    return frozen_vector(unit_rows(array.reshape(1, dim), dim=dim, what="embedding")[0])
