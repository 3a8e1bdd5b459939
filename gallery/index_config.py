"""Which face index to build (exact or HNSW) and with what parameters: a plain value, no faiss.

Kept apart from :mod:`gallery.index` (the only faiss importer) so that settings can name an index
configuration without loading faiss: ``import service.config`` loads no native search or model runtime.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = ["DEFAULT_APPROXIMATE_FROM", "IndexConfig", "IndexKind"]

IndexKind = Literal["exact", "hnsw"]

#: ``auto`` switches to HNSW at this many faces. Measured (docs/results/gallery_scale.md): exact search
#: at one thread costs ~0.1 ms per 1000 faces, so 50k faces is ~5 ms per query, the point where a robot
#: frame with several faces starts to spend more time in search than in the SFace embedding (~8 ms).
DEFAULT_APPROXIMATE_FROM = 50_000


@dataclass(frozen=True, slots=True)
class IndexConfig:
    """Which index to build, and how.

    * ``kind`` — ``"auto"`` (exact below ``approximate_from`` faces, HNSW from there), or force
      ``"exact"`` / ``"hnsw"`` whatever the size.
    * ``hnsw_m`` — graph neighbours per node (memory: ``8·m`` bytes per face on top of the vector).
    * ``ef_construction`` / ``ef_search`` — candidate list lengths while building / searching: larger is
      slower and finds the true nearest face more often. Chosen on the measurements in
      docs/results/gallery_scale.md.
    * ``build_threads`` — OpenMP threads while building a graph (``0`` = faiss's default, every core).
      Searches keep the process-wide setting of :func:`gallery.index.set_search_threads`.
    """

    kind: Literal["auto", "exact", "hnsw"] = "auto"
    approximate_from: int = DEFAULT_APPROXIMATE_FROM
    hnsw_m: int = 16
    ef_construction: int = 40
    ef_search: int = 64
    build_threads: int = 0

    def __post_init__(self) -> None:
        if self.kind not in ("auto", "exact", "hnsw"):
            raise ValueError(f"index kind must be auto, exact or hnsw, got {self.kind!r}")
        if self.approximate_from < 1 or self.hnsw_m < 2 or self.ef_construction < 1 or self.ef_search < 1:
            raise ValueError("approximate_from, ef_construction and ef_search must be >= 1, hnsw_m >= 2")
        if self.build_threads < 0:
            raise ValueError(f"build_threads must be >= 0, got {self.build_threads}")

    def kind_for(self, faces: int) -> IndexKind:
        """The kind a build of ``faces`` faces uses."""
        if self.kind != "auto":
            return self.kind
        return "hnsw" if faces >= self.approximate_from else "exact"
