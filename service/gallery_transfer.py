"""Whole-gallery archives: export every person with its samples, import them into another installation.

An archive is a plain (uncompressed: photos do not compress) POSIX tar, read and written as a stream:

* ``manifest.json`` first: ``{"format": "activeface-gallery", "version": 1, "embedder_fingerprint",
  "dim", "exported_at"}``, the fingerprint naming the model (and its digest) that made the embeddings;
* per person ``persons/<id>/person.json``: ``{"id", "name", "metadata", "created_at", "faces":
  [{"image_digest", "pose": {"yaw", "pitch", "roll"}, "embedding" (base64 of ``dim`` little-endian
  float32), "image" (whether the photo follows)}]}``, then each kept photo as ``persons/<id>/<n>.img``
  (``n``: the face's index in ``faces``), as uploaded at enrolment;
* ``end.json`` last: ``{"persons", "faces"}``, so a truncated archive is told from a complete one.

Real samples only: synthetic samples (rendered views) are derived, and the importing installation
renders its own (on a re-embedding, or with ``activeface augment``). Dates are kept in ``person.json`` for
the record; the importing store stamps its own.

Importing (:func:`import_archive`) reads the archive twice from a seekable file (the route spools the
upload to disk, so memory stays bounded by one person's JSON and one photo):

1. **check everything, store nothing**: member names, types and sizes, JSON shapes, versions, each
   photo's SHA-256 against its face, counts against ``end.json``. Any fault answers 400 ``invalid_archive``
   naming the member. If the archive's embedder is not this service's, every face must carry its photo
   (they are re-embedded), else 409 ``archive_not_reembeddable``.
2. **add, never change or delete**: a person whose id exists keeps its name and metadata and gets only
   the samples it lacks (by image digest); a new one is created under the archive's id. With another
   embedder each photo is enrolled as an upload would be (exactly one face, the target's views), and
   a photo the target's models refuse is listed in the report, not a failure.

So a bad archive changes nothing, and an import stopped half way (a backend outage, a restart) is
completed by importing the same archive again: what is already there is skipped.
"""

from __future__ import annotations

import base64
import binascii
import datetime as dt
import hashlib
import io
import json
import logging
import re
import tarfile
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import IO, Any, Literal, Self

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from common.errors import (
    ArchiveNotReembeddable,
    DuplicateFace,
    IdentityExists,
    IdentityNotFound,
    InvalidArchive,
    ServiceError,
)
from gallery._checks import check_name, copy_metadata
from gallery.models import PERSON_ID_PATTERN, Person, Pose
from gallery.service import Gallery

__all__ = [
    "ARCHIVE_FORMAT",
    "ARCHIVE_VERSION",
    "ArchiveFace",
    "ArchivePerson",
    "EnrollFn",
    "ImportReport",
    "RefusedFace",
    "export_archive",
    "import_archive",
    "write_archive",
]

logger = logging.getLogger(__name__)

ARCHIVE_FORMAT = "activeface-gallery"
ARCHIVE_VERSION = 1
#: Largest ``manifest.json`` / ``end.json`` and ``person.json`` members read into memory.
MAX_SMALL_MEMBER = 64 * 1024
MAX_PERSON_MEMBER = 8 * 1024 * 1024
#: Refused photos listed one by one in a report (all are counted).
MAX_REPORTED = 1000

#: Enrols one photo for a person with this service's models (as an upload would be); raises a
#: ``ServiceError`` (``NoFace``, ``TooManyFaces``, ``DuplicateFace``, ...) for a photo it refuses.
EnrollFn = Callable[[str, bytes], object]

_MANIFEST, _END = "manifest.json", "end.json"
_PERSON_ID = PERSON_ID_PATTERN.strip("^$")
_MEMBER = re.compile(
    rf"persons/(?P<person>{_PERSON_ID})/(?:(?P<json>person\.json)|(?P<face>0|[1-9][0-9]{{0,6}})\.img)"
)


@dataclass(frozen=True, slots=True)
class ArchiveFace:
    """One real sample as an archive holds it; ``image`` is ``None`` when the gallery kept no photo."""

    embedding: npt.NDArray[np.float32]
    pose: Pose
    image_digest: str
    image: bytes | None = None


@dataclass(frozen=True, slots=True)
class ArchivePerson:
    person: Person
    faces: list[ArchiveFace]


@dataclass(frozen=True, slots=True)
class RefusedFace:
    person_id: str
    image_digest: str
    code: str
    message: str


@dataclass(slots=True)
class ImportReport:
    """What :func:`import_archive` did. ``refused`` lists at most :data:`MAX_REPORTED` photos."""

    archive_version: int
    archive_embedder: str
    reembedded: bool
    persons: int = 0
    persons_created: int = 0
    persons_existing: int = 0
    faces: int = 0
    faces_imported: int = 0
    faces_skipped: int = 0
    faces_refused: int = 0
    refused: list[RefusedFace] = field(default_factory=list)
    seconds: float = 0.0


# --- writing ------------------------------------------------------------------------------------------------


class _Sink(io.RawIOBase):
    """Where the tar stream writes; drained after each member, so at most one photo is held."""

    def __init__(self) -> None:
        self._chunks: list[bytes] = []

    def writable(self) -> bool:
        return True

    def write(self, data: Any) -> int:
        chunk = bytes(data)
        self._chunks.append(chunk)
        return len(chunk)

    def drain(self) -> bytes:
        out = b"".join(self._chunks)
        self._chunks.clear()
        return out


def _add(tar: tarfile.TarFile, name: str, data: bytes, mtime: float) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = len(data), int(mtime), 0o644
    tar.addfile(info, io.BytesIO(data))


def _json_bytes(value: Any) -> bytes:
    return json.dumps(value, ensure_ascii=False, separators=(",", ":")).encode("utf-8")


def write_archive(
    persons: Iterable[ArchivePerson], *, embedder_fingerprint: str, dim: int
) -> Iterator[bytes]:
    """The archive of ``persons`` as a stream of byte chunks (see the module docstring for the layout)."""
    now = time.time()
    sink = _Sink()
    tar = tarfile.open(fileobj=sink, mode="w|", format=tarfile.USTAR_FORMAT)  # noqa: SIM115 (a generator)
    manifest = {
        "format": ARCHIVE_FORMAT,
        "version": ARCHIVE_VERSION,
        "embedder_fingerprint": embedder_fingerprint,
        "dim": dim,
        "exported_at": dt.datetime.now(dt.UTC).isoformat(),
    }
    _add(tar, _MANIFEST, _json_bytes(manifest), now)
    yield sink.drain()
    persons_count = faces_count = 0
    for entry in persons:
        person = entry.person
        body = {
            "id": person.id,
            "name": person.name,
            "metadata": person.metadata,
            "created_at": person.created_at.isoformat(),
            "faces": [
                {
                    "image_digest": face.image_digest,
                    "pose": {"yaw": face.pose.yaw, "pitch": face.pose.pitch, "roll": face.pose.roll},
                    "embedding": base64.b64encode(np.asarray(face.embedding, "<f4").tobytes()).decode(
                        "ascii"
                    ),
                    "image": face.image is not None,
                }
                for face in entry.faces
            ],
        }
        _add(tar, f"persons/{person.id}/person.json", _json_bytes(body), now)
        yield sink.drain()
        for index, face in enumerate(entry.faces):
            if face.image is not None:
                _add(tar, f"persons/{person.id}/{index}.img", face.image, now)
                yield sink.drain()
        persons_count += 1
        faces_count += len(entry.faces)
    _add(tar, _END, _json_bytes({"persons": persons_count, "faces": faces_count}), now)
    tar.close()
    yield sink.drain()


def export_archive(gallery: Gallery, *, embedder_fingerprint: str) -> Iterator[bytes]:
    """Every person of ``gallery`` with its real samples and kept photos, as an archive stream.

    Not a snapshot: a person added or deleted while the export runs may or may not be in it, but each
    person is written whole (its samples as listed when it is reached).
    """
    return write_archive(
        _gallery_persons(gallery), embedder_fingerprint=embedder_fingerprint, dim=gallery.dim
    )


def _gallery_persons(gallery: Gallery) -> Iterator[ArchivePerson]:
    for person in gallery.iter_all_persons():
        try:
            samples = [f for f in gallery.list_faces(person_id=person.id) if not f.synthetic]
        except IdentityNotFound:
            continue  # deleted since the listing read it
        faces = []
        for sample in samples:
            image = None
            if sample.has_image:
                try:
                    image = gallery.get_face_image(person_id=person.id, face_id=sample.id)
                except ServiceError:
                    continue  # the sample was deleted meanwhile
            faces.append(
                ArchiveFace(
                    embedding=sample.embedding,
                    pose=sample.pose,
                    image_digest=sample.image_digest,
                    image=image,
                )
            )
        yield ArchivePerson(person=person, faces=faces)


# --- reading ------------------------------------------------------------------------------------------------


class _RefusedMember(Exception):
    """A tar header of a type an archive never holds (link, device, directory, pax/GNU extension)."""


class _RegularFilesOnly(tarfile.TarInfo):
    """Refuses every header but a regular file *before* tarfile acts on it: extended (pax, GNU long name)
    headers are read into memory whole by tarfile, so one declaring gigabytes would defeat the bound."""

    @classmethod
    def frombuf(cls, buf: bytes | bytearray, encoding: str, errors: str) -> Self:
        info = super().frombuf(buf, encoding, errors)
        if info.type not in (tarfile.REGTYPE, tarfile.AREGTYPE):
            raise _RefusedMember(f"member {info.name[:100]!r} is not a regular file (type {info.type!r})")
        return info


class _Pose(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    yaw: float = Field(ge=-180, le=180)
    pitch: float = Field(ge=-180, le=180)
    roll: float = Field(ge=-180, le=180)


class _Face(BaseModel):
    model_config = ConfigDict(extra="forbid")
    image_digest: str = Field(pattern=r"^[0-9a-f]{64}$")
    pose: _Pose
    embedding: str = Field(max_length=65536)
    image: bool


class _Person(BaseModel):
    model_config = ConfigDict(extra="forbid")
    id: str = Field(pattern=PERSON_ID_PATTERN)
    name: str
    metadata: dict[str, Any]
    created_at: str | None = None
    faces: list[_Face]


class _Manifest(BaseModel):
    model_config = ConfigDict(extra="ignore")
    format: Literal["activeface-gallery"]
    version: int
    embedder_fingerprint: str = Field(min_length=1, max_length=1000)
    dim: int = Field(ge=1, le=8192)


class _End(BaseModel):
    model_config = ConfigDict(extra="forbid")
    persons: int = Field(ge=0)
    faces: int = Field(ge=0)


@dataclass(slots=True)
class _Current:
    """The person being read: its checked record and which photos are still to come."""

    person: _Person
    vectors: list[npt.NDArray[np.float32]]
    pending: set[int]


def _invalid(message: str, *, member: str | None = None, **detail: Any) -> InvalidArchive:
    return InvalidArchive(message, detail={"member": member, **detail} if member else detail)


class _Reader:
    """One pass over an archive: checks each member and hands the checked content to ``on_person`` /
    ``on_photo``. Raises :class:`InvalidArchive` on any fault (the first one found)."""

    def __init__(self, file: IO[bytes], *, max_photo_bytes: int) -> None:
        self._file = file
        self._max_photo = max_photo_bytes
        self.manifest: _Manifest | None = None
        self.persons = 0
        self.faces = 0
        self.faces_without_photo = 0

    def members(self) -> Iterator[tuple[str, _Current, int | None, bytes | None]]:
        """Yields ``(kind, current person, face index, photo)`` for each person (``"person"``) and each
        photo (``"photo"``), every one already checked."""
        seen: set[str] = set()
        current: _Current | None = None
        ended = False
        try:
            # Not closed: closing a stream-mode reader only closes self._file, which the caller owns.
            tar = tarfile.open(fileobj=self._file, mode="r|", tarinfo=_RegularFilesOnly)  # noqa: SIM115
            for info in tar:
                name = info.name
                if ended:
                    raise _invalid("a member follows end.json", member=name[:200])
                if self.manifest is None:
                    if name != _MANIFEST:
                        raise _invalid("the first member must be manifest.json", member=name[:200])
                    self.manifest = self._manifest(self._read(tar, info, MAX_SMALL_MEMBER))
                    continue
                if name == _END:
                    self._finish_person(current)
                    current = None
                    self._end(self._read(tar, info, MAX_SMALL_MEMBER))
                    ended = True
                    continue
                match = _MEMBER.fullmatch(name)
                if match is None:
                    raise _invalid("unexpected member name", member=name[:200])
                person_id = match["person"]
                if match["json"]:
                    self._finish_person(current)
                    if person_id in seen:
                        raise _invalid("a person appears twice", member=name)
                    seen.add(person_id)
                    current = self._person(name, person_id, self._read(tar, info, MAX_PERSON_MEMBER))
                    yield "person", current, None, None
                    continue
                index = int(match["face"])
                if current is None or current.person.id != person_id or index not in current.pending:
                    raise _invalid("a photo that no face of the person before it announces", member=name)
                data = self._read(tar, info, self._max_photo)
                face = current.person.faces[index]
                if hashlib.sha256(data).hexdigest() != face.image_digest:
                    raise _invalid("the photo's SHA-256 is not its face's image_digest", member=name)
                current.pending.discard(index)
                yield "photo", current, index, data
        except _RefusedMember as exc:
            raise _invalid(str(exc)) from None
        except (tarfile.TarError, EOFError, OSError) as exc:
            raise _invalid(f"not a readable tar archive ({exc})") from None
        if self.manifest is None:
            raise _invalid("the archive is empty: no manifest.json")
        if not ended:
            raise _invalid("the archive ends before end.json: truncated")

    def _read(self, tar: tarfile.TarFile, info: tarfile.TarInfo, limit: int) -> bytes:
        if info.size > limit:
            raise _invalid(
                f"member of {info.size} bytes; at most {limit} are accepted here",
                member=info.name[:200],
                bytes=info.size,
                max_bytes=limit,
            )
        stream = tar.extractfile(info)
        data = stream.read() if stream is not None else b""
        if len(data) != info.size:
            raise _invalid("the archive ends inside a member: truncated", member=info.name[:200])
        return data

    @staticmethod
    def _json(data: bytes, member: str) -> Any:
        try:
            return json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as exc:
            raise _invalid(f"not valid JSON ({exc})", member=member) from None

    def _manifest(self, data: bytes) -> _Manifest:
        raw = self._json(data, _MANIFEST)
        if not isinstance(raw, dict) or raw.get("format") != ARCHIVE_FORMAT:
            raise _invalid(f"not an {ARCHIVE_FORMAT} archive (manifest format)", member=_MANIFEST)
        if raw.get("version") != ARCHIVE_VERSION:
            raise _invalid(
                f"archive format version {str(raw.get('version'))[:20]}; "
                f"this service reads version {ARCHIVE_VERSION}",
                member=_MANIFEST,
                supported_versions=[ARCHIVE_VERSION],
            )
        try:
            return _Manifest.model_validate(raw)
        except ValidationError as exc:
            raise _invalid(f"bad manifest: {_first_error(exc)}", member=_MANIFEST) from None

    def _person(self, member: str, person_id: str, data: bytes) -> _Current:
        try:
            person = _Person.model_validate(self._json(data, member))
        except ValidationError as exc:
            raise _invalid(f"bad person record: {_first_error(exc)}", member=member) from None
        if person.id != person_id:
            raise _invalid("the record's id is not its folder's", member=member)
        try:
            check_name(person.name)
            copy_metadata(person.metadata)
        except ServiceError as exc:
            raise _invalid(exc.message, member=member) from None
        assert self.manifest is not None
        dim = self.manifest.dim
        vectors = []
        for index, face in enumerate(person.faces):
            try:
                raw = base64.b64decode(face.embedding, validate=True)
            except (binascii.Error, ValueError):
                raise _invalid(f"face {index}: the embedding is not base64", member=member) from None
            vector = np.frombuffer(raw, dtype="<f4").astype(np.float32) if len(raw) == 4 * dim else None
            if vector is None or not np.all(np.isfinite(vector)) or not np.any(vector):
                raise _invalid(
                    f"face {index}: the embedding is not {dim} finite float32, not all zero", member=member
                )
            vectors.append(vector)
        self.persons += 1
        self.faces += len(person.faces)
        self.faces_without_photo += sum(not f.image for f in person.faces)
        return _Current(
            person=person, vectors=vectors, pending={i for i, f in enumerate(person.faces) if f.image}
        )

    @staticmethod
    def _finish_person(current: _Current | None) -> None:
        if current is not None and current.pending:
            raise _invalid(
                f"person {current.person.id}: photos of faces {sorted(current.pending)[:10]} are missing",
                member=f"persons/{current.person.id}/person.json",
            )

    def _end(self, data: bytes) -> None:
        try:
            end = _End.model_validate(self._json(data, _END))
        except ValidationError as exc:
            raise _invalid(f"bad end record: {_first_error(exc)}", member=_END) from None
        if (end.persons, end.faces) != (self.persons, self.faces):
            raise _invalid(
                f"end.json counts {end.persons} persons and {end.faces} faces, the archive holds "
                f"{self.persons} and {self.faces}",
                member=_END,
            )


def _first_error(exc: ValidationError) -> str:
    error = exc.errors()[0]
    where = ".".join(str(p) for p in error["loc"])
    return (f"{where}: {error['msg']}" if where else str(error["msg"]))[:300]


def import_archive(
    file: IO[bytes],
    *,
    gallery: Gallery,
    embedder_fingerprint: str,
    max_photo_bytes: int,
    enroll: EnrollFn,
    keep_images: bool,
) -> ImportReport:
    """Check the whole archive in ``file`` (seekable), then add what the gallery lacks (module docstring).

    ``enroll(person_id, photo)`` enrols one photo with this service's models (used when the archive's
    embedder differs); it raises ``ServiceError`` for a photo it refuses. ``keep_images``: store the
    photos with the samples (``ACTIVEFACE_STORE_FACE_IMAGES``).
    """
    started = time.perf_counter()
    check = _Reader(file, max_photo_bytes=max_photo_bytes)
    for _ in check.members():
        pass
    manifest = check.manifest
    assert manifest is not None
    reembed = manifest.embedder_fingerprint != embedder_fingerprint or manifest.dim != gallery.dim
    if reembed and check.faces_without_photo:
        raise ArchiveNotReembeddable(
            f"the archive's embeddings come from {manifest.embedder_fingerprint[:200]!r}, this service runs "
            f"{embedder_fingerprint!r}, and {check.faces_without_photo} of its {check.faces} samples have no "
            "photo to re-embed them from; nothing was imported",
            detail={
                "archive_embedder": manifest.embedder_fingerprint,
                "service_embedder": embedder_fingerprint,
                "faces_without_photo": check.faces_without_photo,
            },
        )
    report = ImportReport(
        archive_version=manifest.version,
        archive_embedder=manifest.embedder_fingerprint,
        reembedded=reembed,
        persons=check.persons,
        faces=check.faces,
    )
    file.seek(0)
    have: set[str] = set()
    for kind, current, index, photo in _Reader(file, max_photo_bytes=max_photo_bytes).members():
        person = current.person
        if kind == "person":
            have = _ensure_person(gallery, person, report)
            for i, face in enumerate(person.faces):
                if not face.image:
                    _add_face(
                        gallery,
                        current,
                        i,
                        None,
                        have,
                        report,
                        reembed=False,
                        enroll=enroll,
                        keep_images=False,
                    )
            continue
        assert index is not None and photo is not None
        _add_face(
            gallery,
            current,
            index,
            photo,
            have,
            report,
            reembed=reembed,
            enroll=enroll,
            keep_images=keep_images,
        )
    report.seconds = time.perf_counter() - started
    logger.info(
        "gallery archive imported: %d persons (%d new), %d faces: %d added, %d already there, %d refused%s",
        report.persons,
        report.persons_created,
        report.faces,
        report.faces_imported,
        report.faces_skipped,
        report.faces_refused,
        " (re-embedded)" if reembed else "",
    )
    return report


def _ensure_person(gallery: Gallery, person: _Person, report: ImportReport) -> set[str]:
    """Create the person under its id, or find it; the image digests of its real samples."""
    try:
        gallery.create_person(name=person.name, metadata=person.metadata, person_id=person.id)
        report.persons_created += 1
        return set()
    except IdentityExists:
        report.persons_existing += 1
    try:
        return {f.image_digest for f in gallery.list_faces(person_id=person.id) if not f.synthetic}
    except IdentityNotFound:
        return set()  # deleted just now: its faces are then refused (identity_not_found), one by one


def _add_face(
    gallery: Gallery,
    current: _Current,
    index: int,
    photo: bytes | None,
    have: set[str],
    report: ImportReport,
    *,
    reembed: bool,
    enroll: EnrollFn,
    keep_images: bool,
) -> None:
    face = current.person.faces[index]
    person_id = current.person.id
    if face.image_digest in have:
        report.faces_skipped += 1
        return
    try:
        if reembed:
            assert photo is not None  # checked: with another embedder every face carries its photo
            enroll(person_id, photo)
        else:
            gallery.add_face(
                person_id=person_id,
                embedding=current.vectors[index],
                pose=Pose(yaw=face.pose.yaw, pitch=face.pose.pitch, roll=face.pose.roll),
                image_digest=face.image_digest,
                image_bytes=photo if keep_images else None,
            )
    except DuplicateFace:
        report.faces_skipped += 1
        return
    except ServiceError as exc:
        if exc.status_code >= 500:
            raise  # the store is down or overloaded: not this photo's fault; importing again completes it
        report.faces_refused += 1
        if len(report.refused) < MAX_REPORTED:
            report.refused.append(
                RefusedFace(
                    person_id=person_id, image_digest=face.image_digest, code=exc.code, message=exc.message
                )
            )
        return
    have.add(face.image_digest)
    report.faces_imported += 1
