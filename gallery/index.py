"""Nearest-neighbour search over every enrolled face. The only module that imports ``faiss``.

Two kinds of index behind one :class:`FaceIndex` surface, chosen by
:class:`~gallery.index_config.IndexConfig`:

* ``exact`` (``IndexFlatL2``): brute force, every answer exact. At one thread it takes 0.3 ms per query
  at 10k faces and about 10 ms at 100k, growing linearly (106 ms at one million).
* ``hnsw`` (``IndexHNSWFlat``): a navigable small-world graph over the same float32 vectors, sub-millisecond
  at a million faces. It can miss the true nearest face; ``docs/results/gallery_scale.md`` measures how
  often (``bench/gallery_scale.py``), and ``auto`` uses it only past
  :data:`~gallery.index_config.DEFAULT_APPROXIMATE_FROM` faces,
  where exact search stops fitting a robot's frame budget.

The kind is chosen when the index is (re)built, from the number of faces loaded; faces added afterwards
go into the same kind until the next rebuild (a restart, a refresh, a follower reload).

Labels: faiss addresses vectors by ``int64`` labels, which here are positions in the current build (the
n-th face added is label n). An HNSW graph cannot drop a node, so a removed face becomes a tombstone: its
label is filtered out of every search by an ``IDSelector`` and its slot is reclaimed at the next rebuild.
Labels are never reused within a build, and a rebuild swaps maps and index together, so a stale label
can never point at a different face.

A built index can be saved and loaded (:meth:`FaceIndex.save`, :meth:`FaceIndex.load`): loading a million
faces from a snapshot takes seconds where building the graph takes minutes.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import faiss
import numpy as np
import numpy.typing as npt

from gallery._checks import unit_rows
from gallery.index_config import IndexConfig, IndexKind
from gallery.models import FaceBatch, FaceSample

__all__ = ["FaceIndex", "Hit", "LoadProgress", "set_search_threads"]

logger = logging.getLogger(__name__)

# search_persons first asks faiss for this many faces per wanted person; it widens the search only for
# queries whose nearest faces are dominated by a few well-enrolled persons.
_PERSON_OVERFETCH = 8
# Exclusion selectors kept per build (each holds its excluded labels and the tombstones).
_EXCLUSIONS_KEPT = 1024
# Faces added to faiss per call while rebuilding from samples: bounds the temporary float32 batch.
_REBUILD_BATCH = 4096
# Snapshot layout version; a snapshot of another version is ignored (and rebuilt).
_SNAPSHOT_FORMAT = 3  # 2: synthetic.npy (labels of synthetic samples); 3: the files' digest in meta.json
# The snapshot's data files, in the order their digest covers them.
_SNAPSHOT_FILES = ("index.faiss", "faces.npy", "persons.npy", "synthetic.npy")

#: Called while a build loads faces: ``(faces loaded so far, faces expected)``.
LoadProgress = Callable[[int, int], None]


@dataclass(frozen=True, slots=True)
class Hit:
    """One search result: a face, its person, and the Euclidean distance between the unit vectors.

    ``synthetic``: the face is a rendered view (:attr:`gallery.models.FaceSample.synthetic`)."""

    face_id: str
    person_id: str
    distance: float
    synthetic: bool = False


@dataclass(slots=True)
class _State:
    """Everything a rebuild replaces at once: the faiss index and the label maps that describe it.

    ``face_of[label]`` / ``person_of[label]`` describe label ``label``; ``face_of`` holds ``None`` for a
    removed face (an HNSW tombstone, or a gap left in the exact index). Lists, not a dict of tuples: at a
    million faces the per-entry objects of a dict cost more memory than the vectors.
    """

    kind: IndexKind
    index: Any  # faiss.IndexIDMap2 over IndexFlatL2, or IndexHNSWFlat (faiss ships no type stubs)
    label_of: dict[str, int] = field(default_factory=dict)
    face_of: list[str | None] = field(default_factory=list)
    person_of: list[str] = field(default_factory=list)
    # HNSW only: removed labels, and the search parameters that filter them (rebuilt when they change).
    tombstones: set[int] = field(default_factory=set)
    params: Any = None
    # Keeps the selector objects alive as long as ``params`` refers to them (faiss holds raw pointers).
    selectors: tuple[Any, ...] = ()
    # Person id strings, one object per person: a million faces of 200k persons hold 200k strings.
    persons: dict[str, str] = field(default_factory=dict)
    # HNSW only: each person's live labels, so a search for the next person can exclude the ones found.
    labels_of_person: dict[str, list[int]] = field(default_factory=dict)
    # HNSW only: the faiss selector and parameters that exclude a set of persons (and the tombstones),
    # by (persons, their label count, tombstone count). Within a build labels are only appended and
    # tombstones only added, so the counts change whenever the excluded set does.
    exclusions: dict[tuple[tuple[str, ...], int, int], tuple[Any, ...]] = field(default_factory=dict)
    # Live faces of each person with any, kept with every add and remove: the open-set posterior reads it
    # on every search, and a recount after each change would cost a pass over a million labels.
    face_counts: dict[str, int] = field(default_factory=dict)
    # Labels of synthetic samples (rendered views): few next to the faces, so a set, not a per-face flag.
    synthetic: set[int] = field(default_factory=set)


def set_search_threads(threads: int) -> None:
    """Set faiss's OpenMP threads (process-wide; called once from the app's lifespan).

    A flat search over a gallery of thousands of faces takes microseconds, while waking an OpenMP team
    costs about 1 ms per search on this hardware; the API already runs requests in parallel, so one
    thread per search is fastest. ``threads <= 0`` leaves faiss's default.
    """
    if threads > 0:
        faiss.omp_set_num_threads(threads)


class FaceIndex:
    """In-memory L2 index of unit embeddings, keyed by face id; exact or HNSW (see the module doc).

    Usage::

        index = FaceIndex(dim=128, config=IndexConfig(kind="auto"))
        index.rebuild_batches(batches=store.iter_face_batches(), total=store.count_faces())
        index.add(faces=[sample])
        hits = index.search(queries=probes, k=5)            # per probe row: the 5 nearest faces
        people = index.search_persons(queries=probes, k=2)  # per probe row: best face of 2 nearest persons
        index.remove(face_ids=[sample.id])                  # gone from the next search
        index.save(path)                                    # FaceIndex.load(path, ...) at the next start

    Vectors (added and queried) are scaled to unit length here, so every distance is in ``[0, 2]`` and
    compares with SFace's L2 threshold. One re-entrant lock guards all state: faiss allows concurrent
    searches but not a search during ``add``/``remove``; a search takes well under a millisecond with
    either kind at the sizes each is chosen for, so a single lock costs little and cannot be got wrong.
    """

    def __init__(self, *, dim: int = 128, config: IndexConfig | None = None) -> None:
        if dim <= 0:
            raise ValueError(f"dim must be positive, got {dim}")
        self._dim = dim
        self._config = config or IndexConfig()
        self._lock = threading.RLock()
        self._state = self._empty_state(self._config.kind_for(0))
        # Bumped by every change; save() records it so a caller can tell whether a snapshot is stale.
        self._version = 0
        self._cohort: tuple[int, int, int, npt.NDArray[np.float32], list[str]] = (
            -1,
            -1,
            0,
            np.zeros((0, dim), np.float32),
            [],
        )

    @property
    def dim(self) -> int:
        return self._dim

    @property
    def config(self) -> IndexConfig:
        return self._config

    @property
    def kind(self) -> IndexKind:
        """The kind of the current build."""
        with self._lock:
            return self._state.kind

    @property
    def version(self) -> int:
        """Changes applied since this object was made (any add, remove or rebuild)."""
        with self._lock:
            return self._version

    def __len__(self) -> int:
        with self._lock:
            return len(self._state.label_of)

    def cohort_sample(self, size: int) -> tuple[npt.NDArray[np.float32], list[str]]:
        """Up to ``size`` indexed faces drawn at random (vectors and their persons): the deployment's
        own impostors, against which the open-set model normalises every face's similarities. Drawn
        once per change, reproducibly (the same gallery built the same way gives the same sample)."""
        with self._lock:
            state, version = self._state, self._version
            if self._cohort[:3] != (id(state), version, size):
                labels = list(state.label_of.values())
                if len(labels) > size:
                    rng = np.random.default_rng(len(labels))
                    labels = [labels[i] for i in sorted(rng.choice(len(labels), size=size, replace=False))]
                vectors = (
                    np.stack(
                        [np.asarray(state.index.reconstruct(int(label)), np.float32) for label in labels]
                    )
                    if labels
                    else np.zeros((0, self._dim), np.float32)
                )
                self._cohort = (
                    id(state),
                    version,
                    size,
                    vectors,
                    [state.person_of[label] for label in labels],
                )
            return self._cohort[3], self._cohort[4]

    def person_count(self) -> int:
        """Persons with any indexed face: how many a stranger could be mistaken for."""
        with self._lock:
            return len(self._state.face_counts)

    def face_counts(self, person_ids: Sequence[str]) -> list[int]:
        """Indexed faces of each of ``person_ids`` (0 for a person with none): how many chances each had
        to match, which the open-set posterior weighs. Kept with every change, not counted per call."""
        with self._lock:
            counts = self._state.face_counts
            return [counts.get(person_id, 0) for person_id in person_ids]

    def __contains__(self, face_id: object) -> bool:
        with self._lock:
            return face_id in self._state.label_of

    def __repr__(self) -> str:
        return f"FaceIndex(dim={self._dim}, kind={self.kind}, faces={len(self)})"

    def face_ids(self) -> set[str]:
        """Every indexed face id (a copy)."""
        with self._lock:
            return set(self._state.label_of)

    def add(self, *, faces: Iterable[FaceSample]) -> None:
        """Add samples; all or nothing. ``ValueError`` for a face id already indexed or a bad vector."""
        batch = list(faces)
        if not batch:
            return
        vectors = unit_rows(np.stack([f.embedding for f in batch]), dim=self._dim)
        with self._lock:
            self._insert(
                self._state,
                [f.id for f in batch],
                [f.person_id for f in batch],
                vectors,
                [f.synthetic for f in batch],
            )
            self._version += 1

    def remove(self, *, face_ids: Iterable[str]) -> int:
        """Remove faces by id, effective for every search that starts after this returns.

        Unknown ids are ignored (a face deleted twice is still deleted). Returns how many were removed.
        """
        with self._lock:
            state = self._state
            labels = [state.label_of[f] for f in dict.fromkeys(face_ids) if f in state.label_of]
            if not labels:
                return 0
            if state.kind == "exact":
                removed = int(state.index.remove_ids(np.asarray(labels, dtype=np.int64)))
                if removed != len(labels):  # the maps and faiss disagreeing would be a bug, not bad input
                    raise RuntimeError(f"faiss removed {removed} of {len(labels)} faces; index inconsistent")
            else:
                state.tombstones.update(labels)
                state.exclusions.clear()  # they list the tombstones too
                _refresh_filter(state, self._config)
            for label in labels:
                face_id = state.face_of[label]
                assert face_id is not None
                state.face_of[label] = None
                state.synthetic.discard(label)
                del state.label_of[face_id]
                person_id = state.person_of[label]
                if state.face_counts[person_id] == 1:
                    del state.face_counts[person_id]
                else:
                    state.face_counts[person_id] -= 1
                if state.kind == "hnsw":
                    owned = state.labels_of_person[state.person_of[label]]
                    owned.remove(label)
                    if not owned:
                        del state.labels_of_person[state.person_of[label]]
            self._version += 1
            return len(labels)

    def rebuild(self, *, faces: Iterable[FaceSample], total: int | None = None) -> None:
        """Replace the whole content with ``faces`` (see :meth:`rebuild_batches`)."""

        def batches() -> Iterator[FaceBatch]:
            for chunk in _chunks(faces, _REBUILD_BATCH):
                yield FaceBatch(
                    face_ids=[f.id for f in chunk],
                    person_ids=[f.person_id for f in chunk],
                    vectors=np.stack([f.embedding for f in chunk]),
                    synthetic=[f.synthetic for f in chunk],
                )

        self.rebuild_batches(batches=batches(), total=total)

    def rebuild_batches(
        self, *, batches: Iterable[FaceBatch], total: int | None = None, progress: LoadProgress | None = None
    ) -> None:
        """Replace the whole content with the faces in ``batches`` (the stores' bulk read).

        ``total`` — how many faces to expect — chooses the kind (:meth:`IndexConfig.kind_for`); without it
        the batches are read first and the kind follows their count. ``progress`` is called after each
        batch. The new index is built aside and swapped in, so searches keep answering from the old
        content while a large gallery loads; if ``batches`` raises, the old content stays. An
        ``add``/``remove`` made while a rebuild runs is lost at the swap, so callers serialise writes with
        rebuilds (``Gallery`` does).
        """
        started = time.perf_counter()
        if total is None:
            listed = list(batches)
            total = sum(len(b.face_ids) for b in listed)
            batches = listed
        kind = self._config.kind_for(total)
        state = self._empty_state(kind)
        loaded = 0
        with _build_threads(self._config.build_threads if kind == "hnsw" else None):
            for batch in batches:
                if not batch.face_ids:
                    continue
                vectors = unit_rows(batch.vectors, dim=self._dim)
                # ``state`` is private until the swap, so the slow part runs without the lock.
                self._insert(
                    state, list(batch.face_ids), list(batch.person_ids), vectors, list(batch.synthetic)
                )
                loaded += len(batch.face_ids)
                if progress is not None:
                    progress(loaded, max(total, loaded))
        with self._lock:
            self._state = state
            self._version += 1
        logger.info("index built: %d faces, %s, in %.1f s", loaded, kind, time.perf_counter() - started)

    def search(self, *, queries: npt.ArrayLike, k: int = 1) -> list[list[Hit]]:
        """The ``k`` nearest faces to each query row (``(n, dim)``), nearest first.

        Fewer than ``k`` when the index holds fewer faces; ``[]`` per query when it is empty.
        """
        _check_k(k)
        q = unit_rows(queries, dim=self._dim, what="queries")
        with self._lock:
            state = self._state
            total = len(state.label_of)
            if total == 0 or len(q) == 0:
                return [[] for _ in range(len(q))]
            distances, labels = self._faiss_search(state, q, min(k, total))
            return [list(_hits(state, d, ls)) for d, ls in zip(distances, labels, strict=True)]

    def search_persons(self, *, queries: npt.ArrayLike, k: int = 1) -> list[list[Hit]]:
        """For each query row, the best (nearest) face of each of the ``k`` nearest *distinct* persons.

        This is what a recogniser needs for a confidence margin: the gap between the best and second-best
        *person*, which plain :meth:`search` hides when one person has many samples near the query.
        faiss is asked for more faces until ``k`` persons are found or every face was considered (exact
        with the exact kind; with HNSW each round is an approximate search of that many faces).
        """
        _check_k(k)
        q = unit_rows(queries, dim=self._dim, what="queries")
        results: list[list[Hit]] = [[] for _ in range(len(q))]
        with self._lock:
            state = self._state
            total = len(state.label_of)
            if total == 0 or len(q) == 0:
                return results
            pending = np.arange(len(q))
            fetch = k * _PERSON_OVERFETCH
            if state.kind == "hnsw":
                # A graph search walks ef_search candidates whatever k is: returning all of them is free.
                fetch = max(fetch, self._config.ef_search)
            fetch = min(total, fetch)
            while len(pending):
                distances, labels = self._faiss_search(state, q[pending], fetch)
                short = []
                for row, query in enumerate(pending):
                    best: dict[str, Hit] = {}
                    _best_per_person(state, distances[row], labels[row], best, k)
                    results[query] = list(best.values())
                    if len(best) < k and fetch < total:
                        if state.kind == "hnsw":
                            results[query] = self._more_persons(state, q[query], best, k)
                        else:
                            short.append(query)
                pending = np.asarray(short, dtype=np.int64)
                fetch = min(total, fetch * 4)
        return results

    def _more_persons(
        self, state: _State, query: npt.NDArray[np.float32], best: dict[str, Hit], k: int
    ) -> list[Hit]:
        """HNSW: find the persons still missing by searching again *without* the persons found so far.

        Widening the search instead (as for the exact kind) costs a graph search of hundreds of faces when
        one person has many samples near the query; excluding that person's faces keeps each round as
        cheap as the first. Lock held.
        """
        while len(best) < k:
            excluded = [label for person in best for label in state.labels_of_person.get(person, ())]
            if len(excluded) >= len(state.label_of):
                break
            key = (tuple(best), len(excluded), len(state.tombstones))
            cached = state.exclusions.get(key)
            if cached is None:
                # Building the selector (a hash set of the labels) and the parameters through SWIG cost
                # ~0.1 ms per search; the same persons are excluded again and again (a robot's session
                # asks about the same face every frame), so they are kept.
                skip = faiss.IDSelectorBatch(np.asarray(excluded + list(state.tombstones), dtype=np.int64))
                keep = faiss.IDSelectorNot(skip)
                params = faiss.SearchParametersHNSW()
                # The excluded faces are the ones nearest the query and still fill the candidate list while
                # the graph is walked: widen it by as many, up to double (a graph search's cost grows faster
                # than its list: 0.13 ms at 64, 0.75 ms at 181, 10 ms at 400 on a million faces).
                params.efSearch = self._config.ef_search + min(len(excluded), self._config.ef_search)
                params.sel = keep
                if len(state.exclusions) >= _EXCLUSIONS_KEPT:
                    state.exclusions.clear()
                cached = state.exclusions[key] = (params, keep, skip)  # faiss holds raw pointers
            params = cached[0]
            fetch = (k - len(best)) * _PERSON_OVERFETCH
            distances, labels = state.index.search(query[None, :], fetch, params=params)
            found = len(best)
            _best_per_person(state, distances[0], labels[0], best, k)
            if len(best) == found:  # the graph offers no other person: as many as exist, or reachable
                break
        return sorted(best.values(), key=lambda h: h.distance)

    # --- snapshots ----------------------------------------------------------------------------------------
    def save(self, path: Path, *, fingerprint: str) -> None:
        """Write the current build to the folder ``path`` (replaced atomically), tagged with ``fingerprint``.

        Holds the lock while faiss writes (about a second per million faces): searches wait meanwhile,
        so call it at startup or shutdown, not per request.
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        work = Path(tempfile.mkdtemp(prefix=path.name + ".", dir=path.parent))
        try:
            with self._lock:
                state = self._state
                faiss.write_index(state.index, str(work / "index.faiss"))
                np.save(work / "faces.npy", np.asarray([f or "" for f in state.face_of], dtype=np.str_))
                np.save(work / "persons.npy", np.asarray(state.person_of, dtype=np.str_))
                np.save(work / "synthetic.npy", np.asarray(sorted(state.synthetic), dtype=np.int64))
                meta: dict[str, Any] = {
                    "format": _SNAPSHOT_FORMAT,
                    "kind": state.kind,
                    "dim": self._dim,
                    "fingerprint": fingerprint,
                    "faces": len(state.label_of),
                    "config": asdict(self._config),
                }
            # Written with the files, checked before any is used: a file replaced or edited on its own
            # (another snapshot's index, a truncated vector set, swapped ids) is detected at load.
            meta["digest"] = _digest(work)
            (work / "meta.json").write_text(json.dumps(meta), encoding="utf-8")
            old = path.with_name(path.name + ".old")
            shutil.rmtree(old, ignore_errors=True)
            if path.exists():
                os.replace(path, old)
            os.replace(work, path)
            shutil.rmtree(old, ignore_errors=True)
        except BaseException:
            shutil.rmtree(work, ignore_errors=True)
            raise

    @classmethod
    def load(
        cls, path: Path, *, dim: int, fingerprint: str, config: IndexConfig | None = None
    ) -> FaceIndex | None:
        """The index saved at ``path``, or ``None`` (logged, naming the bad file) if absent, unreadable,
        inconsistent, or made for another embedder, dimension or index configuration.

        Nothing in the folder is trusted: the files must match the digest written with them, and the
        faiss index, face ids, person ids and synthetic labels must agree in kind, dimension and count,
        so a damaged or edited snapshot costs a rebuild, never a crash or a silent wrong answer. The
        caller then reconciles the faces and their persons with the store (:meth:`misattributed`).
        """
        config = config or IndexConfig()
        path = Path(path)
        meta_path = path / "meta.json"
        if not meta_path.is_file():
            return None
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
            if not isinstance(meta, dict):
                raise _BadSnapshot(meta_path, f"holds a JSON {type(meta).__name__}, not an object")
            expected = {"format": _SNAPSHOT_FORMAT, "dim": dim, "fingerprint": fingerprint}
            stale = [key for key, value in expected.items() if meta.get(key) != value]
            saved = meta.get("config")
            saved_config = IndexConfig(**saved) if isinstance(saved, dict) else None
            if (
                saved_config is None
                or saved_config.kind != config.kind
                or (
                    meta.get("kind") == "hnsw"
                    and (saved_config.hnsw_m, saved_config.ef_construction)
                    != (config.hnsw_m, config.ef_construction)
                )
            ):
                stale.append("config")
            if stale:
                logger.info("index snapshot %s ignored: its %s differ from this run's", path, stale)
                return None
            state = _read_snapshot(path, meta, dim=dim)
        except (OSError, ValueError, KeyError, TypeError, RuntimeError) as exc:
            # faiss raises RuntimeError for a truncated file. A bad snapshot only costs a rebuild.
            logger.warning("index snapshot %s unusable (%s); rebuilding", path, exc)
            return None
        _refresh_filter(state, config)
        index = cls(dim=dim, config=config)
        index._state = state
        return index

    def misattributed(self, owners: Mapping[str, str]) -> int:
        """How many indexed faces that ``owners`` (face id -> person id, the store's) also lists are
        indexed under another person: a loaded snapshot must name no face's owner wrongly."""
        with self._lock:
            state = self._state
            return sum(
                1
                for face_id, label in state.label_of.items()
                if face_id in owners and owners[face_id] != state.person_of[label]
            )

    # --- internals ----------------------------------------------------------------------------------------
    def _empty_state(self, kind: IndexKind) -> _State:
        if kind == "exact":
            # IndexFlatL2: exact search. IndexIDMap2 adds our labels and supports remove_ids.
            return _State(kind=kind, index=faiss.IndexIDMap2(faiss.IndexFlatL2(self._dim)))
        graph = faiss.IndexHNSWFlat(self._dim, self._config.hnsw_m)
        graph.hnsw.efConstruction = self._config.ef_construction
        state = _State(kind=kind, index=graph)
        _refresh_filter(state, self._config)
        return state

    def _insert(
        self,
        state: _State,
        face_ids: list[str],
        person_ids: list[str],
        vectors: npt.NDArray[np.float32],
        synthetic: list[bool],
    ) -> None:
        """Add to ``state`` after checking every id, so a rejected batch changes nothing.
        ``synthetic`` flags each face (empty: all real)."""
        if len(set(face_ids)) != len(face_ids):
            raise ValueError("duplicate face ids in one batch")
        taken = [face_id for face_id in face_ids if face_id in state.label_of]
        if taken:
            raise ValueError(f"faces already indexed: {taken[:5]}")
        first = len(state.face_of)
        if state.kind == "exact":
            state.index.add_with_ids(vectors, np.arange(first, first + len(face_ids), dtype=np.int64))
        else:
            state.index.add(vectors)  # HNSW labels are insertion positions, which is what ours are
        for offset, (face_id, person_id) in enumerate(zip(face_ids, person_ids, strict=True)):
            state.label_of[face_id] = first + offset
            state.face_of.append(face_id)
            state.person_of.append(state.persons.setdefault(person_id, person_id))
            state.face_counts[state.person_of[-1]] = state.face_counts.get(state.person_of[-1], 0) + 1
            if state.kind == "hnsw":
                state.labels_of_person.setdefault(state.person_of[-1], []).append(first + offset)
        state.synthetic.update(first + i for i, flag in enumerate(synthetic) if flag)

    def _faiss_search(
        self, state: _State, q: npt.NDArray[np.float32], k: int
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int64]]:
        if state.kind == "exact":
            distances, labels = state.index.search(q, k)
        else:
            state.params.efSearch = max(self._config.ef_search, k)
            distances, labels = state.index.search(q, k, params=state.params)
        return distances, labels


class _BadSnapshot(ValueError):
    """A snapshot file that cannot be what :meth:`FaceIndex.save` wrote; the message names the file."""

    def __init__(self, file: Path, problem: str) -> None:
        super().__init__(f"{file} {problem}")


def _digest(folder: Path) -> str:
    """SHA-256 over the snapshot's data files (about a second per GB, next to seconds of loading)."""
    digest = hashlib.sha256()
    for name in _SNAPSHOT_FILES:
        with open(folder / name, "rb") as file:
            digest.update(hashlib.file_digest(file, "sha256").digest())
    return digest.hexdigest()


def _vector_of(file: Path, kinds: str, what: str) -> npt.NDArray[Any]:
    """The 1-d array saved in ``file`` whose dtype kind is one of ``kinds`` (any, when empty)."""
    array = np.load(file)  # allow_pickle stays False: a pickled array is refused (ValueError)
    if not isinstance(array, np.ndarray) or array.ndim != 1 or (array.dtype.kind not in kinds and len(array)):
        shape = getattr(array, "shape", None)
        raise _BadSnapshot(file, f"holds {type(array).__name__} {shape}, not a list of {what}")
    return array


def _read_snapshot(path: Path, meta: dict[str, Any], *, dim: int) -> _State:
    """The state saved in ``path`` (described by ``meta``, already checked for format and fingerprint),
    after checking that its files are the ones written together and agree with each other."""
    meta_path = path / "meta.json"
    kind = meta.get("kind")
    if kind not in ("exact", "hnsw"):
        raise _BadSnapshot(meta_path, f"names index kind {kind!r}")
    if meta.get("digest") != _digest(path):
        raise _BadSnapshot(path, f"files {list(_SNAPSHOT_FILES)} do not match the digest in meta.json")
    index_path = path / "index.faiss"
    raw: Any = faiss.read_index(str(index_path))
    wanted: Any = faiss.IndexIDMap2 if kind == "exact" else faiss.IndexHNSWFlat
    if not isinstance(raw, wanted):
        raise _BadSnapshot(index_path, f"holds a {type(raw).__name__}, not a {kind} index")
    if raw.d != dim:
        raise _BadSnapshot(index_path, f"holds {raw.d}-d vectors, not {dim}-d")
    faces = [str(f) for f in _vector_of(path / "faces.npy", "U", "face ids").tolist()]
    person_of = [str(p) for p in _vector_of(path / "persons.npy", "U", "person ids").tolist()]
    if len(person_of) != len(faces):
        raise _BadSnapshot(path / "persons.npy", f"lists {len(person_of)} persons for {len(faces)} faces")
    live = [label for label, face_id in enumerate(faces) if face_id]
    if len({faces[label] for label in live}) != len(live):
        raise _BadSnapshot(path / "faces.npy", "lists a face id twice")
    if meta.get("faces") != len(live):
        raise _BadSnapshot(meta_path, f"counts {meta.get('faces')!r} faces; faces.npy lists {len(live)}")
    # Every label must have its vector: an exact index holds the live ones (removed ones are gone from
    # faiss), a graph holds every label ever added (removed ones are tombstones).
    if kind == "exact":
        stored = faiss.vector_to_array(raw.id_map).tolist()
        if sorted(stored) != live:
            raise _BadSnapshot(index_path, f"holds {raw.ntotal} vectors for the {len(live)} faces listed")
    elif raw.ntotal != len(faces):
        raise _BadSnapshot(index_path, f"holds {raw.ntotal} vectors for the {len(faces)} labels listed")
    synthetic_path = path / "synthetic.npy"
    flagged = set(_vector_of(synthetic_path, "iu", "face labels").astype(np.int64).tolist())
    if not flagged <= set(live):
        raise _BadSnapshot(synthetic_path, "flags labels that are not live faces")

    state = _State(kind=kind, index=raw)
    for label, person_id in enumerate(person_of):
        # One string per person, not per face: a million faces of 200k persons hold 200k strings.
        person_of[label] = state.persons.setdefault(person_id, person_id)
    state.person_of = person_of
    for label, face_id in enumerate(faces):
        if face_id:
            state.face_of.append(face_id)
            state.label_of[face_id] = label
            state.face_counts[person_of[label]] = state.face_counts.get(person_of[label], 0) + 1
            if kind == "hnsw":
                state.labels_of_person.setdefault(person_of[label], []).append(label)
        else:
            state.face_of.append(None)
            if kind == "hnsw":
                state.tombstones.add(label)
    state.synthetic = flagged
    return state


def _refresh_filter(state: _State, config: IndexConfig) -> None:
    """(Re)make the HNSW search parameters, filtering the current tombstones."""
    params = faiss.SearchParametersHNSW()
    params.efSearch = config.ef_search
    if state.tombstones:
        removed = faiss.IDSelectorBatch(np.fromiter(state.tombstones, dtype=np.int64))
        keep = faiss.IDSelectorNot(removed)
        params.sel = keep
        state.selectors = (removed, keep)
    else:
        state.selectors = ()
    state.params = params


def _best_per_person(
    state: _State, distances: npt.NDArray[Any], labels: npt.NDArray[Any], best: dict[str, Hit], k: int
) -> None:
    """Add to ``best`` the first (nearest: faiss answers in ascending order) face of each person not in it
    yet, until it holds ``k`` persons.

    The same as taking :func:`_hits` in order, but a :class:`Hit` is made only for the faces kept: with
    HNSW the search returns ``ef_search`` faces, often all of one well-enrolled person, and building a
    Hit for each was 0.3-0.5 ms of a 1 ms search (profile in docs/results/performance.md).
    """
    face_of, person_of = state.face_of, state.person_of
    for squared, label in zip(distances.tolist(), labels.tolist(), strict=True):
        if label < 0:  # faiss pads with -1 when it has fewer than k results
            continue
        person = person_of[label]
        if person in best:
            continue
        face_id = face_of[label]
        if face_id is None:  # removed (never returned by faiss; kept as a guard)
            continue
        best[person] = Hit(
            face_id=face_id,
            person_id=person,
            distance=math.sqrt(max(squared, 0.0)),
            synthetic=label in state.synthetic,
        )
        if len(best) == k:
            return


def _hits(state: _State, distances: npt.NDArray[Any], labels: npt.NDArray[Any]) -> Iterator[Hit]:
    # faiss reports SQUARED L2, and rounding can make it slightly negative for identical vectors.
    for squared, label in zip(distances.tolist(), labels.tolist(), strict=True):
        if label < 0:  # faiss pads with -1 when it has fewer than k results
            continue
        face_id = state.face_of[label]
        if face_id is None:  # removed (never returned by faiss; kept as a guard)
            continue
        yield Hit(
            face_id=face_id,
            person_id=state.person_of[label],
            distance=float(np.sqrt(max(squared, 0.0))),
            synthetic=label in state.synthetic,
        )


@contextmanager
def _build_threads(threads: int | None) -> Iterator[None]:
    """Build a graph with ``threads`` OpenMP threads (``0`` = every core), then restore the search
    setting; ``None`` changes nothing (an exact build is a copy, threads do not help it)."""
    if threads is None:
        yield
        return
    before = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(threads or os.cpu_count() or 1)
    try:
        yield
    finally:
        faiss.omp_set_num_threads(before)


def _check_k(k: int) -> None:
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")


def _chunks(items: Iterable[FaceSample], size: int) -> Iterator[list[FaceSample]]:
    chunk: list[FaceSample] = []
    for item in items:
        chunk.append(item)
        if len(chunk) == size:
            yield chunk
            chunk = []
    if chunk:
        yield chunk
