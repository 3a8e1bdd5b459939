"""Corrections ("that's not X", issue 22): mark an answer as wrong, so that face is not named X again.

Two ways to name the wrong answer:

* **a session** (:func:`correct_session`): its answer named X; the correction links every real frame's
  target embedding the answer was decided on (:attr:`SessionRecord.frame_embeddings`) to X. Robot keys
  may correct their own sessions (the robot heard "I'm not X"), operator keys any session.
* **an image** (:func:`correct_image`): a ``/v1/recognize`` answer is stateless, so the client posts the
  image again with the person it was wrongly named as; its face ``face_index`` (largest first, as
  ``/v1/recognize`` lists them) is linked. Operator keys only: an image needs no session the caller ran,
  so a robot key could otherwise blind the fleet to anyone whose photo it holds.

Both go to :meth:`gallery.service.Gallery.add_correction`, which stores the link (with the key id and
the time) in the shared gallery store, where every replica's recognizer reads it
(:mod:`service.recognition`, ``ACTIVEFACE_CORRECTION_RADIUS``).
"""

from __future__ import annotations

import hashlib

import numpy as np

from common.errors import NoFace, NothingNamed, Unprocessable
from gallery.models import Correction
from service.core import Core
from service.sessions import owned

__all__ = ["correct_image", "correct_session"]


def correct_session(core: Core, *, session_id: str, key_id: str, any_session: bool) -> Correction:
    """Link the frames of session ``session_id`` to the person its answer named.

    ``any_session``: the caller may correct sessions other keys started (operator); otherwise only its
    own (``SessionNotFound`` for another's, as for an unknown id). ``NothingNamed`` if the answer named
    nobody; ``CorrectionExists`` if this session was already corrected.
    """
    record = core.sessions.get(session_id=session_id)
    if not any_session:
        record = owned(record, key_id=key_id)
    identity = (record.last_decision or {}).get("identity")
    if not isinstance(identity, dict) or not identity.get("person_id"):
        raise NothingNamed(
            f"session {session_id!r} named nobody: there is no wrong name to correct",
            detail={"session_id": session_id},
        )
    frames = record.frame_embeddings or ([record.target_embedding] if record.target_embedding else [])
    if not frames:
        raise NothingNamed(f"session {session_id!r} saw no face", detail={"session_id": session_id})
    return core.gallery.add_correction(
        person_id=str(identity["person_id"]),
        embeddings=np.asarray(frames, dtype=np.float32),
        origin="session",
        source=session_id,
        created_by=key_id,
    )


def correct_image(
    core: Core, *, data: bytes, media_type: str | None, person_id: str, face_index: int, key_id: str
) -> Correction:
    """Link face ``face_index`` of an image (largest first) to ``person_id``: "this is not that person".

    ``IdentityNotFound`` before any model runs; image errors as :meth:`Core.decode`; ``NoFace``, or
    ``Unprocessable`` for a face index out of range; ``CorrectionExists`` if these bytes were already
    corrected for this person.
    """
    core.gallery.get_person(person_id=person_id)
    image = core.decode(data, media_type=media_type)
    faces = core.pipeline.analyze(image.pixels).faces
    if not faces:
        raise NoFace("no face was found in the image to correct", detail={"faces_found": 0})
    if not 0 <= face_index < len(faces):
        raise Unprocessable(f"face_index {face_index} is out of range", detail={"faces_found": len(faces)})
    return core.gallery.add_correction(
        person_id=person_id,
        embeddings=faces[face_index].embedding[None, :],
        origin="image",
        source=hashlib.sha256(data).hexdigest(),
        created_by=key_id,
    )
