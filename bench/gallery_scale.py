"""Gallery at scale: cold start, search latency, recall against exact search, and memory.

    python bench/gallery_scale.py --faces 1000000 [--json] [--store sqlite|postgres] [--index auto]

What it does, in order:

1. **Queries and enrolled faces.** Every Pointing'04 image is embedded with the service's own pipeline
   (``bench/_p04_embeddings.py``, cached); 1000 of these real SFace embeddings are held back as queries,
   the rest are enrolled as their 15 persons. The crowd filling the gallery up to ``--faces`` is random
   unit vectors, four faces per person.
2. **Truth.** The exact nearest face of every query, by brute force over all vectors (numpy, in chunks).
3. **A temporary store** (SQLite file, or a fresh schema in PostgreSQL with ``--store postgres``), written
   with one bulk insert, and a first :meth:`Gallery.open` that builds the index and saves its snapshot
   (printed as ``build`` on stderr: a one-off per gallery, not a start-up cost).
4. **A cold start in a fresh process**: ``Gallery.open`` on the store with the snapshot folder, timed from
   the call to a searchable gallery (``cold_start_s``); then 1000 single-query ``search_persons(k=2)``
   calls at one faiss thread (``search_p50_ms`` / ``search_p99_ms``); ``recall_at_1`` is the share of
   queries whose answer (top-1 person) is the exact search's; ``rss_mb`` the process's peak RSS (VmHWM).
   Also on stderr: face-level recall, and recall for 1000 random unit queries (no near neighbour: the
   hard case for any approximate index), with the share of those whose verdict (which person, or
   nobody within the SFace threshold) matches exact search.

``--json`` prints exactly one line: ``{"faces", "search_p50_ms", "search_p99_ms", "recall_at_1",
"cold_start_s", "rss_mb"}``; otherwise a markdown table row. Heavy at a million faces: about 1.5 GB of
RAM in the parent while it writes the store and several minutes of graph building (on ``--build-threads``
cores, default 2).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import uuid
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import numpy.typing as npt

# A sibling script's helpers: ``python bench/gallery_scale.py`` puts bench/ on sys.path already.
from _p04_embeddings import pointing04_embeddings

from common.recognition import SFACE_L2_THRESHOLD
from gallery.index import set_search_threads
from gallery.index_config import IndexConfig
from gallery.service import Gallery
from gallery.store import GalleryStore, SqliteStore

REPO = Path(__file__).resolve().parents[1]

QUERIES = 1000
CROWD_FACES_PER_PERSON = 4
_WRITE_BATCH = 20_000


@dataclass(frozen=True, slots=True)
class Gallery_:
    vectors: npt.NDArray[np.float32]
    face_ids: list[str]
    person_ids: list[str]


def _unit(rng: np.random.Generator, n: int, dim: int) -> npt.NDArray[np.float32]:
    x = rng.standard_normal((n, dim), dtype=np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return x


def _make(faces: int, *, seed: int) -> tuple[Gallery_, npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """The gallery (real enrolled faces first, then the crowd), the real queries, random queries."""
    rng = np.random.default_rng(seed)
    real = pointing04_embeddings(cache_dir=REPO / ".activeface" / "bench", data_dir=REPO / ".activeface")
    order = rng.permutation(len(real.vectors))
    held, enrolled = order[:QUERIES], order[QUERIES:]
    if faces < len(enrolled):
        raise SystemExit(f"--faces must be at least {len(enrolled)} (the enrolled Pointing'04 faces)")
    dim = real.vectors.shape[1]
    crowd = faces - len(enrolled)
    vectors = np.empty((faces, dim), dtype=np.float32)
    vectors[: len(enrolled)] = real.vectors[enrolled]
    for start in range(0, crowd, 100_000):
        n = min(100_000, crowd - start)
        vectors[len(enrolled) + start : len(enrolled) + start + n] = _unit(rng, n, dim)
    person_ids = [f"p04-{real.identities[i]}" for i in enrolled]
    person_ids += [f"crowd-{i // CROWD_FACES_PER_PERSON}" for i in range(crowd)]
    face_ids = [uuid.UUID(int=int(rng.integers(0, 2**63)) << 64 | i).hex for i in range(faces)]
    return Gallery_(vectors, face_ids, person_ids), real.vectors[held], _unit(rng, QUERIES, dim)


def _exact(
    vectors: npt.NDArray[np.float32], queries: npt.NDArray[np.float32]
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32]]:
    """Nearest face (index, distance) per query by brute force."""
    best = np.full(len(queries), -1, dtype=np.int64)
    best_d = np.full(len(queries), np.inf, dtype=np.float32)
    for start in range(0, len(vectors), 100_000):
        chunk = vectors[start : start + 100_000]
        d2 = 2.0 - 2.0 * queries @ chunk.T
        i = np.argmin(d2, axis=1)
        d = d2[np.arange(len(queries)), i]
        better = d < best_d
        best[better], best_d[better] = i[better] + start, d[better]
    return best, np.sqrt(np.maximum(best_d, 0.0))


def _write_sqlite(path: Path, g: Gallery_, fingerprint: str) -> None:
    """Bulk insert in one transaction (the store's own add_face fsyncs per face: days at a million)."""
    store = SqliteStore(path)
    store.set_fingerprint(fingerprint=fingerprint)
    store.close()
    import sqlite3

    now = datetime.now(UTC).isoformat()
    conn = sqlite3.connect(path)
    with conn:
        conn.executemany(
            "INSERT INTO persons (id, name, metadata, created_at, updated_at) VALUES (?, ?, '{}', ?, ?)",
            ((p, p, now, now) for p in dict.fromkeys(g.person_ids)),
        )
        for start in range(0, len(g.face_ids), _WRITE_BATCH):
            stop = start + _WRITE_BATCH
            conn.executemany(
                "INSERT INTO faces (id, person_id, embedding, yaw, pitch, roll, image_digest, created_at) "
                "VALUES (?, ?, ?, 0, 0, 0, ?, ?)",
                (
                    (f, p, v.astype("<f4").tobytes(), "0" * 64, now)
                    for f, p, v in zip(
                        g.face_ids[start:stop], g.person_ids[start:stop], g.vectors[start:stop], strict=True
                    )
                ),
            )
    conn.close()


def _write_postgres(url: str, schema: str, g: Gallery_, fingerprint: str) -> None:
    """Bulk load with COPY into a fresh schema (created by the store's own migration)."""
    import psycopg
    from psycopg import sql

    from gallery.store.postgres import PostgresStore

    store = PostgresStore(url, schema=schema)
    store.set_fingerprint(fingerprint=fingerprint)
    store.close()
    now = datetime.now(UTC)
    with psycopg.connect(url) as conn:
        conn.execute(sql.SQL("SET search_path TO {}").format(sql.Identifier(schema)))
        with conn.cursor().copy(
            "COPY persons (id, name, metadata, created_at, updated_at) FROM STDIN"
        ) as copy:
            for p in dict.fromkeys(g.person_ids):
                copy.write_row((p, p, "{}", now, now))
        with conn.cursor().copy(
            "COPY faces (id, person_id, embedding, yaw, pitch, roll, image_digest, created_at) FROM STDIN"
        ) as copy:
            for f, p, v in zip(g.face_ids, g.person_ids, g.vectors, strict=True):
                copy.write_row((f, p, v.astype("<f4").tobytes(), 0.0, 0.0, 0.0, "0" * 64, now))


def _open_store(kind: str, where: str) -> GalleryStore:
    if kind == "sqlite":
        return SqliteStore(where)
    from gallery.store.postgres import PostgresStore

    url, schema = where.rsplit("#", 1)
    return PostgresStore(url, schema=schema)


def _vm(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return float(line.split()[1]) / 1024.0
    return float("nan")


def _serve(args: argparse.Namespace) -> None:
    """Child process: cold start from store + snapshot, then measure search, recall, memory."""
    set_search_threads(1)
    data = np.load(args.work / "queries.npz")
    config = IndexConfig(kind=args.index, build_threads=args.build_threads)
    started = time.perf_counter()
    gallery = Gallery.open(
        store=_open_store(args.store, args.where),
        embedder_fingerprint=args.fingerprint,
        index_config=config,
        snapshot=args.work / "snapshot",
    )
    cold = time.perf_counter() - started
    queries, random_queries = data["queries"], data["random"]
    truth_person, truth_face = data["truth_person"].tolist(), data["truth_face"].tolist()
    times, persons, faces = [], [], []
    for q in queries:
        t0 = time.perf_counter()
        hits = gallery.search_persons(embeddings=q[None, :], k=2)[0]
        times.append(time.perf_counter() - t0)
        persons.append(hits[0].person_id if hits else None)
        faces.append(hits[0].face_id if hits else None)
    random_hits = [gallery.search_persons(embeddings=q[None, :], k=2)[0] for q in random_queries]
    rand_face = data["random_truth_face"].tolist()
    rand_person = data["random_truth_person"].tolist()
    rand_dist = data["random_truth_distance"]
    verdict_same = [
        (h[0].person_id if h[0].distance < SFACE_L2_THRESHOLD else None)
        == (p if d < SFACE_L2_THRESHOLD else None)
        for h, p, d in zip(random_hits, rand_person, rand_dist, strict=True)
    ]
    result = {
        "faces": gallery.indexed_faces,
        "search_p50_ms": round(float(np.percentile(times, 50)) * 1e3, 3),
        "search_p99_ms": round(float(np.percentile(times, 99)) * 1e3, 3),
        "recall_at_1": round(float(np.mean([a == b for a, b in zip(persons, truth_person, strict=True)])), 4),
        "cold_start_s": round(cold, 2),
        "rss_mb": round(_vm("VmHWM"), 1),
    }
    extra = {
        "index": gallery.index_kind,
        "face_recall_at_1": round(
            float(np.mean([a == b for a, b in zip(faces, truth_face, strict=True)])), 4
        ),
        "random_query_face_recall_at_1": round(
            float(np.mean([h[0].face_id == f for h, f in zip(random_hits, rand_face, strict=True)])), 4
        ),
        "random_query_verdict_agreement": round(float(np.mean(verdict_same)), 4),
        # Random queries whose exact nearest face is within the SFace threshold: a false accept even for
        # exact search, and what makes the verdicts above differ (two different false accepts).
        "random_query_exact_within_threshold": round(float(np.mean(rand_dist < SFACE_L2_THRESHOLD)), 4),
        "rss_now_mb": round(_vm("VmRSS"), 1),
    }
    gallery.close()
    print(json.dumps({"result": result, "extra": extra}))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--faces", type=int, required=True)
    parser.add_argument("--json", action="store_true", help="print one JSON line")
    parser.add_argument("--store", choices=("sqlite", "postgres"), default="sqlite")
    parser.add_argument(
        "--postgres-url",
        default=os.environ.get("ACTIVEFACE_TEST_POSTGRES_URL", "postgresql://postgres@127.0.0.1:5432/test"),
    )
    parser.add_argument("--index", choices=("auto", "exact", "hnsw"), default="auto")
    parser.add_argument("--build-threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--snapshot-cache",
        type=Path,
        help="keep the built index here and start from it next time (same --faces/--seed/--index: the "
        "gallery is the same, so the snapshot reconciles with no change and the graph is not rebuilt)",
    )
    # Internal: the measuring child process.
    parser.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--work", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--where", help=argparse.SUPPRESS)
    parser.add_argument("--fingerprint", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.serve:
        _serve(args)
        return

    from service.config import Settings
    from service.core import build_pipeline

    fingerprint = build_pipeline(Settings(data_dir=REPO / ".activeface", threads=1)).embedder.fingerprint
    t0 = time.perf_counter()
    g, queries, random_queries = _make(args.faces, seed=args.seed)
    truth, _ = _exact(g.vectors, queries)
    rtruth, rdist = _exact(g.vectors, random_queries)
    log = sys.stderr
    print(f"generated {args.faces} faces and exact truth in {time.perf_counter() - t0:.1f} s", file=log)
    with tempfile.TemporaryDirectory(prefix="gallery_scale_") as tmp:
        work = Path(tmp)
        np.savez(
            work / "queries.npz",
            queries=queries,
            random=random_queries,
            truth_person=np.asarray([g.person_ids[i] for i in truth]),
            truth_face=np.asarray([g.face_ids[i] for i in truth]),
            random_truth_person=np.asarray([g.person_ids[i] for i in rtruth]),
            random_truth_face=np.asarray([g.face_ids[i] for i in rtruth]),
            random_truth_distance=rdist,
        )
        schema = f"activeface_bench_{uuid.uuid4().hex[:12]}"
        t0 = time.perf_counter()
        if args.store == "sqlite":
            where = str(work / "gallery.db")
            _write_sqlite(Path(where), g, fingerprint)
        else:
            where = f"{args.postgres_url}#{schema}"
            _write_postgres(args.postgres_url, schema, g, fingerprint)
        del g
        print(f"wrote the {args.store} store in {time.perf_counter() - t0:.1f} s", file=log)
        try:
            cached = _cache_dir(args)
            if cached is not None and (cached / "meta.json").is_file():
                shutil.copytree(cached, work / "snapshot")
                print(f"starting from the snapshot in {cached}", file=log)
            # First open: builds the index and saves the snapshot (one-off per gallery).
            t0 = time.perf_counter()
            set_search_threads(1)
            config = IndexConfig(kind=args.index, build_threads=args.build_threads)
            Gallery.open(
                store=_open_store(args.store, where),
                embedder_fingerprint=fingerprint,
                index_config=config,
                snapshot=work / "snapshot",
            ).close()
            print(f"build (first open, saves the snapshot): {time.perf_counter() - t0:.1f} s", file=log)
            if cached is not None and not (cached / "meta.json").is_file():
                shutil.copytree(work / "snapshot", cached)
            child = subprocess.run(
                [sys.executable, __file__, "--serve", "--faces", str(args.faces), "--store", args.store,
                 "--index", args.index, "--build-threads", str(args.build_threads), "--work", str(work),
                 "--where", where, "--fingerprint", fingerprint],
                check=True, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"},
            )  # fmt: skip
        finally:
            if args.store == "postgres":
                _drop_schema(args.postgres_url, schema)
    out = json.loads(child.stdout.strip().splitlines()[-1])
    print(json.dumps(out["extra"]), file=log)
    r = out["result"]
    if args.json:
        print(json.dumps(r))
    else:
        print("| faces | index | cold start | search p50 | search p99 | recall@1 | RSS |")
        print("|---:|---|---:|---:|---:|---:|---:|")
        print(
            f"| {r['faces']:,} | {out['extra']['index']} | {r['cold_start_s']:.1f} s | "
            f"{r['search_p50_ms']:.2f} ms | {r['search_p99_ms']:.2f} ms | {r['recall_at_1']:.4f} | "
            f"{r['rss_mb']:.0f} MB |"
        )


def _cache_dir(args: argparse.Namespace) -> Path | None:
    if args.snapshot_cache is None:
        return None
    return args.snapshot_cache / f"faces{args.faces}-seed{args.seed}-{args.index}"


def _drop_schema(url: str, schema: str) -> None:
    import psycopg
    from psycopg import sql

    with psycopg.connect(url, autocommit=True) as conn:
        conn.execute(sql.SQL("DROP SCHEMA IF EXISTS {} CASCADE").format(sql.Identifier(schema)))


if __name__ == "__main__":
    main()
