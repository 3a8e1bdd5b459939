"""The face gallery: enrolled persons, their face embeddings, and exact search over them.

Usage::

    from gallery import Gallery, open_store

    gallery = Gallery.open(store=open_store("sqlite:///.activeface/gallery.db"), embedder_fingerprint=fp)
    matches = gallery.search_persons(embeddings=probes, k=2)
    gallery.close()

Layout: :mod:`gallery.models` (records), :mod:`gallery.store` (durable backends behind one contract),
:mod:`gallery.index` (in-memory search; the only faiss user), :mod:`gallery.index_config` (which index),
:mod:`gallery.service` (the two together).

The names below are loaded on first use, so importing a light submodule (``gallery.index_config``,
``gallery.models``) does not load faiss through this package.
"""

from __future__ import annotations

import importlib as _importlib
import typing as _typing

if _typing.TYPE_CHECKING:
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

_HOME = {
    **dict.fromkeys(("FaceIndex", "Hit"), "gallery.index"),
    **dict.fromkeys(
        ("NAME_MAX_LENGTH", "PERSON_ID_PATTERN", "FaceSample", "Match", "Person", "Pose", "SyntheticView"),
        "gallery.models",
    ),
    **dict.fromkeys(("Gallery", "ReembedReport", "gallery_fingerprint", "reembed_store"), "gallery.service"),
    **dict.fromkeys(("GalleryStore", "MemoryStore", "SqliteStore", "open_store"), "gallery.store"),
}


def __getattr__(name: str) -> _typing.Any:
    home = _HOME.get(name)
    if home is None:
        raise AttributeError(f"module 'gallery' has no attribute {name!r}")
    value = getattr(_importlib.import_module(home), name)
    globals()[name] = value  # later lookups skip this function
    return value
