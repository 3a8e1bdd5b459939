"""Combine the gallery evidence of several views into one identity decision.

``"max"`` is the paper's rule: the identity of the single view with the highest FRC. The other two
pool all views per identity, so one lucky (or unlucky) frame weighs less:

* ``"mean_distance"``: the lowest mean distance wins. A view where the identity is not among the
  candidates charges it that view's worst listed candidate (distance and FRC): the true value is at
  least that bad, and charging a bound keeps every identity averaged over the same views.
* ``"sum_similarity"``: the highest sum of FRCs wins; a view where the identity is missing adds 0.
  Unlike a mean distance, a very bad view cannot outweigh good ones, since FRC is clamped at 0.

* ``"evidence"`` (the service's default): the calibrated posterior pooled over views, with the stranger
  kept explicit (:mod:`service.calibration.model`). In each view, a listed candidate's confidence c_i is
  P(this person | view) and P(nobody | view) is c_0 = 1 − Σ c; the ratio c_i / c_0 is that view's
  likelihood ratio LR_i for "this person" against "nobody", divided by the prior odds S of "nobody"
  against one person (``prior`` is 1 / (1 + S)). A person's pooled log ratio is its best view's
  ``log(c_i / c_0)`` plus ``weight`` (α ≤ 1) times the other views' log LR; the pooled posterior
  normalises the ratios of every person seen, and "nobody", to 1. A view that does not list the person
  charges it that view's lowest listed ratio (an upper bound of the truth: the person is not even
  among the nearest). So one view gives exactly its own confidences; a view that looks unlike the
  person lowers it, one that looks like it raises it; a near-tie stays split between the persons; and a
  stranger who happens to resemble someone in one view does not get a fresh chance with every move
  (the answer is NOT a maximum over views). α < 1 because views of one face are correlated (a fixed
  0.5; the session operating point, fitted on virtual-robot episodes, is what guards pooled answers:
  see :mod:`service.calibration.fit`).

Ties are broken by the other statistic and then by ``person_id`` so the result is deterministic.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

from service.active.config import Fusion
from service.active.observation import Candidate, Identity, ViewScore

__all__ = ["Fused", "fuse"]


@dataclass(frozen=True, slots=True)
class Fused:
    """The fused decision: ``frc`` is the fused FRC in [0, 1] (max; mean FRC; sum / views; for
    ``evidence`` the FRC of the identity's best view), ``distance`` the identity's smallest distance
    over the views, ``view`` the index (in the sequence given to :func:`fuse`) of the view where the
    identity scored best, ``confidence`` the calibrated probability that the identity is right
    (``evidence``: pooled; ``max``: that view's; pooling FRC rules: the mean over views), and
    ``ranking`` every person's fused score, best first (``frc``/``confidence`` as above), and
    ``evidence`` the log-likelihood ratio of the identity against "nobody" (``evidence``: pooled over
    the views; otherwise read off ``confidence`` against ``prior``): the stop rule's measure of how
    strongly the views speak against everyone enrolled, whatever the gallery's size.

    Usage: ``fused = fuse([v.score for v in state.views], "sum_similarity")``.
    """

    identity: Identity
    frc: float
    distance: float
    view: int
    confidence: float = 0.0
    ranking: tuple[Candidate, ...] = ()
    evidence: float = 0.0


def _evidence(scored: list[tuple[int, ViewScore]], weight: float, prior: float) -> Fused:
    log_s = math.log((1.0 - prior) / prior)  # prior odds of "nobody" against one person
    names: dict[str, str] = {}
    for _, view in scored:
        for c in view.candidates:
            names.setdefault(c.person_id, c.name)
    # Per view: log(c_i / c_0) of each listed person, and the floor charged to an unlisted one.
    ratios: list[tuple[int, dict[str, Candidate], dict[str, float], float]] = []
    for index, view in scored:
        nobody = max(1e-12, 1.0 - sum(c.confidence for c in view.candidates))
        logs = {c.person_id: math.log(max(c.confidence, 1e-12) / nobody) for c in view.candidates}
        ratios.append((index, {c.person_id: c for c in view.candidates}, logs, min(logs.values())))
    rows: list[tuple[float, float, float, int, str]] = []  # (log ratio, frc, distance, view, pid)
    for pid in names:
        per_view: list[tuple[float, float, float, int]] = []  # (log c_i/c_0, frc, distance, view)
        for index, listed, logs, floor in ratios:
            cand = listed.get(pid)
            if cand is not None:
                per_view.append((logs[pid], cand.frc, cand.distance, index))
            else:
                per_view.append((floor, 0.0, math.inf, index))
        best = max(per_view, key=lambda r: (r[0], -r[2], -r[3]))
        others = sum(r[0] + log_s for r in per_view if r is not best)
        nearest = min(per_view, key=lambda r: (r[2], r[3]))
        rows.append((best[0] + weight * others, best[1], nearest[2], best[3], pid))
    rows.sort(key=lambda r: (-r[0], r[2], r[4]))
    top = max(0.0, rows[0][0])
    total = math.exp(-top) + sum(math.exp(r[0] - top) for r in rows)  # "nobody" has ratio 1
    ranking = tuple(
        Candidate(pid, names[pid], dist, frc, min(1.0, math.exp(z - top) / total))
        for z, frc, dist, _, pid in rows
        if math.isfinite(dist)
    )
    z, frc, dist, at, pid = rows[0]
    confidence = min(1.0, math.exp(z - top) / total)
    return Fused(Identity(pid, names[pid]), frc, dist, at, confidence, ranking, evidence=z + log_s)


def fuse(
    views: Sequence[ViewScore], fusion: Fusion, *, evidence_weight: float = 0.5, prior: float = 0.1
) -> Fused | None:
    """Fuse ``views`` per ``fusion``; None when no view has any candidate. ``evidence_weight`` (α) and
    ``prior`` (π) are the ``evidence`` rule's (see the module docstring).

    >>> a = ViewScore.from_distances([("1", "Ada", 0.2), ("2", "Bob", 0.5)], threshold=0.8)
    >>> b = ViewScore.from_distances([("2", "Bob", 0.3), ("1", "Ada", 0.7)], threshold=0.8)
    >>> fuse([a, b], "max").identity.name, fuse([a, b], "mean_distance").identity.name
    ('Ada', 'Bob')
    """
    scored = [(i, v) for i, v in enumerate(views) if v.candidates]
    if not scored:
        return None
    if fusion == "evidence":
        return _evidence(scored, evidence_weight, prior)
    fused = _pooled_frc(scored, fusion)
    c = min(1.0 - 1e-12, max(1e-12, fused.confidence))
    return replace(fused, evidence=math.log(c / (1.0 - c)) - math.log(prior / (1.0 - prior)))


def _pooled_frc(scored: list[tuple[int, ViewScore]], fusion: Fusion) -> Fused:
    if fusion == "max":
        # Highest FRC; equal FRCs (e.g. all clamped to 0) fall back to the smaller distance.
        index, view = min(scored, key=lambda iv: (-iv[1].frc, iv[1].candidates[0].distance, iv[0]))
        best = view.candidates[0]
        return Fused(best.identity, best.frc, best.distance, index, best.confidence, view.candidates)

    names: dict[str, str] = {}
    best_view: dict[str, tuple[float, int]] = {}  # person_id -> (distance, view index)
    for index, view in scored:
        for listed in view.candidates:
            names.setdefault(listed.person_id, listed.name)
            if listed.person_id not in best_view or listed.distance < best_view[listed.person_id][0]:
                best_view[listed.person_id] = (listed.distance, index)

    n = len(scored)
    stats: dict[str, tuple[float, float, float]] = {}  # person_id -> (mean distance, fused frc, conf)
    for pid in names:
        dist_sum = frc_sum = frc_found = conf_sum = 0.0
        for _, view in scored:
            cand = next((c for c in view.candidates if c.person_id == pid), None)
            worst = view.candidates[-1]
            dist_sum += cand.distance if cand else worst.distance
            frc_sum += cand.frc if cand else worst.frc
            frc_found += cand.frc if cand else 0.0
            conf_sum += cand.confidence if cand else 0.0
        frc = frc_sum / n if fusion == "mean_distance" else frc_found / n
        stats[pid] = (dist_sum / n, frc, conf_sum / n)

    if fusion == "mean_distance":
        order = sorted(stats, key=lambda p: (stats[p][0], -stats[p][1], p))
    else:
        order = sorted(stats, key=lambda p: (-stats[p][1], stats[p][0], p))
    ranking = tuple(Candidate(p, names[p], best_view[p][0], stats[p][1], stats[p][2]) for p in order)
    pid = order[0]
    distance, index = best_view[pid]
    return Fused(Identity(pid, names[pid]), stats[pid][1], distance, index, stats[pid][2], ranking)
