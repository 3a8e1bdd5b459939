"""The in-process evaluation: enroll a protocol's gallery, run every policy's episodes, score them.

All vision is precomputed by :class:`~evaluation.analysis.AnalysisCache`; what runs per episode
is the policy state machine (:func:`evaluation.episode.run_episode`), a virtual robot over the dataset
grid and gallery searches (memoised per view), so dozens of policy configurations cost seconds.

Usage::

    splits = [select(PROTOCOLS[k], dataset) for k in "abcd"]
    caches = {1.0: AnalysisCache(...), 0.25: AnalysisCache(..., scale=0.25)}
    config = EvalConfig(theta=15.0, threshold=1.128)
    prepare(dataset, splits, caches, config)          # the slow part, in a thread pool
    results = [evaluate_split(dataset, s, caches, config) for s in splits]
"""

from __future__ import annotations

import logging
import math
import time
import zlib
from collections import Counter, defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from evaluation.analysis import AnalysisCache
from evaluation.datasets import Dataset, DatasetImage
from evaluation.episode import run_episode
from evaluation.metrics import (
    MoveSummary,
    OpenSet,
    Outcome,
    accuracy,
    gap_closure,
    move_summary,
    open_set,
    oracle_correct,
    percent,
)
from evaluation.protocols import Split
from evaluation.scorer import CachedScorer, EnrolledGallery, enroll
from evaluation.simulator import VirtualRobot
from evaluation.specs import EvalConfig, PolicySpec, moves_pitch
from service.active import (
    Policy,
    PolicyConfig,
    delta_key,
    policy_from_config,
)

__all__ = [
    "EpisodeBackend",
    "InProcessBackend",
    "PolicyRow",
    "ProtocolResult",
    "SynthRow",
    "YawRow",
    "evaluate_backend",
    "evaluate_split",
    "limit_queries",
    "play",
    "prepare",
    "seed_for",
]

logger = logging.getLogger(__name__)


# --- preparing the caches -------------------------------------------------------------------------


def limit_queries(split: Split, limit: int | None) -> Split:
    """At most ``limit`` queries, spread evenly over the sorted list (so every identity and yaw stays
    represented in a dev run); the gallery is unchanged."""
    if limit is None or limit >= len(split.queries):
        return split
    if limit < 1:
        raise ValueError(f"limit must be >= 1, got {limit}")
    n = len(split.queries)
    picked = tuple(split.queries[i * n // limit] for i in range(limit))
    return Split(split.protocol, split.gallery, picked, (*split.notes, f"--limit: {limit} of {n} queries"))


def _reachable_row_images(
    dataset: Dataset, queries: Sequence[DatasetImage], reach_deg: float
) -> list[DatasetImage]:
    """Images of the queries' identity/series/tilt rows within ``reach_deg`` of some query's yaw."""
    rows: dict[tuple[str, str, float], list[float]] = defaultdict(list)
    for q in queries:
        rows[(q.identity, q.series, q.tilt_deg)].append(q.yaw_deg)
    out: list[DatasetImage] = []
    for img in dataset.images:
        yaws = rows.get((img.identity, img.series, img.tilt_deg))
        if yaws and min(abs(img.yaw_deg - y) for y in yaws) <= reach_deg + 1e-6:
            out.append(img)
    return out


def _other_tilt_images(dataset: Dataset, rows: Sequence[DatasetImage]) -> list[DatasetImage]:
    """The images a pitch move can reach from ``rows``: same identity, series and yaw, any other tilt."""
    poses = {(img.identity, img.series, img.yaw_deg) for img in rows}
    taken = set(rows)
    return [
        img for img in dataset.images if (img.identity, img.series, img.yaw_deg) in poses and img not in taken
    ]


def _reachable(dataset: Dataset, queries: Sequence[DatasetImage], config: EvalConfig) -> list[DatasetImage]:
    """Every image an episode can visit: the queries' rows within reach, and with a policy moving in
    pitch also those positions at the other recorded tilts (moves in pitch and yaw interleave)."""
    rows = _reachable_row_images(dataset, queries, _reach(dataset, config))
    if any(moves_pitch(s) for s in config.all_specs()):
        rows += _other_tilt_images(dataset, rows)
    return rows


def _reach(dataset: Dataset, config: EvalConfig) -> float:
    """How far (degrees of yaw) the robot can get from its start within ``max(steps)`` moves."""
    step = dataset.yaw_step or config.theta
    on_grid = abs(config.theta / step - round(config.theta / step)) < 1e-6
    # Off the grid, each move snaps and may overshoot θ by up to half a grid step.
    return config.max_steps * (config.theta if on_grid else config.theta + step / 2)


def _needs(config: EvalConfig) -> tuple[bool, bool, bool]:
    """(some policy synthesizes ±θ while moving, static+synthetic is run, synthetic-frontal is run)."""
    names = {s.name for s in config.all_specs()}
    return "synthesis" in names, "static+synthetic" in names, "synthetic-frontal" in names


def prepare(
    dataset: Dataset,
    splits: Sequence[Split],
    caches: Mapping[float, AnalysisCache],
    config: EvalConfig,
    *,
    gallery_cache: AnalysisCache | None = None,
) -> None:
    """Compute every record the splits' episodes will read, in bulk (the run's slow part).

    Real views: gallery images (full size) and every image the robot can reach from a query within
    ``max(steps)`` moves; synthesized ±θ on those reachable images; ±θ … ±kθ and Δ = -yaw on the
    query images for the synthetic baselines. Anything missed is computed lazily later.
    """
    moving, multi, frontal = _needs(config)
    theta = config.theta
    reach = _reach(dataset, config)
    if gallery_cache is not None:
        gallery_cache.precompute([img for s in splits for img in s.gallery], threads=config.threads)
        gallery_cache.save()
    for scale in sorted({s.protocol.query_scale for s in splits} | {1.0}, reverse=True):
        cache = caches[scale]
        gallery_images = (
            [img for s in splits for img in s.gallery] if scale == 1.0 and gallery_cache is None else []
        )
        scaled = [s for s in splits if s.protocol.query_scale == scale]
        queries = list(dict.fromkeys(q for s in scaled for q in s.queries))
        rows = _reachable_row_images(dataset, queries, reach)
        cache.precompute(gallery_images, threads=config.threads)
        cache.precompute(rows, deltas=(-theta, theta) if moving else (), threads=config.threads)
        if any(moves_pitch(s) for s in config.all_specs()):
            # Only pose-steps moves in pitch, and it renders nothing: real frames suffice there.
            cache.precompute(_other_tilt_images(dataset, rows), threads=config.threads)
        start_deltas = (
            tuple(sign * k * theta for k in range(1, config.synth_views + 1) for sign in (-1, 1))
            if multi
            else ()
        )
        if start_deltas or frontal:
            cache.precompute(queries, deltas=start_deltas, frontal=frontal, threads=config.threads)
        cache.save()


# --- running --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PolicyRow:
    """One policy configuration at one N (``steps`` None for the N-independent policies)."""

    spec: PolicySpec
    steps: int | None
    accuracy: float
    closed_set_accuracy: float
    moves: MoveSummary
    reasons: Mapping[str, int]
    by_start_yaw: Mapping[float, float]
    gap_closure: Mapping[int, float | None]
    open_set: OpenSet

    def to_dict(self) -> dict[str, Any]:
        return {
            "label": self.spec.label,
            "policy": self.spec.name,
            "options": self.spec.option_dict(),
            "steps": self.steps,
            "accuracy": self.accuracy,
            "closed_set_accuracy": self.closed_set_accuracy,
            "gap_closure": {str(n): g for n, g in self.gap_closure.items()},
            "mean_moves": self.moves.mean,
            "mean_yaw_moves": self.moves.mean_yaw,
            "mean_pitch_moves": self.moves.mean_pitch,
            "moves_histogram": {str(m): c for m, c in self.moves.histogram.items()},
            "moves_total": self.moves.total,
            "towards_frontal_pct": self.moves.towards_pct,
            "away_from_frontal_pct": self.moves.away_pct,
            "reasons": dict(self.reasons),
            "accuracy_by_start_yaw": {f"{y:g}": a for y, a in self.by_start_yaw.items()},
            "open_set": {
                "enrolled_queries": self.open_set.enrolled,
                "stranger_queries": self.open_set.strangers,
                "enrolled_named_right": self.open_set.enrolled_named_right,
                "strangers_named": self.open_set.strangers_named,
                "enrolled_named_wrong": self.open_set.enrolled_named_wrong,
                "accuracy": self.open_set.accuracy,
                "enrolled_closed_set": self.open_set.enrolled_closed_set,
            },
        }


@dataclass(frozen=True, slots=True)
class YawRow:
    """The static per-yaw table: queries at one labelled yaw."""

    yaw: float
    queries: int
    detected_pct: float
    accuracy: float
    closed_set_accuracy: float
    oracle: Mapping[int, float]

    def to_dict(self) -> dict[str, Any]:
        return {
            "yaw": self.yaw,
            "queries": self.queries,
            "detected_pct": self.detected_pct,
            "accuracy": self.accuracy,
            "closed_set_accuracy": self.closed_set_accuracy,
            "oracle": {str(n): a for n, a in self.oracle.items()},
        }


@dataclass(frozen=True, slots=True)
class SynthRow:
    """How the views synthesized at ±θ from the query frames score, per labelled start yaw: the
    evidence the ``synthesis`` policy decides on. "Towards" is the side that lowers the labelled |yaw|.

    Attributes:
        queries: queries with a face at this yaw.
        refused_pct: synthesized views the synthesizer refused (both sides counted).
        real_frc, towards_frc, away_frc: mean FRC of the real frame and of the two views (refused = 0).
        towards_wins_pct: queries whose towards view scored higher than the away view.
        beats_real_pct: queries where some view beat the real frame (step 0 of ``synthesis`` moves).
        cos_real: mean cosine similarity between the real frame's embedding and its rendered views
            (1 = the rendering kept the identity features exactly).
    """

    yaw: float
    queries: int
    refused_pct: float
    real_frc: float
    towards_frc: float
    away_frc: float
    towards_wins_pct: float
    beats_real_pct: float
    cos_real: float | None

    def to_dict(self) -> dict[str, Any]:
        return {
            "yaw": self.yaw,
            "queries": self.queries,
            "refused_pct": self.refused_pct,
            "real_frc": self.real_frc,
            "towards_frc": self.towards_frc,
            "away_frc": self.away_frc,
            "towards_wins_pct": self.towards_wins_pct,
            "beats_real_pct": self.beats_real_pct,
            "cos_real": self.cos_real,
        }


@dataclass(frozen=True, slots=True)
class ProtocolResult:
    """Everything measured on one protocol."""

    split: Split
    config: EvalConfig
    gallery_persons: int
    gallery_faces: int
    gallery_without_face: int
    detected_pct: float
    oracle: Mapping[int, float]
    oracle_closed_set: Mapping[int, float]
    rows: tuple[PolicyRow, ...]
    variant_rows: tuple[PolicyRow, ...]
    per_yaw: tuple[YawRow, ...]
    seconds: float
    notes: tuple[str, ...] = field(default=())
    synth_views: tuple[SynthRow, ...] = field(default=())
    #: the moving policies at several ``unknown_below`` settings (the stop rule's knob), every N.
    tradeoff_rows: tuple[PolicyRow, ...] = field(default=())

    def row(self, label: str, steps: int | None) -> PolicyRow | None:
        """The row of ``label`` at ``steps`` (an N-independent policy matches any ``steps``)."""
        for r in (*self.rows, *self.variant_rows):
            if r.spec.label == label and (r.steps == steps or r.steps is None):
                return r
        return None

    @property
    def static_accuracy(self) -> float:
        return self.oracle[0]

    def to_dict(self) -> dict[str, Any]:
        p = self.split.protocol
        return {
            "key": p.key,
            "title": p.title,
            "description": p.describe(),
            "query_scale": p.query_scale,
            "queries": len(self.split.queries),
            "gallery_images": len(self.split.gallery),
            "gallery_persons": self.gallery_persons,
            "gallery_faces": self.gallery_faces,
            "gallery_images_without_face": self.gallery_without_face,
            "queries_detected_pct": self.detected_pct,
            "oracle": {str(n): a for n, a in self.oracle.items()},
            "oracle_closed_set": {str(n): a for n, a in self.oracle_closed_set.items()},
            "policies": [r.to_dict() for r in self.rows],
            "synthesis_variants": [r.to_dict() for r in self.variant_rows],
            "stop_rule_tradeoff": [r.to_dict() for r in self.tradeoff_rows],
            "static_per_yaw": [r.to_dict() for r in self.per_yaw],
            "synthesized_views": [r.to_dict() for r in self.synth_views],
            "seconds": self.seconds,
            "notes": list(self.notes),
        }


def seed_for(key: str) -> int:
    """A query's RNG seed: stable across runs and ``--limit`` (unlike its index), so ``random`` replays."""
    return zlib.crc32(key.encode())


class EpisodeBackend(Protocol):
    """Where episodes run: in-process (:class:`InProcessBackend`) or over HTTP (:mod:`.remote`).

    ``judge`` says whether one real frame alone is recognized correctly (for the oracle); ``run`` plays
    one whole episode; ``unsupported`` names why a configuration cannot run here (None when it can).
    """

    gallery_persons: int
    gallery_faces: int
    gallery_without_face: int

    def judge(self, image: DatasetImage, identity: str) -> tuple[bool, bool]: ...

    def run(self, spec: PolicySpec, max_steps: int, query: DatasetImage) -> Outcome: ...

    def unsupported(self, spec: PolicySpec) -> str | None: ...


class InProcessBackend:
    """Episodes with :func:`evaluation.episode.run_episode` over a :class:`CachedScorer`.

    Usage: ``InProcessBackend(dataset=ds, scorer=scorer, enrolled=enrolled, theta=15.0)``.
    """

    def __init__(
        self, *, dataset: Dataset, scorer: CachedScorer, enrolled: EnrolledGallery, config: EvalConfig
    ) -> None:
        self._dataset = dataset
        self._scorer = scorer
        self._config = config
        self.gallery_persons = enrolled.persons
        self.gallery_faces = enrolled.faces
        self.gallery_without_face = len(enrolled.without_face)

    def judge(self, image: DatasetImage, identity: str) -> tuple[bool, bool]:
        return self._scorer.judge(self._scorer.real_score(image), identity)

    def unsupported(self, spec: PolicySpec) -> str | None:
        return None

    def run(self, spec: PolicySpec, max_steps: int, query: DatasetImage) -> Outcome:
        options = self._config.policy_options(self._scorer.recognizer, spec)
        options["max_steps"] = max_steps
        policy = policy_from_config(spec.name, PolicyConfig.from_dict(options))
        return play(policy, self._dataset, self._scorer, query)


def play(policy: Policy, dataset: Dataset, scorer: CachedScorer, query: DatasetImage) -> Outcome:
    """One episode of ``policy`` from ``query`` on the virtual robot, judged (the evaluation's unit)."""
    robot = VirtualRobot(dataset, start=query)
    episode = run_episode(policy, robot, scorer, seed=seed_for(scorer.cache_key(query)))
    correct, closed = scorer.judge_decision(episode.final, query.identity)
    return Outcome(
        start_yaw=query.yaw_deg,
        detected=episode.decisions[0].real_frc is not None,
        correct=correct,
        correct_closed=closed,
        moves=episode.state.moves,
        path_yaws=tuple(img.yaw_deg for img in robot.history),
        reason=episode.final.reason.value,
        enrolled=scorer.is_enrolled(query.identity),
        named=episode.final.recognized,
        path_tilts=tuple(img.tilt_deg for img in robot.history),
    )


def _oracle_paths(
    dataset: Dataset, query: DatasetImage, backend: EpisodeBackend, theta: float, max_steps: int
) -> tuple[list[tuple[bool, bool]], list[tuple[bool, bool]]]:
    """Judged views after 0..N moves of +θ and of -θ (the robot's own snapping; cut at the row's end)."""
    start = backend.judge(query, query.identity)
    sides: list[list[tuple[bool, bool]]] = []
    for sign in (1, -1):
        robot = VirtualRobot(dataset, start=query)
        views = [start]
        for _ in range(max_steps):
            moved = robot.move(sign * theta)
            if moved.could_not_move:
                break
            views.append(backend.judge(moved.image, query.identity))
        sides.append(views)
    return sides[0], sides[1]


def _by_yaw(outcomes: Sequence[Outcome]) -> dict[float, float]:
    groups: dict[float, list[Outcome]] = defaultdict(list)
    for o in outcomes:
        groups[o.start_yaw].append(o)
    return {y: accuracy(groups[y]) for y in sorted(groups)}


def evaluate_split(
    dataset: Dataset,
    split: Split,
    caches: Mapping[float, AnalysisCache],
    config: EvalConfig,
    *,
    gallery_cache: AnalysisCache | None = None,
) -> ProtocolResult:
    """Enroll the split's gallery in memory and evaluate it in-process (see :func:`evaluate_backend`).

    Queries read ``caches[split.protocol.query_scale]``; the gallery reads ``gallery_cache`` (default
    ``caches[1.0]``): a degraded run keeps the clean enrolment photos.
    """
    gallery_source = gallery_cache or caches[1.0]
    enrolled = enroll(split.gallery, gallery_source, views=config.enrollment_views(gallery_source.pipeline))
    try:
        cache = caches[split.protocol.query_scale]
        recognizer = config.recognizer(pipeline=cache.pipeline, gallery=enrolled.gallery)
        scorer = CachedScorer(cache=cache, enrolled=enrolled, recognizer=recognizer)
        scorer.prime([*split.queries, *_reachable(dataset, split.queries, config)])
        backend = InProcessBackend(dataset=dataset, scorer=scorer, enrolled=enrolled, config=config)
        result = evaluate_backend(dataset, split, backend, config)
        if not _needs(config)[0]:
            return result  # no synthesis policy: its views were not computed, and are not wanted
        return replace(result, synth_views=_synth_rows(split.queries, cache, scorer, config.theta))
    finally:
        enrolled.close()


def evaluate_backend(
    dataset: Dataset, split: Split, backend: EpisodeBackend, config: EvalConfig
) -> ProtocolResult:
    """Run the oracle and every configured policy at every N on ``backend``."""
    started = time.perf_counter()
    queries = split.queries
    notes = list(split.notes)

    # Oracle, N = 0 (static) .. max(steps).
    levels = (0, *config.steps)
    hits = dict.fromkeys(levels, 0)
    hits_closed = dict.fromkeys(levels, 0)
    yaw_oracle: dict[float, dict[int, int]] = defaultdict(lambda: dict.fromkeys(levels, 0))
    for q in queries:
        plus, minus = _oracle_paths(dataset, q, backend, config.theta, config.max_steps)
        for n in levels:
            ok = oracle_correct([v[0] for v in plus], [v[0] for v in minus], n)
            hits[n] += ok
            hits_closed[n] += oracle_correct([v[1] for v in plus], [v[1] for v in minus], n)
            yaw_oracle[q.yaw_deg][n] += ok
    oracle = {n: percent(hits[n], len(queries)) for n in levels}
    oracle_closed = {n: percent(hits_closed[n], len(queries)) for n in levels}

    outcomes: dict[tuple[str, int | None], list[Outcome]] = {}

    def rows_of(specs: Sequence[PolicySpec]) -> tuple[PolicyRow, ...]:
        rows: list[PolicyRow] = []
        for spec in specs:
            reason = backend.unsupported(spec)
            if reason is not None:
                notes.append(f"{spec.label} not run: {reason}")
                continue
            for steps in config.steps if spec.uses_steps else (None,):
                runs = [backend.run(spec, steps or config.max_steps, q) for q in queries]
                outcomes[(spec.label, steps)] = runs
                rows.append(_row(spec, steps, runs, oracle, config.steps))
        return tuple(rows)

    rows = rows_of(config.policies)
    variant_rows = rows_of(config.variants)
    tradeoff_rows = rows_of(config.tradeoff_specs())
    # The per-yaw table and detection rate come from the static episodes (one frame each).
    static = outcomes.get(("static", None))
    if static is None:
        static = [backend.run(PolicySpec("static", "static", uses_steps=False), 1, q) for q in queries]
    result = ProtocolResult(
        split=split,
        config=config,
        gallery_persons=backend.gallery_persons,
        gallery_faces=backend.gallery_faces,
        gallery_without_face=backend.gallery_without_face,
        detected_pct=percent(sum(o.detected for o in static), len(queries)),
        oracle=oracle,
        oracle_closed_set=oracle_closed,
        rows=rows,
        variant_rows=variant_rows,
        tradeoff_rows=tradeoff_rows,
        per_yaw=_per_yaw(static, yaw_oracle, levels),
        seconds=time.perf_counter() - started,
        notes=tuple(notes),
    )
    logger.info(
        "protocol %s: %d queries, static %.1f %%, oracle %s, in %.1f s",
        split.protocol.key,
        len(queries),
        oracle[0],
        {n: round(a, 1) for n, a in oracle.items()},
        result.seconds,
    )
    return result


def _row(
    spec: PolicySpec,
    steps: int | None,
    outcomes: Sequence[Outcome],
    oracle: Mapping[int, float],
    all_steps: Sequence[int],
) -> PolicyRow:
    acc = accuracy(outcomes)
    # An N-independent policy is compared with the oracle at every N.
    closure_at = all_steps if steps is None else (steps,)
    return PolicyRow(
        spec=spec,
        steps=steps,
        accuracy=acc,
        closed_set_accuracy=accuracy(outcomes, closed_set=True),
        moves=move_summary(outcomes, max_moves=0 if steps is None else steps),
        reasons=dict(sorted(Counter(o.reason for o in outcomes).items())),
        by_start_yaw=_by_yaw(outcomes),
        gap_closure={m: gap_closure(active=acc, static=oracle[0], oracle=oracle[m]) for m in closure_at},
        open_set=open_set(outcomes),
    )


def _synth_rows(
    queries: Sequence[DatasetImage], cache: AnalysisCache, scorer: CachedScorer, theta: float
) -> tuple[SynthRow, ...]:
    groups: dict[float, list[DatasetImage]] = defaultdict(list)
    for q in queries:
        if cache.real(q).found and q.yaw_deg != 0:
            groups[q.yaw_deg].append(q)
    rows = []
    for yaw in sorted(groups):
        group = groups[yaw]
        towards_d = -math.copysign(theta, yaw)
        refused = real = towards = away = wins = beats = 0.0
        cosines: list[float] = []
        for q in group:
            real_score = scorer.real_score(q)
            r = real_score.frc if real_score is not None else 0.0
            views = scorer.synthesize(q, (towards_d, -towards_d))
            t, a = views[delta_key(towards_d)].frc, views[delta_key(-towards_d)].frc
            embedding = cache.real(q).embedding
            for d in (towards_d, -towards_d):
                record = cache.synth(q, d)
                if record.found:
                    cosines.append(float(np.dot(record.embedding, embedding)))
                else:
                    refused += 1
            real, towards, away = real + r, towards + t, away + a
            wins += t > a
            beats += max(t, a) > r
        n = len(group)
        rows.append(
            SynthRow(
                yaw=yaw,
                queries=n,
                refused_pct=percent(refused, 2 * n),
                real_frc=real / n,
                towards_frc=towards / n,
                away_frc=away / n,
                towards_wins_pct=percent(wins, n),
                beats_real_pct=percent(beats, n),
                cos_real=sum(cosines) / len(cosines) if cosines else None,
            )
        )
    return tuple(rows)


def _per_yaw(
    static: Sequence[Outcome], oracle_hits: Mapping[float, Mapping[int, int]], levels: Sequence[int]
) -> tuple[YawRow, ...]:
    groups: dict[float, list[Outcome]] = defaultdict(list)
    for o in static:
        groups[o.start_yaw].append(o)
    rows = []
    for yaw in sorted(groups):
        group = groups[yaw]
        rows.append(
            YawRow(
                yaw=yaw,
                queries=len(group),
                detected_pct=percent(sum(o.detected for o in group), len(group)),
                accuracy=accuracy(group),
                closed_set_accuracy=accuracy(group, closed_set=True),
                oracle={n: percent(oracle_hits[yaw][n], len(group)) for n in levels if n > 0},
            )
        )
    return tuple(rows)
