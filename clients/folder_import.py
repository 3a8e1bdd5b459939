"""``activeface import DIR``: enrol a folder of ``DIR/<person>/<photos>`` through the public HTTP API.

Only the SDK is used, so it works against any replica (or a load balancer in front of several). One
sub-folder is one person, named after the folder; each photo becomes one sample.

Resumable, from what the API already says (nothing is kept on the client's side):

* the person of a folder is the oldest person with exactly that name (``GET /v1/persons?name=``, which
  matches substrings ignoring case, then filtered to equal names); it is created only when there is none
  (``new=True`` always creates one);
* a photo whose SHA-256 is already a sample of that person (``GET /v1/persons/{id}/faces`` lists each
  sample's ``image_digest``) is skipped without being uploaded; one that races another upload of the same
  bytes is answered 409 ``duplicate_face`` and counted as skipped too.

So an interrupted run, re-run, uploads only what is missing. Photos the service refuses (``no_face``,
``too_many_faces``, ``invalid_image``, ``payload_too_large``, ...) are listed with the code and message;
they are not stored, so a re-run tries them again. Errors that would hit every photo alike (the service
unreachable, 503 after the SDK's retries, a key without the operator role) stop the run; what was
enrolled until then stays, and the report says where it stopped.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from clients.loadtest import IMAGE_SUFFIXES
from clients.progress import ProgressBar
from clients.sdk import (
    ActiveFaceClient,
    APIError,
    Conflict,
    InvalidInput,
    PersonPublic,
    ServerError,
    TransportError,
)

__all__ = ["FolderImportReport", "PhotoRefused", "import_folder", "person_folders"]

logger = logging.getLogger(__name__)

# Persons are looked up by name a page at a time; a page of this many substring matches is rare.
_NAME_PAGE = 200


@dataclass(frozen=True, slots=True)
class PhotoRefused:
    """One photo the service refused: its path under the imported folder, the error code and message."""

    photo: str
    person: str
    code: str
    message: str


@dataclass(slots=True)
class PersonOutcome:
    name: str
    person_id: str
    status: Literal["created", "found"]
    imported: int = 0
    skipped: int = 0  # already a sample of this person
    refused: int = 0


@dataclass(slots=True)
class FolderImportReport:
    """What :func:`import_folder` did; :meth:`as_dict` is the ``--report`` JSON."""

    folder: str
    photos: int
    persons: list[PersonOutcome] = field(default_factory=list)
    refused: list[PhotoRefused] = field(default_factory=list)
    aborted: str | None = None
    seconds: float = 0.0

    @property
    def imported(self) -> int:
        return sum(p.imported for p in self.persons)

    @property
    def skipped(self) -> int:
        return sum(p.skipped for p in self.persons)

    def refused_by_reason(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for item in self.refused:
            counts[item.code] = counts.get(item.code, 0) + 1
        return dict(sorted(counts.items()))

    def as_dict(self) -> dict[str, Any]:
        return {
            "folder": self.folder,
            "photos": self.photos,
            "imported": self.imported,
            "skipped": self.skipped,
            "refused": len(self.refused),
            "refused_by_reason": self.refused_by_reason(),
            "persons_created": sum(p.status == "created" for p in self.persons),
            "persons_found": sum(p.status == "found" for p in self.persons),
            "seconds": round(self.seconds, 2),
            "aborted": self.aborted,
            "persons": [
                {
                    "name": p.name,
                    "id": p.person_id,
                    "status": p.status,
                    "imported": p.imported,
                    "skipped": p.skipped,
                    "refused": p.refused,
                }
                for p in self.persons
            ],
            "refused_photos": [
                {"photo": r.photo, "person": r.person, "code": r.code, "message": r.message}
                for r in self.refused
            ],
        }


def person_folders(root: Path) -> list[tuple[str, list[Path]]]:
    """``(name, photos)`` for every sub-folder of ``root`` holding photos (``clients.loadtest``'s image
    suffixes, any case), sorted by name, then photo."""
    folders = []
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        photos = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
        if photos:
            folders.append((folder.name, photos))
        else:
            logger.warning("skipping %s: no photos", folder)
    return folders


class _Aborted(Exception):
    """Another worker stopped the run; this one stops too."""


def import_folder(
    client: ActiveFaceClient,
    root: Path,
    *,
    new: bool = False,
    force: bool = False,
    concurrency: int = 1,
    progress: ProgressBar | None = None,
    folders: Sequence[tuple[str, list[Path]]] | None = None,
) -> FolderImportReport:
    """Enrol ``root``'s ``<person>/<photos>`` (or the given ``folders``) and report what happened.

    ``concurrency`` persons are imported at once (each over the same client; photos of one person go one
    after the other, so the person's lookup and skip list stay exact). ``progress`` is advanced once per
    photo with ``imported`` / ``skipped`` / ``refused``. ``force`` enrols photos below the service's
    quality bar too, flagged (without it they are refused as ``low_quality``).
    """
    started = time.monotonic()
    chosen = list(folders) if folders is not None else person_folders(root)
    report = FolderImportReport(folder=str(root), photos=sum(len(photos) for _, photos in chosen))
    lock = threading.Lock()
    stop = threading.Event()

    def run(name: str, photos: list[Path]) -> None:
        if stop.is_set():
            return
        try:
            _import_person(
                client,
                root,
                name,
                photos,
                new=new,
                force=force,
                report=report,
                lock=lock,
                progress=progress,
                stop=stop,
            )
        except _Aborted:
            return
        except (TransportError, APIError) as exc:
            with lock:
                if report.aborted is None:
                    report.aborted = f"{name}: {exc}"
            stop.set()

    if concurrency <= 1:
        for name, photos in chosen:
            run(name, photos)
    else:
        with ThreadPoolExecutor(max_workers=concurrency, thread_name_prefix="import") as pool:
            for future in [pool.submit(run, name, photos) for name, photos in chosen]:
                future.result()
    # Persons in folder order, whatever order the workers finished in.
    order = {name: i for i, (name, _) in enumerate(chosen)}
    report.persons.sort(key=lambda p: order[p.name])
    report.refused.sort(key=lambda r: (order[r.person], r.photo))
    report.seconds = time.monotonic() - started
    return report


def _import_person(
    client: ActiveFaceClient,
    root: Path,
    name: str,
    photos: list[Path],
    *,
    new: bool,
    force: bool,
    report: FolderImportReport,
    lock: threading.Lock,
    progress: ProgressBar | None,
    stop: threading.Event,
) -> None:
    found = None if new else _find_person(client, name)
    if found is None:
        outcome = PersonOutcome(name=name, person_id=client.create_person(name).id, status="created")
        have: set[str] = set()
    else:
        outcome = PersonOutcome(name=name, person_id=found.id, status="found")
        have = {face.image_digest for face in client.list_faces(found.id).items if not face.synthetic}
    with lock:
        report.persons.append(outcome)
    for photo in photos:
        if stop.is_set():
            raise _Aborted
        relative = str(photo.relative_to(root)) if photo.is_relative_to(root) else str(photo)
        data = photo.read_bytes()
        result = "skipped"
        if hashlib.sha256(data).hexdigest() in have:
            outcome.skipped += 1
        else:
            try:
                client.add_face(outcome.person_id, photo, force=force)
                outcome.imported += 1
                result = "imported"
            except Conflict as exc:
                if exc.code != "duplicate_face":
                    raise
                outcome.skipped += 1  # the same bytes arrived meanwhile (or twice in this folder)
            except (InvalidInput, ServerError) as exc:
                # A refusal of this photo (4xx) or a crash on it (500) is the report, not a reason to stop;
                # a 503 (after the SDK's retries) would hit every photo alike, so it stops the run.
                if exc.status == 503:
                    raise
                outcome.refused += 1
                result = "refused"
                with lock:
                    report.refused.append(
                        PhotoRefused(photo=relative, person=name, code=exc.code, message=exc.message)
                    )
        if progress is not None:
            progress.advance(result)


def _find_person(client: ActiveFaceClient, name: str) -> PersonPublic | None:
    """The oldest person named exactly ``name`` (the API's ``?name=`` matches substrings, any case)."""
    offset = 0
    while True:
        page = client.list_persons(offset=offset, limit=_NAME_PAGE, name=name)
        for person in page.items:
            if person.name == name:
                return person
        offset += len(page.items)
        if not page.items or offset >= page.total:
            return None
