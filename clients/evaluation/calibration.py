"""Labelled open-set events for fitting and checking the confidence model.

An event is one query face against one gallery (:class:`service.calibration.fit.Event`). Galleries are
drawn as in the open-set protocols: in each round a random half of the identities is enrolled (their
enrolment-eligible faces; on odd rounds one of them per person), and every query face of every identity
is scored against it, so about half of the queries are strangers. Distances are per person (the nearest
sample), the :data:`service.recognition.SCORED_PERSONS` nearest persons are listed, exactly as the
service lists them.

**Episodes** (:func:`build_episodes`, for the session operating point) are drawn over the same
galleries: from each query face with a pose label, the views a virtual robot would see next along its
(identity, series, tilt) row — two moves of θ towards frontal, two away from it, and one jump to yaw 0
(the moves of ``pose-steps``, ``random`` and ``frontal-jump``).

On Pointing'04 the model is fitted on **series 1 only** (enrolment: |yaw| ≤ 15, |tilt| ≤ 15; queries:
|tilt| ≤ 30, every yaw) and checked on series-2 queries against series-1 galleries, clean and under
every degradation (``bench/fit_confidence.py``). ``activeface calibrate DIR`` fits the same way on an
operator's own labelled folder, every image being both enrolment- and query-eligible.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from service.calibration import FaceContext
from service.calibration.fit import Episode, EpisodeView, Event
from service.recognition import SCORED_PERSONS

__all__ = ["LabelledFace", "PoseLabel", "build_episodes", "build_events"]

#: A face's place in a dataset's pose grid: (series, tilt, yaw) in degrees, from the dataset's labels.
PoseLabel = tuple[str, float, float]


@dataclass(frozen=True, slots=True, eq=False)
class LabelledFace:
    """One detected face of a labelled image: its identity, unit embedding and context."""

    identity: str
    embedding: np.ndarray
    ctx: FaceContext
    key: str  # the image it came from (a face is never its own gallery sample)
    pose_label: PoseLabel | None = None  # None: not on a pose grid (no episodes start here)


def _listed(
    gallery: Sequence[LabelledFace], queries: Sequence[LabelledFace]
) -> list[list[tuple[str, float]]]:
    """Per query, the :data:`SCORED_PERSONS` nearest persons ``(identity, distance)``, nearest first."""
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
    out = []
    for i in range(len(queries)):
        order = np.argsort(per_person[i], kind="stable")[:SCORED_PERSONS]
        out.append([(people[j], float(per_person[i, j])) for j in order])
    return out


def _galleries(
    enrol_pool: Sequence[LabelledFace], rounds: int, seed: int
) -> Iterator[tuple[list[LabelledFace], set[str]]]:
    """Each round's gallery and the identities it enrols (see the module docstring)."""
    identities = sorted({f.identity for f in enrol_pool})
    if len(identities) < 2:
        raise ValueError("calibration needs at least two identities with an enrolment image")
    rng = np.random.default_rng(seed)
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
        yield gallery, enrolled


def build_events(
    enrol_pool: Sequence[LabelledFace],
    query_pool: Sequence[LabelledFace],
    *,
    rounds: int = 12,
    seed: int = 0,
    condition: str = "",
) -> list[Event]:
    """Events over ``rounds`` random half-enrolments (see the module docstring), each labelled with the
    image ``condition`` the queries were seen under.

    A query whose image is in the round's gallery is skipped (it would match itself at distance 0).
    """
    events: list[Event] = []
    for gallery, _ in _galleries(enrol_pool, rounds, seed):
        taken = {f.key for f in gallery}
        queries = [f for f in query_pool if f.key not in taken]
        for face, listed in zip(queries, _listed(gallery, queries), strict=True):
            names = [p for p, _ in listed]
            truth = names.index(face.identity) if face.identity in names else None
            events.append(Event(tuple(d for _, d in listed), face.ctx, truth, condition))
    return events


def build_episodes(
    enrol_pool: Sequence[LabelledFace],
    query_pool: Sequence[LabelledFace],
    *,
    theta: float = 15.0,
    rounds: int = 6,
    seed: int = 0,
) -> list[Episode]:
    """Virtual-robot episodes over ``rounds`` random half-enrolments (see the module docstring).

    Only faces with a :attr:`LabelledFace.pose_label` take part; a face in the round's gallery is never
    a view (it would match itself). A path is cut where its row has no face at the next yaw.
    """
    episodes: list[Episode] = []
    for gallery, enrolled in _galleries(enrol_pool, rounds, seed):
        taken = {f.key for f in gallery}
        queries = [f for f in query_pool if f.key not in taken and f.pose_label is not None]
        views: dict[tuple[str, str, float, float], EpisodeView] = {}
        for face, listed in zip(queries, _listed(gallery, queries), strict=True):
            if face.pose_label is not None:
                series, tilt, yaw = face.pose_label
                views[(face.identity, series, tilt, yaw)] = EpisodeView(tuple(listed), face.ctx)
        for (identity, series, tilt, yaw), first in views.items():
            if abs(yaw) < theta:
                continue  # a near-frontal first view: the pose policies answer without moving
            towards = -theta if yaw > 0 else theta
            paths = ([yaw + towards, yaw + 2 * towards], [yaw - towards, yaw - 2 * towards], [0.0])
            for path in paths:
                seen = [first]
                for next_yaw in path:
                    view = views.get((identity, series, tilt, next_yaw))
                    if view is None:
                        break
                    seen.append(view)
                if len(seen) > 1:
                    episodes.append(Episode(tuple(seen), identity if identity in enrolled else None))
    return episodes
