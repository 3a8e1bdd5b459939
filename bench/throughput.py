"""Frames/s of one replica at 1, 4, 16 and 64 robots, beside the bare pipeline's compute bound.

    python bench/throughput.py [--seconds 8] [--robots 1,4,16,64] [--threads 1]

Measured in one run, so the ratios compare like with like on a machine other work also loads:

1. **Compute bound**: the bare :class:`VisionPipeline` (decode + detect + embed + pose, no HTTP, no
   gallery) on every core: one worker thread per core, each with its own pipeline at one onnxruntime
   thread (onnxruntime releases the GIL), looping over the frames for ``--seconds``. Frames/s summed.
2. **One replica** (``python -m service`` on a loopback port, the fixture gallery enrolled, sessions in
   memory, ``ACTIVEFACE_THREADS=--threads``) driven by ``clients.loadtest`` (one async SDK client per
   robot, no retries) for ``--seconds`` per row: ``/v1/recognize`` frames, and ``/v1/next-move`` frames
   of sessions run to ``done`` back to back.

Prints a markdown table; each frames/s is followed by its ratio to the compute bound. Frames are the
Pointing'04 test fixtures (``tests/fixtures/pointing04``): the images the robots of the tests send.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

# The replica harness lives in tests/ (a package of the checkout, not of the install). ``python -m bench.X``
# from the checkout has it on sys.path; ``python bench/X.py`` has only bench/, so add the checkout.
if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from clients.loadtest import LoadTestConfig, find_images, run_loadtest
from clients.sdk import ActiveFaceClient
from service.config import Settings
from service.core import build_pipeline
from tests.scaleout.fleet import GALLERY_IMAGES
from tests.scaleout.harness import Replica, prepare_models

REPO = Path(__file__).resolve().parents[1]

FIXTURES = REPO / "tests" / "fixtures" / "pointing04"


def compute_bound(frames: list[bytes], *, seconds: float, workers: int, models: Path) -> float:
    """Frames/s the bare pipeline sustains with ``workers`` threads (one pipeline, one thread each)."""
    pipelines = [
        build_pipeline(Settings(data_dir=models.parent, model_cache_dir=models, threads=1))
        for _ in range(workers)
    ]
    counts = [0] * workers
    start = threading.Barrier(workers + 1)
    deadline = [0.0]

    def work(w: int) -> None:
        pipeline = pipelines[w]
        start.wait()
        i = w
        while time.perf_counter() < deadline[0]:
            image = cv2.imdecode(np.frombuffer(frames[i % len(frames)], np.uint8), cv2.IMREAD_COLOR)
            pipeline.analyze(image)
            counts[w] += 1
            i += 1

    threads = [threading.Thread(target=work, args=(w,)) for w in range(workers)]
    for t in threads:
        t.start()
    t0 = time.perf_counter()
    deadline[0] = t0 + seconds
    start.wait()
    for t in threads:
        t.join()
    return sum(counts) / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--robots", default="1,4,16,64")
    parser.add_argument(
        "--threads", type=int, default=1, help="the replica's onnxruntime threads per request"
    )
    args = parser.parse_args()
    robots = [int(r) for r in args.robots.split(",")]
    images = find_images(FIXTURES)
    frames = [p.read_bytes() for p in images]
    cores = os.cpu_count() or 1
    with tempfile.TemporaryDirectory(prefix="throughput_") as tmp:
        run_dir = Path(tmp)
        models = prepare_models(REPO / ".activeface" / "models")
        bound = compute_bound(frames, seconds=args.seconds, workers=cores, models=models)
        replica = Replica(
            "throughput",
            run_dir=run_dir,
            models_dir=models,
            threads=args.threads,
            env={"ACTIVEFACE_GALLERY_URL": "memory://", "ACTIVEFACE_LOG_LEVEL": "WARNING"},
        )
        replica.start()
        rows: list[tuple[int, float, float]] = []
        try:
            replica.wait_ready()
            with ActiveFaceClient(replica.url) as client:
                for name, relative in GALLERY_IMAGES.items():
                    person = client.create_person(name)
                    client.add_face(person.id, FIXTURES / relative)
            for n in robots:
                per: dict[str, float] = {}
                for scenario in ("recognize", "next-move"):
                    config = LoadTestConfig(
                        url=replica.url, robots=n, duration_s=args.seconds, images=images, scenario=scenario
                    )
                    report = asyncio.run(run_loadtest(config))
                    per[scenario] = float(report.to_dict()["frames_per_s"])
                rows.append((n, per["recognize"], per["next-move"]))
                print(f"{n} robots: {per}", file=sys.stderr)
        finally:
            replica.stop()  # SIGTERM, then SIGKILL by its pid if it lingers
    print(
        f"Compute bound (bare pipeline, {cores} worker threads × 1 onnxruntime thread): "
        f"{bound:.1f} frames/s\n"
    )
    print("| robots | /v1/recognize frames/s | × bound | /v1/next-move frames/s | × bound |")
    print("|---:|---:|---:|---:|---:|")
    for n, rec, nm in rows:
        print(f"| {n} | {rec:.1f} | {rec / bound:.2f} | {nm:.1f} | {nm / bound:.2f} |")


if __name__ == "__main__":
    main()
