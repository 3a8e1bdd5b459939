"""HNSW parameters against exact search: build time, latency and recall, raw faiss, one search thread.

    python bench/hnsw_sweep.py [--faces 100000] [--gallery real|random]

``real`` (default): the Pointing'04 SFace embeddings (``bench/_p04_embeddings.py``), 1000 held back as
queries, the rest enrolled, padded with random unit vectors to ``--faces``; also 1000 random unit queries.
``random``: ``--faces`` random unit vectors, queries = 1000 of them moved to distance ~0.89.
Recall = the top-1 face equals exact search's. Prints a markdown table (what docs/results/gallery_scale.md
used to choose M, efConstruction and efSearch).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import faiss
import numpy as np
import numpy.typing as npt

# A sibling script's helpers: ``python bench/hnsw_sweep.py`` puts bench/ on sys.path already.
from _p04_embeddings import pointing04_embeddings

REPO = Path(__file__).resolve().parents[1]

GRID = ((16, 40), (32, 64))
EF_SEARCH = (16, 32, 64, 128)


def _unit(rng: np.random.Generator, n: int) -> npt.NDArray[np.float32]:
    x = rng.standard_normal((n, 128), dtype=np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--faces", type=int, default=100_000)
    parser.add_argument("--gallery", choices=("real", "random"), default="real")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    if args.gallery == "real":
        real = pointing04_embeddings(cache_dir=REPO / ".activeface" / "bench", data_dir=REPO / ".activeface")
        order = rng.permutation(len(real.vectors))
        queries, enrolled = real.vectors[order[:1000]], real.vectors[order[1000:]]
        gallery = np.concatenate([enrolled, _unit(rng, args.faces - len(enrolled))])
        gallery = gallery[rng.permutation(len(gallery))]
    else:
        gallery = _unit(rng, args.faces)
        picked = gallery[rng.choice(args.faces, 1000, replace=False)]
        moved = picked * 0.6 + _unit(rng, 1000) * 0.8
        queries = moved / np.linalg.norm(moved, axis=1, keepdims=True)
    random_queries = _unit(rng, 1000)
    exact = faiss.IndexFlatL2(128)
    exact.add(gallery)
    truth = exact.search(queries, 1)[1][:, 0]
    random_truth = exact.search(random_queries, 1)[1][:, 0]
    print(
        f"| M | efConstruction | build | efSearch | p50 | p99 | recall, {args.gallery} queries "
        "| recall, random queries |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for m, ef_construction in GRID:
        faiss.omp_set_num_threads(2)
        t0 = time.perf_counter()
        graph = faiss.IndexHNSWFlat(128, m)
        graph.hnsw.efConstruction = ef_construction
        graph.add(gallery)
        build = time.perf_counter() - t0
        faiss.omp_set_num_threads(1)
        for ef in EF_SEARCH:
            graph.hnsw.efSearch = ef
            times, found = [], []
            for q in queries:
                t = time.perf_counter()
                found.append(graph.search(q[None, :], 8)[1][0, 0])
                times.append(time.perf_counter() - t)
            recall = float(np.mean(np.asarray(found) == truth))
            random_recall = float(np.mean(graph.search(random_queries, 1)[1][:, 0] == random_truth))
            print(
                f"| {m} | {ef_construction} | {build:.0f} s | {ef} | "
                f"{np.percentile(times, 50) * 1e3:.2f} ms | {np.percentile(times, 99) * 1e3:.2f} ms | "
                f"{recall:.3f} | {random_recall:.2f} |"
            )


if __name__ == "__main__":
    main()
