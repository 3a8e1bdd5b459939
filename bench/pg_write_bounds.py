"""Gallery write latencies on PostgreSQL: what the server-side bounds (``lock_timeout``,
``idle_in_transaction_session_timeout``) are chosen from.

    python -m bench.pg_write_bounds [--writes 300] [--writers 8] [--postgres postgresql://postgres@127.0.0.1/test]

Two stores (two "replicas", each its own pool) on one fresh schema (dropped afterwards). First every write
kind runs alone, ``--writes`` times; then ``--writers`` threads split over both stores enrol and delete at
once, so every write also queues for the ``changes`` lock the others hold. A write's latency is one whole
transaction as the caller sees it, so it bounds both how long the transaction held its locks and the
longest pause between two of its statements (when the server sees it ``idle in transaction``); under
contention it adds the wait for the lock. Prints p50 / p99 / max milliseconds per row.
"""

from __future__ import annotations

import argparse
import hashlib
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np

from gallery.models import Pose
from gallery.store.postgres import PostgresStore

DIM = 512


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal(DIM).astype(np.float32)
    return v / np.linalg.norm(v)


def _row(name: str, samples: list[float]) -> str:
    ordered = sorted(samples)
    p = lambda q: ordered[min(len(ordered) - 1, int(q * len(ordered)))]  # noqa: E731
    return f"| {name} | {len(ordered)} | {p(0.5):.1f} | {p(0.99):.1f} | {ordered[-1]:.1f} |"


@contextmanager
def _timed(out: list[float]) -> Iterator[None]:
    start = time.perf_counter()
    yield
    out.append((time.perf_counter() - start) * 1e3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--writes", type=int, default=300)
    parser.add_argument("--writers", type=int, default=8)
    parser.add_argument("--postgres", default="postgresql://postgres@127.0.0.1:5432/test")
    args = parser.parse_args()

    import psycopg
    from psycopg import sql

    schema = f"bench_bounds_{uuid.uuid4().hex[:12]}"
    stores = [PostgresStore(args.postgres, schema=schema) for _ in range(2)]
    rng = np.random.default_rng(0)
    pose = Pose(yaw=0.0, pitch=0.0, roll=0.0)
    rows: list[str] = []
    try:
        store = stores[0]
        store.set_fingerprint(fingerprint="bench")
        alone: dict[str, list[float]] = {
            k: [] for k in ("create_person", "add_face", "delete_face", "delete_person")
        }
        for i in range(args.writes):
            image = rng.bytes(4096)
            digest = hashlib.sha256(image).hexdigest()
            with _timed(alone["create_person"]):
                person = store.create_person(name=f"p{i}", metadata={}).id
            with _timed(alone["add_face"]):
                face = store.add_face(
                    person_id=person, embedding=_unit(rng), pose=pose, image_digest=digest, image_bytes=image
                ).id
            with _timed(alone["delete_face"]):
                store.delete_face(person_id=person, face_id=face)
            with _timed(alone["delete_person"]):
                store.delete_person(person_id=person)
        rows += [_row(f"{kind}, alone", samples) for kind, samples in alone.items()]

        contended: list[float] = []
        lock = threading.Lock()

        def writer(w: int) -> None:
            s = stores[w % 2]
            local_rng = np.random.default_rng(w)
            person = s.create_person(name=f"w{w}", metadata={}).id
            mine: list[float] = []
            for _ in range(args.writes // args.writers):
                image = local_rng.bytes(4096)
                digest = hashlib.sha256(image).hexdigest()
                with _timed(mine):
                    face = s.add_face(
                        person_id=person, embedding=_unit(local_rng), pose=pose, image_digest=digest,
                        image_bytes=image,
                    ).id  # fmt: skip
                with _timed(mine):
                    s.delete_face(person_id=person, face_id=face)
            s.delete_person(person_id=person)
            with lock:
                contended.extend(mine)

        threads = [threading.Thread(target=writer, args=(w,)) for w in range(args.writers)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        rows.append(_row(f"add_face + delete_face, {args.writers} writers on 2 stores", contended))
    finally:
        for s in stores:
            s.close()
        with psycopg.connect(args.postgres, autocommit=True) as conn:
            conn.execute(sql.SQL("DROP SCHEMA IF EXISTS {} CASCADE").format(sql.Identifier(schema)))
    print("ms per write transaction (client side)")
    print("| write | n | p50 | p99 | max |")
    print("|---|---:|---:|---:|---:|")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
