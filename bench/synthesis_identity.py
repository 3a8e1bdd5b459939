"""Does a synthesized view look like the REAL view θ further around? Identity and direction agreement.

    python bench/synthesis_identity.py [--dataset pointing04] [--theta 15] [--threads 2]

For every query (tilt −30..+30, yaw +15..+75 in ActiveFace's convention — for Pointing'04 that is the
issue's pan −75..−15) and Δ = ±θ, the view synthesized from the real image at yaw p is compared with the
REAL image at p + Δ of the same person / series / tilt:

* identity: mean cosine(embed(synth p+Δ), embed(real p+Δ)) next to cosine(embed(real p), embed(real p+Δ));
* FRC direction: how often sign(FRC(synth +θ) − FRC(synth −θ)) equals sign(FRC(real +θ) − FRC(real −θ)),
  where FRC is the best gallery match's (as the policy sees it) against the paper's split gallery
  (yaw 0 and +θ, tilt −30..+30, both series; an image is never matched against itself);
* argmax agreement: argmax over {real p, synth p−θ, synth p+θ} against {real p, real p−θ, real p+θ}.

Per-image work comes from the evaluation's cache (``out/cache``), so this shares renders with ``eval``.
The paper's own guidance went towards frontal in 59.7 % of moves (its Table 5); the aim here is ≥ 85 %.
"""

from __future__ import annotations

import argparse
import logging
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from common.recognition import SFACE_L2_THRESHOLD
from evaluation.analysis import AnalysisCache
from evaluation.datasets import Dataset, DatasetImage, load_dataset
from service.active import frc_from_distance
from service.config import Settings
from service.core import build_pipeline
from service.vision.synthesis import ViewSynthesizer

REPO = Path(__file__).resolve().parents[1]


def _sign(x: float, eps: float = 1e-9) -> int:
    return 0 if abs(x) <= eps else (1 if x > 0 else -1)


class Gallery:
    """The paper's split gallery as a matrix, with leave-one-image-out scoring."""

    def __init__(self, cache: AnalysisCache, images: list[DatasetImage]) -> None:
        records = [(img, cache.real(img)) for img in images]
        kept = [(img, r) for img, r in records if r.found]
        self.keys = [cache.key(img) for img, _ in kept]
        self.labels = np.array([img.identity for img, _ in kept])
        self.matrix = np.stack([r.embedding for _, r in kept]).astype(np.float32)

    def frc(self, embedding: np.ndarray, *, exclude: str | None = None) -> float:
        dist = np.sqrt(np.maximum(0.0, 2.0 - 2.0 * (self.matrix @ embedding)))
        if exclude is not None:
            dist = np.where(np.array(self.keys) == exclude, np.inf, dist)
        return frc_from_distance(float(dist.min()), SFACE_L2_THRESHOLD)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--dataset", default="pointing04")
    parser.add_argument("--theta", type=float, default=15.0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--cache-dir", type=Path, default=REPO / "out" / "cache")
    parser.add_argument(
        "--symmetry", action="store_true", help="render with soft-symmetry fill (use another --cache-dir)"
    )
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    theta = args.theta
    dataset: Dataset = load_dataset(args.dataset)
    pipeline = build_pipeline(Settings(data_dir=REPO / ".activeface", threads=1))
    name = AnalysisCache.cache_name(dataset=dataset.name, pipeline=pipeline, scale=1.0)
    cache = AnalysisCache(
        pipeline=pipeline,
        synthesizer=ViewSynthesizer(pose_estimator=pipeline.pose, symmetry=args.symmetry),
        cache_file=args.cache_dir / name,
        root=dataset.root,
    )
    in_tilt = [img for img in dataset.images if -30 <= img.tilt_deg <= 30]
    queries = [img for img in in_tilt if theta <= img.yaw_deg <= 75 + 1e-9]
    gallery_images = [img for img in in_tilt if img.yaw_deg in (0.0, theta)]
    needed = {
        img for q in queries for img in (q, dataset.neighbour(q, -theta), dataset.neighbour(q, theta)) if img
    }
    cache.precompute(sorted(needed | set(gallery_images), key=lambda i: str(i.path)), threads=args.threads)
    cache.precompute(queries, deltas=(-theta, theta), threads=args.threads)
    cache.save()
    gallery = Gallery(cache, gallery_images)

    cos_synth: dict[float, list[float]] = defaultdict(list)
    cos_real: dict[float, list[float]] = defaultdict(list)
    frc_agree: Counter[str] = Counter()
    argmax_agree: Counter[str] = Counter()
    by_yaw: dict[float, Counter[str]] = defaultdict(Counter)
    for q in queries:
        real = cache.real(q)
        minus, plus = dataset.neighbour(q, -theta), dataset.neighbour(q, theta)
        if not real.found or minus is None or plus is None:
            continue
        real_minus, real_plus = cache.real(minus), cache.real(plus)
        s_minus, s_plus = cache.synth(q, -theta), cache.synth(q, theta)
        for delta, synth, target in ((-theta, s_minus, real_minus), (theta, s_plus, real_plus)):
            if synth.found and target.found:
                cos_synth[delta].append(float(synth.embedding @ target.embedding))
                cos_real[delta].append(float(real.embedding @ target.embedding))
        if not (real_minus.found and real_plus.found):
            continue
        f_real = gallery.frc(real.embedding, exclude=cache.key(q))
        f_rm = gallery.frc(real_minus.embedding, exclude=cache.key(minus))
        f_rp = gallery.frc(real_plus.embedding, exclude=cache.key(plus))
        f_sm = gallery.frc(s_minus.embedding) if s_minus.found else 0.0
        f_sp = gallery.frc(s_plus.embedding) if s_plus.found else 0.0
        truth = _sign(f_rp - f_rm)
        if truth == 0:
            frc_agree["real tie"] += 1
        else:
            frc_agree["agree" if _sign(f_sp - f_sm) == truth else "disagree"] += 1
        real_choice = int(np.argmax([f_real, f_rm, f_rp]))
        synth_choice = int(np.argmax([f_real, f_sm, f_sp]))
        verdict = "agree" if real_choice == synth_choice else "disagree"
        argmax_agree[verdict] += 1
        by_yaw[q.yaw_deg][verdict] += 1
        by_yaw[q.yaw_deg][f"real→{('stay', '-θ', '+θ')[real_choice]}"] += 1
        by_yaw[q.yaw_deg][f"synth→{('stay', '-θ', '+θ')[synth_choice]}"] += 1

    print(f"\n## Synthesized vs real views ({dataset.name}, θ = {theta:g}°, {len(queries)} queries)\n")
    print("| Δ | pairs | mean cos(synth p+Δ, real p+Δ) | mean cos(real p, real p+Δ) |")
    print("|---|---|---|---|")
    for delta in (-theta, theta):
        print(
            f"| {delta:+g}° | {len(cos_synth[delta])} | {np.mean(cos_synth[delta]):.3f} | "
            f"{np.mean(cos_real[delta]):.3f} |"
        )
    decided = frc_agree["agree"] + frc_agree["disagree"]
    total = sum(argmax_agree.values())
    print("\n| direction measure | agree | of | % |")
    print("|---|---|---|---|")
    print(
        f"| sign(FRC s+ − FRC s−) = sign(FRC r+ − FRC r−) | {frc_agree['agree']} | {decided} | "
        f"{100 * frc_agree['agree'] / max(1, decided):.1f} |"
    )
    print(
        f"| argmax{{r, s−, s+}} = argmax{{r, r−, r+}} | {argmax_agree['agree']} | {total} | "
        f"{100 * argmax_agree['agree'] / max(1, total):.1f} |"
    )
    print("\n| start yaw | n | argmax agree % | real says stay / −θ / +θ | synth says stay / −θ / +θ |")
    print("|---|---|---|---|---|")
    for yaw in sorted(by_yaw):
        c = by_yaw[yaw]
        n = c["agree"] + c["disagree"]
        real = " / ".join(str(c[f"real→{k}"]) for k in ("stay", "-θ", "+θ"))
        synth = " / ".join(str(c[f"synth→{k}"]) for k in ("stay", "-θ", "+θ"))
        print(f"| {yaw:+g} | {n} | {100 * c['agree'] / max(1, n):.1f} | {real} | {synth} |")


if __name__ == "__main__":
    main()
