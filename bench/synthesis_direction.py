"""The paper's policy revisited: do synthesized views say where to move, against an augmented gallery,
and when compared with a view rendered at Δ = 0 (so the rendering loss cancels)?

    OMP_NUM_THREADS=1 python bench/synthesis_direction.py [--theta 15] [--threads 2]

Gallery: protocol (b)'s — one frontal series-1 image per identity — either as enrolled today (real
sample only) or pose-augmented (plus the views :class:`service.enrollment_views.ViewAugmenter` renders at
yaw ±10/20/30 and pitch ±10, the best set of ``bench/enrollment_views.py``). Queries: series 2,
yaw +15..+75, tilt −30..+30, whose real neighbours at ±θ exist. A view's FRC is the service's
(nearest gallery sample, threshold 1.128). Measures, per gallery:

* **paper**: sign(FRC synth+θ − FRC synth−θ) = sign(FRC real+θ − FRC real−θ) (direction agreement);
  and argmax{real, synth−θ, synth+θ} = argmax{real, real−θ, real+θ};
* **Δ = 0**: argmax{synth 0, synth−θ, synth+θ} = argmax{real, real−θ, real+θ} — every candidate is
  rendered, so none pays the rendering loss alone;
* **gap closure** at N = 1 of the move each rule picks (the real view it leads to is what is scored),
  against static and the oracle (best of the three real views).
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from common.recognition import SFACE_L2_THRESHOLD
from evaluation.analysis import AnalysisCache
from evaluation.datasets import DatasetImage, load_dataset
from evaluation.protocols import PROTOCOLS, select
from service.active import frc_from_distance
from service.config import Settings
from service.core import build_pipeline
from service.enrollment_views import ViewAugmenter
from service.vision.synthesis import ViewSynthesizer

VIEWS = {"yaw_deltas": (-30.0, -20.0, -10.0, 10.0, 20.0, 30.0), "pitch_deltas": (-10.0, 10.0)}


class Matrix:
    """A gallery as a matrix of unit vectors with the identity of each row."""

    def __init__(self, vectors: Sequence[np.ndarray], labels: Sequence[str]) -> None:
        self.vectors = np.stack(vectors).astype(np.float32)
        self.labels = np.array(labels)

    def frc_and_right(self, embedding: np.ndarray, identity: str) -> tuple[float, bool]:
        d = np.sqrt(np.maximum(0.0, 2.0 - 2.0 * (self.vectors @ embedding)))
        i = int(d.argmin())
        return frc_from_distance(float(d[i]), SFACE_L2_THRESHOLD), bool(
            self.labels[i] == identity and d[i] < SFACE_L2_THRESHOLD
        )


def _sign(x: float, eps: float = 1e-9) -> int:
    return 0 if abs(x) <= eps else (1 if x > 0 else -1)


def measure(
    cache: AnalysisCache,
    gallery: Matrix,
    rows: Sequence[tuple[DatasetImage, DatasetImage, DatasetImage]],
    theta: float,
) -> dict[str, float]:
    agree_sign = agree_paper = agree_zero = 0
    signs = 0
    static = oracle = paper = zero = 0
    for q, minus, plus in rows:
        real = [cache.real(img) for img in (q, minus, plus)]
        scored = [gallery.frc_and_right(r.embedding, q.identity) for r in real]
        f_real = [s[0] for s in scored]
        right = [s[1] for s in scored]
        synth = [cache.synth(q, d) for d in (0.0, -theta, theta)]
        f_synth = [gallery.frc_and_right(s.embedding, q.identity)[0] if s.found else 0.0 for s in synth]
        truth = _sign(f_real[2] - f_real[1])
        if truth != 0:
            signs += 1
            agree_sign += _sign(f_synth[2] - f_synth[1]) == truth
        best_real = int(np.argmax(f_real))
        choice_paper = int(np.argmax([f_real[0], f_synth[1], f_synth[2]]))
        choice_zero = int(np.argmax(f_synth))
        agree_paper += choice_paper == best_real
        agree_zero += choice_zero == best_real
        static += right[0]
        oracle += any(right)
        paper += right[choice_paper]
        zero += right[choice_zero]
    n = len(rows)

    def gap(x: int) -> float:
        return (x - static) / (oracle - static) if oracle > static else float("nan")

    return {
        "queries": n,
        "sign_agree_pct": 100 * agree_sign / max(signs, 1),
        "argmax_paper_pct": 100 * agree_paper / n,
        "argmax_zero_pct": 100 * agree_zero / n,
        "static_pct": 100 * static / n,
        "oracle_pct": 100 * oracle / n,
        "paper_pct": 100 * paper / n,
        "zero_pct": 100 * zero / n,
        "gap_paper": gap(paper),
        "gap_zero": gap(zero),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", default="pointing04")
    parser.add_argument("--theta", type=float, default=15.0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--cache-dir", type=Path, default=Path("out/cache"))
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    theta = args.theta
    dataset = load_dataset(args.dataset)
    pipeline = build_pipeline(Settings(threads=1))
    name = AnalysisCache.cache_name(dataset=dataset.name, pipeline=pipeline, scale=1.0)
    synthesizer = ViewSynthesizer(pose_estimator=pipeline.pose)  # type: ignore[arg-type]
    cache = AnalysisCache(
        pipeline=pipeline, synthesizer=synthesizer, cache_file=args.cache_dir / name, root=dataset.root
    )
    split = select(PROTOCOLS["b"], dataset)
    queries = [
        img
        for img in dataset.images
        if img.series != "1" and -30 <= img.tilt_deg <= 30 and theta <= img.yaw_deg <= 75 + 1e-9
    ]
    rows = []
    for q in queries:
        minus, plus = dataset.neighbour(q, -theta), dataset.neighbour(q, theta)
        if minus is not None and plus is not None:
            rows.append((q, minus, plus))
    needed = {img for row in rows for img in row} | set(split.gallery)
    cache.precompute(sorted(needed, key=lambda i: str(i.path)), threads=args.threads)
    cache.precompute([q for q, _, _ in rows], deltas=(-theta, 0.0, theta), threads=args.threads)
    cache.save()
    rows = [r for r in rows if all(cache.real(img).found for img in r)]

    real_vectors = [cache.real(img).embedding for img in split.gallery]
    labels = [img.identity for img in split.gallery]
    augmenter = ViewAugmenter(synthesizer=synthesizer, **VIEWS)  # type: ignore[arg-type]
    aug_vectors, aug_labels = list(real_vectors), list(labels)
    for img in split.gallery:
        pixels = cache.read_pixels(img)
        for v in augmenter.render(pipeline, pixels, pipeline.analyze(pixels).faces[0]):
            aug_vectors.append(np.asarray(v.embedding, np.float32))
            aug_labels.append(img.identity)
    galleries: dict[str, Matrix] = {
        "enrolled image only": Matrix(real_vectors, labels),
        "pose-augmented (±10/20/30, pitch ±10)": Matrix(aug_vectors, aug_labels),
    }
    results = {label: measure(cache, g, rows, theta) for label, g in galleries.items()}
    print(f"\n{len(rows)} queries (series 2, yaw +{theta:g}..+75, tilt ±30, real ±{theta:g} neighbours)")
    header = ["gallery", "sign agree %", "argmax agree, paper %", "argmax agree, Δ=0 %", "static %",
              "paper N=1 %", "Δ=0 rule N=1 %", "oracle N=1 %", "gap closed, paper",
              "gap closed, Δ=0"]  # fmt: skip
    print("\n| " + " | ".join(header) + " |\n|---|" + "---:|" * (len(header) - 1))
    keys = ("sign_agree_pct", "argmax_paper_pct", "argmax_zero_pct", "static_pct", "paper_pct", "zero_pct",
            "oracle_pct")  # fmt: skip
    for label, r in results.items():
        cells = [f"{r[k]:.1f}" for k in keys] + [f"{r['gap_paper']:.2f}", f"{r['gap_zero']:.2f}"]
        print("| " + " | ".join([label, *cells]) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
