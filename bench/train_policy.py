"""Train the ``learned`` policy on Pointing'04 series 1 episodes; print what it measured.

    OMP_NUM_THREADS=1 ACTIVEFACE_DATASETS=/work/shared/datasets \\
        .venv/bin/python bench/train_policy.py --cache-dir /work/cache [--degradation all] [--write]

* Data: series 1 ONLY (a dataset restricted to it, so no series-2 image is enrolled, queried or visited).
  Four splits: all people or every other person enrolled (closed / open set), with their series-1
  images at |yaw|, |tilt| <= 15 or with one frontal image; queries |yaw| 30..90 on both sides, |tilt|
  <= 30. Each split runs on the clean frames and on every ``--degradation`` (queries degraded, gallery
  clean), through the harness's ``CachedScorer`` (the service's scoring) and virtual robot.
* Episodes: from every query, every sequence of actions (stay, θ towards frontal, θ away) up to
  ``--horizon`` moves is played by the real policy machinery (:class:`service.active.Policy`: stop rule,
  refused moves and faceless frames as the service handles them), recording the features
  (:func:`service.active.learned.features`) wherever the policy would decide.
* Objective: +1 for naming the right person or answering "unknown" for a stranger, 0 for "unknown" on
  an enrolled person, ``-wrong_penalty`` for naming a stranger or the wrong person, ``-move_cost`` per
  move made.
* Fit: backward induction over moves left r = 0..horizon: Q(stay) is a ridge regression of the answer's
  reward; Q(move, r) regresses the return the fitted greedy policy then actually gets with r - 1 moves
  left from where the move leads (so Q is never fitted to its own optimistic maximum).
* Prints, per split and N: accuracy (named right + strangers "unknown"), enrolled named right,
  strangers named, closed-set accuracy and mean moves (``evaluation.metrics``) of static,
  pose-steps and the fitted policy on the TRAINING episodes (held-out numbers come from
  ``activeface eval``; see docs/results/learned-policy.md). ``--write`` saves the parameters to
  ``service/active/assets/learned_policy.json``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from evaluation.analysis import AnalysisCache
from evaluation.datasets import Dataset, DatasetImage, load_dataset
from evaluation.degradations import DEGRADATIONS
from evaluation.metrics import accuracy, open_set
from evaluation.protocols import DegreeRange, EvalProtocol, select
from evaluation.runner import play
from evaluation.scorer import CachedScorer, enroll
from evaluation.simulator import VirtualRobot
from evaluation.specs import EvalConfig, PolicySpec
from service.active import Decision, Observation, Policy, PolicyConfig, Reason, SessionState
from service.active.learned import (
    FEATURES,
    PACKAGED_PARAMETERS,
    STAY,
    LearnedAction,
    LearnedParameters,
    LearnedPolicy,
    features,
    yaw_change,
)
from service.active.registry import policy_from_config
from service.config import get_settings
from service.core import build_pipeline

ROOT = Path(__file__).resolve().parents[1]
#: The shipped action set: yaw only (a pitch move: list it here, map it in LearnedPolicy, retrain).
ACTIONS: tuple[LearnedAction, ...] = (
    LearnedAction(STAY),
    LearnedAction("yaw_towards", yaw=-1),
    LearnedAction("yaw_away", yaw=1),
)
TRAIN_SERIES = "1"
_BOTH = DegreeRange(30, 90, both_sides=True)
_NEAR = DegreeRange(0, 15, both_sides=True)
_ROW_TILT = DegreeRange(0, 30, both_sides=True)  # the robot stays in its query's tilt row
#: Series-1 training splits (on a series-1-only dataset, so "queries" are the other series-1 images).
TRAIN_PROTOCOLS: tuple[EvalProtocol, ...] = tuple(
    EvalProtocol(
        key=key,
        title=title,
        gallery=gallery,
        gallery_yaw=_NEAR,
        gallery_tilt=_NEAR,
        query_series="all",
        query_yaw=_BOTH,
        enrol=enrol,
        gallery_series="first",
    )
    for key, title, gallery, enrol in (
        ("closed-multi", "all enrolled, |yaw|,|tilt| <= 15", "range", "all"),
        ("closed-one", "all enrolled, one frontal image", "first_series_frontal", "all"),
        ("open-multi", "every other enrolled, |yaw|,|tilt| <= 15", "range", "alternate"),
        ("open-one", "every other enrolled, one frontal image", "first_series_frontal", "alternate"),
    )
)


@dataclass(frozen=True, slots=True)
class Objective:
    move_cost: float
    wrong_penalty: float

    def reward(self, decision: Decision, *, correct: bool, enrolled: bool, moves: int) -> float:
        if decision.recognized:
            return (1.0 if correct else -self.wrong_penalty) - self.move_cost * moves
        return (0.0 if enrolled else 1.0) - self.move_cost * moves


@dataclass(slots=True)
class Terminal:
    """A finished session: its return and what it answered."""

    value: float
    named: bool
    correct: bool
    moves: int


@dataclass(slots=True)
class Node:
    """A frame where the policy decides: its features, the return of staying, and where each move leads."""

    x: tuple[float, ...]
    moves: int
    stay: Terminal
    children: dict[str, Node | Terminal] = field(default_factory=dict)


class _Scripted(Policy):
    """The learned policy's machinery with the action forced (stay or one named move); records the
    features wherever ``LearnedPolicy._decide`` would run."""

    name = LearnedPolicy.name

    def __init__(self, config: PolicyConfig, action: LearnedAction, seen: list[tuple[float, ...]]) -> None:
        super().__init__(config)
        self._action = action
        self._seen = seen

    def _decide(self, state: SessionState, obs: Observation) -> tuple[SessionState, Decision]:
        self._seen.append(features(self._config, state, obs))
        if self._action.name == STAY:
            return self._finish(state, obs, Reason.LEARNED_STAY)
        delta = yaw_change(self._action, state, obs, self._config.theta)
        return self._move(state, obs, delta, Reason.LEARNED_MOVE)


class Explorer:
    """Plays every action sequence from one query (see the module docstring)."""

    def __init__(
        self,
        dataset: Dataset,
        scorer: CachedScorer,
        config: PolicyConfig,
        objective: Objective,
        query: DatasetImage,
    ) -> None:
        self.dataset, self.scorer, self.config, self.objective = dataset, scorer, config, objective
        self.query = query
        self.enrolled = scorer.is_enrolled(query.identity)
        self._seen: list[tuple[float, ...]] = []
        self._policies = {a.name: _Scripted(config, a, self._seen) for a in ACTIONS}

    def _terminal(self, state: SessionState, decision: Decision) -> Terminal:
        correct, _ = self.scorer.judge_decision(decision, self.query.identity)
        value = self.objective.reward(decision, correct=correct, enrolled=self.enrolled, moves=state.moves)
        return Terminal(value, decision.recognized, correct, state.moves)

    def explore(
        self, state: SessionState, image: DatasetImage, moved: float | None = None, blocked: bool = False
    ) -> Node | Terminal:
        obs = replace(self.scorer.observe(image), moved_deg=moved, could_not_move=blocked)
        self._seen.clear()
        after, decision = self._policies[STAY].step(state, obs)
        if not self._seen:  # stop rule, refused move or no face: the action does not matter here
            if decision.done:
                return self._terminal(after, decision)
            return self.explore(after, image)  # no_face_retry: the robot sends another frame
        node = Node(self._seen[0], after.moves, self._terminal(after, decision))
        if after.moves >= self.config.max_steps:
            return node
        for action in ACTIONS[1:]:
            moving, decision = self._policies[action.name].step(state, obs)
            result = VirtualRobot(self.dataset, start=image).move(decision.yaw_change_deg)
            node.children[action.name] = self.explore(
                moving,
                result.image,
                None if result.could_not_move else result.moved_deg,
                result.could_not_move,
            )
        return node


def _ridge(xs: np.ndarray, ys: np.ndarray, lam: float) -> np.ndarray:
    penalty = lam * np.eye(xs.shape[1])
    penalty[0, 0] = 0.0  # the bias is not shrunk
    return np.linalg.solve(xs.T @ xs + penalty, xs.T @ ys)


def _decide_nodes(roots: Sequence[Node | Terminal]) -> list[Node]:
    out: list[Node] = []
    stack = list(roots)
    while stack:
        n = stack.pop()
        if isinstance(n, Node):
            out.append(n)
            stack.extend(n.children.values())
    return out


def fit(roots: Sequence[Node | Terminal], *, horizon: int, lam: float) -> LearnedParameters:
    nodes = _decide_nodes(roots)
    moves = [a.name for a in ACTIONS[1:]]
    stay_w = _ridge(np.array([n.x for n in nodes]), np.array([n.stay.value for n in nodes]), lam)
    weights: dict[str, list[np.ndarray]] = {a: [] for a in moves}

    def greedy(n: Node | Terminal, r: int) -> Terminal:
        """The session's end under the fitted greedy policy with r moves left (models 1..r fitted)."""
        if isinstance(n, Terminal):
            return n
        q = {STAY: float(stay_w @ n.x)}
        if r > 0 and n.children:
            q.update({a: float(weights[a][r - 1] @ n.x) for a in moves})
        best = max(q, key=lambda a: (q[a], a == STAY))
        return n.stay if best == STAY else greedy(n.children[best], r - 1)

    for r in range(1, horizon + 1):
        usable = [n for n in nodes if n.children and n.moves <= horizon - r]
        xs = np.array([n.x for n in usable])
        for a in moves:
            ys = np.array([greedy(n.children[a], r - 1).value for n in usable])
            weights[a].append(_ridge(xs, ys, lam))
    return LearnedParameters(
        features=FEATURES,
        actions=ACTIONS,
        horizon=horizon,
        stay=tuple(float(w) for w in stay_w),
        moves={a: tuple(tuple(float(w) for w in row) for row in weights[a]) for a in moves},
        metadata={},
    )


def _series_only(dataset: Dataset, series: str) -> Dataset:
    return Dataset(
        name=dataset.name,
        root=dataset.root,
        images=[i for i in dataset.images if i.series == series],
        pan_sign=dataset.pan_sign,
    )


@dataclass(slots=True)
class Episodes:
    """One split under one degradation: its scorer, queries and explored trees."""

    label: str
    scorer: CachedScorer
    config: PolicyConfig
    queries: list[DatasetImage]
    roots: list[Node | Terminal]


def _row(label: str, episodes: Episodes, dataset: Dataset, policy: Policy) -> str:
    """One table row: ``policy``'s real episodes (``run_episode``) over the split's queries."""
    outcomes = [play(policy, dataset, episodes.scorer, q) for q in episodes.queries]
    rates = open_set(outcomes)
    closed_set = accuracy(outcomes, closed_set=True)
    mean_moves = sum(o.moves for o in outcomes) / len(outcomes)
    return (
        f"| {episodes.label} | {label} | {policy.config.max_steps} | {rates.accuracy:.1f} "
        f"| {rates.enrolled_named_right:.1f} | {rates.strangers_named:.1f} | {closed_set:.1f} "
        f"| {mean_moves:.2f} |"
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache-dir", type=Path, default=ROOT / "out" / "cache")
    parser.add_argument(
        "--degradation",
        action="append",
        default=[],
        help="also train on degraded queries (repeatable, or 'all')",
    )
    parser.add_argument("--horizon", type=int, default=4, help="most moves explored and modelled")
    parser.add_argument("--move-cost", type=float, default=0.02)
    parser.add_argument("--wrong-penalty", type=float, default=1.0)
    parser.add_argument("--ridge", type=float, default=1.0)
    parser.add_argument("--write", action="store_true", help=f"save the parameters to {PACKAGED_PARAMETERS}")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    degradations = ["clean"]
    for value in args.degradation:
        degradations += [d for d in DEGRADATIONS if d != "clean"] if value == "all" else value.split(",")
    unknown = [d for d in degradations if d not in DEGRADATIONS]
    if unknown:
        parser.error(f"unknown degradation(s) {unknown}; known: {', '.join(DEGRADATIONS)}")

    settings = get_settings()
    full = load_dataset("pointing04")
    dataset = _series_only(full, TRAIN_SERIES)
    pipeline = build_pipeline(settings.model_copy(update={"threads": 1}))
    eval_config = EvalConfig(theta=dataset.yaw_step or 15.0, settings=settings, steps=(args.horizon,))
    objective = Objective(args.move_cost, args.wrong_penalty)

    def cache(degradation: str) -> AnalysisCache:
        # Real frames only (the policy asks for no synthesized view), as bench/fit_confidence.py reads them.
        name = AnalysisCache.cache_name(
            dataset=full.name, pipeline=pipeline, scale=1.0, synthesizer=False, degradation=degradation
        )
        return AnalysisCache(
            pipeline=pipeline, cache_file=args.cache_dir / name, root=full.root, degradation=degradation
        )

    clean = cache("clean")
    runs: list[Episodes] = []
    for degradation in dict.fromkeys(degradations):
        queries_cache = clean if degradation == "clean" else cache(degradation)
        splits = [select(p, dataset) for p in TRAIN_PROTOCOLS]
        clean.precompute([i for s in splits for i in s.gallery], threads=1)
        rows = [i for i in dataset.images if i.tilt_deg in _ROW_TILT]
        queries_cache.precompute(rows, threads=1)
        for split in splits:
            enrolled = enroll(split.gallery, clean, views=eval_config.enrollment_views(pipeline))
            recognizer = eval_config.recognizer(pipeline=pipeline, gallery=enrolled.gallery)
            scorer = CachedScorer(cache=queries_cache, enrolled=enrolled, recognizer=recognizer)
            scorer.prime(rows)
            options = eval_config.policy_options(
                recognizer, PolicySpec(LearnedPolicy.name, LearnedPolicy.name)
            )
            config = PolicyConfig.from_dict({**options, "max_steps": args.horizon})
            roots = [
                Explorer(dataset, scorer, config, objective, q).explore(
                    _Scripted(config, ACTIONS[0], []).start(), q
                )
                for q in split.queries
            ]
            runs.append(
                Episodes(f"{split.protocol.key} {degradation}", scorer, config, list(split.queries), roots)
            )
            print(f"explored {runs[-1].label}: {len(roots)} queries", file=sys.stderr)
        if queries_cache.computed:
            queries_cache.save()
    if clean.computed:
        clean.save()

    all_roots = [r for run in runs for r in run.roots]
    fitted = fit(all_roots, horizon=args.horizon, lam=args.ridge)
    params = replace(
        fitted,
        metadata={
            "trained": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d"),
            "script": "bench/train_policy.py",
            "dataset": f"pointing04 series {TRAIN_SERIES} only",
            "splits": [f"{p.key}: {p.title}; queries |yaw| 30..90, |tilt| <= 30" for p in TRAIN_PROTOCOLS],
            "degradations": list(dict.fromkeys(degradations)),
            "episodes": len(all_roots),
            "decision_points": len(_decide_nodes(all_roots)),
            "objective": {
                "correct_name_or_unknown_stranger": 1.0,
                "unknown_enrolled": 0.0,
                "wrong_name_or_stranger_named": -args.wrong_penalty,
                "per_move": -args.move_cost,
            },
            "fit": f"backward induction over moves left 1..{args.horizon}, ridge lambda {args.ridge}",
            "theta_deg": eval_config.theta,
        },
    )

    print(
        "| split | policy | N | accuracy % | enrolled named right % | strangers named % "
        "| closed-set accuracy % | mean moves |"
    )
    print("|---|---|---|---:|---:|---:|---:|---:|")
    for run in runs:
        for steps in (1, 2, 4):
            config = replace(run.config, max_steps=steps)
            policies: list[tuple[str, Policy]] = [
                ("pose-steps", policy_from_config("pose-steps", config)),
                ("learned", LearnedPolicy(config, parameters=params)),
            ]
            if steps == 1:
                policies.insert(0, ("static", policy_from_config("static", config)))
            for label, policy in policies:
                print(_row(label, run, dataset, policy))
    if args.write:
        PACKAGED_PARAMETERS.parent.mkdir(parents=True, exist_ok=True)
        PACKAGED_PARAMETERS.write_text(json.dumps(params.to_dict(), indent=1) + "\n", encoding="utf-8")
        print(f"wrote {PACKAGED_PARAMETERS} ({PACKAGED_PARAMETERS.stat().st_size} bytes)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
