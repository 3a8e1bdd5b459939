"""Fit the shipped open-set model on Pointing'04 series 1 and half of LFW's people; check it on the rest.

    OMP_NUM_THREADS=1 .venv/bin/python bench/fit_confidence.py [--conditions C,..] [--write]

* Fit (:func:`service.calibration.fit.fit_model`): events of galleries drawn from the fit side
  (:mod:`evaluation.openset`): Pointing'04 series 1 (near-frontal photos enrolled, the rest of
  series 1 queried; 7 of its 15 people enrolled per gallery) and the "fit" half of LFW's identities
  (galleries of 8, 32, 128 and 512 people), every query under every ``--conditions`` image condition,
  the gallery clean. The cohort background is the identity-balanced mean and covariance of both fit
  sides' enrolment photos. The session table comes from virtual-robot episodes on series 1.
* Check: Pointing'04 series 2 against series-1 galleries, and LFW's other half (identity-disjoint),
  clean and under every condition: strangers named, enrolled named right against its ceiling (the
  nearest person is right), ECE. Prints a markdown table; ``--write`` saves the asset
  (``service/calibration/assets/confidence.json``) and the reliability diagram (``docs/``).
  Leave-one-dataset-out checks are ``bench/openset_lodo.py``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import logging
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from evaluation.degradations import DEGRADATIONS
from evaluation.face_table import LFW, POINTING04, FaceTable, face_table
from evaluation.openset import (
    Split,
    draw_episodes,
    draw_events,
    open_set_rates,
    photo_split,
    pointing04_split,
)
from evaluation.plots import line_chart
from service.calibration import DEFAULT_ASSET, ConfidenceModel
from service.calibration.fit import (
    Episode,
    Event,
    answer_confidences,
    background_statistics,
    fit_model,
    reliability,
)
from service.calibration.model import FEATURE_NAMES
from service.config import Settings
from service.core import build_pipeline

# The repository root, for default output paths; the packages come from the installed project (make install).
ROOT = Path(__file__).resolve().parents[1]
#: The conditions of the shipped fit: on Pointing'04 every degradation of the suite but gamma and grey
#: (grey_tight covers both the held-out recipe and greyscale); on LFW, whose 6,414 sampled photos take
#: about 6 CPU-minutes per condition, the held-out recipe and the two commonest camera losses.
DEFAULT_CONDITIONS = "clean,grey_tight,low_res,blur,jpeg30,noise,roll"
DEFAULT_LFW_CONDITIONS = "clean,grey_tight,low_res,jpeg30"
FIT_SIZES_LFW = (8, 32, 128, 512)
CHECK_SIZES_LFW = (8, 128, 512)
P04_SIZE = 7


def fit_shipped(
    clean: dict[str, FaceTable], tables: dict[str, dict[str, FaceTable]], *, version: str, seed: int = 0
) -> tuple[ConfidenceModel, int, int]:
    """The shipped model from the fit sides (see the module docstring); also the event and episode
    counts."""
    p04, lfw = clean[POINTING04], clean[LFW]
    p04_split = pointing04_split(p04, enrol_series="1", query_series="1")
    lfw_fit = photo_split(lfw, part="fit")
    events: list[Event] = []
    episodes: list[Episode] = []
    for condition, table in tables[POINTING04].items():
        label = f"{POINTING04}/{condition}"
        events += draw_events(p04, table, p04_split, size=P04_SIZE, rounds=6, seed=seed + 1, condition=label)[
            0
        ]
        episodes += draw_episodes(p04, table, p04_split, size=P04_SIZE, rounds=2, seed=seed + 2)
    for condition, table in tables[LFW].items():
        label = f"{LFW}/{condition}"
        for size in FIT_SIZES_LFW:
            events += draw_events(
                lfw, table, lfw_fit, size=size, rounds=2, seed=seed + size, condition=label
            )[0]
    enrol = np.concatenate([p04.embeddings[p04_split.enrol], lfw.embeddings[lfw_fit.enrol]])
    who = [f"p04:{i}" for i in p04.identities[p04_split.enrol]] + [
        f"lfw:{i}" for i in lfw.identities[lfw_fit.enrol]
    ]
    conditions = sorted({c for per in tables.values() for c in per})
    model = fit_model(
        events,
        background=background_statistics(enrol, who),
        episodes=episodes,
        version=version,
        fitted_on=f"Pointing'04 series 1 and LFW (fit half); {', '.join(conditions)}",
    )
    return model, len(events), len(episodes)


def check_rows(
    model: ConfidenceModel,
    clean: dict[str, FaceTable],
    tables: dict[str, dict[str, FaceTable]],
    target_far: float,
) -> list[tuple[str, str, int, dict[str, float], list[tuple[float, float, float, int]]]]:
    """(data, condition, enrolled, metrics, reliability bins) for every held-out side × condition × size."""
    p04, lfw = clean[POINTING04], clean[LFW]
    sides: list[tuple[str, str, FaceTable, Split, Sequence[int]]] = [
        (
            "Pointing'04 s2",
            POINTING04,
            p04,
            pointing04_split(p04, enrol_series="1", query_series="2"),
            (P04_SIZE,),
        ),
        ("LFW test half", LFW, lfw, photo_split(lfw, part="test"), CHECK_SIZES_LFW),
    ]
    out = []
    for name, dataset, base, split, sizes in sides:
        for condition, table in tables[dataset].items():
            for size in sizes:
                events, known = draw_events(base, table, split, size=size, rounds=2, seed=1000 + size)
                metrics = {"events": float(len(events)), **open_set_rates(model, events, known, target_far)}
                conf, right = answer_confidences(model, events)
                out.append((name, condition, size, metrics, reliability(conf, right)))
    return out


def load_tables(
    conditions: Sequence[str], cache: Path, lfw_conditions: Sequence[str] | None = None
) -> tuple[dict[str, FaceTable], dict[str, dict[str, FaceTable]]]:
    pipeline = build_pipeline(Settings(threads=1))
    per_dataset = {POINTING04: conditions, LFW: conditions if lfw_conditions is None else lfw_conditions}
    tables = {
        ds: {c: face_table(pipeline, ds, c, cache_dir=cache, threads=2) for c in conds}
        for ds, conds in per_dataset.items()
    }
    return {ds: tables[ds]["clean"] for ds in tables}, tables


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help="save the asset and the reliability diagram")
    parser.add_argument(
        "--conditions",
        default=DEFAULT_CONDITIONS,
        help=f"comma-separated, 'clean' first (default {DEFAULT_CONDITIONS})",
    )
    parser.add_argument("--lfw-conditions", default=DEFAULT_LFW_CONDITIONS, help="the same for LFW")
    parser.add_argument("--cache", type=Path, default=ROOT / "out" / "cache" / "openset")
    parser.add_argument("--target-far", type=float, default=0.01)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    conditions = [c for c in args.conditions.split(",") if c]
    lfw_conditions = [c for c in args.lfw_conditions.split(",") if c]
    for conds in (conditions, lfw_conditions):
        if not conds or conds[0] != "clean" or any(c not in DEGRADATIONS for c in conds):
            parser.error(f"conditions must start with 'clean' and be among {', '.join(DEGRADATIONS)}")
    clean, tables = load_tables(conditions, args.cache, lfw_conditions)
    version = f"p04s1+lfw-fit-{dt.date.today().isoformat()}"
    model, n_events, n_episodes = fit_shipped(clean, tables, version=version)
    tau = model.min_confidence(args.target_far)
    print(
        f"fit: {n_events} events, {n_episodes} episodes; operating point at FAR {args.target_far:g}: "
        f"posterior ≥ {tau:.4f} (pooled over views: ≥ {model.session_min_confidence(args.target_far):.4f})"
    )
    names = [*FEATURE_NAMES, "bias"]
    print("evidence weights: " + ", ".join(f"{n} {w:.3f}" for n, w in zip(names, model.weights, strict=True)))
    print()
    print(
        "| data (queries) | condition | enrolled | events | ECE | strangers named | named right | ceiling |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    diagram: dict[str, list[tuple[float, float, float, int]]] = {}
    for name, condition, size, m, bins in check_rows(model, clean, tables, args.target_far):
        print(
            f"| {name} | {condition} | {size} | {int(m['events'])} | {m['ece']:.3f} "
            f"| {100 * m['strangers_named']:.2f} % "
            f"| {100 * m['named_right']:.1f} % | {100 * m['ceiling']:.1f} % |",
            flush=True,
        )
        if condition in ("clean", "grey_tight") and size in (P04_SIZE, 128):
            diagram[f"{name} {condition} ({size} enrolled)"] = bins
    if args.write:
        model.save(DEFAULT_ASSET)
        centres = [0.05 + 0.1 * b for b in range(10)]
        series: dict[str, list[float | None]] = {"perfect calibration": [100 * c for c in centres]}
        for name, bins in diagram.items():
            by_bin = {round(low, 1): acc for low, _, acc, _ in bins}
            series[name] = [
                100 * by_bin[round(c - 0.05, 1)] if round(c - 0.05, 1) in by_bin else None for c in centres
            ]
        line_chart(
            ROOT / "docs" / "reliability.png",
            x=[100 * c for c in centres],
            series=series,
            title="Reliability of the open-set posterior (held out: Pointing'04 s2, LFW test half)",
            x_label="confidence % (bin centre)",
            y_label="named person right %",
            y_range=(0.0, 100.0),
            dashed=["perfect calibration"],
        )
        print(f"\nwrote {DEFAULT_ASSET} and docs/reliability.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
