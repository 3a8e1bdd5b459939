"""Open set across populations: fit the confidence model on one dataset, measure it on another.

    OMP_NUM_THREADS=1 .venv/bin/python bench/openset_lodo.py [--conditions clean,grey_tight] [--json]

For each fit → test pair (leave one dataset out: Pointing'04 series 1 → LFW, LFW (fit half of the
identities) → Pointing'04 series 2; and the identity-disjoint LFW halves), each image condition and each
gallery size, the model fitted on the fit side (every listed condition, gallery sizes of the fit data)
is applied to galleries drawn from the test side (:mod:`evaluation.openset`), and the script
prints, at ``--target-far`` (default 0.01, the service's):

* ``strangers named``: share of stranger faces given a name (the FAR actually reached);
* ``named right`` / ``ceiling``: enrolled faces named as the right person, and the share whose nearest
  enrolled person is the right one (what any cut could name at most);
* ``ECE``: calibration of the posterior of the nearest person (10 bins), strangers included;
* ``sum ≤ 1``: the most any face's candidates' confidences add up to (always ≤ 1 by construction).

Single frames only: the sessions' strangers named and moves are measured on Pointing'04 (which has views)
by ``activeface eval`` (docs/results/open-set.md). Face tables are cached in ``out/cache/openset``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evaluation.face_table import LFW, POINTING04, FaceTable, face_table
from evaluation.openset import Split, draw_events, open_set_rates, photo_split, pointing04_split
from service.calibration import ConfidenceModel
from service.calibration.fit import Event, background_statistics, fit_model
from service.config import Settings
from service.core import build_pipeline

ROOT = Path(__file__).resolve().parents[1]
FIT_SIZES = {POINTING04: (7,), LFW: (8, 32, 128, 512)}
TEST_SIZES = {POINTING04: (7,), LFW: (8, 32, 128, 512, 1024)}


@dataclass(frozen=True, slots=True)
class Side:
    """One population with its split: the rows it may enrol and query, and which gallery sizes it has."""

    name: str
    dataset: str
    split: Split
    sizes: tuple[int, ...]


def sides(clean: dict[str, FaceTable]) -> dict[str, Side]:
    p04, lfw = clean[POINTING04], clean[LFW]
    return {
        "p04-s1": Side(
            "Pointing'04 s1",
            POINTING04,
            pointing04_split(p04, enrol_series="1", query_series="1"),
            FIT_SIZES[POINTING04],
        ),
        "p04-s2": Side(
            "Pointing'04 s2",
            POINTING04,
            pointing04_split(p04, enrol_series="1", query_series="2"),
            TEST_SIZES[POINTING04],
        ),
        "lfw": Side("LFW", LFW, photo_split(lfw), TEST_SIZES[LFW]),
        "lfw-fit": Side("LFW fit half", LFW, photo_split(lfw, part="fit"), FIT_SIZES[LFW]),
        "lfw-test": Side("LFW test half", LFW, photo_split(lfw, part="test"), (8, 32, 128, 512)),
    }


def events_of(
    side: Side, clean: FaceTable, tables: dict[str, FaceTable], sizes: Sequence[int], rounds: int, seed: int
) -> list[tuple[str, int, list[Event], np.ndarray]]:
    out = []
    for condition, table in tables.items():
        for size in sizes:
            events, known = draw_events(clean, table, side.split, size=size, rounds=rounds, seed=seed + size)
            out.append((condition, size, events, known))
    return out


def fit_on(side: Side, clean: FaceTable, tables: dict[str, FaceTable], *, seed: int) -> ConfidenceModel:
    drawn = events_of(
        side, clean, tables, side.sizes, rounds=4 if side.dataset == POINTING04 else 2, seed=seed
    )
    events = [e for _, _, evs, _ in drawn for e in evs]
    enrol = side.split.enrol
    background = background_statistics(clean.embeddings[enrol], clean.identities[enrol].tolist())
    return fit_model(events, background=background, version=f"bench-{side.name}", fitted_on=side.name)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--conditions", default="clean,grey_tight", help="comma-separated degradations")
    parser.add_argument("--target-far", type=float, default=0.01)
    parser.add_argument("--rounds", type=int, default=2, help="galleries drawn per test size")
    parser.add_argument("--cache", type=Path, default=ROOT / "out" / "cache" / "openset")
    parser.add_argument("--json", action="store_true", help="one JSON line per row instead of markdown")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if os.environ.get("ACTIVEFACE_BENCH_VERBOSE") else logging.WARNING)
    conditions = [c for c in args.conditions.split(",") if c]
    pipeline = build_pipeline(Settings(threads=1))
    tables = {
        ds: {c: face_table(pipeline, ds, c, cache_dir=args.cache, threads=2) for c in conditions}
        for ds in (POINTING04, LFW)
    }
    clean = {
        ds: face_table(pipeline, ds, "clean", cache_dir=args.cache, threads=2) for ds in (POINTING04, LFW)
    }
    side = sides(clean)
    pairs = [("p04-s1", "lfw"), ("lfw-fit", "p04-s2"), ("lfw-fit", "lfw-test")]
    if not args.json:
        print(f"target FAR {args.target_far}; single frames; posterior of the nearest person\n")
        print(
            "| fit on | test on | condition | enrolled | strangers named | named right | ceiling | ECE "
            "| max Σ |"
        )
        print("|---|---|---|---:|---:|---:|---:|---:|---:|")
    for fit_key, test_key in pairs:
        fit_side, test_side = side[fit_key], side[test_key]
        model = fit_on(fit_side, clean[fit_side.dataset], tables[fit_side.dataset], seed=args.seed)
        for condition, size, events, known in events_of(
            test_side,
            clean[test_side.dataset],
            tables[test_side.dataset],
            test_side.sizes,
            args.rounds,
            args.seed + 1000,
        ):
            m = open_set_rates(model, events, known, args.target_far)
            row = {
                "fit": fit_side.name,
                "test": test_side.name,
                "condition": condition,
                "enrolled": size,
                **m,
            }
            if args.json:
                print(json.dumps(row))
            else:
                print(
                    f"| {fit_side.name} | {test_side.name} | {condition} | {size} "
                    f"| {100 * m['strangers_named']:.2f} % | {100 * m['named_right']:.1f} % "
                    f"| {100 * m['ceiling']:.1f} % | {m['ece']:.3f} | {m['max_sum']:.3f} |",
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
