"""Fit the shipped confidence model on Pointing'04 series 1; report its reliability on series 2.

    OMP_NUM_THREADS=1 .venv/bin/python bench/fit_confidence.py [--write] [--degradations]

* Fit: :func:`clients.evaluation.calibration.build_events` and ``build_episodes`` (virtual-robot
  sessions, for the session operating point) on series-1 faces only (enrolment |yaw|, |tilt| ≤ 15;
  queries |tilt| ≤ 30), then :func:`service.calibration.fit.fit_model`. With
  ``--degradations`` the series-1 queries are also taken under every degradation of
  ``clients/evaluation/degradations.py`` (still series 1 only).
* Check: series-1 galleries, series-2 queries, clean and under every degradation: ECE, strangers named
  and enrolled named right at the default FAR. Prints a markdown table; ``--write`` saves the asset
  (``service/calibration/assets/confidence.json``) and the reliability diagram (``docs/``).
"""

from __future__ import annotations

import argparse
import datetime as dt
import logging
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from clients.datasets import DatasetImage, load_dataset
from clients.evaluation.analysis import AnalysisCache
from clients.evaluation.calibration import LabelledFace, build_episodes, build_events
from clients.evaluation.degradations import DEGRADATIONS
from clients.evaluation.plots import line_chart
from service.calibration import DEFAULT_ASSET, FaceContext
from service.calibration.fit import (
    Episode,
    Event,
    answer_confidences,
    ece,
    fit_model,
    reliability,
)
from service.config import Settings
from service.core import build_pipeline

# The repository root, for default output paths; the packages come from the installed project (make install).
ROOT = Path(__file__).resolve().parents[1]


def _faces(cache: AnalysisCache, images: Sequence[DatasetImage]) -> list[LabelledFace]:
    out = []
    for img in images:
        r = cache.real(img)
        if not r.found:
            continue
        ctx = FaceContext(yaw=r.pose.yaw, pitch=r.pose.pitch, det_score=r.det_score, face_size=r.face_size)
        label = (img.series, img.tilt_deg, img.yaw_deg)
        out.append(LabelledFace(img.identity, r.embedding, ctx, cache.key(img), label))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help="save the asset and the reliability diagram")
    parser.add_argument("--degradations", action="store_true", help="also fit/check on degraded copies")
    parser.add_argument("--cache-dir", type=Path, default=ROOT / "out" / "cache")
    parser.add_argument("--target-far", type=float, default=0.01)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    dataset = load_dataset("pointing04")
    settings = Settings(threads=1)
    pipeline = build_pipeline(settings)
    rows = [i for i in dataset.images if abs(i.tilt_deg) <= 30]
    s1 = [i for i in rows if i.series == "1"]
    s2 = [i for i in rows if i.series == "2"]
    enrol_imgs = [i for i in s1 if abs(i.yaw_deg) <= 15 and abs(i.tilt_deg) <= 15]
    transforms = list(DEGRADATIONS) if args.degradations else ["clean"]

    caches: dict[str, AnalysisCache] = {}
    for name in transforms:
        cache_name = AnalysisCache.cache_name(
            dataset="pointing04", pipeline=pipeline, scale=1.0, synthesizer=False, degradation=name
        )
        cache = AnalysisCache(
            pipeline=pipeline,
            synthesizer=None,
            cache_file=args.cache_dir / cache_name,
            root=dataset.root,
            degradation=name,
        )
        cache.precompute(rows, threads=2)
        cache.save()
        caches[name] = cache

    clean = caches["clean"]
    enrol = _faces(clean, enrol_imgs)
    fit_events: list[Event] = []
    episodes: list[Episode] = []
    for name, cache in caches.items():
        s1_faces = _faces(cache, s1)
        fit_events += build_events(enrol, s1_faces, seed=1 + len(fit_events), condition=name)
        episodes += build_episodes(enrol, s1_faces, seed=1 + len(episodes))
    version = f"p04-series1-{dt.date.today().isoformat()}"
    model = fit_model(
        fit_events,
        episodes=episodes,
        version=version,
        fitted_on="Pointing'04 series 1"
        + (", clean and " + ", ".join(n for n in transforms if n != "clean") if len(transforms) > 1 else ""),
    )
    tau = model.min_confidence(args.target_far)
    print(
        f"fit: {len(fit_events)} events, {len(episodes)} episodes; operating point at FAR "
        f"{args.target_far:g}: confidence ≥ {tau:.4f} (a session pooled over views: "
        f"≥ {model.session_min_confidence(args.target_far):.4f})"
    )
    print()
    print("| data (queries) | events | ECE | strangers named | enrolled named right | enrolled named wrong |")
    print("|---|---:|---:|---:|---:|---:|")
    diagram: dict[str, list[tuple[float, float, float, int]]] = {}
    for name, cache in [("series 1 (fit)", clean), *((f"series 2 {n}", c) for n, c in caches.items())]:
        queries = _faces(cache, s1 if name.startswith("series 1") else s2)
        events = build_events(enrol, queries, seed=99)
        conf, right = answer_confidences(model, events)
        named = conf >= tau
        strangers = np.array([e.truth is None for e in events if e.distances])
        enrolled = ~strangers
        print(
            f"| {name} | {len(events)} | {ece(conf, right):.3f} | "
            f"{100 * named[strangers].mean():.1f} % | {100 * (named & right)[enrolled].mean():.1f} % | "
            f"{100 * (named & ~right)[enrolled].mean():.1f} % |"
        )
        diagram[name] = reliability(conf, right)
    if args.write:
        model.save(DEFAULT_ASSET)
        centres = [0.05 + 0.1 * b for b in range(10)]
        series: dict[str, list[float | None]] = {"perfect calibration": [100 * c for c in centres]}
        for name, bins in diagram.items():
            if name.startswith("series 1"):
                continue
            by_bin = {round(low, 1): acc for low, _, acc, _ in bins}
            series[name] = [
                100 * by_bin[round(c - 0.05, 1)] if round(c - 0.05, 1) in by_bin else None for c in centres
            ]
        line_chart(
            ROOT / "docs" / "reliability.png",
            x=[100 * c for c in centres],
            series=series,
            title="Reliability of the calibrated confidence (Pointing'04 series 2; fit on series 1)",
            x_label="confidence % (bin centre)",
            y_label="named person right %",
            y_range=(0.0, 100.0),
            dashed=["perfect calibration"],
        )
        print(f"\nwrote {DEFAULT_ASSET} and docs/reliability.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
