"""Which synthetic views should enrollment add? The Δ-set sweep, and what enrollment then costs.

    python bench/enrollment_views.py [--dataset pointing04] [--threads 1] [--splits 20]
                                     [--json out/enrollment_views.json]

One enrollment image per identity: the most frontal image of its first series (protocol (b)'s gallery).
Every candidate view set renders that image with the service's own enrollment code
(:class:`service.enrollment_views.ViewAugmenter`: :class:`ViewSynthesizer` + the pipeline's embedder) and adds
the views to the person's gallery entry. Queries are |yaw| 30..90°, tilt −30..+30°:

* **choose** on series 1 (the enrollment series, other images), clean;
* **report** on series 2 (protocol (d): both sides; (b) is its yaw > 0 half), clean and under every
  degradation of :mod:`evaluation.degradations` (the gallery stays clean, as enrollment
  photos are).

Closed set: the nearest person is right and within the service's threshold (1.128). Open set ("half
enrolled"): ``--splits`` seeded splits of the identities into 8 enrolled / 7 strangers; a query is named
when its nearest enrolled person's distance is below τ, where τ is fitted on series 1 per view set so that
≤ 1 % of stranger queries are named. Synthetic-aware variant: a synthetic sample's distance counts
``+penalty`` (weaker evidence), penalty chosen on series 1 too. Then: enrollment cost (ms per enrolled
image with and without views, side by side) and memory per person (vector bytes and SQLite bytes).
Query embeddings are cached in ``out/cache/enrollment_views/``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from common.recognition import SFACE_L2_THRESHOLD
from evaluation.datasets import DatasetImage, load_dataset
from evaluation.degradations import DEGRADATIONS
from evaluation.protocols import PROTOCOLS, select
from gallery.store.sqlite import SqliteStore
from service.config import Settings
from service.core import build_pipeline
from service.enrollment_views import ViewAugmenter
from service.vision.pipeline import VisionPipeline
from service.vision.pose import HeadPoseEstimator
from service.vision.synthesis import ViewSynthesizer

ALL_YAWS = (
    -60.0,
    -45.0,
    -40.0,
    -30.0,
    -25.0,
    -20.0,
    -15.0,
    -10.0,
    10.0,
    15.0,
    20.0,
    25.0,
    30.0,
    40.0,
    45.0,
    60.0,
)
ALL_PITCHES = (-15.0, -10.0, 10.0, 15.0)
PENALTIES = (0.0, 0.02, 0.04, 0.06, 0.1)
TARGET_FAR = 0.01
ENROLLED_PER_SPLIT = 8


def sym(*magnitudes: float) -> tuple[float, ...]:
    return tuple(sorted({s * m for m in magnitudes for s in (-1.0, 1.0)}))


@dataclass(frozen=True)
class ViewSet:
    yaws: tuple[float, ...]
    pitches: tuple[float, ...] = ()
    symmetry: bool = False

    @property
    def label(self) -> str:
        if not self.yaws and not self.pitches:
            return "frontal only"
        parts = []
        if self.yaws:
            parts.append("yaw ±" + "/".join(f"{y:g}" for y in self.yaws if y > 0))
        if self.pitches:
            parts.append("pitch ±" + "/".join(f"{p:g}" for p in self.pitches if p > 0))
        return " + ".join(parts) + (" (sym)" if self.symmetry else "")


def candidate_sets() -> list[ViewSet]:
    yaw_sets = [
        (),
        sym(10), sym(15), sym(20), sym(30), sym(45),
        sym(10, 20), sym(15, 30), sym(20, 40), sym(10, 20, 30), sym(15, 30, 45), sym(20, 40, 60),
        sym(30, 45), sym(45, 60), sym(15, 30, 45, 60), sym(10, 20, 30, 40), sym(15, 25, 40),
    ]  # fmt: skip
    sets = [ViewSet(yaws=y) for y in yaw_sets]
    sets += [ViewSet(yaws=y, symmetry=True) for y in yaw_sets if y]
    for y in (sym(15, 30), sym(15, 30, 45), sym(10, 20, 30)):
        sets += [ViewSet(yaws=y, pitches=sym(10)), ViewSet(yaws=y, pitches=sym(15))]
    return sets


# --- data -------------------------------------------------------------------------------------------------


def _box(img: DatasetImage) -> tuple[float, float, float, float] | None:
    try:
        cx, cy = float(img.extra["face_center_x"]), float(img.extra["face_center_y"])
        w, h = float(img.extra["face_width"]), float(img.extra["face_height"])
    except (KeyError, ValueError):
        return None
    return (cx - w / 2, cy - h / 2, w, h)


def embed_queries(
    pipeline: VisionPipeline, images: Sequence[DatasetImage], degradation: str, cache: Path
) -> np.ndarray:
    """(n, dim) embeddings of the largest face of each degraded image; NaN rows where none was found."""
    cache.mkdir(parents=True, exist_ok=True)
    key = zlib.crc32("\n".join(str(i.path) for i in images).encode())
    path = cache / f"{degradation}-{key:08x}-{pipeline.embedder.fingerprint}.npy"
    if path.exists():
        return np.load(path)
    out = np.full((len(images), pipeline.embedder.dim), np.nan, dtype=np.float32)
    apply = DEGRADATIONS[degradation]
    for n, img in enumerate(images):
        pixels = cv2.imread(str(img.path))
        rng = np.random.default_rng(zlib.crc32(f"{img.path.name}:{degradation}".encode()))
        faces = pipeline.analyze(apply(pixels, rng, box=_box(img))).faces
        if faces:
            out[n] = faces[0].embedding
    np.save(path, out)
    return out


@dataclass
class Enrolled:
    identity: str
    real: np.ndarray  # (dim,)
    # (yaw, pitch, symmetry) -> embedding; absent when the renderer refused that view
    views: dict[tuple[float, float, bool], np.ndarray]


def enroll_all(pipeline: VisionPipeline, images: Sequence[DatasetImage]) -> list[Enrolled]:
    pose = pipeline.pose if isinstance(pipeline.pose, HeadPoseEstimator) else None
    augmenters = {
        s: ViewAugmenter(
            synthesizer=ViewSynthesizer(pose_estimator=pose, symmetry=s),
            yaw_deltas=ALL_YAWS,
            pitch_deltas=ALL_PITCHES,
        )
        for s in (False, True)
    }
    enrolled = []
    for img in images:
        pixels = cv2.imread(str(img.path))
        face = pipeline.analyze(pixels).faces[0]
        views: dict[tuple[float, float, bool], np.ndarray] = {}
        for s, augmenter in augmenters.items():
            for v in augmenter.render(pipeline, pixels, face):
                views[(v.yaw_delta, v.pitch_delta, s)] = np.asarray(v.embedding, np.float32)
        enrolled.append(Enrolled(identity=img.identity, real=face.embedding, views=views))
    return enrolled


# --- scoring ----------------------------------------------------------------------------------------------


@dataclass
class PersonDistances:
    """Per query × person: nearest real and nearest synthetic distance (inf without synthetic)."""

    real: np.ndarray
    synth: np.ndarray


def person_distances(enrolled: Sequence[Enrolled], views: ViewSet, queries: np.ndarray) -> PersonDistances:
    q = np.nan_to_num(queries, nan=0.0)
    real = np.stack([e.real for e in enrolled])
    d_real = np.sqrt(np.maximum(0.0, 2.0 - 2.0 * q @ real.T))
    d_synth = np.full_like(d_real, np.inf)
    wanted = [(y, 0.0) for y in views.yaws] + [(0.0, p) for p in views.pitches]
    for j, e in enumerate(enrolled):
        vecs = [e.views[(y, p, views.symmetry)] for y, p in wanted if (y, p, views.symmetry) in e.views]
        if vecs:
            d = np.sqrt(np.maximum(0.0, 2.0 - 2.0 * q @ np.stack(vecs).T))
            d_synth[:, j] = d.min(axis=1)
    missing = np.isnan(queries).any(axis=1)
    d_real[missing] = np.inf
    d_synth[missing] = np.inf
    return PersonDistances(real=d_real, synth=d_synth)


def closed_accuracy(d: PersonDistances, labels: np.ndarray, ids: np.ndarray) -> float:
    dist = np.minimum(d.real, d.synth)
    best = dist.argmin(axis=1)
    ok = (ids[best] == labels) & (dist[np.arange(len(labels)), best] < SFACE_L2_THRESHOLD)
    return float(ok.mean())


def splits(ids: np.ndarray, count: int) -> list[np.ndarray]:
    rng = np.random.default_rng(10)
    return [np.sort(rng.permutation(len(ids))[:ENROLLED_PER_SPLIT]) for _ in range(count)]


def open_set_scores(
    d: PersonDistances, labels: np.ndarray, ids: np.ndarray, parts: Sequence[np.ndarray], penalty: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pooled over splits: enrolled queries' (best distance, right?) and strangers' best distance."""
    dist = np.minimum(d.real, d.synth + penalty)
    enrolled_d, enrolled_ok, stranger_d = [], [], []
    for cols in parts:
        sub = dist[:, cols]
        best = sub.argmin(axis=1)
        bd = sub[np.arange(len(labels)), best]
        member = np.isin(labels, ids[cols])
        enrolled_d.append(bd[member])
        enrolled_ok.append(ids[cols][best][member] == labels[member])
        stranger_d.append(bd[~member])
    return np.concatenate(enrolled_d), np.concatenate(enrolled_ok), np.concatenate(stranger_d)


def fit_tau(stranger_d: np.ndarray) -> float:
    """The largest τ naming at most TARGET_FAR of the strangers (named: distance < τ)."""
    ordered = np.sort(stranger_d)
    allowed = int(np.floor(TARGET_FAR * len(ordered)))
    return float(ordered[allowed]) if allowed < len(ordered) else float("inf")


def open_set(
    d: PersonDistances,
    labels: np.ndarray,
    ids: np.ndarray,
    parts: Sequence[np.ndarray],
    tau: float,
    penalty: float,
) -> tuple[float, float]:
    ed, eok, sd = open_set_scores(d, labels, ids, parts, penalty)
    return float(((ed < tau) & eok).mean()), float((sd < tau).mean())


# --- cost -------------------------------------------------------------------------------------------------


def enrollment_cost(
    pipeline: VisionPipeline, images: Sequence[DatasetImage], views: ViewSet, repeats: int = 3
) -> dict[str, float]:
    pose = pipeline.pose if isinstance(pipeline.pose, HeadPoseEstimator) else None
    augmenter = ViewAugmenter(
        synthesizer=ViewSynthesizer(pose_estimator=pose, symmetry=views.symmetry),
        yaw_deltas=views.yaws,
        pitch_deltas=views.pitches,
    )
    frames = [cv2.imread(str(i.path)) for i in images]
    plain: list[float] = []
    augmented: list[float] = []
    counts: list[int] = []
    for _ in range(repeats):  # interleaved, so both see the same machine load
        for pixels in frames:
            t0 = time.perf_counter()
            face = pipeline.analyze(pixels).faces[0]
            t1 = time.perf_counter()
            rendered = augmenter.render(pipeline, pixels, face)
            t2 = time.perf_counter()
            plain.append((t1 - t0) * 1e3)
            augmented.append((t2 - t0) * 1e3)
            counts.append(len(rendered))
    with tempfile.TemporaryDirectory() as tmp:
        sizes = {}
        for label, with_views in (("real", False), ("augmented", True)):
            path = Path(tmp) / f"{label}.db"
            store = SqliteStore(path)
            for pixels in frames:
                face = pipeline.analyze(pixels).faces[0]
                person = store.create_person(name="x", metadata={})
                sample = store.add_face(
                    person_id=person.id, embedding=face.embedding, pose=face.pose, image_digest="0" * 64
                )
                if with_views:
                    store.add_synthetic_faces(
                        source_face_id=sample.id, views=augmenter.render(pipeline, pixels, face)
                    )
            store.close()
            sizes[label] = (path.stat().st_size + _wal_size(path)) / len(frames)
    dim = pipeline.embedder.dim
    mean_views = float(np.mean(counts))
    return {
        "views_per_image": mean_views,
        "ms_real_median": float(np.median(plain)),
        "ms_augmented_median": float(np.median(augmented)),
        "ms_real_mean": float(np.mean(plain)),
        "ms_augmented_mean": float(np.mean(augmented)),
        "vector_bytes_per_person_real": float(dim * 4),
        "vector_bytes_per_person_augmented": float(dim * 4 * (1 + mean_views)),
        "sqlite_bytes_per_person_real": sizes["real"],
        "sqlite_bytes_per_person_augmented": sizes["augmented"],
    }


def _wal_size(path: Path) -> int:
    wal = path.with_name(path.name + "-wal")
    return wal.stat().st_size if wal.exists() else 0


# --- report ---------------------------------------------------------------------------------------------


def pct(x: object) -> str:
    return f"{100 * float(x):.1f}"  # type: ignore[arg-type]


def print_report(
    results: list[dict[str, object]],
    chosen: dict[str, object],
    baseline: dict[str, object],
    degradations: list[str],
    n_choose: int,
    n_report: int,
    n_b: int,
    n_splits: int,
    n_ids: int,
) -> None:
    strangers = n_ids - ENROLLED_PER_SPLIT
    print(f"\nchoose: series 1 clean, {n_choose} queries; report: series 2, {n_report} queries ((b) = {n_b})")
    print(f"open set: {n_splits} splits of {ENROLLED_PER_SPLIT} enrolled / {strangers} strangers, "
          f"τ fit for ≤ {100 * TARGET_FAR:g} % strangers named on series 1")  # fmt: skip
    print("\n| views | s1 closed | s1 open ENR | penalty | s2 (b) closed | s2 (d) closed "
          "| s2 (d) ENR / strangers named | degraded (d) closed, min..mean | degraded ENR, min..mean "
          "| helps everywhere |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|:---:|")
    degraded = [n for n in degradations if n != "clean"]
    for row in results:
        closed = [float(row[f"{n}_closed_d"]) for n in degraded]  # type: ignore[arg-type]
        enr = [float(row[f"{n}_enr"]) for n in degraded]  # type: ignore[arg-type]
        spread = (
            (f"{pct(min(closed))}..{pct(np.mean(closed))}", f"{pct(min(enr))}..{pct(np.mean(enr))}")
            if degraded
            else ("–", "–")
        )
        mark = "**" if row is chosen else ""
        cells = [
            f"{mark}{row['views']}{mark}",
            pct(row["choose_closed"]),
            pct(row["choose_open"]),
            f"{row['penalty']:g}",
            pct(row["clean_closed_b"]),
            pct(row["clean_closed_d"]),
            f"{pct(row['clean_enr'])} / {pct(row['clean_far'])}",
            *spread,
            "yes" if row["helps_everywhere"] else "no",
        ]
        print("| " + " | ".join(cells) + " |")
    print("\nper degradation, series 2 (d): closed % / ENR % / strangers named %, frontal only → chosen")
    print(f"\n| degradation | frontal only | {chosen['views']} |\n|---|---:|---:|")
    for n in degradations:
        cells = [
            f"{pct(r[f'{n}_closed_d'])} / {pct(r[f'{n}_enr'])} / {pct(r[f'{n}_far'])}"
            for r in (baseline, chosen)
        ]
        print(f"| {n} | {cells[0]} | {cells[1]} |")


def print_cost(cost: dict[str, float], views: ViewSet, images: int, threads: int) -> None:
    print(f"\nenrollment cost ({views.label}, {images} images × 3, threads={threads}):")
    print("\n| | real only | + views | ratio |\n|---|---:|---:|---:|")
    rows = (
        ("ms per enrolled image, median", "ms_real_median", "ms_augmented_median", ".1f"),
        ("ms per enrolled image, mean", "ms_real_mean", "ms_augmented_mean", ".1f"),
        ("vector bytes per person (index)", "vector_bytes_per_person_real",
         "vector_bytes_per_person_augmented", ".0f"),
        ("SQLite bytes per person (no image stored)", "sqlite_bytes_per_person_real",
         "sqlite_bytes_per_person_augmented", ".0f"),
    )  # fmt: skip
    for label, real, augmented, fmt in rows:
        print(
            f"| {label} | {cost[real]:{fmt}} | {cost[augmented]:{fmt}} | {cost[augmented] / cost[real]:.2f} |"
        )
    print(f"\nviews rendered per image: {cost['views_per_image']:.2f}")


# --- main -------------------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", default="pointing04")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--splits", type=int, default=20)
    parser.add_argument("--degradations", default=",".join(DEGRADATIONS))
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--cache", type=Path, default=Path("out/cache/enrollment_views"))
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)

    dataset = load_dataset(args.dataset)
    pipeline = build_pipeline(Settings(threads=args.threads))
    split = select(PROTOCOLS["d"], dataset)
    gallery_images = list(split.gallery)
    enrolled_paths = {g.path for g in gallery_images}
    enrol_series = {g.identity: g.series for g in gallery_images}
    q = PROTOCOLS["d"]
    choose_images = [
        i
        for i in dataset.images
        if i.series == enrol_series.get(i.identity)
        and i.path not in enrolled_paths
        and i.yaw_deg in q.query_yaw
        and i.tilt_deg in q.query_tilt
    ]
    report_images = list(split.queries)
    t0 = time.perf_counter()
    enrolled = enroll_all(pipeline, gallery_images)
    ids = np.array([e.identity for e in enrolled])
    elapsed = time.perf_counter() - t0
    print(
        f"enrolled {len(enrolled)} identities with every candidate view in {elapsed:.1f} s", file=sys.stderr
    )
    choose_q = embed_queries(pipeline, choose_images, "clean", args.cache)
    choose_labels = np.array([i.identity for i in choose_images])
    degradations = [d for d in args.degradations.split(",") if d]
    report_q = {}
    for name in degradations:
        t0 = time.perf_counter()
        report_q[name] = embed_queries(pipeline, report_images, name, args.cache)
        print(f"queries {name}: {len(report_images)} in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    report_labels = np.array([i.identity for i in report_images])
    b_rows = np.array([i.yaw_deg > 0 for i in report_images])
    parts = splits(ids, args.splits)

    results = []
    for views in candidate_sets():
        d_choose = person_distances(enrolled, views, choose_q)
        row: dict[str, object] = {"views": views.label, "yaws": views.yaws, "pitches": views.pitches,
                                  "symmetry": views.symmetry}  # fmt: skip
        row["choose_closed"] = closed_accuracy(d_choose, choose_labels, ids)
        best = None
        for penalty in PENALTIES if (views.yaws or views.pitches) else (0.0,):
            _, _, sd = open_set_scores(d_choose, choose_labels, ids, parts, penalty)
            tau = fit_tau(sd)
            enr, far = open_set(d_choose, choose_labels, ids, parts, tau, penalty)
            if best is None or enr > best[0] + 1e-12:
                best = (enr, far, tau, penalty)
            if penalty == 0.0:
                row["choose_open_plain"] = enr
                row["tau_plain"] = tau
        assert best is not None
        row["choose_open"], row["choose_far"], row["tau"], row["penalty"] = best
        for name in degradations:
            d = person_distances(enrolled, views, report_q[name])
            row[f"{name}_closed_d"] = closed_accuracy(d, report_labels, ids)
            row[f"{name}_closed_b"] = closed_accuracy(
                PersonDistances(real=d.real[b_rows], synth=d.synth[b_rows]), report_labels[b_rows], ids
            )
            row[f"{name}_enr"], row[f"{name}_far"] = open_set(
                d, report_labels, ids, parts, float(row["tau"]), float(row["penalty"])
            )
            row[f"{name}_enr_plain"], row[f"{name}_far_plain"] = open_set(
                d, report_labels, ids, parts, float(row["tau_plain"]), 0.0
            )
        results.append(row)

    baseline = results[0]
    for row in results:
        row["helps_everywhere"] = (
            all(
                row[f"{n}_closed_d"] >= baseline[f"{n}_closed_d"] and row[f"{n}_enr"] >= baseline[f"{n}_enr"]  # type: ignore[operator]
                for n in degradations
            )
            and row is not baseline
        )
    chosen = max(results, key=lambda r: (r["choose_open"], r["choose_closed"]))  # type: ignore[arg-type, return-value]

    print_report(results, chosen, baseline, degradations, len(choose_images), len(report_images),
                 int(b_rows.sum()), args.splits, len(ids))  # fmt: skip
    chosen_set = ViewSet(
        yaws=tuple(chosen["yaws"]),  # type: ignore[arg-type]
        pitches=tuple(chosen["pitches"]),  # type: ignore[arg-type]
        symmetry=bool(chosen["symmetry"]),
    )
    cost = enrollment_cost(pipeline, gallery_images, chosen_set)
    print_cost(cost, chosen_set, len(gallery_images), args.threads)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"results": results, "chosen": chosen["views"], "cost": cost},
                                        indent=1, default=float))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
