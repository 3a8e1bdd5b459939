"""Corrections ("that's not X", issue 22): does a corrected wrong name come back for the same stranger?

    OMP_NUM_THREADS=1 .venv/bin/python bench/feedback.py [--identities 1680] [--rounds 10] \
        [--target-far 0.01,0.1,0.3]

LFW people with two or more photos (a seeded sample of ``--identities``, at most 4 photos each, the
subject being the face nearest the image centre, as LFW labels it) are split into two identity-disjoint
halves (:func:`evaluation.openset.identity_part`): "fit" chooses the radius, "test" reports it.
Per half and round, half of its people are enrolled (their first photo) in a real
:class:`gallery.service.Gallery` and the others are strangers; every photo is scored by the service's
own :class:`service.recognition.Recognizer` (the open-set posterior at the default operating point).

* **Look-alikes**: strangers with a photo named as an enrolled person X (a wrong name). Per stranger,
  the first such photo is corrected ("not X", one correction from one photo, stored through
  :meth:`Gallery.add_correction` as the API does).
* Then, at each radius: the stranger's **other** photos are queried again: how many are named X again
  (**came back**; the bar is 0 on the test half), how many get another wrong name instead, and how
  many lie within the radius of the corrected photo (those can never be named X, at any operating
  point); and X's own photos that were named X before the correction and no longer are (**genuine
  refused**), over X's photos that were named X. Before-correction rates are printed as the baseline.
* ``--target-far``: the operating points measured. At the default (0.01) the posterior names so few
  strangers that look-alikes are rare; a looser one (0.1, 0.3) makes many more, whose corrections test
  the same radius.

Prints a markdown table per operating point and half, and the radius chosen on "fit": the smallest
radius (the most of the stranger's photos covered) whose genuine refusals there, pooled over the
operating points, stay within :data:`GENUINE_BUDGET` (a correction must not cost X his own name). Face
rows are cached in ``out/cache/feedback-*.npz`` (about 5 minutes on one core for 1680 identities; the
scoring takes under 2 minutes per operating point).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from common.pose import Pose
from evaluation.analysis import vision_key
from evaluation.datasets import dataset_root
from evaluation.openset import identity_part
from gallery.service import Gallery
from gallery.store import MemoryStore
from service.calibration import FaceContext
from service.config import Settings
from service.core import build_pipeline
from service.recognition import Recognizer, face_context
from service.vision.pipeline import VisionPipeline

ROOT = Path(__file__).resolve().parents[1]
RADII = (0.30, 0.35, 0.40, 0.45, 0.50, 0.55, 0.60, 0.65, 0.70)
_PHOTOS_PER_PERSON = 4
#: The share of the corrected person's own photos (named X before) that a correction may refuse.
GENUINE_BUDGET = 0.01


@dataclass(frozen=True, slots=True)
class Faces:
    """One row per photo whose subject was found."""

    identities: npt.NDArray[np.str_]
    embeddings: npt.NDArray[np.float32]
    contexts: list[FaceContext]


def sample(root: Path, identities: int, seed: int) -> list[tuple[str, str]]:
    """``(relative path, identity)``: up to 4 photos of ``identities`` seeded LFW people with 2+ photos."""
    rows: dict[str, list[str]] = {}
    with (root / "manifest.csv").open(newline="", encoding="utf-8") as fh:
        for row in csv.DictReader(fh):
            rows.setdefault(row["identity"], []).append(row["path"])
    multi = sorted(p for p, paths in rows.items() if len(paths) >= 2)
    chosen = np.random.default_rng(seed).choice(multi, size=min(identities, len(multi)), replace=False)
    return [(path, str(p)) for p in sorted(chosen) for path in sorted(rows[p])[:_PHOTOS_PER_PERSON]]


def analyse(pipeline: VisionPipeline, root: Path, photos: list[tuple[str, str]], cache: Path) -> Faces:
    """The service's analysis of every photo (the face nearest the centre), cached by photo list and
    vision code."""
    key = hashlib.sha256(f"{photos}|{vision_key(pipeline, 'clean')}".encode()).hexdigest()[:12]
    path = cache / f"feedback-{key}.npz"
    if path.is_file():
        data = np.load(path, allow_pickle=False)
        contexts = [
            FaceContext(yaw=float(c[0]), pitch=float(c[1]), det_score=float(c[2]), face_size=float(c[3]),
                        quality=float(c[4]))
            for c in data["contexts"]
        ]  # fmt: skip
        return Faces(identities=data["identities"], embeddings=data["embeddings"], contexts=contexts)
    found: list[tuple[str, np.ndarray, FaceContext]] = []
    for rel, identity in photos:
        pixels = cv2.imread(str(root / rel), cv2.IMREAD_COLOR)
        if pixels is None:
            continue
        faces = pipeline.analyze(pixels).faces
        if not faces:
            continue
        h, w = pixels.shape[:2]
        face = min(
            faces,
            key=lambda f: (
                (f.detection.box[0] + f.detection.box[2] / 2 - w / 2) ** 2
                + (f.detection.box[1] + f.detection.box[3] / 2 - h / 2) ** 2
            ),
        )
        found.append((identity, face.embedding, face_context(face)))
    identities = np.array([f[0] for f in found], dtype=np.str_)
    embeddings = np.array([f[1] for f in found], dtype=np.float32)
    ctx = np.array([[c.yaw, c.pitch, c.det_score, c.face_size, c.quality] for _, _, c in found])
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(path, identities=identities, embeddings=embeddings, contexts=ctx)
    contexts = [
        FaceContext(yaw=c.yaw, pitch=c.pitch, det_score=c.det_score, face_size=c.face_size, quality=c.quality)
        for _, _, c in found
    ]
    return Faces(identities=identities, embeddings=embeddings, contexts=contexts)


@dataclass
class Tally:
    """Counts at one radius, summed over rounds."""

    other_photos: int = 0
    covered: int = 0
    came_back: int = 0
    other_wrong: int = 0
    genuine_named: int = 0
    genuine_refused: int = 0


@dataclass
class Baseline:
    strangers: int = 0
    stranger_photos: int = 0
    lookalikes: int = 0
    other_photos: int = 0
    named_x_before: int = 0
    other_wrong_before: int = 0
    genuine_photos: int = 0


def named(
    recognizer: Recognizer, faces: Faces, rows: npt.NDArray[np.int64], person_of: dict[str, str]
) -> list[str | None]:
    """The identity each row is named as (None: nobody), by the service's scorer."""
    if len(rows) == 0:
        return []
    scores = recognizer.score(faces.embeddings[rows], [faces.contexts[i] for i in rows])
    out = []
    for score in scores:
        identity = recognizer.named(score)
        out.append(None if identity is None else person_of[identity.person_id])
    return out


def run_round(
    faces: Faces,
    people: npt.NDArray[np.str_],
    settings: Settings,
    pipeline: VisionPipeline,
    rng: np.random.Generator,
    tallies: dict[float, Tally],
    base: Baseline,
) -> list[tuple[float, float]]:
    """One gallery: enrol half of ``people``, correct each look-alike stranger once, count at each radius.
    Returns per correction (similarity of the stranger's nearest other photo, of X's nearest photo)."""
    order = rng.permutation(people)
    enrolled, strangers = set(order[: len(order) // 2].tolist()), set(order[len(order) // 2 :].tolist())
    store = MemoryStore()
    gallery = Gallery.open(store=store, embedder_fingerprint="bench-feedback", dim=faces.embeddings.shape[1])
    first: dict[str, int] = {}
    person_of: dict[str, str] = {}
    ids_of = {identity: pid for pid, identity in person_of.items()}
    for i, identity in enumerate(faces.identities.tolist()):
        if identity in enrolled and identity not in first:
            first[identity] = i
            # LFW names may hold characters a person id may not; the name is the identity.
            person = gallery.create_person(name=identity)
            person_of[person.id] = identity
            gallery.add_face(
                person_id=person.id,
                embedding=faces.embeddings[i],
                pose=Pose(0.0, 0.0, 0.0),
                image_digest=hashlib.sha256(f"{identity}/{i}".encode()).hexdigest(),
            )
    ids_of.update({identity: pid for pid, identity in person_of.items()})
    recognizer = Recognizer.from_settings(settings, pipeline=pipeline, gallery=gallery)
    stranger_rows = np.array(
        [i for i, p in enumerate(faces.identities.tolist()) if p in strangers], dtype=np.int64
    )
    genuine_rows = np.array(
        [i for i, p in enumerate(faces.identities.tolist()) if p in enrolled and first[p] != i],
        dtype=np.int64,
    )
    before_s = dict(
        zip(stranger_rows.tolist(), named(recognizer, faces, stranger_rows, person_of), strict=True)
    )
    before_g = dict(
        zip(genuine_rows.tolist(), named(recognizer, faces, genuine_rows, person_of), strict=True)
    )
    base.strangers += len(strangers)
    base.stranger_photos += len(stranger_rows)
    base.genuine_photos += len(genuine_rows)
    corrections: dict[str, tuple[int, str]] = {}  # stranger -> (corrected row, wrong person)
    for row in stranger_rows.tolist():
        stranger = str(faces.identities[row])
        if before_s[row] is not None and stranger not in corrections:
            corrections[stranger] = (row, str(before_s[row]))
    base.lookalikes += len(corrections)
    for stranger, (row, wrong) in corrections.items():
        gallery.add_correction(
            person_id=ids_of[wrong], embeddings=faces.embeddings[row][None, :], origin="image",
            source=f"{stranger}/{row}", created_by="bench",
        )  # fmt: skip
    others = {
        s: np.array(
            [i for i in stranger_rows.tolist() if faces.identities[i] == s and i != row], dtype=np.int64
        )
        for s, (row, _) in corrections.items()
    }
    wronged = {wrong for _, wrong in corrections.values()}
    genuine_x = np.array([i for i in genuine_rows.tolist() if faces.identities[i] in wronged], dtype=np.int64)
    for s, (_, wrong) in corrections.items():
        base.other_photos += len(others[s])
        base.named_x_before += sum(before_s[i] == wrong for i in others[s].tolist())
        base.other_wrong_before += sum(before_s[i] not in (None, wrong) for i in others[s].tolist())
    margins = []
    for s, (row, wrong) in corrections.items():
        corrected = faces.embeddings[row]
        own = faces.embeddings[others[s]] @ corrected if len(others[s]) else np.array([-1.0])
        x_rows = [i for i in genuine_rows.tolist() if faces.identities[i] == wrong]
        x_sims = faces.embeddings[x_rows] @ corrected if x_rows else np.array([-1.0])
        margins.append((float(own.max()), float(x_sims.max())))
    for radius, tally in tallies.items():
        recognizer.correction_radius = radius
        for s, (row, wrong) in corrections.items():
            after = named(recognizer, faces, others[s], person_of)
            tally.other_photos += len(after)
            tally.covered += int((faces.embeddings[others[s]] @ faces.embeddings[row] >= radius).sum())
            tally.came_back += sum(a == wrong for a in after)
            tally.other_wrong += sum(a not in (None, wrong) for a in after)
        after_g = named(recognizer, faces, genuine_x, person_of)
        for i, a in zip(genuine_x.tolist(), after_g, strict=True):
            if before_g[i] == faces.identities[i]:
                tally.genuine_named += 1
                tally.genuine_refused += int(a != faces.identities[i])
    gallery.close()
    return margins


def pct(part: int, whole: int) -> str:
    return f"{100.0 * part / whole:.1f} %" if whole else "—"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--identities", type=int, default=1680)
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--target-far",
        default="0.01,0.1,0.3",
        help="operating points (ACTIVEFACE_TARGET_FAR) to measure at; the default's look-alikes are few",
    )
    parser.add_argument("--cache", type=Path, default=ROOT / "out" / "cache")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    base_settings = Settings(data_dir=ROOT / ".activeface", threads=1)
    pipeline = build_pipeline(base_settings)
    root = dataset_root() / "lfw_deepfunneled"
    faces = analyse(pipeline, root, sample(root, args.identities, args.seed), args.cache)
    print(f"{len(faces.identities)} photos of {len(set(faces.identities.tolist()))} LFW people found\n")
    refused_on_fit = {r: [0, 0] for r in RADII}  # radius -> [refused, named] over operating points
    for far in (float(v) for v in args.target_far.split(",")):
        settings = base_settings.model_copy(update={"target_far": far})
        for part in ("fit", "test"):
            people = np.array(sorted({p for p in faces.identities.tolist() if identity_part(p) == part}))
            tallies = {r: Tally() for r in RADII}
            base = Baseline()
            rng = np.random.default_rng(args.seed)
            margins: list[tuple[float, float]] = []
            for _ in range(args.rounds):
                margins += run_round(faces, people, settings, pipeline, rng, tallies, base)
            report(part, far, len(people), args.rounds, base, tallies, margins)
            if part == "fit":
                for r, t in tallies.items():
                    refused_on_fit[r][0] += t.genuine_refused
                    refused_on_fit[r][1] += t.genuine_named
    within = [r for r, (refused, of) in refused_on_fit.items() if refused <= GENUINE_BUDGET * max(of, 1)]
    chosen = min(within) if within else None
    pooled = ", ".join(f"{r:.2f}: {pct(a, b)}" for r, (a, b) in refused_on_fit.items())
    print(f"Genuine X refused on fit, pooled over the operating points: {pooled}.\n")
    print(
        f"Chosen on fit: radius {chosen} (the smallest whose genuine refusals are within "
        f"{GENUINE_BUDGET:.0%}); ACTIVEFACE_CORRECTION_RADIUS default: {base_settings.correction_radius}"
    )


def report(
    part: str,
    far: float,
    people: int,
    rounds: int,
    base: Baseline,
    tallies: dict[float, Tally],
    margins: list[tuple[float, float]],
) -> None:
    print(
        f"### {part} half, target FAR {far:g}: {people} people, {rounds} rounds of {people // 2} enrolled\n"
    )
    print(
        f"{base.stranger_photos} stranger photos of {base.strangers} strangers; look-alikes (a stranger "
        f"named as an enrolled person, corrected once): {base.lookalikes}, with {base.other_photos} "
        f"other photos. Before the correction those were named X {base.named_x_before} times "
        f"({pct(base.named_x_before, base.other_photos)}), another wrong name "
        f"{base.other_wrong_before} times.\n"
    )
    print(
        "| radius | other photos within it | came back (same wrong name) | another wrong name "
        "| genuine X refused |"
    )
    print("|---:|---:|---:|---:|---:|")
    for radius, t in tallies.items():
        print(
            f"| {radius:.2f} | {pct(t.covered, t.other_photos)} "
            f"| {t.came_back} / {t.other_photos} ({pct(t.came_back, t.other_photos)}) "
            f"| {t.other_wrong} ({pct(t.other_wrong, t.other_photos)}) "
            f"| {t.genuine_refused} / {t.genuine_named} ({pct(t.genuine_refused, t.genuine_named)}) |"
        )
    if margins:
        own = np.array([m[0] for m in margins])
        xs = np.array([m[1] for m in margins])
        print(
            f"\nPer correction, cosine similarity to the corrected photo: the stranger's most similar "
            f"other photo median {np.median(own):.3f} (5th percentile {np.percentile(own, 5):.3f}); X's "
            f"most similar own photo median {np.median(xs):.3f} (95th percentile "
            f"{np.percentile(xs, 95):.3f}).\n"
        )


if __name__ == "__main__":
    main()
