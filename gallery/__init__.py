"""The face gallery: enrolled persons, their face embeddings, and exact search over them.

Usage::

    from gallery import Gallery, open_store

    gallery = Gallery.open(store=open_store("sqlite:///.activeface/gallery.db"), embedder_fingerprint=fp)
    matches = gallery.search_persons(embeddings=probes, k=2)
    gallery.close()

Layout: :mod:`gallery.models` (records), :mod:`gallery.store` (durable backends behind one protocol),
:mod:`gallery.index` (in-memory exact search; the only faiss user), :mod:`gallery.service` (the two together).
"""

from __future__ import annotations

from gallery.index import FaceIndex, Hit
from gallery.models import (
    NAME_MAX_LENGTH,
    PERSON_ID_PATTERN,
    FaceSample,
    Match,
    Person,
    Pose,
    SyntheticView,
)
from gallery.service import Gallery, ReembedReport, gallery_fingerprint, reembed_store
from gallery.store import GalleryStore, MemoryStore, SqliteStore, open_store

__all__ = [
    "NAME_MAX_LENGTH",
    "PERSON_ID_PATTERN",
    "FaceIndex",
    "FaceSample",
    "Gallery",
    "GalleryStore",
    "Hit",
    "Match",
    "MemoryStore",
    "Person",
    "Pose",
    "ReembedReport",
    "SqliteStore",
    "SyntheticView",
    "gallery_fingerprint",
    "open_store",
    "reembed_store",
]
