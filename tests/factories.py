"""Test data builders: random unit embeddings, poses, fake images, enrolled persons, a fake embedder.

Every builder takes an explicit ``numpy.random.Generator`` so tests are reproducible and threads never
share one (a Generator is not thread-safe). The ``rng`` fixture in ``tests/gallery/conftest.py`` seeds one
per test.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from common.errors import NoFace
from gallery.models import FaceSample, Person, Pose

DIM = 128

#: Images starting with this prefix make :class:`FakeEmbedder` raise ``NoFace``.
NO_FACE_PREFIX = b"no-face:"

_FIRST_NAMES = ("Ada", "Alan", "Grace", "Edsger", "Barbara", "Donald", "Frances", "Ken", "Radia", "Tim")


def unit_embeddings(rng: np.random.Generator, n: int, *, dim: int = DIM) -> npt.NDArray[np.float32]:
    """``n`` random unit vectors, shape ``(n, dim)`` (Gaussian directions are uniform on the sphere)."""
    raw = rng.standard_normal((n, dim))
    return np.asarray(raw / np.linalg.norm(raw, axis=1, keepdims=True), dtype=np.float32)


def unit_embedding(rng: np.random.Generator, *, dim: int = DIM) -> npt.NDArray[np.float32]:
    return np.asarray(unit_embeddings(rng, 1, dim=dim)[0], dtype=np.float32)


def near(
    rng: np.random.Generator, vector: npt.NDArray[np.float32], *, noise: float = 0.05
) -> npt.NDArray[np.float32]:
    """A unit vector close to ``vector``: another "photo" of the same face."""
    moved = vector.astype(np.float64) + noise * rng.standard_normal(vector.shape) / np.sqrt(vector.size)
    return np.asarray(moved / np.linalg.norm(moved), dtype=np.float32)


def random_pose(rng: np.random.Generator) -> Pose:
    yaw, pitch, roll = rng.uniform(-60.0, 60.0), rng.uniform(-25.0, 25.0), rng.uniform(-15.0, 15.0)
    return Pose(yaw=float(yaw), pitch=float(pitch), roll=float(roll))


def image_bytes(rng: np.random.Generator, *, size: int = 256) -> bytes:
    """Opaque bytes standing in for an uploaded JPEG (the gallery never decodes images)."""
    return b"\xff\xd8fake-jpeg:" + rng.bytes(size)


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def person_name(rng: np.random.Generator) -> str:
    return f"{_FIRST_NAMES[int(rng.integers(len(_FIRST_NAMES)))]} {int(rng.integers(1000, 9999))}"


def face_kwargs(
    rng: np.random.Generator,
    *,
    embedding: npt.NDArray[np.float32] | None = None,
    with_image: bool = True,
    image: bytes | None = None,
) -> dict[str, Any]:
    """Keyword arguments for ``add_face`` (store or gallery), minus ``person_id``."""
    data = image if image is not None else image_bytes(rng)
    return {
        "embedding": embedding if embedding is not None else unit_embedding(rng),
        "pose": random_pose(rng),
        "image_digest": sha256_hex(data),
        "image_bytes": data if with_image else None,
    }


@dataclass(frozen=True)
class Enrolled:
    """A person enrolled by :func:`enroll`, with its samples."""

    person: Person
    faces: list[FaceSample] = field(default_factory=list)


def enroll(
    target: Any,
    rng: np.random.Generator,
    *,
    faces: int = 3,
    name: str | None = None,
    metadata: dict[str, Any] | None = None,
    with_images: bool = True,
) -> Enrolled:
    """Create a person with ``faces`` random samples on a ``Gallery`` or a ``GalleryStore``.

    Typed ``Any`` because both expose the same keyword methods; the tests exercise each.
    """
    person = target.create_person(name=name or person_name(rng), metadata=metadata or {})
    samples = [
        target.add_face(person_id=person.id, **face_kwargs(rng, with_image=with_images)) for _ in range(faces)
    ]
    return Enrolled(person=person, faces=samples)


class FakeEmbedder:
    """A deterministic stand-in for detector+SFace: the same bytes always give the same unit vector.

    ``embed`` raises ``NoFace`` for images starting with :data:`NO_FACE_PREFIX`. Different ``fingerprint``
    values give unrelated vectors for the same bytes, as two real models would.
    """

    def __init__(self, fingerprint: str = "fake-embedder-v2", *, dim: int = DIM) -> None:
        self.fingerprint = fingerprint
        self.dim = dim
        self.calls = 0

    def embed(self, image: bytes) -> npt.NDArray[np.float32]:
        self.calls += 1
        if image.startswith(NO_FACE_PREFIX):
            raise NoFace("no face in image")
        seed = int.from_bytes(hashlib.sha256(self.fingerprint.encode() + image).digest()[:8], "little")
        # Not unit length on purpose: SFace outputs are not either, and the gallery must normalise.
        return 3.0 * unit_embedding(np.random.default_rng(seed), dim=self.dim)
