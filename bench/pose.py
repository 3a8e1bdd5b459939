"""Head-pose accuracy on Pointing'04: yaw error per labelled pan, calibration fitted on series 1.

    python bench/pose.py          # tables for series 2 (held out) with the shipped calibration
    python bench/pose.py --fit    # also refit the knots on series 1 and print them as Python

Landmarks come from OpenCV's ``FaceDetectorYN`` on the shipped YuNet file (the detection nearest the
labelled face centre). The yaw label is ``|pan|`` signed by the manifest's ``nose_points_to`` column
(image_right → positive), never by Pointing'04's file-name signs. Yaw rows use tilt -30..+30.
Dataset: ``$ACTIVEFACE_DATASETS/pointing04`` (default ``../shared/datasets`` next to the repository).
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from service.vision.models import DETECTOR, shipped_path
from service.vision.pose import (
    POINTING04_CALIBRATION,
    UNCALIBRATED,
    HeadPoseEstimator,
    PoseCalibration,
)

REPO = Path(__file__).resolve().parents[1]

YUNET = shipped_path(DETECTOR)
YAW_TILTS = (-30, -15, 0, 15, 30)
SIGN = {"image_right": 1, "image_left": -1, "frontal": 0}


@dataclass(frozen=True, slots=True)
class Sample:
    path: str
    series: int
    yaw_label: int
    tilt: int
    pan: int
    landmarks: np.ndarray | None
    size: tuple[int, int]


def dataset_root() -> Path:
    base = Path(os.environ.get("ACTIVEFACE_DATASETS", REPO.parent / "shared" / "datasets"))
    return base / "pointing04"


def load_samples(root: Path, *, tilts: tuple[int, ...], max_abs_pan: int = 90) -> list[Sample]:
    """Detect the face in every manifest row with a tilt in ``tilts``."""
    detector = cv2.FaceDetectorYN.create(str(YUNET), "", (384, 288))
    samples = []
    with (root / "manifest.csv").open(newline="") as fh:
        rows = [
            r
            for r in csv.DictReader(fh)
            if int(r["tilt_deg"]) in tilts and abs(int(r["pan_deg"])) <= max_abs_pan
        ]
    for row in rows:
        image = cv2.imread(str(root / row["path"]))
        h, w = image.shape[:2]
        detector.setInputSize((w, h))
        faces = detector.detect(image)[1]
        landmarks = None
        if faces is not None and len(faces):
            centre = np.array([float(row["face_center_x"]), float(row["face_center_y"])])
            nearest = np.argmin(np.linalg.norm(faces[:, :2] + faces[:, 2:4] / 2 - centre, axis=1))
            landmarks = faces[nearest, 4:14].reshape(5, 2).astype(np.float64)
        samples.append(
            Sample(
                path=row["path"],
                series=int(row["series"]),
                yaw_label=abs(int(row["pan_deg"])) * SIGN[row["nose_points_to"]],
                tilt=int(row["tilt_deg"]),
                pan=int(row["pan_deg"]),
                landmarks=landmarks,
                size=(w, h),
            )
        )
    return samples


def fit_calibration(
    raw_yaw: np.ndarray, yaw_label: np.ndarray, raw_pitch: np.ndarray, tilt: np.ndarray
) -> PoseCalibration:
    """Fit the monotone knots (see ``POINTING04_CALIBRATION`` in service/vision/pose.py).

    Yaw: one knot per label, (median |raw yaw|, |label|), pooling +pan and -pan so the map is odd; the
    per-label mean of the calibrated yaw is then close to the label. Pitch: raw pitch is ~3x compressed
    and noisy; inverting per-label medians would amplify that noise tenfold around 0 and a binned
    regression biases frontal faces by the label mix, so pitch gets one least-squares gain through 0
    (label ≈ gain · raw), clamped at ±60°.
    """
    yaw_raw, yaw_deg = [0.0], [0.0]
    for label in sorted({abs(int(v)) for v in yaw_label} - {0}):
        yaw_raw.append(float(np.median(np.abs(raw_yaw[np.abs(yaw_label) == label]))))
        yaw_deg.append(float(label))
    gain = float(np.sum(raw_pitch * tilt) / np.sum(raw_pitch**2))
    limit = round(60.0 / gain, 1)
    return PoseCalibration(
        yaw_raw=_strictly_increasing(yaw_raw),
        yaw_deg=tuple(yaw_deg),
        pitch_raw=(-limit, limit),
        pitch_deg=(-60.0, 60.0),
    )


def _strictly_increasing(values: list[float]) -> tuple[float, ...]:
    out = np.maximum.accumulate(np.asarray(values))
    for i in range(1, len(out)):
        out[i] = max(out[i], out[i - 1] + 0.1)
    return tuple(round(float(v), 1) for v in out)


def raw_poses(samples: list[Sample], estimator: HeadPoseEstimator) -> np.ndarray:
    out = np.full((len(samples), 3), np.nan)
    for i, s in enumerate(samples):
        if s.landmarks is not None:
            p = estimator.infer(s.landmarks, s.size)
            out[i] = (p.yaw, p.pitch, p.roll)
    return out


def _row(*cells: object) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def _mae(a: np.ndarray, b: np.ndarray | int) -> str:
    return f"{np.mean(np.abs(a - b)):.1f}"


def yaw_table(samples: list[Sample], raw: np.ndarray, calibration: PoseCalibration, series: int) -> str:
    labels = np.array([s.yaw_label for s in samples])
    ser = np.array([s.series for s in samples])
    tilt = np.array([s.tilt for s in samples])
    cal = np.array([calibration.yaw(v) if np.isfinite(v) else np.nan for v in raw[:, 0]])
    lines = [
        f"Yaw on Pointing'04 series {series} (tilt -30..+30), calibration fitted on series 1",
        "",
        _row(
            "labelled yaw",
            "n images",
            "n detected",
            "mean yaw (raw PnP)",
            "mean abs err (raw)",
            "mean yaw (calibrated)",
            "mean abs err (calibrated)",
        ),
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    sel_all = (ser == series) & np.isin(tilt, YAW_TILTS)
    for label in sorted(set(labels[sel_all].tolist())):
        sel = sel_all & (labels == label)
        det = sel & np.isfinite(raw[:, 0])
        lines.append(
            _row(
                f"{label:+d}",
                sel.sum(),
                det.sum(),
                f"{np.mean(raw[det, 0]):+.1f}",
                _mae(raw[det, 0], label),
                f"{np.mean(cal[det]):+.1f}",
                _mae(cal[det], label),
            )
        )
    det = sel_all & np.isfinite(raw[:, 0])
    lines.append(
        _row(
            "all",
            sel_all.sum(),
            det.sum(),
            "",
            _mae(raw[det, 0], labels[det]),
            "",
            _mae(cal[det], labels[det]),
        )
    )
    inner = det & (np.abs(labels) <= 60)
    lines.append(
        _row(
            "\\|yaw\\| ≤ 60",
            "",
            inner.sum(),
            "",
            _mae(raw[inner, 0], labels[inner]),
            "",
            _mae(cal[inner], labels[inner]),
        )
    )
    return "\n".join(lines)


def pitch_table(samples: list[Sample], raw: np.ndarray, calibration: PoseCalibration, series: int) -> str:
    tilt = np.array([s.tilt for s in samples])
    ser = np.array([s.series for s in samples])
    pan = np.array([abs(s.pan) for s in samples])
    cal = np.array([calibration.pitch(v) if np.isfinite(v) else np.nan for v in raw[:, 1]])
    lines = [
        f"Pitch on Pointing'04 series {series} (\\|pan\\| ≤ 45): 5 landmarks barely see pitch",
        "",
        _row(
            "labelled tilt",
            "n detected",
            "mean pitch (raw)",
            "mean abs err (raw)",
            "mean pitch (calibrated)",
            "mean abs err (calibrated)",
        ),
        "|---:|---:|---:|---:|---:|---:|",
    ]
    every = (ser == series) & (pan <= 45) & np.isfinite(raw[:, 1])
    for label in sorted(set(tilt.tolist())):
        det = every & (tilt == label)
        lines.append(
            _row(
                f"{label:+d}",
                det.sum(),
                f"{np.mean(raw[det, 1]):+.1f}",
                _mae(raw[det, 1], label),
                f"{np.mean(cal[det]):+.1f}",
                _mae(cal[det], label),
            )
        )
    lines.append(
        _row("all", every.sum(), "", _mae(raw[every, 1], tilt[every]), "", _mae(cal[every], tilt[every]))
    )
    return "\n".join(lines)


def timing_table(samples: list[Sample], estimator: HeadPoseEstimator, repeat: int = 5) -> str:
    chosen = [s for s in samples if s.landmarks is not None][:200]
    for s in chosen[:20]:
        estimator.infer(s.landmarks, s.size)  # warm-up
    runs = []
    for _ in range(repeat):
        t = time.perf_counter()
        for s in chosen:
            estimator.infer(s.landmarks, s.size)
        runs.append((time.perf_counter() - t) / len(chosen) * 1e3)
    stats = (statistics.fmean(runs), statistics.median(runs), min(runs))
    return "\n".join(
        [
            _row("HeadPoseEstimator.infer", "mean ms", "median ms", "min ms"),
            "|---|---:|---:|---:|",
            _row("per face (1 thread)", *(f"{v:.3f}" for v in stats)),
        ]
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--fit", action="store_true", help="refit the calibration on series 1 and print it")
    args = parser.parse_args()
    root = dataset_root()
    if not (root / "manifest.csv").is_file():
        sys.exit(f"Pointing'04 not found at {root} (set ACTIVEFACE_DATASETS)")
    cv2.setNumThreads(1)
    samples = load_samples(root, tilts=(-60, -30, -15, 0, 15, 30, 60))
    raw = raw_poses(samples, HeadPoseEstimator(calibration=UNCALIBRATED))

    calibration = POINTING04_CALIBRATION
    if args.fit:
        ser = np.array([s.series for s in samples])
        labels = np.array([s.yaw_label for s in samples])
        tilt = np.array([s.tilt for s in samples])
        pan = np.array([abs(s.pan) for s in samples])
        ok = np.isfinite(raw[:, 0])
        yaw_sel = ok & (ser == 1) & np.isin(tilt, YAW_TILTS)
        pitch_sel = ok & (ser == 1) & (pan <= 45)
        calibration = fit_calibration(raw[yaw_sel, 0], labels[yaw_sel], raw[pitch_sel, 1], tilt[pitch_sel])
        print("Calibration refitted on series 1 (paste into service/vision/pose.py):\n")
        print(f"POINTING04_CALIBRATION = {calibration!r}\n")
        if calibration != POINTING04_CALIBRATION:
            print("NOTE: differs from the shipped POINTING04_CALIBRATION; tables below use the refit.\n")

    print(yaw_table(samples, raw, calibration, series=2))
    print()
    print(
        yaw_table(samples, raw, calibration, series=1).replace("series 1 (", "series 1 — training data (", 1)
    )
    print()
    print(pitch_table(samples, raw, calibration, series=2))
    print()
    print(timing_table(samples, HeadPoseEstimator()))


if __name__ == "__main__":
    main()
