"""Gallery storage backends behind one :class:`GalleryStore` contract (an abstract base), chosen by URL.

Usage::

    store = open_store("sqlite:///.activeface/gallery.db")   # relative path
    store = open_store("sqlite:////var/lib/activeface/g.db")  # absolute path (four slashes)
    store = open_store("memory://")                           # tests: nothing persists
    store = open_store("postgresql://activeface@db/activeface?schema=gallery")  # shared by replicas
"""

from __future__ import annotations

import urllib.parse

from gallery.store.base import GalleryStore
from gallery.store.memory import MemoryStore
from gallery.store.sqlite import SqliteStore

__all__ = ["GalleryStore", "MemoryStore", "SqliteStore", "open_store"]

_SCHEMES = "sqlite:///<path>, postgresql://<host>/<db>[?schema=<name>] or memory://"


def open_store(
    url: str,
    *,
    timeout_s: float | None = None,
    lock_timeout_s: float | None = None,
    idle_in_transaction_s: float | None = None,
) -> GalleryStore:
    """Open the store a URL names; the caller owns it and must ``close()`` it.

    ``timeout_s`` bounds every call: SQLite's wait for another process's write lock; PostgreSQL's
    connect, pool wait and statement time, checked by the server and by the client (a stalled server
    answers nothing). ``lock_timeout_s`` and ``idle_in_transaction_s`` are PostgreSQL's server-side bounds
    (see :mod:`gallery.store.postgres`); other stores ignore them. ``None`` keeps each store's defaults.

    ``sqlite:///`` follows SQLAlchemy's convention: what follows the third slash is the path, so
    ``sqlite:///data/g.db`` is relative to the working directory and ``sqlite:////data/g.db`` absolute.
    ``postgresql://`` (also ``postgres://``, ``postgresql+psycopg://``) is a libpq URL plus an optional
    ``schema`` query parameter; it connects at once (``BackendUnavailable`` if the server is unreachable).
    Raises ``ValueError`` for a URL this build cannot open, naming the schemes it can.
    """
    parts = urllib.parse.urlsplit(url)
    scheme = parts.scheme.lower()
    if scheme == "memory":
        if parts.netloc or parts.path or parts.query:
            raise ValueError(f"memory:// takes no path or options, got {url!r}")
        return MemoryStore()
    if scheme == "sqlite":
        # urlsplit("sqlite:///a/b.db").path == "/a/b.db": drop exactly the slash that ends "sqlite://".
        if parts.netloc or not parts.path.startswith("/") or parts.query or parts.fragment:
            raise ValueError(f"expected sqlite:///<path>, got {url!r}")
        path = urllib.parse.unquote(parts.path[1:])
        if not path:
            raise ValueError(f"sqlite URL has no file path: {url!r}")
        return SqliteStore(path) if timeout_s is None else SqliteStore(path, busy_timeout=timeout_s)
    if scheme in ("postgres", "postgresql") or scheme.startswith("postgresql+"):
        # Imported here: psycopg is an optional dependency (the "scale" extra); the embedded default
        # must import without it. Import gallery.store.postgres directly for PostgresStore itself.
        from gallery.store.postgres import (
            DEFAULT_IDLE_IN_TRANSACTION_S,
            DEFAULT_LOCK_TIMEOUT_S,
            PostgresStore,
        )

        lock = DEFAULT_LOCK_TIMEOUT_S if lock_timeout_s is None else lock_timeout_s
        idle = DEFAULT_IDLE_IN_TRANSACTION_S if idle_in_transaction_s is None else idle_in_transaction_s
        if timeout_s is None:
            return PostgresStore(url, lock_timeout=lock, idle_in_transaction_timeout=idle)
        return PostgresStore(
            url,
            connect_timeout=timeout_s,
            pool_timeout=timeout_s,
            statement_timeout=timeout_s,
            client_timeout=timeout_s + 0.5,
            lock_timeout=lock,
            idle_in_transaction_timeout=idle,
        )
    # Name only the scheme: a URL may carry credentials, and this message ends up in logs.
    raise ValueError(f"unsupported gallery store URL scheme {scheme!r}; expected {_SCHEMES}")
