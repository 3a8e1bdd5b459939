"""Calibrate SFace's int8 build on real aligned crops; check it against fp32 on held-out crops.

    python bench/calibrate_int8.py           # ranges + cosine table (nothing written)
    python bench/calibrate_int8.py --write   # ... and write service/vision/assets/sface_int8_ranges.json

Calibration crops: Pointing'04 series 1 and LFW (``$ACTIVEFACE_DATASETS``, default ``../shared/datasets``),
``--crops`` of each (a fixed-seed shuffle), detected and aligned by the service's own fp32 pipeline, the
way a request's faces are. Every activation's range is the ``--percentile`` (and 100 − it) of its values
over those crops (a random subsample per batch, so memory stays bounded): min/max ranges are set by rare
outliers and gave cosine 0.976 to fp32; 99.999 gave 0.990.

Held out for the check: Pointing'04 series 2 and other LFW people. Printed: cosine of int8 to fp32
embeddings (mean, 1st percentile, min) per dataset. The service converts with the written asset at first
start (``ACTIVEFACE_PRECISION=int8``); the conversion itself needs no data.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import random
import tempfile
from pathlib import Path

import cv2
import numpy as np
import onnx
import onnxruntime as ort

from service.config import Settings
from service.core import build_pipeline
from service.vision.align import align_face
from service.vision.models import (
    ASSETS,
    CONVERTER_VERSION,
    EMBEDDER,
    EMBEDDER_INT8,
    convert_model,
    shipped_path,
)
from service.vision.pipeline import VisionPipeline
from service.vision.quantize import quantize_model
from service.vision.rewrite import scales_as_depthwise

REPO = Path(__file__).resolve().parents[1]
# Layers the int8 build keeps in float (output-name prefixes), chosen by the sensitivity sweep in
# docs/results/performance.md: the 3-channel stem is slow in int8 (im2col over 3 channels) and sensitive.
KEEP_FLOAT = ("conv_1_",)


def _datasets() -> Path:
    return Path(os.environ.get("ACTIVEFACE_DATASETS", REPO.parent / "shared" / "datasets"))


def _paths(name: str, *, series: str | None, seed: int) -> list[Path]:
    root = _datasets() / name
    with (root / "manifest.csv").open(newline="", encoding="utf-8") as fh:
        rows = [r for r in csv.DictReader(fh) if series is None or r.get("series") == series]
    paths = [root / r["path"] for r in rows]
    random.Random(seed).shuffle(paths)
    return paths


def real_crops(pipeline: VisionPipeline, paths: list[Path], limit: int) -> np.ndarray:
    """Aligned crops of the largest face of each image, up to ``limit``."""
    crops = []
    size = pipeline.embedder.input_size[0]
    for path in paths:
        image = cv2.imread(str(path))
        faces = pipeline.detector.infer(image) if image is not None else ()
        if faces:
            crops.append(align_face(image, faces[0].landmarks, size=size))
        if len(crops) == limit:
            break
    return np.stack(crops)


def _blob(crops: np.ndarray) -> np.ndarray:  # the embedder's pre-processing: BGR HWC → RGB NCHW float
    return np.ascontiguousarray(crops.astype(np.float32)[..., ::-1].transpose(0, 3, 1, 2))


def activation_ranges(
    model: onnx.ModelProto, crops: np.ndarray, *, percentile: float, sample: int = 200_000, seed: int = 0
) -> dict[str, tuple[float, float]]:
    """The ``percentile`` range of the graph input and every node output over ``crops`` (float model)."""
    probe = onnx.ModelProto()
    probe.CopyFrom(model)
    listed = {o.name for o in probe.graph.output}
    for node in probe.graph.node:
        for name in node.output:
            if name and name not in listed:
                probe.graph.output.append(
                    onnx.helper.make_tensor_value_info(name, onnx.TensorProto.FLOAT, None)
                )
                listed.add(name)
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL  # keep every tensor
    session = ort.InferenceSession(probe.SerializeToString(), options, providers=["CPUExecutionProvider"])
    names = [o.name for o in session.get_outputs()]
    input_name = session.get_inputs()[0].name
    rng = np.random.default_rng(seed)
    values: dict[str, list[np.ndarray]] = {}
    for start in range(0, len(crops), 16):
        blob = _blob(crops[start : start + 16])
        outputs = dict(zip(names, session.run(None, {input_name: blob}), strict=True))
        outputs[input_name] = blob
        for name, value in outputs.items():
            flat = np.asarray(value, dtype=np.float32).ravel()
            values.setdefault(name, []).append(flat if flat.size <= sample else rng.choice(flat, sample))
    ranges = {}
    for name, parts in values.items():
        v = np.concatenate(parts)
        lo, hi = np.percentile(v, [100.0 - percentile, percentile])
        ranges[name] = (float(min(lo, 0.0)), float(max(hi, 0.0)))
    return ranges


def _session(model: onnx.ModelProto) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    return ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])


def embed(session: ort.InferenceSession, crops: np.ndarray) -> np.ndarray:
    name = session.get_inputs()[0].name
    out = np.concatenate(
        [session.run(None, {name: _blob(crops[i : i + 32])})[0] for i in range(0, len(crops), 32)]
    )
    return np.asarray(out / np.linalg.norm(out, axis=1, keepdims=True), dtype=np.float32)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--crops", type=int, default=200, help="calibration crops per dataset")
    parser.add_argument("--held-out", type=int, default=200, help="check crops per dataset")
    parser.add_argument("--percentile", type=float, default=99.999)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--write", action="store_true", help=f"write {ASSETS / str(EMBEDDER_INT8.int8_ranges)}"
    )
    args = parser.parse_args()
    cache = Path(tempfile.mkdtemp(prefix="activeface-calibrate-"))
    pipeline = build_pipeline(Settings(data_dir=cache, model_cache_dir=cache, threads=1))
    lfw = _paths("lfw_deepfunneled", series=None, seed=args.seed)
    half = len(lfw) // 2
    calibration = {
        "pointing04 series 1": real_crops(
            pipeline, _paths("pointing04", series="1", seed=args.seed), args.crops
        ),
        "lfw": real_crops(pipeline, lfw[:half], args.crops),
    }
    held_out = {
        "pointing04 series 2": real_crops(
            pipeline, _paths("pointing04", series="2", seed=args.seed), args.held_out
        ),
        "lfw (other images)": real_crops(pipeline, lfw[half:], args.held_out),
    }
    fp32 = convert_model(onnx.load(str(shipped_path(EMBEDDER))), EMBEDDER)
    ranges = activation_ranges(
        scales_as_depthwise(fp32), np.concatenate(list(calibration.values())), percentile=args.percentile
    )
    int8 = quantize_model(fp32, ranges=ranges, keep_float=KEEP_FLOAT)
    reference, quantized = _session(fp32), _session(int8)
    print(f"calibrated on {', '.join(f'{len(c)} {k}' for k, c in calibration.items())}; p{args.percentile}\n")
    print("| held-out crops | n | cosine int8 to fp32, mean | 1st percentile | min |")
    print("|---|---:|---:|---:|---:|")
    for name, crops in held_out.items():
        cos = (embed(reference, crops) * embed(quantized, crops)).sum(axis=1)
        print(f"| {name} | {len(crops)} | {cos.mean():.4f} | {np.percentile(cos, 1):.4f} | {cos.min():.4f} |")
    if args.write:
        asset = {
            "converter_version": CONVERTER_VERSION,
            "method": f"percentile {args.percentile} of each activation (bench/calibrate_int8.py)",
            "crops": {name: len(c) for name, c in calibration.items()},
            "keep_float": list(KEEP_FLOAT),
            "ranges": {name: [round(lo, 6), round(hi, 6)] for name, (lo, hi) in sorted(ranges.items())},
        }
        path = ASSETS / str(EMBEDDER_INT8.int8_ranges)
        path.write_text(json.dumps(asset, indent=1) + "\n", encoding="utf-8")
        print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
