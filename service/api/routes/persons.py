"""Gallery enrollment: persons and their face samples."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Query, Request, Response, status
from starlette.concurrency import run_in_threadpool

from gallery.models import FaceSample, Person
from service.api.deps import CoreDep, GalleryDep
from service.api.errors import ERROR_RESPONSES
from service.api.frames import FRAME_OPENAPI, read_frame
from service.api.schemas import (
    FacePublic,
    FacesPublic,
    PersonCreate,
    PersonPublic,
    PersonsPublic,
    PersonUpdate,
    PosePublic,
)
from service.api.security import require_role
from service.auth import Role
from service.enrollment import enroll_face

router = APIRouter(
    prefix="/v1/persons",
    tags=["gallery"],
    responses=ERROR_RESPONSES,
    dependencies=[Depends(require_role(Role.operator))],
)


def person_public(person: Person) -> PersonPublic:
    return PersonPublic(
        id=person.id,
        name=person.name,
        metadata=dict(person.metadata),
        created_at=person.created_at,
        updated_at=person.updated_at,
        face_count=person.face_count,
        synthetic_face_count=person.synthetic_face_count,
    )


def face_public(
    face: FaceSample,
    *,
    box: list[float] | None = None,
    score: float | None = None,
    synthetic_samples: int | None = None,
) -> FacePublic:
    return FacePublic(
        id=face.id,
        person_id=face.person_id,
        pose=PosePublic(yaw=face.pose.yaw, pitch=face.pose.pitch, roll=face.pose.roll),
        image_digest=face.image_digest,
        created_at=face.created_at,
        box=box,
        score=score,
        synthetic=face.synthetic,
        source_face_id=face.source_face_id,
        view_delta=list(face.view_delta) if face.view_delta is not None else None,
        synthetic_samples=synthetic_samples,
    )


@router.post("", status_code=status.HTTP_201_CREATED)
def create_person(body: PersonCreate, gallery: GalleryDep) -> PersonPublic:
    return person_public(gallery.create_person(name=body.name, metadata=body.metadata))


@router.get("")
def list_persons(
    gallery: GalleryDep,
    # Bounded so a storage backend never sees an integer it cannot represent (SQLite: 64-bit).
    offset: int = Query(0, ge=0, le=1_000_000_000),
    limit: int = Query(50, ge=1, le=500),
) -> PersonsPublic:
    items, total = gallery.list_persons(offset=offset, limit=limit)
    return PersonsPublic(items=[person_public(p) for p in items], total=total, offset=offset, limit=limit)


@router.get("/{person_id}")
def get_person(person_id: str, gallery: GalleryDep) -> PersonPublic:
    return person_public(gallery.get_person(person_id=person_id))


@router.patch("/{person_id}")
def update_person(person_id: str, body: PersonUpdate, gallery: GalleryDep) -> PersonPublic:
    return person_public(gallery.update_person(person_id=person_id, name=body.name, metadata=body.metadata))


@router.delete("/{person_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_person(person_id: str, gallery: GalleryDep) -> Response:
    gallery.delete_person(person_id=person_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.post("/{person_id}/faces", status_code=status.HTTP_201_CREATED, openapi_extra=FRAME_OPENAPI)
async def add_face(person_id: str, request: Request, core: CoreDep) -> FacePublic:
    frame = await read_frame(request, max_bytes=core.settings.max_upload_bytes)
    enrolled = await run_in_threadpool(
        enroll_face, core, person_id=person_id, data=frame.data, media_type=frame.media_type
    )
    return face_public(
        enrolled.sample,
        box=list(enrolled.detection.box),
        score=enrolled.detection.score,
        synthetic_samples=len(enrolled.synthetic),
    )


@router.get("/{person_id}/faces")
def list_faces(
    person_id: str,
    gallery: GalleryDep,
    include_synthetic: bool = Query(
        False, description="Also list the synthetic samples (marked `synthetic`, with their source)."
    ),
) -> FacesPublic:
    faces = [f for f in gallery.list_faces(person_id=person_id) if include_synthetic or not f.synthetic]
    return FacesPublic(items=[face_public(f) for f in faces], total=len(faces))


@router.delete("/{person_id}/faces/{face_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_face(person_id: str, face_id: str, gallery: GalleryDep) -> Response:
    gallery.delete_face(person_id=person_id, face_id=face_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
