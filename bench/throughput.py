"""Frames/s of one replica at 1, 4, 16 and 64 robots, beside the bare pipeline's compute bound.

    python -m bench.throughput [--seconds 8] [--robots 1,4,16,64] [--threads 1] [--markdown]
    python bench/throughput.py  ...            # the same

Measured in one run, so the ratios compare like with like on a machine other work also loads:

1. **Compute bound**: the bare :class:`VisionPipeline` (decode + detect + embed + pose, no HTTP, no
   gallery) on every core: one worker thread per core, each with its own pipeline at one onnxruntime
   thread (onnxruntime releases the GIL), looping over the frames for ``--seconds``. Frames/s summed.
2. **One replica** (``python -m service`` on a loopback port, the fixture gallery enrolled, sessions in
   memory, ``ACTIVEFACE_THREADS=--threads``) driven by ``clients.loadtest`` (one async SDK client per
   robot, no retries) for ``--seconds`` per row: ``/v1/recognize`` frames, and ``/v1/next-move`` frames
   of sessions run to ``done`` back to back.

Two replicas run side by side, one with the embedder's cross-request batching off
(``ACTIVEFACE_EMBED_BATCHING=false``) and one with it on (the default), each row measured on both back to
back. Prints one JSON line for the compute bound, then one per (robots, build) row: frames/s of each
scenario, its ratio to the compute bound and its p50 latency; ``--markdown`` adds the table. Frames are the
Pointing'04 test fixtures (``tests/fixtures/pointing04``): the images the robots of the tests send.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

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


def _p50(report: dict[str, Any], endpoint: str) -> float | None:
    stats = report["endpoints"].get(endpoint)
    return None if stats is None else stats.get("p50_ms")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--robots", default="1,4,16,64")
    parser.add_argument(
        "--threads", type=int, default=1, help="the replica's onnxruntime threads per request"
    )
    parser.add_argument("--markdown", action="store_true", help="also print the markdown table at the end")
    args = parser.parse_args()
    robots = [int(r) for r in args.robots.split(",")]
    images = find_images(FIXTURES)
    frames = [p.read_bytes() for p in images]
    cores = os.cpu_count() or 1
    builds = {"unbatched": "false", "batched": "true"}  # ACTIVEFACE_EMBED_BATCHING of each replica
    with tempfile.TemporaryDirectory(prefix="throughput_") as tmp:
        run_dir = Path(tmp)
        models = prepare_models(REPO / ".activeface" / "models")
        bound = compute_bound(frames, seconds=args.seconds, workers=cores, models=models)
        print(
            json.dumps({"row": "compute_bound", "workers": cores, "frames_per_s": round(bound, 2)}),
            flush=True,
        )
        replicas = {
            build: Replica(
                f"throughput-{build}",
                run_dir=run_dir,
                models_dir=models,
                threads=args.threads,
                env={
                    "ACTIVEFACE_GALLERY_URL": "memory://",
                    "ACTIVEFACE_LOG_LEVEL": "WARNING",
                    "ACTIVEFACE_EMBED_BATCHING": flag,
                },
            )
            for build, flag in builds.items()
        }
        rows: list[dict[str, Any]] = []
        try:
            for replica in replicas.values():
                replica.start()
            for replica in replicas.values():
                replica.wait_ready()
                with ActiveFaceClient(replica.url) as client:
                    for name, relative in GALLERY_IMAGES.items():
                        person = client.create_person(name)
                        client.add_face(person.id, FIXTURES / relative)
            for n in robots:
                # The two builds back to back for each row, so the same load hits both.
                for build, replica in replicas.items():
                    row: dict[str, Any] = {"row": "replica", "build": build, "robots": n}
                    for scenario in ("recognize", "next-move"):
                        config = LoadTestConfig(
                            url=replica.url,
                            robots=n,
                            duration_s=args.seconds,
                            images=images,
                            scenario=scenario,
                        )
                        report = asyncio.run(run_loadtest(config)).to_dict()
                        key = scenario.replace("-", "_")
                        row[f"{key}_frames_per_s"] = float(report["frames_per_s"])
                        row[f"{key}_x_bound"] = round(float(report["frames_per_s"]) / bound, 3)
                        row[f"{key}_p50_ms"] = _p50(report, key)  # the load test's endpoint names
                        row[f"{key}_errors"] = report["errors"]
                    print(json.dumps(row), flush=True)
                    rows.append(row)
        finally:
            for replica in replicas.values():
                replica.stop()  # SIGTERM, then SIGKILL by its pid if it lingers
    if args.markdown:
        print(
            f"\nCompute bound (bare pipeline, {cores} worker threads × 1 onnxruntime thread): "
            f"{bound:.1f} frames/s\n"
        )
        print(
            "| robots | build | /v1/recognize frames/s | × bound | p50 ms | /v1/next-move frames/s | × bound "
            "| p50 ms |"
        )
        print("|---:|---|---:|---:|---:|---:|---:|---:|")
        for r in rows:
            cells = [
                f"{r[f'{key}_frames_per_s']:.1f} | {r[f'{key}_x_bound']:.2f} | {r[f'{key}_p50_ms']}"
                for key in ("recognize", "next_move")
            ]
            print(f"| {r['robots']} | {r['build']} | {cells[0]} | {cells[1]} |")


if __name__ == "__main__":
    main()
