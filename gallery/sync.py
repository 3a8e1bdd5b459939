"""Keep a replica's in-memory index in step with the shared PostgreSQL store's change sequence.

Each replica searches its own in-memory :class:`~gallery.index.FaceIndex`, so a face enrolled through
replica A must reach replica B's index. :class:`GallerySync` does that on a thread of its own, with a
connection of its own (:meth:`PostgresStore.open_change_feed`):

* it ``LISTEN``\\ s on :data:`~gallery.store.postgres.CHANNEL`, which every store write ``NOTIFY``\\ s in its
  own transaction, and reads the changes after the last seq it applied as soon as one arrives;
* it also reads every ``poll_interval_s`` (default :data:`DEFAULT_POLL_INTERVAL_S`, 0.5 s) whatever
  arrived, and always right after (re)connecting: a notification lost while disconnected costs nothing,
  because the position, not the notification, says what to read;
* it applies each batch through :meth:`Gallery.apply_changes`, which reads and applies under the gallery's
  write lock; the batch carries the touched rows' *current* state, so re-applying is harmless and this
  replica's own writes (already indexed) come back as no-ops;
* every ``prune_interval_s`` it deletes change rows older than ``changes_retention_s``
  (:meth:`PostgresStore.prune_changes`; every replica may, it is idempotent), so the table stays small; a
  follower that was away longer than that finds its position below the pruned seq and reloads the index;
* a lost connection is retried with exponential backoff (``backoff_initial_s`` doubling to
  ``backoff_max_s``, with jitter so replicas do not reconnect in lockstep); a batch that fails to apply
  is rolled back (its transaction, and nothing of it reaches the index) and answered with a full reload.

While PostgreSQL is down, recognition keeps answering from the in-memory index, gallery writes raise
``BackendUnavailable`` (503), and the follower keeps retrying; once the server is back it catches up from
its position, so nothing committed in between is missed.
"""

from __future__ import annotations

import functools
import logging
import random
import threading
import time
from dataclasses import dataclass, replace

from common.errors import BackendUnavailable
from gallery.service import Gallery, IndexDelta
from gallery.store.postgres import ChangeBatch, ChangeFeed, PostgresStore

__all__ = [
    "DEFAULT_BACKOFF_INITIAL_S",
    "DEFAULT_BACKOFF_MAX_S",
    "DEFAULT_BATCH_SIZE",
    "DEFAULT_CHANGES_RETENTION_S",
    "DEFAULT_POLL_INTERVAL_S",
    "DEFAULT_PRUNE_INTERVAL_S",
    "GallerySync",
    "SyncStatus",
]

logger = logging.getLogger(__name__)

#: Longest a change can wait for this replica when its notification is lost (the poll fallback).
#: Half a second keeps "enrolled on A, searchable on B" under one second even then.
DEFAULT_POLL_INTERVAL_S = 0.5
#: Changes read and applied per write-lock hold: bounds how long a catch-up blocks local writes.
DEFAULT_BATCH_SIZE = 1000
DEFAULT_BACKOFF_INITIAL_S = 0.1
DEFAULT_BACKOFF_MAX_S = 5.0
#: Change rows older than this are pruned: a day, far longer than any follower should be away (one that
#: is only reloads), while the table holds a day of writes instead of all of them.
DEFAULT_CHANGES_RETENTION_S = 86_400.0
#: How often each follower prunes (one small DELETE).
DEFAULT_PRUNE_INTERVAL_S = 60.0

# How often the thread checks for stop() while waiting for notifications.
_STOP_CHECK_S = 0.1
# Change kinds after which the index is reloaded whole: every vector may have changed.
_RELOAD_KINDS = frozenset({"replace_embeddings"})


@dataclass(frozen=True, slots=True)
class SyncStatus:
    """A snapshot of the follower, for health checks and metrics.

    ``position`` is the last change seq applied (``None`` before the first catch-up); ``lag_s`` how old the
    newest applied change was when applied (server clock against this host's, so approximate);
    ``reconnects`` counts reconnection attempts; ``last_error`` is the last failure's message (``None``
    once connected and caught up again); ``head`` the store's highest seq at the last read (so
    ``head - position`` changes were not applied yet); ``pruned`` change rows this follower deleted.
    Published when a catch-up finishes, so it may trail the index by a moment.
    """

    running: bool = False
    connected: bool = False
    position: int | None = None
    last_catch_up_at: float | None = None  # time.time()
    last_catch_up_ms: float | None = None
    lag_s: float | None = None
    applied: int = 0
    reloads: int = 0
    reconnects: int = 0
    last_error: str | None = None
    listener_pid: int | None = None
    head: int | None = None
    pruned: int = 0


class GallerySync:
    """Follow the store's change sequence on a background thread and apply it to ``gallery``'s index.

    Usage (in the app lifespan, when the gallery URL is ``postgresql://``)::

        store = PostgresStore(settings.gallery_url)
        since = store.last_change_seq()            # before loading: nothing after it is missed
        gallery = Gallery.open(store=store, embedder_fingerprint=fp)
        sync = GallerySync(gallery=gallery, store=store, since=since)
        sync.start()
        ...
        sync.stop()                                # before gallery.close()

    Parameters:

    * ``gallery`` — the replica's gallery; changes are applied with :meth:`Gallery.apply_changes`.
    * ``store`` — the same database the gallery's store uses; only its change feed is used here.
    * ``since`` — the seq the gallery's content is known to include. ``None`` (default) makes the first
      catch-up reload the whole index, which is always correct but loads the gallery a second time.
    * ``poll_interval_s`` — read the feed at least this often even without notifications.
    * ``batch_size`` — changes per batch (one write-lock hold each).
    * ``backoff_initial_s`` / ``backoff_max_s`` — reconnect delays.
    * ``changes_retention_s`` — prune change rows older than this (``None``: never prune);
      ``prune_interval_s`` — how often.

    :meth:`start` returns at once; the first catch-up runs on the thread (use :meth:`wait_for` to wait).
    The follower never raises into the caller: failures are logged and shown in :attr:`status`.
    """

    def __init__(
        self,
        *,
        gallery: Gallery,
        store: PostgresStore,
        since: int | None = None,
        poll_interval_s: float = DEFAULT_POLL_INTERVAL_S,
        batch_size: int = DEFAULT_BATCH_SIZE,
        backoff_initial_s: float = DEFAULT_BACKOFF_INITIAL_S,
        backoff_max_s: float = DEFAULT_BACKOFF_MAX_S,
        changes_retention_s: float | None = DEFAULT_CHANGES_RETENTION_S,
        prune_interval_s: float = DEFAULT_PRUNE_INTERVAL_S,
    ) -> None:
        if poll_interval_s <= 0:
            raise ValueError(f"poll_interval_s must be positive, got {poll_interval_s}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if not 0 < backoff_initial_s <= backoff_max_s:
            raise ValueError("need 0 < backoff_initial_s <= backoff_max_s")
        self._gallery = gallery
        self._store = store
        self._poll_s = poll_interval_s
        self._batch = batch_size
        self._backoff = (backoff_initial_s, backoff_max_s)
        if changes_retention_s is not None and changes_retention_s < 0:
            raise ValueError(f"changes_retention_s must be >= 0, got {changes_retention_s}")
        self._retention_s = changes_retention_s
        self._prune_every_s = prune_interval_s
        self._next_prune = 0.0  # monotonic; the first catch-up prunes
        self._position = since
        self._needs_reload = since is None
        # _position is the thread's; status.position is published only when a catch-up has finished.
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # Guards _status; notified after every catch-up, for wait_for().
        self._progress = threading.Condition()
        self._status = SyncStatus(position=since)
        self._warned_fingerprint: str | None = None

    def __enter__(self) -> GallerySync:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def __repr__(self) -> str:
        s = self.status
        return (
            f"GallerySync({self._store!r}, running={s.running}, connected={s.connected}, "
            f"position={s.position})"
        )

    @property
    def status(self) -> SyncStatus:
        with self._progress:
            return self._status

    @property
    def alive(self) -> bool:
        """Whether the follower thread is running: ``False`` before :meth:`start`, after :meth:`stop`, and
        when it died (then this replica's index no longer follows the store)."""
        return self._thread is not None and self._thread.is_alive() and not self._stop.is_set()

    def store_head(self) -> int:
        """The store's highest change seq, read now (one pooled query): with :attr:`status`'s position,
        how far this replica's index is behind."""
        return self._store.last_change_seq()

    def start(self) -> None:
        """Start the follower thread. A ``GallerySync`` starts once; make a new one to start again."""
        if self._thread is not None:
            raise RuntimeError("GallerySync was already started")
        self._thread = threading.Thread(target=self._run, name="gallery-sync", daemon=True)
        self._update(running=True)
        self._thread.start()

    def stop(self, *, timeout: float = 10.0) -> None:
        """Stop the thread and close its connection. Idempotent; waits up to ``timeout`` seconds.

        The thread notices within 0.1 s (or the connect timeout, if it is connecting).
        """
        self._stop.set()
        thread = self._thread
        if thread is not None and thread.is_alive():
            thread.join(timeout)
            if thread.is_alive():
                logger.warning("gallery sync thread did not stop within %.1f s", timeout)
        self._update(running=False, connected=False, listener_pid=None)

    def wait_for(self, seq: int, *, timeout: float) -> bool:
        """Block until changes up to ``seq`` are applied here (``True``) or ``timeout`` passes (``False``).

        With :meth:`PostgresStore.last_change_seq` read after a write elsewhere, this gives
        read-your-writes across replicas.
        """
        deadline = time.monotonic() + timeout
        with self._progress:
            while (self._status.position or 0) < seq:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._progress.wait(remaining)
            return True

    # --- the thread -----------------------------------------------------------------------------------------
    def _run(self) -> None:
        delay = self._backoff[0]
        failing_since: float | None = None
        while not self._stop.is_set():
            feed: ChangeFeed | None = None
            try:
                # LISTEN first, then catch up: a change committed in between is notified *and* read.
                feed = self._store.open_change_feed()
                self._catch_up(feed)
                self._update(connected=True, listener_pid=feed.backend_pid, last_error=None)
                if failing_since is not None:
                    logger.info(
                        "gallery sync reconnected to %r after %.1f s; caught up to seq %s",
                        self._store,
                        time.monotonic() - failing_since,
                        self._position,
                    )
                    failing_since = None
                delay = self._backoff[0]
                next_poll = time.monotonic() + self._poll_s
                while not self._stop.is_set():
                    # Wait in short slices so stop() is noticed promptly, not after a whole poll interval.
                    slice_s = min(max(0.0, next_poll - time.monotonic()), _STOP_CHECK_S)
                    notified = feed.wait(timeout=slice_s)
                    if self._stop.is_set():
                        break
                    if notified or time.monotonic() >= next_poll:
                        self._catch_up(feed)
                        next_poll = time.monotonic() + self._poll_s
                    self._maybe_prune()
            except BackendUnavailable as exc:
                if failing_since is None:
                    failing_since = time.monotonic()
                    logger.warning("gallery sync lost %r (%s); retrying with backoff", self._store, exc)
                else:
                    logger.debug("gallery sync still cannot reach %r: %s", self._store, exc)
                self._update(connected=False, listener_pid=None, last_error=str(exc))
            except RuntimeError as exc:
                # The gallery or store was closed under us: a shutdown-order mistake, not an outage.
                logger.warning("gallery sync stopped: %s (stop the sync before closing the gallery)", exc)
                self._update(connected=False, listener_pid=None, last_error=str(exc))
                break
            except Exception as exc:
                # A batch that cannot be applied (a bug, or vectors this index cannot take). Nothing of
                # it was committed to the index's view of the position; start over from a full reload.
                logger.exception("gallery sync failed to apply changes; will reload the index")
                self._needs_reload = True
                if failing_since is None:
                    failing_since = time.monotonic()
                self._update(connected=False, listener_pid=None, last_error=f"{type(exc).__name__}: {exc}")
            finally:
                if feed is not None:
                    feed.close()
            if self._stop.is_set():
                break
            self._update(reconnects=self._status.reconnects + 1)
            # Full jitter: replicas that lost the server together do not come back together.
            self._stop.wait(random.uniform(delay / 2, delay))
            delay = min(delay * 2, self._backoff[1])
        self._update(running=False, connected=False, listener_pid=None)

    def _catch_up(self, feed: ChangeFeed) -> None:
        """Apply every change after the position, batch by batch; log and time what was applied."""
        started = time.perf_counter()
        first = self._position
        applied = 0
        reloaded = False
        lag_s: float | None = None
        head: int | None = None
        while not self._stop.is_set():
            if self._needs_reload:
                self._reload(feed)
                reloaded = True
                continue
            read: list[ChangeBatch] = []
            self._gallery.apply_changes(read=functools.partial(self._delta, feed, read))
            batch = read[0]
            head = batch.head
            if batch.head < (self._position or 0):
                logger.warning(
                    "gallery change sequence went back from %s to %d (database restored or recreated?); "
                    "reloading the index",
                    self._position,
                    batch.head,
                )
                self._needs_reload = True
                continue
            if batch.pruned_through > (self._position or 0):
                logger.warning(
                    "gallery changes up to seq %d were pruned before this replica (at seq %s) read them; "
                    "reloading the index",
                    batch.pruned_through,
                    self._position,
                )
                self._needs_reload = True
                continue
            self._check_fingerprint(batch)
            last = batch.last_seq
            if last is None:
                break
            if any(c.kind in _RELOAD_KINDS for c in batch.changes):
                reloaded = True
            applied += len(batch.changes)
            lag_s = max(0.0, time.time() - batch.changes[-1].at.timestamp())
            self._position = last
            if len(batch.changes) < self._batch:
                break
        elapsed_ms = (time.perf_counter() - started) * 1e3
        if applied or reloaded:
            logger.info(
                "gallery sync applied %d changes (seq %s -> %s)%s in %.1f ms%s",
                applied,
                first,
                self._position,
                ", reloading the index" if reloaded else "",
                elapsed_ms,
                f", lag {lag_s * 1e3:.0f} ms" if lag_s is not None else "",
            )
        with self._progress:
            s = self._status
            self._status = replace(
                s,
                position=self._position,
                last_catch_up_at=time.time(),
                last_catch_up_ms=elapsed_ms,
                lag_s=lag_s if applied else s.lag_s,
                head=head if head is not None else s.head,
                applied=s.applied + applied,
                reloads=s.reloads + int(reloaded),
            )
            self._progress.notify_all()

    def _maybe_prune(self) -> None:
        if self._retention_s is None or time.monotonic() < self._next_prune:
            return
        # Jittered, so replicas started together do not all prune at the same moment.
        self._next_prune = time.monotonic() + self._prune_every_s * random.uniform(0.8, 1.2)
        try:
            pruned = self._store.prune_changes(older_than_s=self._retention_s)
        except BackendUnavailable as exc:
            # Only housekeeping: the next interval tries again; the feed's own failures reconnect.
            logger.warning("gallery sync could not prune the change sequence: %s", exc)
            return
        if pruned:
            logger.info("gallery sync pruned %d change rows older than %.0f s", pruned, self._retention_s)
            self._update(pruned=self._status.pruned + pruned)

    def _delta(self, feed: ChangeFeed, out: list[ChangeBatch]) -> IndexDelta:
        # Runs under the gallery's write lock (see Gallery.apply_changes).
        batch = feed.read(after=self._position or 0, limit=self._batch)
        out.append(batch)
        if batch.head < (self._position or 0) or batch.pruned_through > (self._position or 0):
            # The caller reloads: applying rows of another history would mix them, and changes pruned
            # before this replica read them are gone.
            return IndexDelta()
        reload = any(c.kind in _RELOAD_KINDS for c in batch.changes)
        return IndexDelta(faces=batch.faces, names=batch.names, reload=reload, corrections=batch.corrections)

    def _reload(self, feed: ChangeFeed) -> None:
        heads: list[int] = []

        def read() -> IndexDelta:
            # The head is read before the reload reads the store, so every change after it is followed.
            heads.append(feed.head())
            return IndexDelta(reload=True)

        started = time.perf_counter()
        self._gallery.apply_changes(read=read)
        self._needs_reload = False
        self._position = heads[0]
        logger.info(
            "gallery sync reloaded the index at seq %d in %.1f ms",
            heads[0],
            (time.perf_counter() - started) * 1e3,
        )

    def _check_fingerprint(self, batch: ChangeBatch) -> None:
        stored = batch.fingerprint
        if stored is None or stored == self._gallery.fingerprint or stored == self._warned_fingerprint:
            return
        self._warned_fingerprint = stored
        # Another replica re-embedded the gallery: its vectors are no longer comparable with this
        # replica's embedder. Only a restart with the new embedder fixes that; say so loudly, once.
        logger.error(
            "the gallery store now records embedder %r but this replica runs %r: its matches are unreliable "
            "until it is restarted with that embedder",
            stored,
            self._gallery.fingerprint,
        )

    def _update(self, **changes: object) -> None:
        with self._progress:
            self._status = replace(self._status, **changes)  # type: ignore[arg-type]
            self._progress.notify_all()
