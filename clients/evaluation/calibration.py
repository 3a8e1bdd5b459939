"""Labelled open-set events for fitting and checking the confidence model.

An event is one query face against one gallery (:class:`service.calibration.fit.Event`). Galleries are
drawn as in the open-set protocols: in each round a random half of the identities is enrolled (their
enrolment-eligible faces; on odd rounds one of them per person), and every query face of every identity
is scored against it, so about half of the queries are strangers. Distances are per person (the nearest
sample), the :data:`service.recognition.SCORED_PERSONS` nearest persons are listed, exactly as the
service lists them.

On Pointing'04 the model is fitted on **series 1 only** (enrolment: |yaw| ≤ 15, |tilt| ≤ 15; queries:
|tilt| ≤ 30, every yaw) and checked on series-2 queries against series-1 galleries, clean and under
every degradation (``bench/fit_confidence.py``). ``activeface calibrate DIR`` fits the same way on an
operator's own labelled folder, every image being both enrolment- and query-eligible.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from service.calibration import FaceContext
from service.calibration.fit import Event
from service.recognition import SCORED_PERSONS

__all__ = ["LabelledFace", "build_events"]


@dataclass(frozen=True, slots=True, eq=False)
class LabelledFace:
    """One detected face of a labelled image: its identity, unit embedding and context."""

    identity: str
    embedding: np.ndarray
    ctx: FaceContext
    key: str  # the image it came from (a face is never its own gallery sample)


def _events_for(gallery: Sequence[LabelledFace], queries: Sequence[LabelledFace]) -> list[Event]:
    if not gallery or not queries:
        return []
    people = sorted({g.identity for g in gallery})
    person_index = {p: i for i, p in enumerate(people)}
    g = np.stack([f.embedding for f in gallery]).astype(np.float64)
    owner = np.array([person_index[f.identity] for f in gallery])
    q = np.stack([f.embedding for f in queries]).astype(np.float64)
    dist = np.sqrt(np.maximum(0.0, 2.0 - 2.0 * np.clip(q @ g.T, -1.0, 1.0)))
    per_person = np.full((len(queries), len(people)), np.inf)
    for j in range(len(people)):
        per_person[:, j] = dist[:, owner == j].min(axis=1)
    events = []
    for i, face in enumerate(queries):
        order = np.argsort(per_person[i], kind="stable")[:SCORED_PERSONS]
        listed = [people[j] for j in order]
        truth = listed.index(face.identity) if face.identity in listed else None
        events.append(Event(tuple(float(per_person[i, j]) for j in order), face.ctx, truth))
    return events


def build_events(
    enrol_pool: Sequence[LabelledFace],
    query_pool: Sequence[LabelledFace],
    *,
    rounds: int = 12,
    seed: int = 0,
) -> list[Event]:
    """Events over ``rounds`` random half-enrolments (see the module docstring).

    A query whose image is in the round's gallery is skipped (it would match itself at distance 0).
    """
    identities = sorted({f.identity for f in enrol_pool})
    if len(identities) < 2:
        raise ValueError("calibration needs at least two identities with an enrolment image")
    rng = np.random.default_rng(seed)
    events: list[Event] = []
    for r in range(rounds):
        order = list(rng.permutation(len(identities)))
        half = (len(identities) + (r % 2)) // 2
        enrolled = {identities[i] for i in order[: max(1, half)]}
        gallery: list[LabelledFace] = []
        for person in sorted(enrolled):
            faces = [f for f in enrol_pool if f.identity == person]
            if r % 2 == 1 and len(faces) > 1:
                faces = [faces[int(rng.integers(len(faces)))]]
            gallery.extend(faces)
        taken = {f.key for f in gallery}
        queries = [f for f in query_pool if f.key not in taken]
        events.extend(_events_for(gallery, queries))
    return events
