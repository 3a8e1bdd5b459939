"""Head-pose accuracy on Pointing'04 per 15° bin of true yaw, before/after the profile fit (series 2 held out)

    python bench/pose.py                  # tables for series 2 (held out) with the shipped calibration
    python bench/pose.py --fit            # also refit everything on series 1 (tables then use the refit)
    python bench/pose.py --fit --write    # ... and write it to service/vision/assets/pose_calibration.json
    python bench/pose.py --no-degraded    # skip the per-degradation table (it runs the detector 9× more)

Landmarks come from the service's own detector (``YuNetDetector`` on the shipped model at the
``Settings`` operating point), the detection nearest the labelled head centre. The yaw label is
``|pan|`` signed by the manifest's ``nose_points_to`` column (image_right → positive), never by
Pointing'04's file-name signs; labels are 15° apart, so a label is its 15° bin. Yaw rows use tilt
-30..+30, pitch rows |pan| ≤ 45. "before" is what main shipped (``BEFORE``: PnP knots only), "after"
the shipped asset (or the refit): knots refitted on the service's detector plus :class:`ProfileCalibration`.

Fit (series 1 only): yaw knots = (median |raw yaw|, |label|) per label; pitch = one least-squares gain
through 0, clamped at ±60°; profile = least squares of |label| on ``ProfileFeatures`` over faces with
|label| ≥ 45, then knots = the median score per |label| (monotone).
Dataset: ``$ACTIVEFACE_DATASETS/pointing04`` (default ``../shared/datasets`` next to the repository).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import sys
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from common.pose import Pose
from evaluation.degradations import DEGRADATIONS, Box
from service.config import Settings
from service.vision.detector import YuNetDetector
from service.vision.models import DETECTOR, prepare_model
from service.vision.pose import (
    CALIBRATION_ASSET,
    POINTING04_CALIBRATION,
    UNCALIBRATED,
    HeadPoseEstimator,
    PoseCalibration,
    ProfileCalibration,
    ProfileFeatures,
    profile_features,
)

YAW_TILTS = (-30, -15, 0, 15, 30)
#: What main shipped before the profile fit (knots fitted on OpenCV's YuNet landmarks): the "before".
BEFORE = PoseCalibration(
    yaw_raw=(0.0, 12.1, 27.2, 43.0, 53.4, 58.3, 60.3),
    yaw_deg=(0.0, 15.0, 30.0, 45.0, 60.0, 75.0, 90.0),
    pitch_raw=(-29.1, 29.1),
    pitch_deg=(-60.0, 60.0),
)

REPO = Path(__file__).resolve().parents[1]
SIGN = {"image_right": 1, "image_left": -1, "frontal": 0}
PROFILE_MIN_LABEL = 45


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


def service_detector() -> YuNetDetector:
    settings = Settings()
    return YuNetDetector(
        prepare_model(DETECTOR, cache_dir=settings.models_dir),
        score_threshold=settings.detector_score_threshold,
        fallback_threshold=settings.detector_fallback,
        max_side=settings.detector_max_side,
        min_face_size=settings.min_face_size,
        threads=1,
    )


def load_samples(
    root: Path,
    detector: YuNetDetector,
    *,
    tilts: tuple[int, ...],
    series: tuple[int, ...] = (1, 2),
    degradation: str = "clean",
) -> list[Sample]:
    """Detect the face in every manifest row with a tilt in ``tilts`` (after ``degradation``)."""
    with (root / "manifest.csv").open(newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if int(r["tilt_deg"]) in tilts and int(r["series"]) in series]
    samples = []
    for row in rows:
        image = cv2.imread(str(root / row["path"]))
        assert image is not None, row["path"]
        w, h = float(row["face_width"]), float(row["face_height"])
        box: Box = (float(row["face_center_x"]) - w / 2, float(row["face_center_y"]) - h / 2, w, h)
        rng = np.random.default_rng([zlib.crc32(row["path"].encode()), zlib.crc32(degradation.encode())])
        frame = DEGRADATIONS[degradation](image, rng, box=box)
        faces = detector.infer(frame)
        landmarks = None
        if faces:
            # The frame's own centre for re-framed crops, the label's otherwise (low_res scales it).
            centre = _expected_centre(degradation, box, frame.shape)
            nearest = min(
                faces,
                key=lambda f: np.hypot(
                    f.box[0] + f.box[2] / 2 - centre[0], f.box[1] + f.box[3] / 2 - centre[1]
                ),
            )
            landmarks = nearest.landmarks.astype(np.float64)
        samples.append(
            Sample(
                path=row["path"],
                series=int(row["series"]),
                yaw_label=abs(int(row["pan_deg"])) * SIGN[row["nose_points_to"]],
                tilt=int(row["tilt_deg"]),
                pan=int(row["pan_deg"]),
                landmarks=landmarks,
                size=(frame.shape[1], frame.shape[0]),
            )
        )
    return samples


def _expected_centre(degradation: str, box: Box, shape: tuple[int, ...]) -> tuple[float, float]:
    if degradation == "tight_crop":
        return shape[1] / 2.0, shape[0] / 2.0
    scale = shape[1] / 384.0  # Pointing'04 frames are 384 px wide; low_res shrinks them
    return (box[0] + box[2] / 2) * scale, (box[1] + box[3] / 2) * scale


@dataclass(frozen=True, slots=True)
class Measured:
    """Raw PnP angles (NaN where no face) and the profile features per sample."""

    raw: np.ndarray  # (N, 3) yaw, pitch, roll
    features: list[ProfileFeatures | None]


def measure(samples: list[Sample]) -> Measured:
    estimator = HeadPoseEstimator(calibration=UNCALIBRATED)
    raw = np.full((len(samples), 3), np.nan)
    features: list[ProfileFeatures | None] = []
    for i, s in enumerate(samples):
        fit = estimator.fit(s.landmarks, s.size) if s.landmarks is not None else None
        features.append(
            profile_features(s.landmarks, fit) if fit is not None and s.landmarks is not None else None
        )
        if fit is not None:
            raw[i] = (fit.raw_pose.yaw, fit.raw_pose.pitch, fit.raw_pose.roll)
    return Measured(raw=raw, features=features)


def calibrated(measured: Measured, calibration: PoseCalibration) -> np.ndarray:
    """(N, 2) calibrated yaw and pitch."""
    cal = calibration
    out = np.full((len(measured.features), 2), np.nan)
    for i, (r, f) in enumerate(zip(measured.raw, measured.features, strict=True)):
        if np.isfinite(r[0]):
            p = cal.apply(Pose(yaw=r[0], pitch=r[1], roll=r[2]), f)
            out[i] = (p.yaw, p.pitch)
    return out


def fit_calibration(samples: list[Sample], measured: Measured) -> PoseCalibration:
    """Fit knots, pitch gain and the profile on series 1 (see the module docstring)."""
    ser = np.array([s.series for s in samples])
    labels = np.array([s.yaw_label for s in samples])
    tilt = np.array([s.tilt for s in samples])
    pan = np.array([abs(s.pan) for s in samples])
    raw = measured.raw
    ok = np.isfinite(raw[:, 0]) & np.array([f is not None for f in measured.features])
    yaw_sel = ok & (ser == 1) & np.isin(tilt, YAW_TILTS)
    pitch_sel = ok & (ser == 1) & (pan <= 45)

    yaw_raw, yaw_deg = [0.0], [0.0]
    for label in sorted({abs(int(v)) for v in labels[yaw_sel]} - {0}):
        yaw_raw.append(float(np.median(np.abs(raw[yaw_sel & (np.abs(labels) == label), 0]))))
        yaw_deg.append(float(label))
    gain = float(np.sum(raw[pitch_sel, 1] * tilt[pitch_sel]) / np.sum(raw[pitch_sel, 1] ** 2))
    limit = round(60.0 / gain, 1)

    x = np.stack([f.vector() if f is not None else np.full(6, np.nan) for f in measured.features])
    train = yaw_sel & (np.abs(labels) >= PROFILE_MIN_LABEL)
    weights, *_ = np.linalg.lstsq(x[train], np.abs(labels[train]).astype(np.float64), rcond=None)
    score = x @ weights
    score_knots, yaw_knots = [], []
    for label in sorted({abs(int(v)) for v in labels[yaw_sel]}):
        score_knots.append(float(np.median(score[yaw_sel & (np.abs(labels) == label)])))
        yaw_knots.append(float(label))
    profile = ProfileCalibration(
        weights=tuple(round(float(w), 6) for w in weights),
        score_knots=_strictly_increasing(score_knots, step=0.01, digits=3),
        yaw_knots=tuple(yaw_knots),
    )
    return PoseCalibration(
        yaw_raw=_strictly_increasing(yaw_raw, step=0.1, digits=1),
        yaw_deg=tuple(yaw_deg),
        pitch_raw=(-limit, limit),
        pitch_deg=(-60.0, 60.0),
        profile=profile,
    )


def _strictly_increasing(values: list[float], *, step: float, digits: int) -> tuple[float, ...]:
    out = np.maximum.accumulate(np.asarray(values))
    for i in range(1, len(out)):
        out[i] = max(out[i], out[i - 1] + step)
    return tuple(round(float(v), digits) for v in out)


def _row(*cells: object) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def _mae(a: np.ndarray, b: np.ndarray | int) -> float:
    return float(np.mean(np.abs(a - b)))


@dataclass(frozen=True, slots=True)
class YawSummary:
    mae_inner: float  # |yaw| ≤ 45
    mae_all: float
    mean_abs_60: float
    mean_abs_90: float
    detected: int

    @property
    def gap(self) -> float:
        return self.mean_abs_90 - self.mean_abs_60


def yaw_summary(samples: list[Sample], est: np.ndarray, series: int) -> YawSummary:
    labels = np.array([s.yaw_label for s in samples])
    sel = (
        (np.array([s.series for s in samples]) == series)
        & np.isin([s.tilt for s in samples], YAW_TILTS)
        & np.isfinite(est)
    )
    a = np.abs(labels)
    return YawSummary(
        mae_inner=_mae(est[sel & (a <= 45)], labels[sel & (a <= 45)]),
        mae_all=_mae(est[sel], labels[sel]),
        mean_abs_60=float(np.mean(np.abs(est[sel & (a == 60)]))),
        mean_abs_90=float(np.mean(np.abs(est[sel & (a == 90)]))),
        detected=int(sel.sum()),
    )


def yaw_table(samples: list[Sample], measured: Measured, calibration: PoseCalibration, series: int) -> str:
    labels = np.array([s.yaw_label for s in samples])
    ser = np.array([s.series for s in samples])
    tilt = np.array([s.tilt for s in samples])
    raw = measured.raw[:, 0]
    before = calibrated(measured, BEFORE)[:, 0]
    after = calibrated(measured, calibration)[:, 0]
    lines = [
        f"Yaw on Pointing'04 series {series} (tilt -30..+30), per 15° bin of true yaw; fit on series 1",
        "",
        _row(
            "true yaw",
            "n",
            "detected",
            "mean raw PnP",
            "MAE raw",
            "mean before",
            "MAE before",
            "mean after",
            "MAE after",
        ),
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    sel_all = (ser == series) & np.isin(tilt, YAW_TILTS)
    for label in sorted(set(labels[sel_all].tolist())):
        sel = sel_all & (labels == label)
        det = sel & np.isfinite(raw)
        lines.append(
            _row(
                f"{label:+d}",
                sel.sum(),
                det.sum(),
                f"{np.mean(raw[det]):+.1f}",
                f"{_mae(raw[det], label):.1f}",
                f"{np.mean(before[det]):+.1f}",
                f"{_mae(before[det], label):.1f}",
                f"{np.mean(after[det]):+.1f}",
                f"**{_mae(after[det], label):.1f}**",
            )
        )
    det = sel_all & np.isfinite(raw)
    for name, mask in (
        ("\\|yaw\\| ≤ 45", det & (np.abs(labels) <= 45)),
        ("\\|yaw\\| ≥ 60", det & (np.abs(labels) >= 60)),
        ("all", det),
    ):
        lines.append(
            _row(
                name,
                "",
                mask.sum(),
                "",
                f"{_mae(raw[mask], labels[mask]):.1f}",
                "",
                f"{_mae(before[mask], labels[mask]):.1f}",
                "",
                f"**{_mae(after[mask], labels[mask]):.1f}**",
            )
        )
    b, a = yaw_summary(samples, before, series), yaw_summary(samples, after, series)
    r = yaw_summary(samples, raw, series)
    lines += [
        "",
        _row("mean \\|yaw\\| estimate", "at true \\|yaw\\| 60", "at true \\|yaw\\| 90", "90 − 60"),
        "|---|---:|---:|---:|",
        _row("raw PnP", f"{r.mean_abs_60:.1f}", f"{r.mean_abs_90:.1f}", f"{r.gap:+.1f}"),
        _row("before (main: knots only)", f"{b.mean_abs_60:.1f}", f"{b.mean_abs_90:.1f}", f"{b.gap:+.1f}"),
        _row("after (knots + profile)", f"{a.mean_abs_60:.1f}", f"{a.mean_abs_90:.1f}", f"**{a.gap:+.1f}**"),
    ]
    return "\n".join(lines)


def pitch_table(samples: list[Sample], measured: Measured, calibration: PoseCalibration, series: int) -> str:
    tilt = np.array([s.tilt for s in samples])
    ser = np.array([s.series for s in samples])
    pan = np.array([abs(s.pan) for s in samples])
    raw = measured.raw[:, 1]
    cal = calibrated(measured, calibration)[:, 1]
    lines = [
        f"Pitch on Pointing'04 series {series}, per 15° bin of true tilt (5 landmarks barely see pitch)",
        "",
        _row(
            "true tilt",
            "\\|pan\\| ≤ 45: n",
            "mean raw",
            "MAE raw",
            "mean calibrated",
            "MAE calibrated",
            "all pans: n",
            "MAE calibrated",
        ),
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    found = (ser == series) & np.isfinite(raw)
    inner = found & (pan <= 45)
    for label in sorted(set(tilt[found].tolist())):
        if abs(label) > 60:
            continue
        det = inner & (tilt == label)
        every = found & (tilt == label)
        lines.append(
            _row(
                f"{label:+d}",
                det.sum(),
                f"{np.mean(raw[det]):+.1f}",
                f"{_mae(raw[det], label):.1f}",
                f"{np.mean(cal[det]):+.1f}",
                f"{_mae(cal[det], label):.1f}",
                every.sum(),
                f"{_mae(cal[every], label):.1f}",
            )
        )
    inner60 = inner & (np.abs(tilt) <= 60)
    all60 = found & (np.abs(tilt) <= 60)
    lines.append(
        _row(
            "all",
            inner60.sum(),
            "",
            f"{_mae(raw[inner60], tilt[inner60]):.1f}",
            "",
            f"{_mae(cal[inner60], tilt[inner60]):.1f}",
            all60.sum(),
            f"{_mae(cal[all60], tilt[all60]):.1f}",
        )
    )
    return "\n".join(lines)


def degraded_table(root: Path, detector: YuNetDetector, calibration: PoseCalibration) -> str:
    lines = [
        "Yaw on series 2 (tilt -30..+30) under each degradation, before → after the profile fit",
        "",
        _row(
            "degradation",
            "detected",
            "MAE \\|yaw\\| ≤ 45",
            "MAE all",
            "mean \\|yaw\\| at 60",
            "at 90",
            "90 − 60",
        ),
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name in DEGRADATIONS:
        samples = load_samples(root, detector, tilts=YAW_TILTS, series=(2,), degradation=name)
        measured = measure(samples)
        b = yaw_summary(samples, calibrated(measured, BEFORE)[:, 0], 2)
        a = yaw_summary(samples, calibrated(measured, calibration)[:, 0], 2)
        lines.append(
            _row(
                name,
                a.detected,
                f"{b.mae_inner:.1f} → {a.mae_inner:.1f}",
                f"{b.mae_all:.1f} → {a.mae_all:.1f}",
                f"{b.mean_abs_60:.1f} → {a.mean_abs_60:.1f}",
                f"{b.mean_abs_90:.1f} → {a.mean_abs_90:.1f}",
                f"{b.gap:+.1f} → **{a.gap:+.1f}**",
            )
        )
    return "\n".join(lines)


def timing_table(samples: list[Sample], estimator: HeadPoseEstimator, repeat: int = 5) -> str:
    chosen = [s for s in samples if s.landmarks is not None][:200]
    for s in chosen[:20]:
        estimator.infer(s.landmarks, s.size)  # type: ignore[arg-type]  # warm-up
    runs = []
    for _ in range(repeat):
        t = time.perf_counter()
        for s in chosen:
            estimator.infer(s.landmarks, s.size)  # type: ignore[arg-type]
        runs.append((time.perf_counter() - t) / len(chosen) * 1e3)
    stats = (statistics.fmean(runs), statistics.median(runs), min(runs))
    return "\n".join(
        [
            _row("HeadPoseEstimator.infer", "mean ms", "median ms", "min ms"),
            "|---|---:|---:|---:|",
            _row("per face (1 thread)", *(f"{v:.3f}" for v in stats)),
        ]
    )


def write_asset(calibration: PoseCalibration, path: Path = CALIBRATION_ASSET) -> None:
    document = {
        "version": 2,
        "fit": (
            "python bench/pose.py --fit --write: Pointing'04 series 1 only, landmarks from the service's "
            "YuNet at the Settings operating point; yaw knots = (median |raw PnP yaw|, |label|) per label "
            "(tilt -30..+30); pitch = least-squares gain through 0 (|pan| <= 45), clamped at +-60; "
            "profile = least squares of |label| on "
            "(|raw yaw|, eye width, mouth width, nose offset, residual, 1) "
            f"over |label| >= {PROFILE_MIN_LABEL}, knots = median score per |label|"
        ),
        "calibration": calibration.to_json(),
    }
    path.write_text(json.dumps(document, indent=1) + "\n", encoding="utf-8")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--fit", action="store_true", help="refit the calibration on series 1")
    parser.add_argument("--write", action="store_true", help="with --fit: write the shipped asset")
    parser.add_argument("--no-degraded", action="store_true", help="skip the per-degradation table")
    args = parser.parse_args()
    root = dataset_root()
    if not (root / "manifest.csv").is_file():
        sys.exit(f"Pointing'04 not found at {root} (set ACTIVEFACE_DATASETS)")
    cv2.setNumThreads(1)
    detector = service_detector()
    samples = load_samples(root, detector, tilts=(-60, -30, -15, 0, 15, 30, 60))
    measured = measure(samples)

    calibration = POINTING04_CALIBRATION
    if args.fit:
        calibration = fit_calibration(samples, measured)
        print(f"Calibration refitted on series 1:\n\n{json.dumps(calibration.to_json())}\n")
        if args.write:
            write_asset(calibration)
            print(f"written to {CALIBRATION_ASSET.relative_to(REPO)}\n")
        elif calibration != POINTING04_CALIBRATION:
            print("NOTE: differs from the shipped asset; tables below use the refit.\n")

    print(yaw_table(samples, measured, calibration, series=2))
    print()
    print(
        yaw_table(samples, measured, calibration, series=1).replace(
            "series 1 (", "series 1 — training data (", 1
        )
    )
    print()
    print(pitch_table(samples, measured, calibration, series=2))
    print()
    if not args.no_degraded:
        print(degraded_table(root, detector, calibration))
        print()
    print(timing_table(samples, HeadPoseEstimator(calibration=calibration)))


if __name__ == "__main__":
    main()
