"""Whole-gallery export and import between installations (admin role): :mod:`service.gallery_transfer`."""

from __future__ import annotations

import tempfile
from typing import Any

from fastapi import APIRouter, Depends, Request
from fastapi.responses import StreamingResponse
from starlette.concurrency import run_in_threadpool

from service.api.deps import CoreDep
from service.api.presenters import import_report_public
from service.api.schemas import GalleryImportReport
from service.api.security import require_role
from service.auth import Role
from service.enrollment import enroll_face
from service.gallery_transfer import export_archive, import_archive

router = APIRouter(prefix="/v1/gallery", tags=["transfer"], dependencies=[Depends(require_role(Role.admin))])

ARCHIVE_MEDIA_TYPE = "application/x-tar"
#: The body the import route reads itself (no body model): the middleware bounds it by
#: ``max_import_bytes`` because the document says it is a tar (``service.api.middleware.RouteRule``).
ARCHIVE_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "description": "A gallery archive as `GET /v1/gallery/export` writes it (a tar stream).",
        "content": {ARCHIVE_MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"}}},
    }
}
# Spooled to disk in pieces of this size (one thread hop per piece, not per network chunk).
_SPOOL_PIECE = 1024 * 1024


@router.get(
    "/export",
    summary="Export the whole gallery as an archive",
    response_class=StreamingResponse,
    responses={200: {"content": {ARCHIVE_MEDIA_TYPE: {}}, "description": "The archive, streamed."}},
)
def export_gallery(core: CoreDep) -> StreamingResponse:
    """Every person (id, name, metadata) with its real samples (pose, image digest, embedding) and the
    photos kept for them, plus the embedder's fingerprint and the format version: a tar streamed as it
    is written (memory holds one photo). Not a snapshot: a person changed meanwhile may or may not be in
    it. An archive cut short (a lost connection, an outage) lacks its `end.json` and is refused by an
    import."""
    stream = export_archive(core.gallery, embedder_fingerprint=core.pipeline.embedder.fingerprint)
    return StreamingResponse(
        stream,
        media_type=ARCHIVE_MEDIA_TYPE,
        headers={"Content-Disposition": 'attachment; filename="activeface-gallery.tar"'},
    )


@router.post("/import", summary="Import a gallery archive", openapi_extra=ARCHIVE_BODY)
async def import_gallery(request: Request, core: CoreDep) -> GalleryImportReport:
    """The archive is checked whole first (names, sizes, JSON, version, photo digests, counts): any fault
    answers 400 `invalid_archive` and stores nothing. From another embedder, every sample is re-embedded
    from its photo with this service's models; if some have no photo, 409 `archive_not_reembeddable`
    and nothing is stored. Then persons are added under their archive ids, and a person already here
    (same id) only gets the samples it lacks: nothing stored is changed or deleted, so importing the
    same archive again skips all of it and completes an import that stopped half way (503)."""
    settings = core.settings
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryFile(dir=settings.data_dir, prefix="import-") as spool:
        piece = bytearray()
        async for chunk in request.stream():
            piece += chunk
            if len(piece) >= _SPOOL_PIECE:
                await run_in_threadpool(spool.write, bytes(piece))
                piece.clear()
        await run_in_threadpool(spool.write, bytes(piece))
        spool.seek(0)

        def enroll(person_id: str, photo: bytes) -> object:
            return enroll_face(core, person_id=person_id, data=photo)

        report = await run_in_threadpool(
            import_archive,
            spool,
            gallery=core.gallery,
            embedder_fingerprint=core.pipeline.embedder.fingerprint,
            max_photo_bytes=settings.max_upload_bytes,
            enroll=enroll,
            keep_images=settings.store_face_images,
        )
    return import_report_public(report)
