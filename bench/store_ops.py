"""Per-call latency of the gallery stores' operations, SQLite and PostgreSQL side by side.

    python bench/store_ops.py [--faces 2000] [--repeat 200] [--postgres postgresql://postgres@127.0.0.1/test]

Each store starts empty (a temporary SQLite file; a fresh schema in PostgreSQL, dropped afterwards) and is
filled with ``--faces`` faces of 4 each per person (512-dimensional unit vectors, a 4 KB image each). Then
every row of the table calls one public store method ``--repeat`` times after one warm-up call and reports
mean / median / min milliseconds per call; the bulk rows (``iter_face_batches`` over every face,
``replace_embeddings`` of every face) repeat 5 times. Everything goes through the public
:class:`~gallery.store.base.GalleryStore` API only, so the same script times any revision of the stores.
PostgreSQL rows are skipped (with a note) when no server answers at ``--postgres``.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from gallery.models import Pose
from gallery.store import GalleryStore, SqliteStore

FACES_PER_PERSON = 4
DIM = 512
BULK_REPEAT = 5


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal(DIM).astype(np.float32)
    return v / np.linalg.norm(v)


def _time(fn: Callable[[int], object], repeat: int) -> tuple[float, float, float]:
    fn(-1)  # warm-up
    samples = []
    for i in range(repeat):
        start = time.perf_counter()
        fn(i)
        samples.append((time.perf_counter() - start) * 1000.0)
    return statistics.fmean(samples), statistics.median(samples), min(samples)


def bench(store: GalleryStore, *, faces: int, repeat: int) -> list[tuple[str, tuple[float, float, float]]]:
    rng = np.random.default_rng(0)
    image = rng.bytes(4096)
    pose = Pose(yaw=0.0, pitch=0.0, roll=0.0)
    serial = iter(range(10**9))

    def kwargs() -> dict[str, Any]:
        # A digest per sample (a person keeps one sample per image); the bytes stay the same 4 KB.
        return {"pose": pose, "image_digest": f"{next(serial):064x}", "image_bytes": image}

    store.set_fingerprint(fingerprint="bench")
    persons = [store.create_person(name=f"p{i}", metadata={"i": i}) for i in range(faces // FACES_PER_PERSON)]
    face_ids = [
        store.add_face(person_id=p.id, embedding=_unit(rng), **kwargs()).id
        for p in persons
        for _ in range(FACES_PER_PERSON)
    ]
    target = persons[len(persons) // 2].id
    extra: list[str] = []

    def add(_: int) -> None:
        extra.append(store.add_face(person_id=target, embedding=_unit(rng), **kwargs()).id)

    def delete(i: int) -> None:
        store.delete_face(person_id=target, face_id=extra[i + 1])

    vectors = {face_id: _unit(rng) for face_id in face_ids}
    rows = [
        ("create_person", _time(lambda i: store.create_person(name=f"n{i}", metadata={}), repeat)),
        ("add_face (4 KB image)", _time(add, repeat)),
        ("get_person", _time(lambda _: store.get_person(person_id=target), repeat)),
        ("get_face", _time(lambda i: store.get_face(face_id=face_ids[i]), repeat)),
        ("list_persons (50)", _time(lambda _: store.list_persons(offset=0, limit=50), repeat)),
        ("update_person", _time(lambda i: store.update_person(person_id=target, name=f"u{i}"), repeat)),
        ("delete_face", _time(delete, repeat)),
        (f"iter_face_batches ({faces})", _time(lambda _: list(store.iter_face_batches()), BULK_REPEAT)),
        (
            f"replace_embeddings ({faces})",
            _time(lambda _: store.replace_embeddings(embeddings=vectors, fingerprint="b2"), BULK_REPEAT),
        ),
    ]
    return rows


@contextmanager
def _postgres(url: str) -> Iterator[GalleryStore]:
    import psycopg
    from psycopg import sql

    from gallery.store.postgres import PostgresStore

    schema = f"bench_{uuid.uuid4().hex[:12]}"
    store = PostgresStore(url, schema=schema)
    try:
        yield store
    finally:
        store.close()
        with psycopg.connect(url, autocommit=True) as conn:
            conn.execute(sql.SQL("DROP SCHEMA {} CASCADE").format(sql.Identifier(schema)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--faces", type=int, default=2000)
    parser.add_argument("--repeat", type=int, default=200)
    parser.add_argument("--postgres", default="postgresql://postgres@127.0.0.1:5432/test")
    args = parser.parse_args()

    results: dict[str, list[tuple[str, tuple[float, float, float]]]] = {}
    with tempfile.TemporaryDirectory() as tmp, SqliteStore(Path(tmp) / "g.db") as sqlite_store:
        results["SQLite"] = bench(sqlite_store, faces=args.faces, repeat=args.repeat)
    try:
        with _postgres(args.postgres) as pg_store:
            results["PostgreSQL"] = bench(pg_store, faces=args.faces, repeat=args.repeat)
    except Exception as exc:  # no server: the SQLite rows still stand
        print(f"(PostgreSQL skipped: {type(exc).__name__}: {str(exc).splitlines()[0]})")

    names = list(results)
    print(f"{args.faces} faces, {args.repeat} calls per row (+1 warm-up), ms per call")
    print("| operation | " + " | ".join(f"{n} mean | {n} median | {n} min" for n in names) + " |")
    print("|---|" + "---:|" * (3 * len(names)))
    for index, (op, _) in enumerate(results[names[0]]):
        cells = [f"{v:.2f}" for n in names for v in results[n][index][1]]
        print(f"| {op} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
