"""View-synthesis speed and a contact sheet to look at.

    python bench/synthesis.py [--repeat 20] [--people 5] [--out out/synthesis_sheet.png]

1. Speed: ms per synthesized view, single thread (``cv2.setNumThreads(1)``), the way the policy calls
   it: ``render_many(frame, landmarks, [-15, +15])`` once per frame, time / 2. Frames: a Pointing'04 image
   (384×288, face ~100 px), and the astronaut photo at 640×480 with a ~140 px face and a ~280 px close-up.
   One warm-up, then ``--repeat`` timed frames; mean / median / min.
2. Direction: how turned YuNet + HeadPoseEstimator find synthesized ±15° views of Pointing'04 series 2
   faces (tilt 0, source yaw −30..+30), next to the real images 15° away.
3. Contact sheet (PNG under ``out/``): per person, Pointing'04 series 1, tilt 0, at yaw y = +15, +30, +45
   (pan −15..−45, nose towards the image's right per the manifest's ``nose_points_to``), columns
   ``real y | synth y−15 | synth y+15 | real y−15 | real y+15``. A tile's caption says whether YuNet
   finds a face in it. Identity measures belong to the evaluation (they need the embedder).
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import time
from pathlib import Path

import cv2
import numpy as np

from service.vision.models import DETECTOR, shipped_path
from service.vision.pose import HeadPoseEstimator
from service.vision.synthesis import ViewSynthesizer

REPO = Path(__file__).resolve().parents[1]

YUNET = shipped_path(DETECTOR)
SIGN = {"image_right": 1, "image_left": -1, "frontal": 0}
TILE = 176


class Detector:
    """OpenCV's YuNet on the shipped model; returns (box, landmarks) of the face nearest a point."""

    def __init__(self) -> None:
        self._net = cv2.FaceDetectorYN.create(str(YUNET), "", (320, 320))

    def detect(
        self, image: np.ndarray, near: tuple[float, float] | None = None
    ) -> tuple[np.ndarray, np.ndarray] | None:
        h, w = image.shape[:2]
        self._net.setInputSize((w, h))
        faces = self._net.detect(image)[1]
        if faces is None or len(faces) == 0:
            return None
        if near is None:
            best = int(np.argmax(faces[:, 2] * faces[:, 3]))
        else:
            best = int(np.argmin(np.linalg.norm(faces[:, :2] + faces[:, 2:4] / 2 - np.asarray(near), axis=1)))
        return faces[best, :4].astype(np.float64), faces[best, 4:14].reshape(5, 2).astype(np.float64)


def dataset_root() -> Path:
    base = Path(os.environ.get("ACTIVEFACE_DATASETS", REPO.parent / "shared" / "datasets"))
    return base / "pointing04"


def astronaut() -> np.ndarray:
    from skimage import data

    return cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR)


def speed_frames(detector: Detector) -> list[tuple[str, np.ndarray, np.ndarray]]:
    frames = []
    root = dataset_root()
    p04 = root / "Person01" / "person01146+0+0.jpg"
    if p04.is_file():
        image = cv2.imread(str(p04))
        found = detector.detect(image)
        if found is not None:
            frames.append(("384×288 Pointing'04, face ~100 px", image, found[1]))
    astro = astronaut()
    # 640×480, face ~140 px: the top 512×384 of the photo scaled by 1.25.
    frame = cv2.resize(astro[:384], (640, 480), interpolation=cv2.INTER_LINEAR)
    found = detector.detect(frame)
    if found is not None:
        frames.append(("640×480 astronaut, face ~140 px", frame, found[1]))
    # 640×480 close-up, face ~280 px: a 320×240 window around the face scaled by 2.
    close = cv2.resize(astro[20:260, 60:380], (640, 480), interpolation=cv2.INTER_CUBIC)
    found = detector.detect(close)
    if found is not None:
        frames.append(("640×480 close-up, face ~280 px", close, found[1]))
    return frames


def speed_table(synthesizer: ViewSynthesizer, detector: Detector, repeat: int) -> str:
    lines = [
        "ms per synthesized view (render_many with deltas [-15, +15], per frame / 2), cv2.setNumThreads(1)",
        "",
        "| frame | mean ms | median ms | min ms | ok |",
        "|---|---:|---:|---:|---|",
    ]
    for name, image, landmarks in speed_frames(detector):
        views = synthesizer.render_many(image, landmarks, [-15.0, 15.0])  # warm-up
        samples = []
        for _ in range(repeat):
            t = time.perf_counter()
            synthesizer.render_many(image, landmarks, [-15.0, 15.0])
            samples.append((time.perf_counter() - t) * 1e3 / 2)
        ok = all(v.ok for v in views)
        stats = (statistics.fmean(samples), statistics.median(samples), min(samples))
        lines.append(f"| {name} | " + " | ".join(f"{v:.1f}" for v in stats) + f" | {ok} |")
    return "\n".join(lines)


def _manifest_rows(root: Path, series: str) -> dict[tuple[str, int], dict[str, str]]:
    """Tilt-0 rows of one series keyed by (identity, signed yaw label from ``nose_points_to``)."""
    with (root / "manifest.csv").open(newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["series"] == series and r["tilt_deg"] == "0"]
    return {(r["identity"], abs(int(r["pan_deg"])) * SIGN[r["nose_points_to"]]): r for r in rows}


def direction_table(synthesizer: ViewSynthesizer, detector: Detector) -> str:
    """How turned YuNet + HeadPoseEstimator find synthesized ±15° views, next to real ±15° images."""
    root = dataset_root()
    if not (root / "manifest.csv").is_file():
        return f"(no direction table: Pointing'04 not found at {root})"
    estimator = HeadPoseEstimator()
    by_key = _manifest_rows(root, "2")
    lines = [
        "Measured yaw change (YuNet landmarks → HeadPoseEstimator) of synthesized ±15° views vs the real",
        "images 15° away, Pointing'04 series 2, tilt 0. Identity measures need the embedder (evaluation).",
        "",
        "| source yaw | n | synth -15 detected | synth -15 Δyaw | real -15 Δyaw "
        "| synth +15 detected | synth +15 Δyaw | real +15 Δyaw |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for yaw in (-30, -15, 0, 15, 30):
        keys = sorted(k for k in by_key if k[1] == yaw)
        found: dict[int, list[float]] = {-15: [], 15: []}
        real: dict[int, list[float]] = {-15: [], 15: []}
        n = 0
        for identity, _ in keys:
            row = by_key[(identity, yaw)]
            image = cv2.imread(str(root / row["path"]))
            size = (image.shape[1], image.shape[0])
            source = detector.detect(image, (float(row["face_center_x"]), float(row["face_center_y"])))
            if source is None:
                continue
            n += 1
            box, landmarks = source
            base = estimator.infer(landmarks, size).yaw
            centre = tuple(box[:2] + box[2:] / 2)
            for view in synthesizer.render_many(image, landmarks, [-15.0, 15.0]):
                again = detector.detect(view.image, centre) if view.ok else None
                if again is not None:
                    found[int(view.yaw_delta)].append(estimator.infer(again[1], size).yaw - base)
            for delta in (-15, 15):
                other = by_key.get((identity, yaw + delta))
                if other is None:
                    continue
                seen = detector.detect(cv2.imread(str(root / other["path"])), centre)
                if seen is not None:
                    real[delta].append(estimator.infer(seen[1], size).yaw - base)
        cells = [f"{yaw:+d}", str(n)]
        for delta in (-15, 15):
            cells += [
                f"{len(found[delta]) / max(n, 1):.0%}",
                f"{np.mean(found[delta]):+.1f}" if found[delta] else "-",
                f"{np.mean(real[delta]):+.1f}" if real[delta] else "-",
            ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _tile(image: np.ndarray, centre: np.ndarray, size: float, caption: str) -> np.ndarray:
    half = size / 2
    src = np.float32(
        [
            [centre[0] - half, centre[1] - half],
            [centre[0] + half, centre[1] - half],
            [centre[0] - half, centre[1] + half],
        ]
    )
    dst = np.float32([[0, 0], [TILE, 0], [0, TILE]])
    tile = cv2.warpAffine(
        image,
        cv2.getAffineTransform(src, dst),
        (TILE, TILE),
        flags=cv2.INTER_LINEAR,
        borderValue=(40, 40, 40),
    )
    cv2.rectangle(tile, (0, TILE - 16), (TILE, TILE), (0, 0, 0), -1)
    cv2.putText(tile, caption, (3, TILE - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.36, (255, 255, 255), 1, cv2.LINE_AA)
    return tile


def contact_sheet(synthesizer: ViewSynthesizer, detector: Detector, people: int, out: Path) -> Path | None:
    root = dataset_root()
    if not (root / "manifest.csv").is_file():
        print(f"(no contact sheet: Pointing'04 not found at {root})")
        return None
    by_key = _manifest_rows(root, "1")
    identities = sorted({identity for identity, _ in by_key})
    chosen = identities[:: max(1, len(identities) // people)][:people]
    header = ["real y", "synth y-15", "synth y+15", "real y-15", "real y+15"]
    sheet_rows = []
    for identity in chosen:
        for yaw in (15, 30, 45):
            row = by_key[(identity, yaw)]
            image = cv2.imread(str(root / row["path"]))
            centre = (float(row["face_center_x"]), float(row["face_center_y"]))
            found = detector.detect(image, centre)
            if found is None:
                continue
            box, landmarks = found
            face_centre = box[:2] + box[2:] / 2
            size = 2.0 * max(box[2], box[3])
            minus, plus = synthesizer.render_many(image, landmarks, [-15.0, 15.0])
            tiles = [_tile(image, face_centre, size, f"{identity[-2:]} real {yaw:+d}")]
            for view, delta in ((minus, -15), (plus, 15)):
                if view.ok:
                    again = detector.detect(view.image, tuple(face_centre))
                    caption = f"synth {yaw + delta:+d} det {'yes' if again is not None else 'NO'}"
                else:
                    caption = "refused: " + (view.reason or "")[len("cannot synthesize: ") :]
                tiles.append(_tile(view.image, face_centre, size, caption))
            for delta in (-15, 15):
                other = by_key[(identity, yaw + delta)]
                other_image = cv2.imread(str(root / other["path"]))
                tiles.append(_tile(other_image, face_centre, size, f"real {yaw + delta:+d}"))
            sheet_rows.append(np.hstack(tiles))
    if not sheet_rows:
        return None
    head = np.zeros((20, TILE * len(header), 3), np.uint8)
    for i, text in enumerate(header):
        cv2.putText(
            head, text, (i * TILE + 4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), np.vstack([head, *sheet_rows]))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--repeat", type=int, default=20)
    parser.add_argument("--people", type=int, default=5)
    parser.add_argument("--out", type=Path, default=REPO / "out" / "synthesis_sheet.png")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    synthesizer = ViewSynthesizer()
    detector = Detector()
    print(speed_table(synthesizer, detector, args.repeat))
    print()
    print(direction_table(synthesizer, detector))
    print()
    path = contact_sheet(synthesizer, detector, args.people, args.out)
    if path is not None:
        print(f"contact sheet: {path}")


if __name__ == "__main__":
    main()
