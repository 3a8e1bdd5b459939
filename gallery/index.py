"""Exact nearest-neighbour search over every enrolled face. The only module that imports ``faiss``.

Exact, not approximate: a gallery of a few thousand to a few hundred thousand 128-d vectors is searched
brute force in milliseconds, and an approximate index would trade recall — a missed enrolled person is a
wrong answer to a robot — for speed we do not need. Keeping faiss behind this module means swapping it
(or adding an IVF index for very large galleries) touches nothing else.

faiss addresses vectors by ``int64`` labels, so the index keeps its own map between labels and the
gallery's string face ids. Labels come from a counter and are never reused, so a stale label can never
point at a different face.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import faiss
import numpy as np
import numpy.typing as npt

from gallery._checks import unit_rows
from gallery.models import FaceSample

__all__ = ["FaceIndex", "Hit", "set_search_threads"]

# search_persons first asks faiss for this many faces per wanted person; it widens the search only for
# queries whose nearest faces are dominated by a few well-enrolled persons.
_PERSON_OVERFETCH = 8
# Faces added to faiss per call while rebuilding: bounds the temporary float32 batch (~2 MB at 128-d).
_REBUILD_BATCH = 4096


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
    """Everything a rebuild replaces at once: the faiss index and the label maps that describe it."""

    index: Any  # faiss.IndexIDMap2 (faiss ships no type stubs)
    label_of: dict[str, int]
    entry_of: dict[int, tuple[str, str, bool]]  # label -> (face_id, person_id, synthetic)


def set_search_threads(threads: int) -> None:
    """Set faiss's OpenMP threads (process-wide; called once from the app's lifespan).

    A flat search over a gallery of thousands of faces takes microseconds, while waking an OpenMP team
    costs about 1 ms per search on this hardware; the API already runs requests in parallel, so one
    thread per search is fastest. ``threads <= 0`` leaves faiss's default.
    """
    if threads > 0:
        faiss.omp_set_num_threads(threads)


class FaceIndex:
    """In-memory exact L2 index of unit embeddings, keyed by face id. Thread-safe.

    Usage::

        index = FaceIndex(dim=128)
        index.rebuild(faces=store.iter_all_faces())
        index.add(faces=[sample])
        hits = index.search(queries=probes, k=5)            # per probe row: the 5 nearest faces
        people = index.search_persons(queries=probes, k=2)  # per probe row: best face of 2 nearest persons
        index.remove(face_ids=[sample.id])                  # gone from the next search

    Vectors (added and queried) are scaled to unit length here, so every distance is in ``[0, 2]`` and
    compares with SFace's L2 threshold. One re-entrant lock guards all state: faiss allows concurrent
    searches but not a search during ``add``/``remove``, and searches of a flat index take microseconds
    per face, so a single lock costs little and cannot be got wrong.
    """

    def __init__(self, *, dim: int = 128) -> None:
        if dim <= 0:
            raise ValueError(f"dim must be positive, got {dim}")
        self._dim = dim
        self._lock = threading.RLock()
        self._state = self._empty_state()
        self._next_label = 0

    @property
    def dim(self) -> int:
        return self._dim

    def __len__(self) -> int:
        with self._lock:
            return len(self._state.label_of)

    def __contains__(self, face_id: object) -> bool:
        with self._lock:
            return face_id in self._state.label_of

    def __repr__(self) -> str:
        return f"FaceIndex(dim={self._dim}, faces={len(self)})"

    def add(self, *, faces: Iterable[FaceSample]) -> None:
        """Add samples; all or nothing. ``ValueError`` for a face id already indexed or a bad vector."""
        batch = list(faces)
        if not batch:
            return
        vectors = unit_rows(np.stack([f.embedding for f in batch]), dim=self._dim)
        with self._lock:
            self._insert(self._state, batch, vectors)

    def remove(self, *, face_ids: Iterable[str]) -> int:
        """Remove faces by id, effective for every search that starts after this returns.

        Unknown ids are ignored (a face deleted twice is still deleted). Returns how many were removed.
        """
        with self._lock:
            state = self._state
            labels = [state.label_of[f] for f in dict.fromkeys(face_ids) if f in state.label_of]
            if not labels:
                return 0
            removed = int(state.index.remove_ids(np.asarray(labels, dtype=np.int64)))
            for label in labels:
                face_id, _, _ = state.entry_of.pop(label)
                del state.label_of[face_id]
            if removed != len(labels):  # the maps and faiss disagreeing would be a bug here, not bad input
                raise RuntimeError(f"faiss removed {removed} of {len(labels)} faces; index is inconsistent")
            return removed

    def rebuild(self, *, faces: Iterable[FaceSample]) -> None:
        """Replace the whole content with ``faces``.

        The new index is built aside and swapped in, so searches keep answering from the old content while
        a large gallery loads; if ``faces`` raises, the old content stays. An ``add``/``remove`` made while
        a rebuild runs is lost at the swap, so callers serialise writes with rebuilds (``Gallery`` does).
        """
        with self._lock:
            # Labels keep counting across rebuilds: an id from before the swap never aliases a new face.
            state = self._empty_state()
        for chunk in _chunks(faces, _REBUILD_BATCH):
            vectors = unit_rows(np.stack([f.embedding for f in chunk]), dim=self._dim)
            with self._lock:
                self._insert(state, chunk, vectors)
        with self._lock:
            self._state = state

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
            distances, labels = state.index.search(q, min(k, total))
            return [list(self._hits(state, d, ls)) for d, ls in zip(distances, labels, strict=True)]

    def search_persons(self, *, queries: npt.ArrayLike, k: int = 1) -> list[list[Hit]]:
        """For each query row, the best (nearest) face of each of the ``k`` nearest *distinct* persons.

        This is what a recogniser needs for a confidence margin: the gap between the best and second-best
        *person*, which plain :meth:`search` hides when one person has many samples near the query.
        Exact: faiss is asked for more faces until ``k`` persons are found or every face was considered.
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
            fetch = min(total, k * _PERSON_OVERFETCH)
            while len(pending):
                distances, labels = state.index.search(q[pending], fetch)
                short = []
                for row, query in enumerate(pending):
                    best: dict[str, Hit] = {}
                    # faiss returns ascending distances, so the first hit per person is its best one.
                    for hit in self._hits(state, distances[row], labels[row]):
                        best.setdefault(hit.person_id, hit)
                        if len(best) == k:
                            break
                    results[query] = list(best.values())
                    if len(best) < k and fetch < total:
                        short.append(query)
                pending = np.asarray(short, dtype=np.int64)
                fetch = min(total, fetch * 4)
        return results

    # --- internals ----------------------------------------------------------------------------------------
    def _empty_state(self) -> _State:
        # IndexFlatL2: exact search. IndexIDMap2 adds our labels and supports remove_ids.
        return _State(index=faiss.IndexIDMap2(faiss.IndexFlatL2(self._dim)), label_of={}, entry_of={})

    def _insert(self, state: _State, faces: list[FaceSample], vectors: npt.NDArray[np.float32]) -> None:
        """Add to ``state`` after checking every id, so a rejected batch changes nothing. Lock held."""
        ids = [f.id for f in faces]
        if len(set(ids)) != len(ids):
            raise ValueError("duplicate face ids in one batch")
        taken = [face_id for face_id in ids if face_id in state.label_of]
        if taken:
            raise ValueError(f"faces already indexed: {taken[:5]}")
        labels = np.arange(self._next_label, self._next_label + len(faces), dtype=np.int64)
        self._next_label += len(faces)
        state.index.add_with_ids(vectors, labels)
        for label, face in zip(labels.tolist(), faces, strict=True):
            state.label_of[face.id] = label
            state.entry_of[label] = (face.id, face.person_id, face.synthetic)

    @staticmethod
    def _hits(state: _State, distances: npt.NDArray[Any], labels: npt.NDArray[Any]) -> Iterator[Hit]:
        # faiss reports SQUARED L2, and rounding can make it slightly negative for identical vectors.
        for squared, label in zip(distances.tolist(), labels.tolist(), strict=True):
            if label < 0:  # faiss pads with -1 when it has fewer than k results
                continue
            face_id, person_id, synthetic = state.entry_of[label]
            yield Hit(
                face_id=face_id,
                person_id=person_id,
                distance=float(np.sqrt(max(squared, 0.0))),
                synthetic=synthetic,
            )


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
