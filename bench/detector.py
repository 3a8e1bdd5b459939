"""Detector operating point: face recall on Pointing'04 (clean and every degradation) vs false positives.

    python bench/detector.py                 # tables; the operating point is chosen on series 1
    python bench/detector.py --json          # the same numbers as JSON
    python bench/detector.py --tilt 30       # recall over |tilt| ≤ 30 only (the evaluation's range)
    python bench/detector.py --hard-views    # issue 19: recall per |pan| bin, before/after the extra views

What it measures, with the service's own detector (``YuNetDetector`` on the shipped model, default
``max_side`` and ``min_face_size``):

* **recall**: share of Pointing'04 frames (15 people × 93 frames per series) in which a detection lies on
  the labelled head (centre within half the head's size of the label, size within ×2), under every
  degradation of ``evaluation/degradations.py`` plus ``grey+tight_crop`` (the maintainers'
  held-out recipe: tight 100 px greyscale crops, upscaled 2× and padded). ``top`` is the share whose
  *largest* detection is the labelled head (the one ``/v1/next-move`` follows);
* **false positives**: share of face-free frames (``tests/fixtures/face_free``: 26 images, each as the
  whole image and 3 fixed crops, under every degradation: 26 × 4 × 10 = 1040 frames) with any detection,
  and on Pointing'04 the share of frames with a detection off the labelled head.

The detector is run once per frame at ``FLOOR``; any threshold ≥ ``FLOOR`` is then evaluated offline.
That is exact: greedy NMS suppresses a box only by a higher-scoring one, so the faces kept at threshold
``t`` are the floor's faces whose score is ≥ ``t``. A policy is ``(primary, fallback)``: the faces
scoring ≥ ``primary``, or, when there are none, those scoring ≥ ``fallback`` (the second pass).

Choice (series 1 and its degraded copies only; series 2 is reported, never used):
``fallback`` = the lowest threshold on the grid whose face-free false-positive rate is ≤ ``FP_BUDGET``
(in a face-free frame the primary finds nothing, so the fallback alone sets that rate);
``primary`` = the threshold ≥ ``fallback`` with the fewest Pointing'04 frames that carry a detection
off the labelled head (ties: the lower one). The printed choice is compared with the ``Settings``
defaults.
Scans are cached in ``out/bench/`` keyed by a digest of the vision code, the degradations and this file.
Dataset: ``$ACTIVEFACE_DATASETS/pointing04`` (default ``../shared/datasets``).

``--hard-views`` (issue 19) measures the detector's consensus pass for hard views
(``Settings.detector_extra_views``: in a frame where nothing reaches the fallback, the frame is also run
mirrored / padded / upscaled and the faces whose score averaged over all views reaches the fallback are
kept) at the shipped thresholds, on every degradation of Pointing'04 (recall per |pan| bin over
|tilt| ≤ 60, plus the tilt ±90 frames), ``LFW_SAMPLE`` LFW photos (the face is the centred one:
``LFW_BOX``) and the face-free frames. The view set is chosen on series 1: the most labelled heads
found with no more face-free frames with a detection than without the pass (ties: fewer views).
Series 2 and LFW are reported. ms/frame is timed on a subsample, with and without the pass.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import itertools
import json
import os
import pickle
import sys
import time
import zlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from evaluation.degradations import (
    DEGRADATIONS,
    LOW_RES_FACTOR,
    TIGHT_CROP_PAD,
    TIGHT_CROP_SIDE,
    TIGHT_CROP_UPSCALE,
    Box,
)
from service.config import Settings
from service.vision.detector import VIEW_FLOOR, VIEWS, View, YuNetDetector, consensus
from service.vision.models import DETECTOR, prepare_model
from service.vision.types import Detection

REPO = Path(__file__).resolve().parents[1]

FLOOR = 0.3
GRID = tuple(round(v, 2) for v in np.arange(0.30, 0.951, 0.05))
# A false face in an empty scene still has to pass the recognizer's open-set decision; a missed face
# is a lost frame: so the lowest threshold may spend up to 1 in 50 face-free frames.
FP_BUDGET = 0.02  # face-free frames with any detection
HELD_OUT_LIKE = "grey+tight_crop"
CONDITIONS = (*DEGRADATIONS, HELD_OUT_LIKE)
FACE_FREE = REPO / "tests" / "fixtures" / "face_free"
CROPS_PER_IMAGE = 3
CACHE_VERSION = 1


@dataclass(frozen=True, slots=True)
class Frame:
    """One scanned frame: the floor's detections (score, area, on the labelled head) and its labels."""

    condition: str
    series: int  # 0 for face-free frames
    tilt: int
    scores: np.ndarray
    areas: np.ndarray
    on_face: np.ndarray  # bool per detection; all False for face-free frames


def dataset_root() -> Path:
    base = Path(os.environ.get("ACTIVEFACE_DATASETS", REPO.parent / "shared" / "datasets"))
    return base / "pointing04"


def degrade(condition: str, image: np.ndarray, rng: np.random.Generator, box: Box | None) -> np.ndarray:
    if condition == HELD_OUT_LIKE:
        return DEGRADATIONS["tight_crop"](DEGRADATIONS["grey"](image, rng), rng, box=box)
    return DEGRADATIONS[condition](image, rng, box=box)


def expected_face(condition: str, box: Box) -> tuple[float, float, float]:
    """Centre and size (longer side) of the labelled head after ``condition``."""
    x, y, w, h = box
    cx, cy, size = x + w / 2.0, y + h / 2.0, float(max(w, h))
    if condition in ("tight_crop", "grey_tight", HELD_OUT_LIKE):
        up = TIGHT_CROP_SIDE * TIGHT_CROP_UPSCALE
        centre = round(TIGHT_CROP_PAD * up) + up / 2.0
        return centre, centre, float(up)
    if condition == "low_res":
        return cx / LOW_RES_FACTOR, cy / LOW_RES_FACTOR, size / LOW_RES_FACTOR
    return cx, cy, size  # roll turns about the face centre; the rest keep geometry


def on_face(
    boxes: Sequence[tuple[float, float, float, float]], face: tuple[float, float, float]
) -> np.ndarray:
    cx, cy, size = face
    out = []
    for x, y, w, h in boxes:
        near = np.hypot(x + w / 2.0 - cx, y + h / 2.0 - cy) <= 0.5 * size
        similar = 0.5 <= max(w, h) / size <= 2.0
        out.append(bool(near and similar))
    return np.array(out, dtype=bool)


def _rng(key: str, condition: str) -> np.random.Generator:
    return np.random.default_rng([zlib.crc32(key.encode()), zlib.crc32(condition.encode())])


def face_free_frames() -> Iterator[tuple[str, np.ndarray]]:
    """Each face-free image whole and as ``CROPS_PER_IMAGE`` fixed crops (60-85 % per side) at 384 × 288."""
    for path in sorted(FACE_FREE.glob("*.jpg")):
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        assert image is not None, path
        yield path.stem, image
        h, w = image.shape[:2]
        rng = np.random.default_rng(zlib.crc32(path.stem.encode()))
        for i in range(CROPS_PER_IMAGE):
            cw, ch = int(w * rng.uniform(0.6, 0.85)), int(h * rng.uniform(0.6, 0.85))
            x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
            crop = cv2.resize(image[y0 : y0 + ch, x0 : x0 + cw], (384, 288), interpolation=cv2.INTER_AREA)
            yield f"{path.stem}#{i}", crop


def scan(detector: YuNetDetector, root: Path, *, progress: Callable[[str], None]) -> list[Frame]:
    frames: list[Frame] = []
    with (root / "manifest.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    for n, row in enumerate(rows):
        image = cv2.imread(str(root / row["path"]), cv2.IMREAD_COLOR)
        assert image is not None, row["path"]
        w, h = float(row["face_width"]), float(row["face_height"])
        box: Box = (float(row["face_center_x"]) - w / 2, float(row["face_center_y"]) - h / 2, w, h)
        for condition in CONDITIONS:
            frame = degrade(condition, image, _rng(row["path"], condition), box)
            faces = detector.infer(frame)
            frames.append(
                Frame(
                    condition=condition,
                    series=int(row["series"]),
                    tilt=int(row["tilt_deg"]),
                    scores=np.array([f.score for f in faces], np.float32),
                    areas=np.array([f.area for f in faces], np.float32),
                    on_face=on_face([f.box for f in faces], expected_face(condition, box)),
                )
            )
        if n % 200 == 0:
            progress(f"pointing04 {n}/{len(rows)}")
    for key, image in face_free_frames():
        for condition in CONDITIONS:
            faces = detector.infer(degrade(condition, image, _rng(key, condition), None))
            frames.append(
                Frame(
                    condition=condition,
                    series=0,
                    tilt=0,
                    scores=np.array([f.score for f in faces], np.float32),
                    areas=np.array([f.area for f in faces], np.float32),
                    on_face=np.zeros(len(faces), dtype=bool),
                )
            )
    return frames


def _digest() -> str:
    digest = hashlib.sha256(f"{CACHE_VERSION}-{FLOOR}".encode())
    vision = REPO / "service" / "vision"
    files = [
        *(vision / name for name in ("detector.py", "models.py", "convert.py", "runtime.py", "types.py")),
        REPO / "clients" / "evaluation" / "degradations.py",
        *sorted(FACE_FREE.glob("*.jpg")),
    ]
    for path in files:
        digest.update(path.read_bytes())
    return digest.hexdigest()[:12]


def load_or_scan(root: Path, cache_dir: Path) -> list[Frame]:
    cache = cache_dir / f"detector-scan-{_digest()}.npz"
    if cache.is_file():
        data = np.load(cache, allow_pickle=False)
        offsets = data["offsets"]
        return [
            Frame(
                condition=str(data["condition"][i]),
                series=int(data["series"][i]),
                tilt=int(data["tilt"][i]),
                scores=data["scores"][offsets[i] : offsets[i + 1]],
                areas=data["areas"][offsets[i] : offsets[i + 1]],
                on_face=data["on_face"][offsets[i] : offsets[i + 1]],
            )
            for i in range(len(offsets) - 1)
        ]
    t0 = time.perf_counter()
    frames = scan(
        YuNetDetector(
            prepare_model(DETECTOR, cache_dir=Settings().models_dir),
            score_threshold=FLOOR,
            max_side=Settings().detector_max_side,
            min_face_size=Settings().min_face_size,
            max_faces=256,
            threads=1,
        ),
        root,
        progress=lambda msg: print(f"[scan] {msg} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr),
    )
    cache_dir.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        cache,
        condition=np.array([f.condition for f in frames]),
        series=np.array([f.series for f in frames]),
        tilt=np.array([f.tilt for f in frames]),
        offsets=np.cumsum([0, *(len(f.scores) for f in frames)]),
        scores=np.concatenate([f.scores for f in frames]),
        areas=np.concatenate([f.areas for f in frames]),
        on_face=np.concatenate([f.on_face for f in frames]),
    )
    return frames


@dataclass(frozen=True, slots=True)
class Rates:
    n: int
    recall: float  # frames with a detection on the labelled head (face frames) / with any (face-free)
    top: float  # frames whose largest detection is the labelled head
    extra: float  # frames with a detection off the labelled head


def kept(frame: Frame, primary: float, fallback: float) -> np.ndarray:
    """Mask of the detections a ``(primary, fallback)`` policy returns for this frame."""
    first = frame.scores >= primary
    return first if first.any() else frame.scores >= fallback


def rates(frames: Sequence[Frame], primary: float, fallback: float) -> Rates:
    found = top = extra = 0
    for f in frames:
        mask = kept(f, primary, fallback)
        if not mask.any():
            continue
        on = f.on_face[mask]
        found += bool(on.any()) if f.series else 1
        top += bool(on[int(np.argmax(f.areas[mask]))])
        extra += bool((~on).any())
    n = max(len(frames), 1)
    return Rates(n=len(frames), recall=found / n, top=top / n, extra=extra / n)


def choose(frames: Sequence[Frame]) -> tuple[float, float]:
    """The operating point from series 1 (all conditions) and the face-free frames (see module docstring)."""
    face_free = [f for f in frames if f.series == 0]
    train = [f for f in frames if f.series == 1]
    fallback = next((t for t in GRID if rates(face_free, t, t).extra <= FP_BUDGET), GRID[-1])
    candidates = [t for t in GRID if t >= fallback]
    primary = min(candidates, key=lambda t: (rates(train, t, fallback).extra, t))
    return primary, fallback


def _pct(v: float) -> str:
    return f"{100 * v:.1f}"


def tables(frames: Sequence[Frame], policies: dict[str, tuple[float, float]], max_tilt: int) -> str:
    lines: list[str] = []
    names = list(policies)
    for series in (2, 1):
        sel = [f for f in frames if f.series == series and abs(f.tilt) <= max_tilt]
        n = sum(1 for f in sel if f.condition == "clean")
        role = "held out: reported" if series == 2 else "used for the choice"
        lines += [
            f"Recall (labelled head found) / largest face is the head, % of {n} frames per row — "
            f"Pointing'04 series {series} ({role}), |tilt| ≤ {max_tilt}",
            "",
            "| condition | " + " | ".join(names) + " |",
            "|---|" + "---:|" * len(names),
        ]
        for condition in CONDITIONS:
            cond = [f for f in sel if f.condition == condition]
            cells = []
            for name in names:
                r = rates(cond, *policies[name])
                cells.append(f"{_pct(r.recall)} / {_pct(r.top)}")
            lines.append(f"| {condition} | " + " | ".join(cells) + " |")
        missed = []
        for name in names:
            r = rates(sel, *policies[name])
            missed.append(f"{round((1 - r.recall) * r.n)} / {_pct(r.recall)}")
        lines.append("| **all: frames missed / recall %** | " + " | ".join(missed) + " |")
        extra = [_pct(rates(sel, *policies[name]).extra) for name in names]
        lines += ["| off-head detections, % frames | " + " | ".join(extra) + " |", ""]
    face_free = [f for f in frames if f.series == 0]
    n = sum(1 for f in face_free if f.condition == "clean")
    lines += [
        f"False positives: % of face-free frames with any detection ({n} frames per condition)",
        "",
        "| condition | " + " | ".join(names) + " |",
        "|---|" + "---:|" * len(names),
    ]
    for condition in CONDITIONS:
        cond = [f for f in face_free if f.condition == condition]
        lines.append(
            f"| {condition} | "
            + " | ".join(_pct(rates(cond, *policies[name]).extra) for name in names)
            + " |"
        )
    lines.append(
        "| **all** | "
        + " | ".join(f"**{_pct(rates(face_free, *policies[name]).extra)}**" for name in names)
        + " |"
    )
    return "\n".join(lines)


def sweep(frames: Sequence[Frame], max_tilt: int) -> str:
    """Single-threshold recall per series and face-free FP rate over the grid."""
    s1 = [f for f in frames if f.series == 1 and abs(f.tilt) <= max_tilt]
    s2 = [f for f in frames if f.series == 2 and abs(f.tilt) <= max_tilt]
    ff = [f for f in frames if f.series == 0]
    held1 = [f for f in s1 if f.condition == HELD_OUT_LIKE]
    lines = [
        "Single threshold sweep (all conditions pooled; FP = face-free frames with any detection)",
        "",
        "| threshold | recall s1 | recall s2 | recall s1 grey+tight_crop | off-head s1 | FP face-free |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for t in GRID:
        lines.append(
            f"| {t:.2f} | {_pct(rates(s1, t, t).recall)} | {_pct(rates(s2, t, t).recall)} | "
            f"{_pct(rates(held1, t, t).recall)} | {_pct(rates(s1, t, t).extra)} | "
            f"{_pct(rates(ff, t, t).extra)} |"
        )
    return "\n".join(lines)


# -- issue 19: hard views --------------------------------------------------------------------------

PAN_BINS = (0, 15, 30, 45, 60, 75, 90)
HARD = 75  # |pan| from which a view counts as a profile
LFW_SAMPLE = 300
# Deep-funneled LFW frames are 250 × 250 with the labelled face centred: the median detection on a sample
# is centred at (124, 128) with a longer side of 123 px.
LFW_BOX: Box = (64.0, 66.0, 122.0, 122.0)
# Timing: one Pointing'04 series-2 frame in TIMING_EVERY and one face-free frame in 4, every degradation.
TIMING_EVERY = 20


@dataclass(frozen=True, slots=True)
class HardFrame:
    """One frame of the hard-view scan: the plain pass at ``VIEW_FLOOR`` and, when it found nothing at
    the fallback, every extra view; ``face`` is the labelled head (None for face-free frames)."""

    dataset: str  # "p04", "lfw" or "free"
    series: int
    pan: int
    tilt: int
    condition: str
    face: tuple[float, float, float] | None
    plain: tuple[Detection, ...]
    views: dict[str, tuple[Detection, ...]]


def _lfw_rows() -> list[dict[str, str]]:
    root = dataset_root().parent / "lfw_deepfunneled"
    if not (root / "manifest.csv").is_file():
        return []
    with (root / "manifest.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    rng = np.random.default_rng(19)
    return [rows[i] for i in sorted(rng.choice(len(rows), size=min(LFW_SAMPLE, len(rows)), replace=False))]


def _hard_frame(
    detector: YuNetDetector,
    *,
    dataset: str,
    series: int,
    pan: int,
    tilt: int,
    condition: str,
    frame: np.ndarray,
    face: tuple[float, float, float] | None,
) -> HardFrame:
    plain = tuple(detector.view_faces(frame, None, floor=VIEW_FLOOR))
    found = any(f.score >= detector.fallback_threshold for f in plain)
    views = {} if found else {v: tuple(detector.view_faces(frame, v, floor=VIEW_FLOOR)) for v in VIEWS}
    return HardFrame(dataset, series, pan, tilt, condition, face, plain, views)


def hard_scan(detector: YuNetDetector, root: Path, *, progress: Callable[[str], None]) -> list[HardFrame]:
    frames: list[HardFrame] = []
    with (root / "manifest.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    for n, row in enumerate(rows):
        image = cv2.imread(str(root / row["path"]), cv2.IMREAD_COLOR)
        assert image is not None, row["path"]
        w, h = float(row["face_width"]), float(row["face_height"])
        box: Box = (float(row["face_center_x"]) - w / 2, float(row["face_center_y"]) - h / 2, w, h)
        for condition in DEGRADATIONS:
            frame = degrade(condition, image, _rng(row["path"], condition), box)
            frames.append(
                _hard_frame(
                    detector,
                    dataset="p04",
                    series=int(row["series"]),
                    pan=int(row["pan_deg"]),
                    tilt=int(row["tilt_deg"]),
                    condition=condition,
                    frame=frame,
                    face=expected_face(condition, box),
                )
            )
        if n % 200 == 0:
            progress(f"pointing04 {n}/{len(rows)}")
    lfw_root = root.parent / "lfw_deepfunneled"
    for row in _lfw_rows():
        image = cv2.imread(str(lfw_root / row["path"]), cv2.IMREAD_COLOR)
        assert image is not None, row["path"]
        for condition in DEGRADATIONS:
            frame = degrade(condition, image, _rng(row["path"], condition), LFW_BOX)
            frames.append(
                _hard_frame(
                    detector,
                    dataset="lfw",
                    series=0,
                    pan=0,
                    tilt=0,
                    condition=condition,
                    frame=frame,
                    face=expected_face(condition, LFW_BOX),
                )
            )
    progress("lfw done")
    for key, image in face_free_frames():
        for condition in DEGRADATIONS:
            frame = degrade(condition, image, _rng(key, condition), None)
            frames.append(
                _hard_frame(
                    detector,
                    dataset="free",
                    series=0,
                    pan=0,
                    tilt=0,
                    condition=condition,
                    frame=frame,
                    face=None,
                )
            )
    return frames


def _hard_detector(extra_views: Sequence[View] = ()) -> YuNetDetector:
    settings = Settings()
    return YuNetDetector(
        prepare_model(DETECTOR, cache_dir=settings.models_dir),
        score_threshold=settings.detector_score_threshold,
        fallback_threshold=settings.detector_fallback,
        max_side=settings.detector_max_side,
        min_face_size=settings.min_face_size,
        max_faces=256,
        extra_views=extra_views,
        threads=1,
    )


def load_or_hard_scan(root: Path, cache_dir: Path) -> list[HardFrame]:
    settings = Settings()
    key = f"{_digest()}-{settings.detector_score_threshold}-{settings.detector_fallback}-{LFW_SAMPLE}"
    cache = cache_dir / f"detector-hard-{hashlib.sha256(key.encode()).hexdigest()[:12]}.pickle"
    if cache.is_file():
        with cache.open("rb") as fh:
            frames: list[HardFrame] = pickle.load(fh)  # our own cache file, written below
        return frames
    t0 = time.perf_counter()
    frames = hard_scan(
        _hard_detector(),
        root,
        progress=lambda msg: print(f"[hard] {msg} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr),
    )
    cache_dir.mkdir(parents=True, exist_ok=True)
    with cache.open("wb") as fh:
        pickle.dump(frames, fh)
    return frames


def returned(frame: HardFrame, views: Sequence[str], primary: float, fallback: float) -> list[Detection]:
    """What the detector returns for ``frame`` with ``views`` as its extra views (as ``infer`` does)."""
    faces = [f for f in frame.plain if f.score >= primary] or [f for f in frame.plain if f.score >= fallback]
    if faces or not views:
        return faces
    return list(consensus([frame.plain, *(frame.views[v] for v in views)], threshold=fallback))


def found(frame: HardFrame, views: Sequence[str], primary: float, fallback: float) -> bool:
    """Face frames: a returned detection lies on the labelled head. Face-free frames: any detection."""
    faces = returned(frame, views, primary, fallback)
    if frame.face is None:
        return bool(faces)
    return bool(on_face([f.box for f in faces], frame.face).any())


def _off_head(frame: HardFrame, views: Sequence[str], policy: tuple[float, float]) -> bool:
    """A face frame whose returned detections include one off the labelled head."""
    assert frame.face is not None
    faces = returned(frame, views, *policy)
    return bool((~on_face([f.box for f in faces], frame.face)).any())


def _share(frames: Sequence[HardFrame], views: Sequence[str], policy: tuple[float, float]) -> tuple[int, int]:
    return sum(found(f, views, *policy) for f in frames), len(frames)


def choose_views(frames: Sequence[HardFrame], policy: tuple[float, float]) -> tuple[tuple[str, ...], str]:
    """The view set chosen on series 1 (see the module docstring) and its table."""
    train = [f for f in frames if f.dataset == "p04" and f.series == 1]
    free = [f for f in frames if f.dataset == "free"]
    hard = [f for f in train if abs(f.pan) >= HARD and abs(f.tilt) <= 60]
    fp_before = _share(free, (), policy)[0]
    lines = [
        f"View sets on Pointing'04 series 1 (all {len(DEGRADATIONS)} degradations; used for the choice) at "
        f"{policy[0]:.2f} → {policy[1]:.2f}",
        "",
        f"| extra views | heads found (of {len(train)}) | at \\|pan\\| ≥ {HARD} (of {len(hard)}) "
        f"| face-free frames with a detection (of {len(free)}) |",
        "|---|---:|---:|---:|",
    ]
    best: tuple[tuple[str, ...], tuple[int, int]] = ((), (_share(train, (), policy)[0], 0))
    for k in range(len(VIEWS) + 1):
        for views in itertools.combinations(VIEWS, k):
            heads = _share(train, views, policy)[0]
            fp = _share(free, views, policy)[0]
            profiles = _share(hard, views, policy)[0]
            lines.append(f"| {' + '.join(views) or 'none (before)'} | {heads} | {profiles} | {fp} |")
            if fp <= fp_before and (heads, -len(views)) > (best[1][0], -len(best[0])):
                best = (views, (heads, fp))
    return best[0], "\n".join(lines)


def _ratio(frames: Sequence[HardFrame], views: Sequence[str], policy: tuple[float, float]) -> str:
    hit, n = _share(frames, views, policy)
    return f"{_pct(hit / n) if n else '—'}"


def hard_tables(frames: Sequence[HardFrame], after: Sequence[str], policy: tuple[float, float]) -> str:
    def cell(sel: Sequence[HardFrame]) -> str:
        return f"{_ratio(sel, (), policy)} → {_ratio(sel, after, policy)}"

    lines: list[str] = []
    s2 = [f for f in frames if f.dataset == "p04" and f.series == 2]
    hard = [f for f in s2 if abs(f.pan) >= HARD and abs(f.tilt) <= 60]
    name = " + ".join(after) or "none"
    lines += [
        f"Recall at |pan| ≥ {HARD} (|tilt| ≤ 60), Pointing'04 series 2 (held out), before → after "
        f"(extra views: {name}): clean {cell([f for f in hard if f.condition == 'clean'])}, "
        f"grey_tight {cell([f for f in hard if f.condition == 'grey_tight'])}",
        "",
        f"Recall (labelled head found), % — Pointing'04 series 2 (held out), before → after; |pan| bins over "
        f"|tilt| ≤ 60 ({sum(1 for f in s2 if f.condition == 'clean' and f.pan == 0 and abs(f.tilt) <= 60)} "
        f"frames at 0, {sum(1 for f in s2 if f.condition == 'clean' and abs(f.pan) == 15)} per other bin), "
        f"tilt ±90 apart ({sum(1 for f in s2 if f.condition == 'clean' and abs(f.tilt) == 90)})",
        "",
        "| condition | " + " | ".join(str(b) for b in PAN_BINS) + f" | ≥ {HARD} | tilt ±90 | all |",
        "|---|" + "---:|" * (len(PAN_BINS) + 3),
    ]
    for condition in DEGRADATIONS:
        cond = [f for f in s2 if f.condition == condition]
        cells = [cell([f for f in cond if abs(f.pan) == b and abs(f.tilt) <= 60]) for b in PAN_BINS]
        cells += [cell([f for f in cond if abs(f.pan) >= HARD and abs(f.tilt) <= 60])]
        cells += [cell([f for f in cond if abs(f.tilt) == 90]), cell(cond)]
        lines.append(f"| {condition} | " + " | ".join(cells) + " |")
    missed = [len(s2) - _share(s2, v, policy)[0] for v in ((), after)]
    off = [sum(_off_head(f, v, policy) for f in s2) for v in ((), after)]
    lines += [
        f"| **frames missed (of {len(s2)})** | {missed[0]} → {missed[1]} |",
        f"| **frames with a detection off the head** | {off[0]} → {off[1]} |",
        "",
    ]
    lfw = [f for f in frames if f.dataset == "lfw"]
    free = [f for f in frames if f.dataset == "free"]
    n_lfw = sum(1 for f in lfw if f.condition == "clean")
    n_free = sum(1 for f in free if f.condition == "clean")
    lines += [
        f"LFW ({n_lfw} photos sampled, the centred face) recall % and face-free frames with any detection "
        f"(of {n_free} per condition), before → after",
        "",
        "| condition | LFW recall | face-free FP frames |",
        "|---|---:|---:|",
    ]
    for condition in DEGRADATIONS:
        ff = [f for f in free if f.condition == condition]
        fp = [_share(ff, v, policy)[0] for v in ((), after)]
        lines.append(
            f"| {condition} | {cell([f for f in lfw if f.condition == condition])} | {fp[0]} → {fp[1]} |"
        )
    fp = [_share(free, v, policy)[0] for v in ((), after)]
    rate = " → ".join(_pct(x / len(free)) for x in fp)
    lines.append(f"| **all** | {cell(lfw)} | **{fp[0]} → {fp[1]}** ({rate} %) |")
    return "\n".join(lines)


def time_hard_views(root: Path, after: Sequence[View]) -> str:
    """CPU ms per ``infer`` call with and without the extra views, on frames with and without a face.

    CPU time of this process (one onnxruntime thread), not wall time: the machine is shared, and the
    two detectors run frame by frame in turn so that both see the same conditions.
    """
    with (root / "manifest.csv").open(newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["series"] == "2"][::TIMING_EVERY]
    face_frames, free_frames = [], []
    for row in rows:
        image = cv2.imread(str(root / row["path"]), cv2.IMREAD_COLOR)
        assert image is not None
        w, h = float(row["face_width"]), float(row["face_height"])
        box: Box = (float(row["face_center_x"]) - w / 2, float(row["face_center_y"]) - h / 2, w, h)
        face_frames += [degrade(c, image, _rng(row["path"], c), box) for c in DEGRADATIONS]
    for i, (key, image) in enumerate(face_free_frames()):
        if i % 4 == 0:
            free_frames += [degrade(c, image, _rng(key, c), None) for c in DEGRADATIONS]
    detectors = {"none (before)": _hard_detector(), " + ".join(after): _hard_detector(after)}
    spent = {name: [0.0, 0.0] for name in detectors}
    for k, sel in enumerate((face_frames, free_frames)):
        for detector in detectors.values():
            for frame in sel[:5]:
                detector.infer(frame)
        for frame in sel:
            for name, detector in detectors.items():
                t0 = time.process_time()
                detector.infer(frame)
                spent[name][k] += time.process_time() - t0
    lines = [
        f"CPU ms per frame (one thread; {len(face_frames)} Pointing'04 series-2 frames, {len(free_frames)} "
        "face-free frames, every degradation)",
        "",
        "| extra views | Pointing'04 frames | face-free frames |",
        "|---|---:|---:|",
    ]
    for name, (faces, free) in spent.items():
        lines.append(
            f"| {name} | {faces * 1e3 / len(face_frames):.1f} | {free * 1e3 / len(free_frames):.1f} |"
        )
    return "\n".join(lines)


def hard_views_main(root: Path, cache_dir: Path) -> None:
    frames = load_or_hard_scan(root, cache_dir)
    settings = Settings()
    policy = (settings.detector_score_threshold, settings.detector_fallback)
    chosen, table = choose_views(frames, policy)
    shipped = tuple(settings.detector_extra_views)
    print(
        f"Extra views chosen on series 1 + face-free frames: {' + '.join(chosen) or 'none'}; "
        f"shipped Settings.detector_extra_views: {' + '.join(shipped) or 'none'}"
        + ("" if tuple(chosen) == shipped else "  ** differs from the shipped default **")
    )
    print()
    print(table)
    print()
    print(hard_tables(frames, shipped or chosen, policy))
    print()
    print(time_hard_views(root, shipped or tuple(v for v in VIEWS if v in chosen)))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--json", action="store_true", help="print JSON instead of markdown")
    parser.add_argument("--tilt", type=int, default=90, help="recall over frames with |tilt| ≤ this")
    parser.add_argument("--cache-dir", type=Path, default=REPO / "out" / "bench")
    parser.add_argument(
        "--hard-views",
        action="store_true",
        help="issue 19: recall per |pan| bin before/after the extra views",
    )
    args = parser.parse_args()
    root = dataset_root()
    if not (root / "manifest.csv").is_file():
        sys.exit(f"Pointing'04 not found at {root} (set ACTIVEFACE_DATASETS)")
    cv2.setNumThreads(1)
    if args.hard_views:
        hard_views_main(root, args.cache_dir)
        return
    frames = load_or_scan(root, args.cache_dir)
    primary, fallback = choose(frames)
    settings = Settings()
    shipped = (settings.detector_score_threshold, settings.detector_fallback)
    policies = {
        "0.8 (before)": (0.8, 0.8),
        "0.5": (0.5, 0.5),
        f"chosen {primary:.2f} → {fallback:.2f}": (primary, fallback),
        f"shipped {shipped[0]:.2f} → {shipped[1]:.2f}": shipped,
    }
    if args.json:
        out = {
            "chosen": {"primary": primary, "fallback": fallback},
            "shipped": {"primary": shipped[0], "fallback": shipped[1]},
            "policies": {
                name: {
                    ("face_free" if s == 0 else f"series{s}"): {
                        c: vars_of(rates(select(frames, series=s, condition=c, max_tilt=args.tilt), *pol))
                        for c in CONDITIONS
                    }
                    for s in (0, 1, 2)
                }
                for name, pol in policies.items()
            },
        }
        print(json.dumps(out, indent=1))
        return
    print(
        "Operating point chosen on series 1 + face-free frames: "
        f"primary {primary:.2f}, fallback {fallback:.2f} "
        f"(face-free FP budget {_pct(FP_BUDGET)} %, then fewest off-head detections); "
        f"shipped Settings: {shipped[0]:.2f} → {shipped[1]:.2f}"
        + ("" if (primary, fallback) == shipped else "  ** differs from the shipped default **")
    )
    print()
    print(tables(frames, policies, args.tilt))
    print()
    print(sweep(frames, args.tilt))


def vars_of(r: Rates) -> dict[str, float]:
    return {"n": r.n, "recall": r.recall, "top": r.top, "extra": r.extra}


def select(frames: Sequence[Frame], *, series: int, condition: str, max_tilt: int) -> list[Frame]:
    return [f for f in frames if f.series == series and f.condition == condition and abs(f.tilt) <= max_tilt]


if __name__ == "__main__":
    main()
