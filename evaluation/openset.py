"""Open-set events drawn from face tables: galleries of any size, strangers from the same population.

The open-set model must hold on people and cameras it never saw, at any gallery size. This module makes
the labelled :class:`~service.calibration.fit.Event` lists that fit it and check it, from
:class:`~evaluation.face_table.FaceTable` rows (one vision pass per image and condition):

* a **split** says which rows may be enrolled and which may be queries (:class:`Split`): Pointing'04
  enrols near-frontal photos (|pan|, |tilt| ≤ 15) of one series and queries the other series (or the
  rest of the same one, for a fit); LFW (and an operator's folder, :func:`photo_split`) enrols up to
  three photos of a person and queries
  the rest;
* each **round** enrols ``size`` random identities that have a query left, and queries every query row
  of the enrolled identities (genuine) and of the others (strangers), capped per round;
* the gallery is always clean (enrolment is controlled); queries come from the table of the condition
  being measured, matched by image key.

Listing is the service's: per query, the :data:`service.recognition.SCORED_PERSONS` nearest persons by
their nearest sample.

Usage::

    split = photo_split(clean, part="test")
    events = draw_events(clean, degraded, split, size=128, rounds=3, seed=0)
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from evaluation.face_table import FaceTable
from service.calibration import ConfidenceModel, FaceContext
from service.calibration.fit import Episode, EpisodeView, Event, answer_confidences, ece
from service.recognition import COHORT_FACES, SCORED_PERSONS

__all__ = [
    "EPISODE_THETA",
    "Split",
    "draw_episodes",
    "draw_events",
    "identity_part",
    "open_set_rates",
    "photo_split",
    "pointing04_split",
    "query_rows",
]


@dataclass(frozen=True, slots=True)
class Split:
    """Row masks over a clean table: which rows may be enrolled, which may be queries."""

    enrol: npt.NDArray[np.bool_]
    query: npt.NDArray[np.bool_]


def identity_part(identity: str) -> str:
    """ "fit" or "test": a stable, identity-disjoint half of a population (by a digest of the name)."""
    return "fit" if hashlib.sha256(identity.encode()).digest()[0] % 2 == 0 else "test"


def pointing04_split(table: FaceTable, *, enrol_series: str, query_series: str) -> Split:
    """Enrol near-frontal photos of ``enrol_series``; query ``query_series`` (|tilt| ≤ 30), the
    enrolment photos excluded when both are the same series."""
    frontal = (np.abs(table.pan) <= 15) & (np.abs(table.tilt) <= 15)
    enrol = (table.series == enrol_series) & frontal
    query = (table.series == query_series) & (np.abs(table.tilt) <= 30) & ~enrol
    return Split(enrol=enrol, query=query)


def photo_split(table: FaceTable, *, part: str | None = None, per_person: int = 3) -> Split:
    """For photo collections (LFW, an operator's folder): enrol up to ``per_person`` photos of each
    person with two or more (always leaving one to query); every other photo is a query. ``part`` keeps
    one identity-disjoint half (:func:`identity_part`)."""
    enrol = np.zeros(len(table), dtype=bool)
    keep = np.ones(len(table), dtype=bool)
    if part is not None:
        keep = np.array([identity_part(str(i)) == part for i in table.identities], dtype=bool)
    for identity in np.unique(table.identities[keep]):
        rows = np.flatnonzero((table.identities == identity) & keep)
        if len(rows) >= 2:
            enrol[np.sort(rows)[: min(per_person, len(rows) - 1)]] = True
    return Split(enrol=enrol & keep, query=keep & ~enrol)


def query_rows(clean: FaceTable, degraded: FaceTable) -> npt.NDArray[np.int64]:
    """Index into ``degraded`` of each clean row's image (-1 where the degraded image showed no face)."""
    where = {k: i for i, k in enumerate(degraded.keys.tolist())}
    return np.array([where.get(k, -1) for k in clean.keys.tolist()], dtype=np.int64)


def _rounds(
    identities: npt.NDArray[np.str_], split: Split, size: int, rounds: int, rng: np.random.Generator
) -> Iterator[npt.NDArray[np.str_]]:
    # Only identities with an enrolment photo AND a query photo can be enrolled: their queries are the
    # genuine side. Identities without enrolment photos are strangers in every round.
    eligible = np.intersect1d(np.unique(identities[split.enrol]), np.unique(identities[split.query]))
    if len(eligible) < size + 1:
        raise ValueError(f"{len(eligible)} identities can be enrolled; a gallery of {size} needs more")
    for _ in range(rounds):
        yield rng.choice(eligible, size=size, replace=False)


def _cohort_sample(faces: int, rng: np.random.Generator) -> npt.NDArray[np.int64]:
    """Which gallery faces form the cohort: all, or COHORT_FACES of them drawn once per gallery."""
    if faces <= COHORT_FACES:
        return np.arange(faces)
    return np.sort(rng.choice(faces, size=COHORT_FACES, replace=False))


@dataclass(frozen=True, slots=True)
class _Listing:
    """One query face scored against a gallery, as the service lists it."""

    distances: tuple[float, ...]
    persons: tuple[str, ...]
    samples: tuple[int, ...]
    ctx: FaceContext


class _Gallery:
    """The enrolment photos of ``enrolled`` identities, scored as the service scores a face."""

    def __init__(
        self, clean: FaceTable, split: Split, enrolled: npt.NDArray[np.str_], rng: np.random.Generator
    ):
        self.in_gallery = np.isin(clean.identities, enrolled)
        rows = np.flatnonzero(split.enrol & self.in_gallery)
        self.owners, owner_index = np.unique(clean.identities[rows], return_inverse=True)
        order = np.argsort(owner_index, kind="stable")
        self.owner_index = owner_index[order]
        self.starts = np.flatnonzero(np.r_[True, self.owner_index[1:] != self.owner_index[:-1]])
        self.vectors = clean.embeddings[rows[order]].astype(np.float64)
        self.per_owner = np.bincount(self.owner_index, minlength=len(self.owners))
        self.cohort = _cohort_sample(len(rows), rng)

    @property
    def size(self) -> int:
        return len(self.owners)

    def listings(self, table: FaceTable, rows: npt.NDArray[np.int64]) -> list[_Listing]:
        """Each of ``table``'s ``rows`` scored: the nearest persons by their nearest sample, and the
        face's context with the deployment's own impostors as its cohort (the service's rule,
        :mod:`service.recognition`: a sample of enrolled faces, the nearest person's excluded)."""
        sims = table.embeddings[rows].astype(np.float64) @ self.vectors.T
        per_person = np.maximum.reduceat(sims, self.starts, axis=1)
        k = min(SCORED_PERSONS, per_person.shape[1])
        top = np.argsort(-per_person, axis=1, kind="stable")[:, :k]
        out = []
        for qi, (row, listed) in enumerate(zip(rows, top, strict=True)):
            keep = self.cohort[self.owner_index[self.cohort] != listed[0]]
            cohort = sims[qi, keep]
            persons = len(np.unique(self.owner_index[keep]))
            best = per_person[qi, listed]
            ctx = FaceContext(
                yaw=float(table.yaw[row]),
                pitch=float(table.pitch[row]),
                det_score=float(table.det_score[row]),
                face_size=float(table.face_size[row]),
                quality=float(table.norm[row]),
                embedding=table.embeddings[row],
                gallery_cohort=(float(cohort.mean()), float(cohort.var()), persons) if persons else None,
            )
            out.append(
                _Listing(
                    distances=tuple(
                        float(d) for d in np.sqrt(np.maximum(0.0, 2.0 - 2.0 * np.clip(best, -1, 1)))
                    ),
                    persons=tuple(str(p) for p in self.owners[listed]),
                    samples=tuple(int(c) for c in self.per_owner[listed]),
                    ctx=ctx,
                )
            )
        return out


def draw_events(
    clean: FaceTable,
    degraded: FaceTable,
    split: Split,
    *,
    size: int,
    rounds: int,
    seed: int,
    max_queries: int = 1500,
    condition: str | None = None,
) -> tuple[list[Event], npt.NDArray[np.bool_]]:
    """Events of ``rounds`` galleries of ``size`` persons (see the module docstring), and per event
    whether its face's identity is enrolled; per round at most ``max_queries`` genuine and as many
    stranger queries."""
    rng = np.random.default_rng(seed)
    to_degraded = query_rows(clean, degraded)
    label = condition if condition is not None else degraded.condition
    out: list[Event] = []
    known: list[bool] = []
    for enrolled in _rounds(clean.identities, split, size, rounds, rng):
        gallery = _Gallery(clean, split, enrolled, rng)
        candidates = np.flatnonzero(split.query & (to_degraded >= 0))
        genuine = candidates[gallery.in_gallery[candidates]]
        strangers = candidates[~gallery.in_gallery[candidates]]
        if len(genuine) > max_queries:
            genuine = rng.choice(genuine, size=max_queries, replace=False)
        if len(strangers) > max_queries:
            strangers = rng.choice(strangers, size=max_queries, replace=False)
        queries = np.concatenate([genuine, strangers])
        for query, listing in zip(queries, gallery.listings(degraded, to_degraded[queries]), strict=True):
            truth = str(clean.identities[query])
            out.append(
                Event(
                    listing.distances,
                    listing.ctx,
                    listing.persons.index(truth) if truth in listing.persons else None,
                    condition=label,
                    enrolled=gallery.size,
                    samples=listing.samples,
                )
            )
            known.append(bool(gallery.in_gallery[query]))
    return out, np.asarray(known, dtype=bool)


#: The moves of a virtual robot's episode, in degrees of pan (Pointing'04's grid is 15°): two steps
#: towards frontal, two away from it, one jump to frontal (the moves of ``pose-steps``, ``random`` and
#: ``frontal-jump``).
EPISODE_THETA = 15.0


def draw_episodes(
    clean: FaceTable, degraded: FaceTable, split: Split, *, size: int, rounds: int, seed: int
) -> list[Episode]:
    """Episodes (for the session operating point) over ``rounds`` galleries of ``size`` persons: from
    every query face on a pose grid (Pointing'04), the views a virtual robot would see next along its
    (identity, series, tilt) row."""
    rng = np.random.default_rng(seed)
    to_degraded = query_rows(clean, degraded)
    grid = {
        (str(clean.identities[i]), str(clean.series[i]), float(clean.tilt[i]), float(clean.pan[i])): i
        for i in range(len(clean))
        if to_degraded[i] >= 0 and np.isfinite(clean.pan[i])
    }
    out: list[Episode] = []
    for enrolled in _rounds(clean.identities, split, size, rounds, rng):
        gallery = _Gallery(clean, split, enrolled, rng)
        rows = np.array(sorted(grid.values()), dtype=np.int64)
        listed = dict(zip(rows.tolist(), gallery.listings(degraded, to_degraded[rows]), strict=True))
        for start in np.flatnonzero(split.query & (to_degraded >= 0) & np.isfinite(clean.pan)):
            ident, series, tilt, pan = (
                str(clean.identities[start]),
                str(clean.series[start]),
                float(clean.tilt[start]),
                float(clean.pan[start]),
            )
            towards = -1.0 if pan > 0 else 1.0
            for path in ((towards, 2 * towards), (-towards, -2 * towards), (None,)):
                pans = [pan + EPISODE_THETA * step for step in path] if path[0] is not None else [0.0]
                views = [listed[int(start)]]
                for p in pans:
                    row = grid.get((ident, series, tilt, p))
                    if row is None:
                        break
                    views.append(listed[row])
                if len(views) >= 2 and not (path[0] is None and pan == 0.0):
                    out.append(
                        Episode(
                            views=tuple(
                                EpisodeView(tuple(zip(v.persons, v.distances, strict=True)), v.ctx, v.samples)
                                for v in views
                            ),
                            identity=ident if gallery.in_gallery[start] else None,
                            enrolled=gallery.size,
                        )
                    )
    return out


def open_set_rates(
    model: ConfidenceModel, events: list[Event], known: npt.NDArray[np.bool_], target_far: float
) -> dict[str, float]:
    """Single-frame open-set rates of ``events`` at ``target_far``: strangers named, enrolled named
    right and its ceiling (the nearest person is right), ECE of the nearest person's posterior, and the
    largest sum of a face's candidates' confidences (over the first 500 events; never above 1)."""
    conf, right = answer_confidences(model, events)
    named = conf >= model.min_confidence(target_far)
    strangers = ~known
    sums = [
        sum(model.posterior(e.distances, e.ctx, enrolled=e.enrolled, samples=e.samples)[0])
        for e in events[:500]
    ]
    return {
        "strangers_named": float(named[strangers].mean()) if strangers.any() else float("nan"),
        "named_right": float((named & right)[known].mean()) if known.any() else float("nan"),
        "ceiling": float(right[known].mean()) if known.any() else float("nan"),
        "ece": ece(conf, right),
        "max_sum": float(max(sums)) if sums else 0.0,
        "strangers": int(strangers.sum()),
        "enrolled": int(known.sum()),
    }
