"""Per-stage pipeline timings vs OpenCV DNN running the same shipped models, and the SFace FLOP floor.

    python bench/pipeline.py [--frames 60] [--repeat 3] [--faces 30]

Prints three markdown tables (mean / median / min, after a warm-up):
1. our stages (decode, detect, total per frame; align and embed per *face* and search per frame, over
   frames with a face only, so frames without one do not pull the minimum to ~0)
   at 1 thread and at onnxruntime's default threads, side by side with OpenCV DNN (``cv2.FaceDetectorYN`` +
   ``cv2.FaceRecognizerSF`` on the shipped int8 files) measured in the same run, and the ratio ours / OpenCV;
2. SFace ms per face at 1 thread on real aligned crops: the plain float conversion (dequantize only, what
   converter v1 shipped), ours (fp32), ours at ``precision="int8"``, and OpenCV's ``feature()``,
   interleaved so load hits all alike, with each row's cosine to ours fp32 on the same crops;
3. the floor: SFace FLOPs / single-thread sgemm rate, and each row's time over it (the fp32 floor: the
   int8 rows can go under it).

FLOPs count a multiply-add as 2, like the sgemm rate (2·n³ per n×n×n product, onnxruntime's own MatMul at
1 thread, best of several runs spread over the measurement). The model's FLOPs come from shape inference
on the plain float conversion, so they do not depend on the weights' tensor names or on our rewrites (the
rewritten graph executes a little more, reported alongside: some cheap convs are computed twice).
Frames are Pointing'04 images (``$ACTIVEFACE_DATASETS/pointing04``, default ``../shared/datasets``), or
the test fixtures when the dataset is absent. Other work on the machine adds noise: compare within a run.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np
import onnx
import onnxruntime as ort
from onnx import helper, numpy_helper

from common.pose import Pose
from gallery.index import set_search_threads
from gallery.service import Gallery
from gallery.store import open_store
from service.config import Settings
from service.core import build_pipeline
from service.vision.align import align_face
from service.vision.convert import dequantize_model
from service.vision.models import DETECTOR, EMBEDDER, prepare_model, shipped_path
from service.vision.pipeline import VisionPipeline
from service.vision.runtime import create_session

REPO = Path(__file__).resolve().parents[1]

STAGES = ("decode", "detect", "align", "embed", "search", "total")
# decode, detect and total are per frame (every frame); the others count only frames with a face.
_LABELS = {"align": "align (per face)", "embed": "embed (per face)", "search": "search (frame with faces)"}


def _frames(limit: int) -> list[bytes]:
    root = Path(os.environ.get("ACTIVEFACE_DATASETS", REPO.parent / "shared" / "datasets")) / "pointing04"
    if not root.is_dir():
        root = REPO / "tests" / "fixtures" / "pointing04"
    paths = sorted(root.glob("Person*/*.jpg"))
    step = max(1, len(paths) // limit)
    return [p.read_bytes() for p in paths[::step][:limit]]


def _stats(samples: Sequence[float]) -> tuple[float, float, float]:
    return statistics.fmean(samples), statistics.median(samples), min(samples)


def _time(fn: Callable[[], object], repeat: int) -> list[float]:
    fn()  # warm-up
    out = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t) * 1e3)
    return out


# -- FLOPs ----------------------------------------------------------------------------------------


def _shapes(model: onnx.ModelProto) -> dict[str, list[int]]:
    """Every tensor's static shape at batch 1 (0 where unknown), from ONNX shape inference."""
    m = onnx.ModelProto()
    m.CopyFrom(model)
    for value in m.graph.input:
        dims = value.type.tensor_type.shape.dim
        if dims and not dims[0].HasField("dim_value"):
            dims[0].dim_value = 1
    m = onnx.shape_inference.infer_shapes(m, data_prop=True)
    shapes = {
        v.name: [d.dim_value for d in v.type.tensor_type.shape.dim]
        for v in [*m.graph.value_info, *m.graph.output, *m.graph.input]
    }
    shapes.update({t.name: list(t.dims) for t in m.graph.initializer})
    return shapes


def model_flops(model: onnx.ModelProto) -> float:
    """FLOPs of every Conv, Gemm, MatMul and MatMulNBits at batch 1, a multiply-add counted as 2.

    Weight shapes come from shape inference (so weights reached through ``Reshape``/``DequantizeLinear``
    nodes or renamed initializers count alike), and a shape inference cannot give raises, not guesses.
    """
    shapes = _shapes(model)

    def shape(name: str) -> list[int]:
        dims = shapes.get(name)
        if not dims or any(d <= 0 for d in dims):
            raise ValueError(f"no static shape for {name!r}; cannot count FLOPs")
        return dims

    flops = 0.0
    for node in model.graph.node:
        if node.op_type == "Conv":
            w, out = shape(node.input[1]), shape(node.output[0])
            flops += 2.0 * float(np.prod(out[1:])) * float(np.prod(w[1:]))
        elif node.op_type == "Gemm":
            attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
            a, b = shape(node.input[0]), shape(node.input[1])
            m, k = (a[1], a[0]) if attrs.get("transA", 0) else (a[0], a[1])
            n = b[0] if attrs.get("transB", 0) else b[1]
            flops += 2.0 * m * k * n
        elif node.op_type == "MatMul":
            a, out = shape(node.input[0]), shape(node.output[0])
            flops += 2.0 * float(np.prod(out)) * a[-1]
        elif node.op_type == "MatMulNBits":
            attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
            rows = float(np.prod(shape(node.input[0])[:-1]))
            flops += 2.0 * rows * int(attrs["K"]) * int(attrs["N"])
    return flops


def ort_sgemm_gflops(n: int = 1024, repeat: int = 5) -> float:
    """Single-thread float32 GEMM rate of onnxruntime's MatMul on this machine (best of ``repeat``)."""
    b = numpy_helper.from_array(np.random.default_rng(0).random((n, n), dtype=np.float32), "B")
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["A", "B"], ["C"])],
        "gemm",
        [helper.make_tensor_value_info("A", onnx.TensorProto.FLOAT, [n, n])],
        [helper.make_tensor_value_info("C", onnx.TensorProto.FLOAT, [n, n])],
        [b],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
    a = np.random.default_rng(1).random((n, n), dtype=np.float32)
    best = min(_time(lambda: session.run(None, {"A": a}), repeat))
    return 2.0 * n**3 / (best / 1e3) / 1e9


# -- per-stage pipeline ---------------------------------------------------------------------------


def _record(per_stage: dict[str, list[float]], times: dict[str, float]) -> None:
    for key, dt in times.items():
        per_stage[key].append(dt * 1e3)


def bench_ours(pipeline: VisionPipeline, frames: list[bytes], repeat: int) -> dict[str, list[float]]:
    # A 1000-sample gallery (100 persons × 10 random unit vectors) so search costs what it would in use.
    set_search_threads(1)  # as build_core does: request-sized searches are fastest on one thread
    gallery = Gallery.open(store=open_store("memory://"), embedder_fingerprint=pipeline.embedder.fingerprint)
    rng = np.random.default_rng(0)
    for p in range(100):
        person = gallery.create_person(name=f"p{p}")
        for f in range(10):
            gallery.add_face(
                person_id=person.id,
                embedding=rng.standard_normal(pipeline.embedder.dim),
                pose=Pose(0.0, 0.0, 0.0),
                image_digest=f"{p * 10 + f:064x}",  # one per sample: a person keeps one sample per image
            )
    per_stage: dict[str, list[float]] = {k: [] for k in STAGES}
    for r in range(repeat + 1):  # round 0 is the warm-up
        for data in frames:
            t0 = time.perf_counter()
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            t1 = time.perf_counter()
            faces = pipeline.detector.infer(image)
            t2 = time.perf_counter()
            crops = [align_face(image, f.landmarks) for f in faces]
            t3 = time.perf_counter()
            emb = pipeline.embedder.infer(crops)
            t4 = time.perf_counter()
            if len(emb):
                gallery.search(embeddings=emb, k=1)
            t5 = time.perf_counter()
            if r == 0:
                continue
            times = {"decode": t1 - t0, "detect": t2 - t1, "total": t5 - t0}
            if crops:  # per face, and only where there is one (a frame without faces aligns nothing)
                n = len(crops)
                times |= {"align": (t3 - t2) / n, "embed": (t4 - t3) / n, "search": t5 - t4}
            _record(per_stage, times)
    return per_stage


def bench_opencv(frames: list[bytes], threads: int, repeat: int) -> dict[str, list[float]]:
    cv2.setNumThreads(threads)
    recognizer = cv2.FaceRecognizerSF.create(str(shipped_path(EMBEDDER)), "")
    detectors: dict[tuple[int, int], cv2.FaceDetectorYN] = {}
    per_stage: dict[str, list[float]] = {k: [] for k in STAGES if k != "search"}
    for r in range(repeat + 1):
        for data in frames:
            t0 = time.perf_counter()
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            h, w = image.shape[:2]
            if (w, h) not in detectors:
                detectors[(w, h)] = cv2.FaceDetectorYN.create(
                    str(shipped_path(DETECTOR)), "", (w, h), 0.8, 0.3
                )
            t1 = time.perf_counter()
            _, faces = detectors[(w, h)].detect(image)
            t2 = time.perf_counter()
            crops = [recognizer.alignCrop(image, f) for f in (faces if faces is not None else [])]
            t3 = time.perf_counter()
            for crop in crops:
                recognizer.feature(crop)
            t4 = time.perf_counter()
            if r == 0:
                continue
            times = {"decode": t1 - t0, "detect": t2 - t1, "total": t4 - t0}
            if crops:
                times |= {"align": (t3 - t2) / len(crops), "embed": (t4 - t3) / len(crops)}
            _record(per_stage, times)
    return per_stage


def stage_table(frames: list[bytes], repeat: int, cache: Path) -> list[str]:
    rows = [
        "| threads | stage | ours mean | ours median | ours min | OpenCV mean | OpenCV median | OpenCV min "
        "| ours/OpenCV (median) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    cores = os.cpu_count() or 1
    for threads in (1, 0):
        label = "1 thread" if threads == 1 else f"default ({cores} cores)"
        pipeline = build_pipeline(Settings(data_dir=cache, model_cache_dir=cache, threads=threads))
        ours = bench_ours(pipeline, frames, repeat)
        ocv = bench_opencv(frames, 1 if threads == 1 else cores, repeat)
        for stage in STAGES:
            if not ours[stage]:
                continue
            o = _stats(ours[stage])
            c = _stats(ocv[stage]) if ocv.get(stage) else None
            ratio = f"{o[1] / c[1]:.2f}" if c and c[1] > 0 else "-"
            cv_cells = " | ".join(f"{v:.2f}" for v in c) if c else "- | - | -"
            name = _LABELS.get(stage, stage)
            rows.append(f"| {label} | {name} | {o[0]:.2f} | {o[1]:.2f} | {o[2]:.2f} | {cv_cells} | {ratio} |")
    return rows


# -- SFace against the floor ----------------------------------------------------------------------


def _real_crops(pipeline: VisionPipeline, frames: list[bytes], limit: int) -> list[np.ndarray]:
    crops: list[np.ndarray] = []
    for data in frames:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        crops += [align_face(image, f.landmarks) for f in pipeline.detector.infer(image)]
        if len(crops) >= limit:
            break
    if not crops:
        raise SystemExit("no face found in the frames; cannot time SFace on real crops")
    return crops[:limit]


def sface_table(frames: list[bytes], faces: int, rounds: int, cache: Path) -> list[str]:
    pipeline = build_pipeline(Settings(data_dir=cache, model_cache_dir=cache, threads=1))
    crops = _real_crops(pipeline, frames, faces)
    shipped = onnx.load(str(shipped_path(EMBEDDER)))
    plain = dequantize_model(shipped, dynamic_batch=True)
    plain_path = cache / "sface-plain-float.onnx"
    onnx.save(plain, str(plain_path))
    flops = model_flops(plain)
    executed = model_flops(onnx.load(str(prepare_model(EMBEDDER, cache_dir=cache))))

    plain_session = create_session(plain_path, threads=1)
    cv2.setNumThreads(1)
    recognizer = cv2.FaceRecognizerSF.create(str(shipped_path(EMBEDDER)), "")
    int8 = build_pipeline(
        Settings(data_dir=cache, model_cache_dir=cache, threads=1, precision="int8")
    ).embedder
    reference = pipeline.embedder.infer(crops)
    cosine = {
        "ours, batch 1": (reference * reference).sum(axis=1),
        "int8, batch 1": (int8.infer(crops) * reference).sum(axis=1),
    }

    def blob(crop: np.ndarray) -> np.ndarray:  # the embedder's own pre-processing: BGR HWC → RGB NCHW
        return np.ascontiguousarray(crop[None].astype(np.float32)[..., ::-1].transpose(0, 3, 1, 2))

    runs: dict[str, tuple[Callable[[int], object], int]] = {  # name → (run on crop i, faces per run)
        "plain float conversion (v1), batch 1": (
            lambda i: plain_session.run(None, {"data": blob(crops[i])}),
            1,
        ),
        "ours, batch 1": (lambda i: pipeline.embedder.infer(crops[i : i + 1]), 1),
        "ours, batch 8 (per face)": (lambda i: pipeline.embedder.infer([*crops, *crops][i : i + 8]), 8),
        "int8, batch 1": (lambda i: int8.infer(crops[i : i + 1]), 1),
        "int8, batch 8 (per face)": (lambda i: int8.infer([*crops, *crops][i : i + 8]), 8),
        "OpenCV feature(), batch 1": (lambda i: recognizer.feature(crops[i]), 1),
    }
    samples: dict[str, list[float]] = {k: [] for k in runs}
    for fn, _ in runs.values():
        fn(0)  # warm-up
    rates = [ort_sgemm_gflops()]
    for _ in range(rounds):
        for i in range(len(crops)):
            # Interleaved, each on a different real crop, so every row sees the same load and the same faces.
            for name, (fn, faces_per_run) in runs.items():
                t = time.perf_counter()
                fn(i)
                samples[name].append((time.perf_counter() - t) * 1e3 / faces_per_run)
        rates.append(ort_sgemm_gflops(repeat=3))
    rate = max(rates)
    floor = flops / (rate * 1e9) * 1e3
    rows = [
        f"SFace {flops / 1e9:.3f} GFLOP/face (multiply-add = 2; our rewritten graph executes "
        f"{executed / 1e9:.3f}); onnxruntime sgemm at 1 thread {rate:.1f} GFLOP/s (best of {len(rates)}) "
        f"→ floor {floor:.2f} ms/face; {len(crops)} real crops × {rounds} rounds.",
        "",
        "| SFace, 1 thread | mean ms/face | median | min | median / floor | min / floor "
        "| median / ours fp32 | cosine to fp32 (mean / min) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    ours = statistics.median(samples["ours, batch 1"])
    for name, values in samples.items():
        m = _stats(values)
        cos = cosine.get(name.replace("batch 8 (per face)", "batch 1"))
        cos_cell = f"{cos.mean():.4f} / {cos.min():.4f}" if cos is not None else "-"
        rows.append(
            f"| {name} | {m[0]:.2f} | {m[1]:.2f} | {m[2]:.2f} | {m[1] / floor:.2f}× | {m[2] / floor:.2f}× "
            f"| {m[1] / ours:.2f}× | {cos_cell} |"
        )
    return rows


def _int8_isa() -> str:
    """Which integer dot-product instructions onnxruntime can pick on this CPU (Linux /proc/cpuinfo)."""
    try:
        flags = set(Path("/proc/cpuinfo").read_text().split("flags", 2)[1].split("\n", 1)[0].split())
    except (OSError, IndexError):
        return "unknown"
    found = [f for f in ("avx2", "avx_vnni", "avx512_vnni", "amx_int8") if f in flags]
    return ", ".join(found) + (
        "" if {"avx_vnni", "avx512_vnni"} & flags else " (no VNNI: u8×s8 via vpmaddubsw)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--faces", type=int, default=30, help="real crops timed in the SFace table")
    parser.add_argument("--sface-only", action="store_true", help="only the SFace table (skip per stage)")
    args = parser.parse_args()
    frames = _frames(args.frames)
    cache = Path(tempfile.mkdtemp(prefix="activeface-bench-"))
    print(
        f"{len(frames)} frames × {args.repeat} repeats (+1 warm-up); onnxruntime {ort.__version__}, "
        f"OpenCV {cv2.__version__}, {os.cpu_count()} cores\n"
    )
    print(f"CPU integer dot-product extensions: {_int8_isa()}\n")
    if not args.sface_only:
        print("## Per stage, ms — ours vs OpenCV DNN on the same shipped models\n")
        print("\n".join(stage_table(frames, args.repeat, cache)))
    print("\n## SFace per face vs the FLOP floor\n")
    print("\n".join(sface_table(frames, args.faces, args.repeat, cache)))


if __name__ == "__main__":
    main()
