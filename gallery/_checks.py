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


#: Stored metadata limits: every listing page carries each person's metadata, so an unbounded value
#: would make every page that holds it unbounded too; 32 levels is far past any real annotation and
#: far below the recursion limits of the JSON encoders and pydantic's serializer (~255).
METADATA_MAX_BYTES = 64 * 1024
METADATA_MAX_DEPTH = 32


def check_unicode(value: str, what: str) -> str:
    """Refuse lone surrogates: valid in a Python ``str`` and as JSON escapes, but not encodable as UTF-8,
    so every later response holding them would fail while being encoded."""
    try:
        value.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise Unprocessable(
            f"{what} must be valid Unicode (it holds a lone surrogate at position {exc.start})"
        ) from exc
    return value


def check_text(value: str, what: str) -> str:
    """Text columns: valid Unicode and no NUL (PostgreSQL text refuses NUL, SQLite would keep it).

    Metadata needs only :func:`check_unicode`: it is stored as JSON text, where NUL is an escape."""
    if "\x00" in value:
        raise Unprocessable(f"{what} must not contain NUL characters")
    return check_unicode(value, what)


#: Bidirectional embeddings, overrides and isolates (and the marks): in a name they make the console
#: show it reversed or reordered ("\u202egnp.exe" reads "exe.png"), so what an operator reads is not
#: what is stored.
BIDI_CONTROLS = "\u061c\u200e\u200f\u202a\u202b\u202c\u202d\u202e\u2066\u2067\u2068\u2069"
#: Characters that draw nothing by themselves besides whitespace: controls (C0, DEL, C1), soft hyphen,
#: zero-width and joiner characters (U+200B..U+200F, U+2060..U+206F), fillers, variation selectors, the
#: BOM. An explicit list, not Unicode categories, so the OpenAPI document states the same rule as a
#: pattern (service.api.schemas.Name).
INVISIBLE = (
    "\u0000-\u001f\u007f-\u009f\u00ad\u034f\u061c\u115f\u1160\u17b4\u17b5\u180b-\u180f"
    "\u200b-\u200f\u202a-\u202e\u2060-\u206f\u3164\ufe00-\ufe0f\ufeff\uffa0"
)
_INVISIBLE = re.compile(f"[{INVISIBLE}]")


def _visible(char: str) -> bool:
    return not char.isspace() and _INVISIBLE.match(char) is None


def check_name(name: str) -> str:
    check_text(name, "person name")
    if not name.strip():
        raise Unprocessable("person name must not be empty")
    if not any(_visible(char) for char in name):
        raise Unprocessable("person name must contain a visible character (it would look blank)")
    bidi = sorted({f"U+{ord(char):04X}" for char in name if char in BIDI_CONTROLS})
    if bidi:
        raise Unprocessable(
            "person name must not contain bidirectional control characters (they make it read reordered)",
            detail={"characters": bidi},
        )
    if len(name) > NAME_MAX_LENGTH:
        raise Unprocessable(
            f"person name must be at most {NAME_MAX_LENGTH} characters", detail={"length": len(name)}
        )
    return name


def _check_metadata_tree(metadata: Mapping[str, Any]) -> None:
    # Iterative, so a hostile nesting depth cannot raise RecursionError here.
    stack: list[tuple[Any, int]] = [(metadata, 1)]
    while stack:
        value, depth = stack.pop()
        if isinstance(value, str):
            check_unicode(value, "person metadata")
        elif isinstance(value, Mapping | list | tuple):
            if depth > METADATA_MAX_DEPTH:
                raise Unprocessable(
                    f"person metadata may nest at most {METADATA_MAX_DEPTH} levels deep",
                    detail={"max_depth": METADATA_MAX_DEPTH},
                )
            if isinstance(value, Mapping):
                for key in value:
                    if isinstance(key, str):
                        check_unicode(key, "person metadata")
                items: Any = value.values()
            else:
                items = value
            stack.extend((item, depth + 1) for item in items)


def copy_metadata(metadata: Mapping[str, Any]) -> dict[str, Any]:
    """Deep-copy ``metadata`` through JSON: proves it is storable and detaches it from the caller's dict.

    Refused (422): lone surrogates or NUL in any key or string, nesting deeper than
    :data:`METADATA_MAX_DEPTH`, more than :data:`METADATA_MAX_BYTES` of JSON, NaN or infinities.
    """
    _check_metadata_tree(metadata)
    try:
        # allow_nan=False: NaN/Infinity are not JSON; storing them would make the API emit invalid JSON.
        text = json.dumps(dict(metadata), allow_nan=False, ensure_ascii=False, separators=(",", ":"))
    except (TypeError, ValueError, RecursionError) as exc:
        raise Unprocessable(f"person metadata must be JSON-serialisable: {exc}") from exc
    size = len(text.encode("utf-8"))
    if size > METADATA_MAX_BYTES:
        raise Unprocessable(
            f"person metadata is {size} bytes of JSON; the limit is {METADATA_MAX_BYTES}",
            detail={"bytes": size, "max_bytes": METADATA_MAX_BYTES},
        )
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
