"""Evaluation protocols: which images are enrolled and which are queries, for any ``manifest.csv`` dataset.

Everything is selected by ``yaw_deg`` (ActiveFace's convention: > 0 when the nose points towards the
image's right), ``tilt_deg``, ``series`` and ``identity`` — never by file names or a dataset's own pan
sign — so the same protocol runs unchanged on a held-out dataset. Ranges are closed intervals.

* **(a) paper**: gallery = every series, yaw ∈ [0, +15], tilt ∈ [-30, +30]; queries = every series,
  yaw ∈ [+30, +90], tilt ∈ [-30, +30]. On Pointing'04 (yaw = -pan) this is the paper's "gallery pan
  -15/0, queries pan -90..-30".
* **(b) one frontal enrollment**: gallery = per identity, the most frontal image (smallest |yaw|, then
  smallest |tilt|) of its first series in sorted order; queries = the identity's OTHER series, yaw ∈
  [+30, +90], tilt ∈ [-30, +30].
* **(c) distant robot**: (b) with every query frame (and every later frame of the virtual robot)
  downscaled ×4; the gallery stays full-size.
* **(d) both sides**: (b) with queries |yaw| ∈ [30, 90] on both sides of the semicircle.
* **(e) open set**: every other identity (sorted) is enrolled with its first series' images at
  |yaw| ≤ 15, |tilt| ≤ 15; queries come from EVERY identity's other series, yaw ∈ [+30, +90], tilt ∈
  [-30, +30], so about half of the queries are strangers, who must be answered "unknown".
* **(f) open set, one image**: (e) with one enrolment image per person (the most frontal image of its
  first series) — on Pointing'04, series 1 pan 0 tilt 0: the setting of issue 9's table.
* **(g) open set, tilted queries** (issue 15, for moves in pitch): (e)'s gallery; queries from every
  identity's other series at |tilt| = 60 (looking well up or down) and yaw ∈ [-90, +90], both sides.
  A pan-only robot can fix the yaw but never the tilt; a two-axis one can move its camera towards it.
* **(h) open set, tilted queries, one image**: (g) with one enrolment image per person, as (f).

An identity recorded in a single series has no "other series": for (b)-(d) its queries come from that
series (a same-session query, easier), and the split says so in :attr:`Split.notes`.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Literal

from evaluation.datasets import Dataset, DatasetImage

__all__ = ["DEFAULT_STEPS", "PROTOCOLS", "DegreeRange", "EvalProtocol", "Split", "protocol_names", "select"]

logger = logging.getLogger(__name__)

_EPS = 1e-6

#: The N (most moves) values every protocol is evaluated at.
DEFAULT_STEPS: tuple[int, ...] = (1, 2, 4)


@dataclass(frozen=True, slots=True)
class DegreeRange:
    """A closed interval of degrees; with ``both_sides`` it applies to the absolute value.

    >>> 45.0 in DegreeRange(30, 90), -45.0 in DegreeRange(30, 90), -45.0 in DegreeRange(30, 90, True)
    (True, False, True)
    """

    low: float
    high: float
    both_sides: bool = False

    def __post_init__(self) -> None:
        if self.low > self.high:
            raise ValueError(f"empty range [{self.low}, {self.high}]")

    def __contains__(self, value: object) -> bool:
        if not isinstance(value, int | float):
            return False
        v = abs(value) if self.both_sides else value
        return self.low - _EPS <= v <= self.high + _EPS

    def describe(self, name: str) -> str:
        """``"yaw +30..+90°"``, ``"|yaw| 30..90°"`` or, for one value, ``"|tilt| 60°"``."""
        if self.low == self.high:
            return f"|{name}| {self.low:g}°" if self.both_sides else f"{name} {self.low:+g}°"
        if self.both_sides:
            return f"|{name}| {self.low:g}..{self.high:g}°"
        return f"{name} {self.low:+g}..{self.high:+g}°"


@dataclass(frozen=True, slots=True, kw_only=True)
class EvalProtocol:
    """How one protocol splits a dataset into gallery and queries (see the module docstring).

    Parameters:
        key: short name (``"a"``).
        title: one line for the report.
        gallery: ``"range"`` (every image of every series within ``gallery_yaw``/``gallery_tilt``) or
            ``"first_series_frontal"`` (one image per identity).
        gallery_yaw, gallery_tilt: the ranges for ``"range"`` galleries.
        query_series: ``"all"`` or ``"other"`` (every series but the identity's enrollment series).
        query_yaw, query_tilt: the query ranges.
        query_scale: queries (and the robot's later frames) are resized by this factor.
        enrol: ``"all"`` identities, or ``"alternate"``: every other identity in sorted order (the
            rest are strangers whose queries are kept).
        gallery_series: ``"range"`` galleries from ``"all"`` series or only the ``"first"``.
    """

    key: str
    title: str
    gallery: Literal["range", "first_series_frontal"]
    gallery_yaw: DegreeRange = DegreeRange(0, 15)
    gallery_tilt: DegreeRange = DegreeRange(-30, 30)
    query_series: Literal["all", "other"]
    query_yaw: DegreeRange
    query_tilt: DegreeRange = DegreeRange(-30, 30)
    query_scale: float = 1.0
    enrol: Literal["all", "alternate"] = "all"
    gallery_series: Literal["all", "first"] = "all"

    def describe(self) -> str:
        """The protocol in one sentence, for the report."""
        if self.gallery == "range":
            where = "every series" if self.gallery_series == "all" else "the first series"
            enrolled = f"{where}, {self.gallery_yaw.describe('yaw')}, {self.gallery_tilt.describe('tilt')}"
        else:
            enrolled = "one image per identity: the most frontal image of its first series"
        if self.enrol == "alternate":
            enrolled = f"every other identity (the rest are strangers), {enrolled}"
        series = "every series" if self.query_series == "all" else "the other series"
        scale = f", downscaled ×{1 / self.query_scale:g}" if self.query_scale != 1.0 else ""
        return (
            f"gallery: {enrolled}; queries: {series}, {self.query_yaw.describe('yaw')}, "
            f"{self.query_tilt.describe('tilt')}{scale}"
        )


PROTOCOLS: Mapping[str, EvalProtocol] = MappingProxyType(
    {
        p.key: p
        for p in (
            EvalProtocol(
                key="a",
                title="paper split: gallery yaw 0/+15, queries yaw +30..+90",
                gallery="range",
                query_series="all",
                query_yaw=DegreeRange(30, 90),
            ),
            EvalProtocol(
                key="b",
                title="one frontal enrollment, queries from the other series",
                gallery="first_series_frontal",
                query_series="other",
                query_yaw=DegreeRange(30, 90),
            ),
            EvalProtocol(
                key="c",
                title="(b) with queries downscaled ×4",
                gallery="first_series_frontal",
                query_series="other",
                query_yaw=DegreeRange(30, 90),
                query_scale=0.25,
            ),
            EvalProtocol(
                key="d",
                title="(b) with queries on both sides (|yaw| 30..90)",
                gallery="first_series_frontal",
                query_series="other",
                query_yaw=DegreeRange(30, 90, both_sides=True),
            ),
            EvalProtocol(
                key="e",
                title="open set: half the people enrolled, queries from everyone",
                gallery="range",
                gallery_yaw=DegreeRange(-15, 15),
                gallery_tilt=DegreeRange(-15, 15),
                gallery_series="first",
                query_series="other",
                query_yaw=DegreeRange(30, 90),
                enrol="alternate",
            ),
            EvalProtocol(
                key="f",
                title="open set with one enrolment image per person",
                gallery="first_series_frontal",
                query_series="other",
                query_yaw=DegreeRange(30, 90),
                enrol="alternate",
            ),
            EvalProtocol(
                key="g",
                title="open set, queries at tilt ±60 and yaw -90..+90 (moves in two axes)",
                gallery="range",
                gallery_yaw=DegreeRange(-15, 15),
                gallery_tilt=DegreeRange(-15, 15),
                gallery_series="first",
                query_series="other",
                query_yaw=DegreeRange(-90, 90),
                query_tilt=DegreeRange(60, 60, both_sides=True),
                enrol="alternate",
            ),
            EvalProtocol(
                key="h",
                title="(g) with one enrolment image per person",
                gallery="first_series_frontal",
                query_series="other",
                query_yaw=DegreeRange(-90, 90),
                query_tilt=DegreeRange(60, 60, both_sides=True),
                enrol="alternate",
            ),
        )
    }
)


def protocol_names() -> tuple[str, ...]:
    return tuple(PROTOCOLS)


@dataclass(frozen=True, slots=True)
class Split:
    """A protocol applied to a dataset: enrolled images and query images (sorted, deterministic)."""

    protocol: EvalProtocol
    gallery: tuple[DatasetImage, ...]
    queries: tuple[DatasetImage, ...]
    notes: tuple[str, ...] = ()


def _sort_key(img: DatasetImage) -> tuple[str, str, float, float, str]:
    return (img.identity, img.series, img.tilt_deg, img.yaw_deg, img.path.as_posix())


def _most_frontal(images: Sequence[DatasetImage]) -> DatasetImage | None:
    if not images:
        return None
    return min(images, key=lambda i: (abs(i.yaw_deg), abs(i.tilt_deg), _sort_key(i)))


def select(protocol: EvalProtocol, dataset: Dataset) -> Split:
    """Apply ``protocol`` to ``dataset``.

    Raises ValueError when the protocol yields no gallery or no queries on this dataset.
    """
    notes: list[str] = []
    gallery: list[DatasetImage] = []
    queries: list[DatasetImage] = []
    by_identity: dict[str, list[DatasetImage]] = {}
    for img in dataset.images:
        by_identity.setdefault(img.identity, []).append(img)

    single_series: list[str] = []
    identities = sorted(by_identity)
    members = set(identities[::2]) if protocol.enrol == "alternate" else set(identities)
    for identity in identities:
        images = by_identity[identity]
        series = sorted({img.series for img in images})
        enrollment_series = series[0]
        if identity not in members:
            enrolled = []
        elif protocol.gallery == "range":
            enrolled = [
                i
                for i in images
                if i.yaw_deg in protocol.gallery_yaw
                and i.tilt_deg in protocol.gallery_tilt
                and (protocol.gallery_series == "all" or i.series == enrollment_series)
            ]
        else:
            frontal = _most_frontal([i for i in images if i.series == enrollment_series])
            enrolled = [frontal] if frontal is not None else []
        gallery.extend(enrolled)

        if protocol.query_series == "all" or len(series) == 1:
            query_pool = images
            if protocol.query_series == "other":
                single_series.append(identity)
        else:
            query_pool = [i for i in images if i.series != enrollment_series]
        taken = set(enrolled)
        queries.extend(
            i
            for i in query_pool
            if i.yaw_deg in protocol.query_yaw and i.tilt_deg in protocol.query_tilt and i not in taken
        )
    if single_series:
        notes.append(
            f"{len(single_series)} identities have a single series; their queries come from the "
            f"enrollment series (same session): {', '.join(single_series[:5])}"
            + (" …" if len(single_series) > 5 else "")
        )
        logger.warning("protocol %s: %s", protocol.key, notes[-1])
    if not gallery:
        raise ValueError(f"protocol {protocol.key}: no gallery image in dataset {dataset.name!r}")
    if not queries:
        raise ValueError(f"protocol {protocol.key}: no query image in dataset {dataset.name!r}")
    gallery_ids = {i.identity for i in gallery}
    orphans = sorted({q.identity for q in queries} - gallery_ids)
    if protocol.enrol == "alternate":
        notes.append(f"{len(orphans)} of {len(identities)} identities are strangers (not enrolled)")
    elif orphans:
        # A query whose identity is not enrolled can only be answered wrongly; that is not what a
        # closed-set protocol measures, so it is dropped (and said).
        queries = [q for q in queries if q.identity in gallery_ids]
        notes.append(f"queries of {len(orphans)} identities without a gallery image dropped")
    return Split(
        protocol=protocol,
        gallery=tuple(sorted(gallery, key=_sort_key)),
        queries=tuple(sorted(queries, key=_sort_key)),
        notes=tuple(notes),
    )
