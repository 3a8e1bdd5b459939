"""Gallery enrollment: persons and their face samples."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Query, Response, status
from starlette.concurrency import run_in_threadpool

from service.api.deps import CoreDep, GalleryDep
from service.api.frames import Frame, FrameBody
from service.api.presenters import face_public, faces_public, person_public, persons_public
from service.api.schemas import (
    EnrollFields,
    FacePublic,
    FacesPublic,
    PersonCreate,
    PersonPublic,
    PersonsPublic,
    PersonUpdate,
)
from service.api.security import require_role
from service.auth import Role
from service.enrollment import enroll_face
from service.vision.image import media_type_of

router = APIRouter(
    prefix="/v1/persons",
    tags=["gallery"],
    dependencies=[Depends(require_role(Role.operator))],
)

_ENROLL = FrameBody(EnrollFields)


@router.post("", status_code=status.HTTP_201_CREATED, summary="Create a person")
def create_person(body: PersonCreate, gallery: GalleryDep) -> PersonPublic:
    """A new identity with no faces yet; enrol photos with `POST /v1/persons/{id}/faces`. Names need not
    be unique (`activeface enroll` reuses the oldest person of a name)."""
    return person_public(gallery.create_person(name=body.name, metadata=body.metadata))


@router.get("", summary="List persons (paged, oldest first)")
def list_persons(
    gallery: GalleryDep,
    # Bounded so a storage backend never sees an integer it cannot represent (SQLite: 64-bit).
    offset: int = Query(0, ge=0, le=1_000_000_000),
    limit: int = Query(50, ge=1, le=500),
    # No NUL (the store's text rule): said in the document, so a schema-valid search is never refused.
    name: str | None = Query(
        None,
        max_length=200,
        pattern="^[^\x00]*$",
        description="Only persons whose name contains this, ignoring case.",
    ),
) -> PersonsPublic:
    """`items` of one page and the `total`; page with `offset` and `limit` (≤ 500). With `name`, only
    (and `total` counts only) the persons whose name contains it: the console searches on the server."""
    items, total = gallery.list_persons(offset=offset, limit=limit, name_contains=name or None)
    return persons_public(items, total=total, offset=offset, limit=limit)


@router.get("/{person_id}", summary="Read a person")
def get_person(person_id: str, gallery: GalleryDep) -> PersonPublic:
    """The person with its `face_count`."""
    return person_public(gallery.get_person(person_id=person_id))


@router.patch("/{person_id}", summary="Rename a person or replace its metadata")
def update_person(person_id: str, body: PersonUpdate, gallery: GalleryDep) -> PersonPublic:
    """Fields left out are unchanged; `metadata` is replaced whole. Recognition uses the new name at once."""
    return person_public(gallery.update_person(person_id=person_id, name=body.name, metadata=body.metadata))


@router.delete("/{person_id}", status_code=status.HTTP_204_NO_CONTENT, summary="Delete a person")
def delete_person(person_id: str, gallery: GalleryDep) -> Response:
    """The person, its samples and their stored images; none of them matches any later search."""
    gallery.delete_person(person_id=person_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.post(
    "/{person_id}/faces",
    status_code=status.HTTP_201_CREATED,
    openapi_extra=_ENROLL.openapi,
    summary="Enrol a photo of a person",
)
async def add_face(
    person_id: str, frame: Annotated[Frame[EnrollFields], Depends(_ENROLL)], core: CoreDep
) -> FacePublic:
    """The image must show exactly one face (else 422 `no_face` / `too_many_faces`, with the count).
    The same image bytes twice for one person are refused: 409 `duplicate_face`, with the existing sample
    in `error.detail.existing_face`; of concurrent identical uploads exactly one is stored (the store checks
    atomically). Bytes already enrolled under *another* person are enrolled, with those samples listed in
    `same_image_elsewhere` as a warning. Every sample gets a `quality` report; a face below the
    enrolment quality bar is refused with 422 `low_quality` (`error.detail.reasons`: each measure that
    missed, its value and the bar) unless `force=true`, which enrols it flagged."""
    enrolled = await run_in_threadpool(
        enroll_face,
        core,
        person_id=person_id,
        data=frame.data,
        media_type=frame.media_type,
        force=frame.fields.force,
    )
    return face_public(
        enrolled.sample,
        box=list(enrolled.detection.box),
        score=enrolled.detection.score,
        synthetic_samples=len(enrolled.synthetic),
        same_image_elsewhere=enrolled.same_image_elsewhere,
    )


@router.get("/{person_id}/faces", summary="List a person's samples")
def list_faces(
    person_id: str,
    gallery: GalleryDep,
    include_synthetic: bool = Query(
        False, description="Also list the synthetic samples (marked `synthetic`, with their source)."
    ),
) -> FacesPublic:
    """Each sample's id, pose at enrolment, image digest and quality report (null for samples enrolled
    before reports existed, and for synthetic ones); the image itself is `…/faces/{id}/image`.
    Synthetic samples (views rendered from a real one at enrolment) are listed only on request."""
    faces = [f for f in gallery.list_faces(person_id=person_id) if include_synthetic or not f.synthetic]
    return faces_public(faces)


@router.get(
    "/{person_id}/faces/{face_id}/image",
    summary="The enrolled image of one sample",
    response_class=Response,
    responses={200: {"content": {"image/*": {}}, "description": "The bytes as uploaded at enrollment."}},
)
def get_face_image(person_id: str, face_id: str, gallery: GalleryDep) -> Response:
    """The image a sample was enrolled from, as uploaded (the console's thumbnails). Operator role: a
    robot key can recognize people but never read their stored photos. 404 `face_not_found` also when
    the service was configured not to keep images (`ACTIVEFACE_STORE_FACE_IMAGES=false`)."""
    data = gallery.get_face_image(person_id=person_id, face_id=face_id)
    # private: the photo of a person must not sit in a shared cache; ids never change content.
    return Response(data, media_type=media_type_of(data), headers={"Cache-Control": "private, max-age=3600"})


@router.delete(
    "/{person_id}/faces/{face_id}", status_code=status.HTTP_204_NO_CONTENT, summary="Delete a sample"
)
def delete_face(person_id: str, face_id: str, gallery: GalleryDep) -> Response:
    """One sample of this person (404 `face_not_found` when it belongs to someone else)."""
    gallery.delete_face(person_id=person_id, face_id=face_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
