"""``activeface export FILE`` / ``import FILE``: a whole gallery as one archive, through the admin API.

The archive is made and read by the service (``GET /v1/gallery/export``, ``POST /v1/gallery/import``;
format in :mod:`service.gallery_transfer`): it carries embeddings and the embedder's fingerprint, which no
other route exposes. This side only streams bytes between a file and the service, never holding the
archive in memory, so it works against any replica. An export is written to ``FILE.part`` and renamed to
``FILE`` once complete: a cut connection never leaves a file that looks like a finished archive (the
service would refuse it anyway, for its missing ``end.json``).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from clients.sdk import ActiveFaceClient
from clients.sdk._schemas import GalleryImportReport

__all__ = ["export_to_file", "import_from_file"]


def export_to_file(
    client: ActiveFaceClient, path: Path, *, progress: Callable[[int], None] | None = None
) -> int:
    """Write the service's gallery archive to ``path``; returns its size in bytes. ``progress(n)``: ``n``
    more bytes written."""
    partial = path.with_name(path.name + ".part")
    try:
        with partial.open("wb") as out:
            size = client.export_gallery(out, progress=progress)
            out.flush()
            os.fsync(out.fileno())
        partial.replace(path)
    finally:
        partial.unlink(missing_ok=True)
    return size


def import_from_file(
    client: ActiveFaceClient, path: Path, *, progress: Callable[[int], None] | None = None
) -> GalleryImportReport:
    """Upload the archive at ``path``; the service's report of what it added, skipped and refused.
    ``progress(n)``: ``n`` more bytes sent."""
    with path.open("rb") as archive:
        return client.import_gallery(archive, progress=progress)
