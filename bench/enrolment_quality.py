"""Does the enrolment quality bar help? Recognition and strangers named, with and without it.

    OMP_NUM_THREADS=1 python -m bench.enrolment_quality [--conditions clean,blur,low_res]
        [--rounds 5] [--lfw-identities 150] [--json out/enrolment_quality.json]

Every image is analysed once per condition with the service's own pipeline and quality measures
(:func:`service.quality.measure_quality`); rows are cached in ``out/cache/enrolment_quality/``.

Protocol, per population (identities × condition), ``--rounds`` seeded rounds:

* identities are split into **enrolled** and **strangers** (Pointing'04 series: 8 / 7 of its 15; LFW:
  half of the people with two or more photos, the other half and every one-photo person strangers);
* each enrolled person is enrolled with **one** photo: its photos are shuffled, and the first one the
  service would take (exactly one face found) is enrolled. *With the bar*, a photo that misses it is
  refused and the next one is tried, as an operator would after a 422 ``low_quality``; a person none of
  whose photos clears it is enrolled with its first photo anyway (``force=true``, counted as forced);
* every other photo of an enrolled person is a genuine query, every photo of a stranger a stranger
  query (Pointing'04: |tilt| ≤ 30 for enrolment photos and queries alike); enrolment photos and queries
  come from the same condition (a blurred camera enrols and recognizes blurred);
* queries are scored by :class:`service.recognition.Recognizer` (the server's scorer: calibrated
  confidence at the service's operating point, ``ACTIVEFACE_TARGET_FAR``) against an in-memory gallery.

``named right`` = genuine queries named as their person; ``strangers named`` = stranger queries named
as anyone. The bar is **chosen** on Pointing'04 series 1 and LFW's ``fit`` identities
(:func:`evaluation.openset.identity_part`), and **reported** on series 2 and LFW's ``test``
identities. Among :data:`CANDIDATES`, *best* is the bar with the most named right (mean over the
choosing populations) whose strangers named stay within ``--tolerance`` of no bar's; *chosen* is the
same among the bars that refuse at most ``--max-refused`` of the ordinary studio photos (clean series-1
photos within ±45° pan and ±30° tilt, the range the test fixtures and the evaluation protocols enrol):
and that leave at most ``--max-forced`` of any population's persons without a photo that clears them:
the service's default must take ordinary photos, and must not send back every photo of a poor camera.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import logging
import re
import sys
import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from evaluation.analysis import labelled_box, vision_key
from evaluation.datasets import dataset_root, load_dataset
from evaluation.degradations import DEGRADATIONS
from evaluation.openset import identity_part
from gallery.models import QUALITY_MEASURES, FaceQuality, Pose
from gallery.service import Gallery
from gallery.store import open_store
from service.calibration import ConfidenceModel, FaceContext, load_model
from service.config import Settings
from service.core import build_pipeline
from service.quality import QualityBar, measure_quality
from service.recognition import Recognizer
from service.vision.pipeline import VisionPipeline

logger = logging.getLogger("bench.enrolment_quality")

POINTING04 = "pointing04"
LFW = "lfw_deepfunneled"
_CACHE_VERSION = 1

#: The bars compared: one measure at a time over a few values, then combinations.
CANDIDATES: dict[str, QualityBar] = {
    "none": QualityBar(),
    **{f"eyes>={v:g}": QualityBar(min_eye_distance_px=v) for v in (8.0, 12.0, 16.0, 20.0, 25.0)},
    **{f"sharp>={v:g}": QualityBar(min_sharpness=v) for v in (0.03, 0.04, 0.06, 0.08, 0.1)},
    **{f"|yaw|<={v:g}": QualityBar(max_abs_yaw_deg=v) for v in (20.0, 30.0, 45.0, 60.0, 75.0)},
    **{f"|pitch|<={v:g}": QualityBar(max_abs_pitch_deg=v) for v in (15.0, 25.0, 35.0, 45.0)},
    **{f"det>={v:g}": QualityBar(min_detector_score=v) for v in (0.7, 0.8, 0.9)},
    **{f"norm>={v:g}": QualityBar(min_embedding_norm=v) for v in (6.0, 7.0, 8.0, 9.0, 10.0)},
    "|yaw|<=30 eyes>=12": QualityBar(max_abs_yaw_deg=30.0, min_eye_distance_px=12.0),
    "|yaw|<=45 eyes>=12": QualityBar(max_abs_yaw_deg=45.0, min_eye_distance_px=12.0),
    "|yaw|<=60 eyes>=8": QualityBar(max_abs_yaw_deg=60.0, min_eye_distance_px=8.0),
    "|yaw|<=60 eyes>=12": QualityBar(max_abs_yaw_deg=60.0, min_eye_distance_px=12.0),
    "|yaw|<=60 eyes>=8 norm>=9": QualityBar(
        max_abs_yaw_deg=60.0, min_eye_distance_px=8.0, min_embedding_norm=9.0
    ),
}
#: Pointing'04's tilt and pan in a file name (``person01146+0-15.jpg``: tilt +0, pan -15).
_P04_LABELS = re.compile(r"([+-]\d+)([+-]\d+)\.jpg$")


@dataclass(frozen=True, slots=True)
class Rows:
    """One analysed image per row (the subject's face), under one condition."""

    keys: npt.NDArray[np.str_]
    identities: npt.NDArray[np.str_]
    group: npt.NDArray[np.str_]  # Pointing'04: the series ("1"/"2"); LFW: identity_part ("fit"/"test")
    tilt: npt.NDArray[np.float64]  # NaN for LFW
    faces: npt.NDArray[np.int64]  # faces the pipeline found in the image (enrolment needs exactly one)
    embeddings: npt.NDArray[np.float32]
    measures: npt.NDArray[np.float64]  # (n, len(QUALITY_MEASURES))

    def select(self, mask: npt.NDArray[np.bool_]) -> Rows:
        return Rows(**{name: getattr(self, name)[mask] for name in self.__slots__})

    def quality(self, row: int) -> FaceQuality:
        return FaceQuality(**dict(zip(QUALITY_MEASURES, (float(v) for v in self.measures[row]), strict=True)))

    def context(self, row: int) -> FaceContext:
        m = dict(zip(QUALITY_MEASURES, self.measures[row].tolist(), strict=True))
        return FaceContext(
            yaw=m["yaw_deg"],
            pitch=m["pitch_deg"],
            det_score=m["detector_score"],
            face_size=m["face_px"],
            quality=m["embedding_norm"],
            embedding=self.embeddings[row],
        )


def _lfw_images(root: Path, per_part: int) -> list[tuple[str, str, str]]:
    """``(relative path, identity, part)``: per identity part, the first ``per_part`` people with two or
    more photos (ordered by a digest of the name) with up to 4 photos each, and ``per_part`` one-photo
    people."""
    rows: dict[str, list[str]] = {}
    with (root / "manifest.csv").open(newline="", encoding="utf-8") as fh:
        for row in csv.DictReader(fh):
            rows.setdefault(row["identity"], []).append(row["path"])
    order = sorted(rows, key=lambda p: hashlib.sha256(p.encode()).hexdigest())
    out: list[tuple[str, str, str]] = []
    for part in ("fit", "test"):
        people = [p for p in order if identity_part(p) == part]
        multi = [p for p in people if len(rows[p]) >= 2][:per_part]
        single = [p for p in people if len(rows[p]) == 1][:per_part]
        out += [(path, p, part) for p in multi for path in sorted(rows[p])[:4]]
        out += [(rows[p][0], p, part) for p in single]
    return out


def analyse(
    pipeline: VisionPipeline, dataset: str, condition: str, *, lfw_identities: int, cache_dir: Path
) -> Rows:
    base = dataset_root()
    root = base / dataset
    items: list[tuple[Path, str, str, str, float, tuple[int, int, int, int] | None]] = []
    if dataset == POINTING04:
        for img in load_dataset(POINTING04, root=base).images:
            key = img.path.relative_to(root).as_posix()
            items.append((img.path, key, img.identity, img.series, float(img.tilt_deg), labelled_box(img)))
    else:
        for rel, identity, part in _lfw_images(root, lfw_identities):
            items.append((root / rel, rel, identity, part, float("nan"), None))
    # Bump _CACHE_VERSION when service.quality's measures change.
    digest = hashlib.sha256(
        f"{_CACHE_VERSION}|{dataset}|{lfw_identities}|{vision_key(pipeline, condition)}".encode()
    ).hexdigest()[:12]
    cache = cache_dir / f"{dataset}-{condition}-{digest}.npz"
    if cache.is_file():
        data = np.load(cache, allow_pickle=False)
        return Rows(**{k: data[k] for k in data.files})
    logger.info("analysing %d %s images (%s)", len(items), dataset, condition)
    started = time.perf_counter()
    kept: list[tuple[str, str, str, float, int, np.ndarray, list[float]]] = []
    crop = pipeline.embedder.input_size[0]
    for path, key, identity, group, tilt, box in items:
        pixels = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if pixels is None:
            continue
        if condition != "clean":
            rng = np.random.default_rng(zlib.crc32(f"{condition}|{key}".encode()))
            pixels = DEGRADATIONS[condition](pixels, rng, box=box)
        faces = pipeline.analyze(pixels).faces
        if not faces:
            continue
        h, w = pixels.shape[:2]
        if dataset == LFW:  # LFW labels the face at the image centre (its README)
            face = min(
                faces,
                key=lambda f: (
                    (f.detection.box[0] + f.detection.box[2] / 2 - w / 2) ** 2
                    + (f.detection.box[1] + f.detection.box[3] / 2 - h / 2) ** 2
                ),
            )
        else:  # Pointing'04 shows one person: the largest face (faces come largest first)
            face = faces[0]
        report = measure_quality(pixels, face, crop_size=crop)
        kept.append(
            (key, identity, group, tilt, len(faces), face.embedding, list(report.measures().values()))
        )
    rows = Rows(
        keys=np.array([k[0] for k in kept], dtype=np.str_),
        identities=np.array([k[1] for k in kept], dtype=np.str_),
        group=np.array([k[2] for k in kept], dtype=np.str_),
        tilt=np.array([k[3] for k in kept], dtype=np.float64),
        faces=np.array([k[4] for k in kept], dtype=np.int64),
        embeddings=np.array([k[5] for k in kept], dtype=np.float32).reshape(len(kept), -1),
        measures=np.array([k[6] for k in kept], dtype=np.float64).reshape(len(kept), len(QUALITY_MEASURES)),
    )
    logger.info("%s %s: %d of %d images in %.0f s", dataset, condition, len(kept), len(items),
                time.perf_counter() - started)  # fmt: skip
    cache.parent.mkdir(parents=True, exist_ok=True)
    tmp = cache.with_suffix(".tmp.npz")
    np.savez(tmp, **{name: getattr(rows, name) for name in Rows.__slots__})
    tmp.replace(cache)
    return rows


@dataclass(frozen=True, slots=True)
class Outcome:
    genuine: int
    named_right: int
    named_wrong: int
    strangers: int
    strangers_named: int
    enrolled: int
    refused: int  # enrolment photos the bar refused (and the next one was tried)
    forced: int  # persons none of whose photos cleared the bar (enrolled with force)

    def rates(self) -> dict[str, float]:
        return {
            "named_right": self.named_right / max(1, self.genuine),
            "named_wrong": self.named_wrong / max(1, self.genuine),
            "strangers_named": self.strangers_named / max(1, self.strangers),
        }


def _split(rows: Rows, dataset: str, rng: np.random.Generator) -> tuple[set[str], set[str]]:
    people = sorted(set(rows.identities.tolist()))
    counts = {p: int((rows.identities == p).sum()) for p in people}
    if dataset == POINTING04:
        order = rng.permutation(len(people))
        enrolled = {people[i] for i in order[:8]}
    else:
        multi = [p for p in people if counts[p] >= 2]
        order = rng.permutation(len(multi))
        enrolled = {multi[i] for i in order[: len(multi) // 2]}
    return enrolled, set(people) - enrolled


def run_round(
    rows: Rows,
    dataset: str,
    bars: dict[str, QualityBar],
    *,
    pipeline: VisionPipeline,
    settings: Settings,
    model: ConfidenceModel,
    seed: int,
) -> dict[str, Outcome]:
    rng = np.random.default_rng(seed)
    enrolled, _strangers = _split(rows, dataset, rng)
    photos = {p: rng.permutation(np.flatnonzero(rows.identities == p)).tolist() for p in sorted(enrolled)}
    contexts = [rows.context(i) for i in range(len(rows.keys))]
    passes = {
        name: [not bar.shortfalls(rows.quality(i)) for i in range(len(rows.keys))]
        for name, bar in bars.items()
    }
    out: dict[str, Outcome] = {}
    # Bars that pick the same photos give the same answers: each gallery is scored once.
    scored: dict[tuple[int, ...], tuple[int, int, int, int, int]] = {}
    for name in bars:
        chosen_rows: list[int] = []
        refused = forced = 0
        for person in sorted(enrolled):
            takeable = [i for i in photos[person] if rows.faces[i] == 1]
            if not takeable:
                continue
            chosen = next((i for i in takeable if passes[name][i]), None)
            if chosen is None:  # none clears the bar: the operator forces the first one
                forced += 1
                refused += len(takeable)
                chosen = takeable[0]
            else:
                refused += takeable.index(chosen)
            chosen_rows.append(chosen)
        key = tuple(chosen_rows)
        if key not in scored:
            scored[key] = _score(
                rows, enrolled, chosen_rows, contexts, pipeline=pipeline, settings=settings, model=model
            )
        out[name] = Outcome(*scored[key], len(chosen_rows), refused, forced)
    return out


def _score(
    rows: Rows,
    enrolled: set[str],
    chosen: Sequence[int],
    contexts: Sequence[FaceContext],
    *,
    pipeline: VisionPipeline,
    settings: Settings,
    model: ConfidenceModel,
) -> tuple[int, int, int, int, int]:
    """``(genuine, named right, named wrong, strangers, strangers named)`` with ``chosen`` enrolled."""
    gallery = Gallery.open(
        store=open_store("memory://"),
        embedder_fingerprint=pipeline.embedder.fingerprint,
        dim=pipeline.embedder.dim,
    )
    try:
        for i in chosen:
            pid = gallery.create_person(name=str(rows.identities[i])).id
            gallery.add_face(
                person_id=pid,
                embedding=rows.embeddings[i],
                pose=_pose(rows, i),
                image_digest=hashlib.sha256(str(rows.keys[i]).encode()).hexdigest(),
            )
        # Recognizer.from_settings, with the confidence model read once for the whole run.
        recognizer = Recognizer(
            pipeline=pipeline,
            gallery=gallery,
            threshold=settings.recognition_threshold,
            model=model,
            target_far=settings.target_far,
            synthetic_penalty=settings.enrollment_view_penalty,
        )
        used = set(chosen)
        queries = [i for i in range(len(rows.keys)) if i not in used]
        scores = recognizer.score(rows.embeddings[queries], [contexts[i] for i in queries])
        genuine = right = wrong = stranger = stranger_named = 0
        for i, score in zip(queries, scores, strict=True):
            who = recognizer.named(score)
            truth = str(rows.identities[i])
            if truth in enrolled:
                genuine += 1
                right += who is not None and who.name == truth
                wrong += who is not None and who.name != truth
            else:
                stranger += 1
                stranger_named += who is not None
        return genuine, right, wrong, stranger, stranger_named
    finally:
        gallery.close()


def _pose(rows: Rows, row: int) -> Pose:
    m = dict(zip(QUALITY_MEASURES, rows.measures[row].tolist(), strict=True))
    return Pose(yaw=m["yaw_deg"], pitch=m["pitch_deg"], roll=0.0)


def _population(rows: Rows, dataset: str, group: str) -> Rows:
    mask = rows.group == group
    if dataset == POINTING04:
        mask &= np.abs(rows.tilt) <= 30
    return rows.select(mask)


def evaluate(
    populations: dict[str, tuple[Rows, str]],
    bars: dict[str, QualityBar],
    *,
    rounds: int,
    pipeline: VisionPipeline,
    settings: Settings,
) -> dict[str, dict[str, Outcome]]:
    """``{population: {bar: outcome summed over rounds}}``."""
    model = load_model(settings.confidence_model_path)
    out: dict[str, dict[str, Outcome]] = {}
    for label, (rows, dataset) in populations.items():
        started = time.perf_counter()
        total: dict[str, list[int]] = {}
        for r in range(rounds):
            for name, o in run_round(
                rows, dataset, bars, pipeline=pipeline, settings=settings, model=model, seed=r
            ).items():
                acc = total.setdefault(name, [0] * 8)
                for j, v in enumerate(
                    (o.genuine, o.named_right, o.named_wrong, o.strangers, o.strangers_named, o.enrolled,
                     o.refused, o.forced)
                ):  # fmt: skip
                    acc[j] += v
        out[label] = {name: Outcome(*acc) for name, acc in total.items()}
        logger.info(
            "%s: %d bars x %d rounds in %.0f s", label, len(bars), rounds, time.perf_counter() - started
        )
    return out


def _objective(results: dict[str, dict[str, Outcome]], bar: str) -> tuple[float, float]:
    """Mean named-right and mean strangers-named over the populations."""
    rates = [results[p][bar].rates() for p in results]
    return float(np.mean([r["named_right"] for r in rates])), float(
        np.mean([r["strangers_named"] for r in rates])
    )


def ordinary_refusals(rows: Rows, bar: QualityBar) -> float:
    """The share of ordinary studio photos ``bar`` refuses: clean Pointing'04 series-1 photos with
    |pan| ≤ 45° and |tilt| ≤ 30°, the range the test fixtures and the evaluation protocols enrol."""
    labels = [_P04_LABELS.search(str(k)) for k in rows.keys]
    keep = [
        i
        for i, m in enumerate(labels)
        if m is not None and rows.group[i] == "1" and abs(int(m[1])) <= 30 and abs(int(m[2])) <= 45
    ]
    return sum(bool(bar.shortfalls(rows.quality(i))) for i in keep) / max(1, len(keep))


def _most_forced(results: dict[str, dict[str, Outcome]], bar: str) -> float:
    """The largest share, over the populations, of enrolled persons none of whose photos cleared ``bar``."""
    return max(results[p][bar].forced / max(1, results[p][bar].enrolled) for p in results)


def choose(
    results: dict[str, dict[str, Outcome]],
    refusals: dict[str, float],
    *,
    tolerance: float,
    max_refused: float,
    max_forced: float,
) -> tuple[str, str]:
    """``(best, chosen)`` on the choosing populations: the bar with the most named right (mean over the
    populations) whose strangers named are at most ``tolerance`` above no bar's; ``chosen`` the same
    among the bars that also refuse at most ``max_refused`` of the ordinary studio photos and leave at
    most ``max_forced`` of the persons of any population with no photo that clears them (a bar that
    sends back every photo of a camera only makes its operator force them all)."""
    base_strangers = _objective(results, "none")[1]
    ok = {
        name: _objective(results, name)[0]
        for name in CANDIDATES
        if _objective(results, name)[1] <= base_strangers + tolerance
    }
    best = max(ok, key=lambda n: ok[n])
    usable = [n for n in ok if refusals[n] <= max_refused and _most_forced(results, n) <= max_forced]
    return best, max(usable, key=lambda n: ok[n])


def table(results: dict[str, dict[str, Outcome]], bars: Sequence[str]) -> str:
    lines = [
        "| population | bar | enrolled | refused | forced | genuine | named right | named wrong "
        "| strangers | strangers named |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, by_bar in results.items():
        for name in bars:
            o = by_bar[name]
            r = o.rates()
            lines.append(
                f"| {label} | {name} | {o.enrolled} | {o.refused} | {o.forced} | {o.genuine} "
                f"| {r['named_right']:.3f} | {r['named_wrong']:.3f} | {o.strangers} "
                f"| {r['strangers_named']:.4f} |"
            )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    parser.add_argument("--conditions", default="clean,blur", help="comma-separated degradations")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--lfw-identities", type=int, default=150, help="people per LFW identity part")
    parser.add_argument("--tolerance", type=float, default=0.002, help="strangers-named slack when choosing")
    parser.add_argument(
        "--max-refused", type=float, default=0.05, help="ordinary studio photos a chosen bar may refuse"
    )
    parser.add_argument(
        "--max-forced", type=float, default=0.05, help="persons of a population a chosen bar may leave forced"
    )
    parser.add_argument("--cache", type=Path, default=Path("out/cache/enrolment_quality"))
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--analyse-only", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stderr)
    settings = Settings(threads=1)
    pipeline = build_pipeline(settings)
    conditions = [c for c in args.conditions.split(",") if c]
    data = {
        (dataset, condition): analyse(
            pipeline, dataset, condition, lfw_identities=args.lfw_identities, cache_dir=args.cache
        )
        for dataset in (POINTING04, LFW)
        for condition in conditions
    }
    if args.analyse_only:
        return 0
    choosing = {
        f"{'P04 s1' if d == POINTING04 else 'LFW fit'} {c}": (
            _population(rows, d, "1" if d == POINTING04 else "fit"),
            d,
        )
        for (d, c), rows in data.items()
    }
    reporting = {
        f"{'P04 s2' if d == POINTING04 else 'LFW test'} {c}": (
            _population(rows, d, "2" if d == POINTING04 else "test"),
            d,
        )
        for (d, c), rows in data.items()
    }
    chose = evaluate(choosing, CANDIDATES, rounds=args.rounds, pipeline=pipeline, settings=settings)
    refusals = {name: ordinary_refusals(data[(POINTING04, "clean")], bar) for name, bar in CANDIDATES.items()}
    best, chosen = choose(
        chose, refusals, tolerance=args.tolerance, max_refused=args.max_refused, max_forced=args.max_forced
    )
    shipped = QualityBar.from_settings(Settings())
    print("## Choosing (P04 series 1, LFW fit identities)\n")
    print(table(chose, list(CANDIDATES)))
    print(
        "\n| bar | mean named right | mean strangers named | ordinary photos refused | most forced |"
        "\n|---|---|---|---|---|"
    )
    for name in CANDIDATES:
        right, strangers = _objective(chose, name)
        forced = _most_forced(chose, name)
        print(f"| {name} | {right:.4f} | {strangers:.4f} | {refusals[name]:.3f} | {forced:.3f} |")
    print(f"\nbest = {best}: {CANDIDATES[best].as_dict()}\nchosen = {chosen}: {CANDIDATES[chosen].as_dict()}")
    print(f"shipped default = {shipped.as_dict()}\n")
    report_bars = {
        "none": QualityBar(),
        f"best ({best})": CANDIDATES[best],
        f"chosen ({chosen})": CANDIDATES[chosen],
    }
    if shipped != CANDIDATES[chosen]:
        report_bars["shipped default"] = shipped
    reported = evaluate(reporting, report_bars, rounds=args.rounds, pipeline=pipeline, settings=settings)
    print("## Reporting (P04 series 2, LFW test identities)\n")
    print(table(reported, list(report_bars)))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps(
                {
                    "best": {"name": best, "bar": CANDIDATES[best].as_dict()},
                    "chosen": {"name": chosen, "bar": CANDIDATES[chosen].as_dict()},
                    "shipped": shipped.as_dict(),
                    "choosing": {p: {b: o.rates() for b, o in r.items()} for p, r in chose.items()},
                    "reporting": {p: {b: o.rates() for b, o in r.items()} for p, r in reported.items()},
                },
                indent=2,
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
