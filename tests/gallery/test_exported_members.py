"""The public surface of ``gallery`` is exactly ``__all__`` (as httpx guards its own)."""

from __future__ import annotations

import gallery
import gallery.store


def test_all_is_what_is_exported() -> None:
    # gallery resolves its names on first use (so a light submodule loads no faiss): resolve them all.
    for name in gallery.__all__:
        getattr(gallery, name)
    for module in (gallery, gallery.store):
        public = {name for name in vars(module) if not name.startswith("_")}
        submodules = {name for name in public if type(getattr(module, name)).__name__ == "module"}
        assert set(module.__all__) == public - submodules - {"annotations"}
