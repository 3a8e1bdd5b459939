"""Readiness that answers within a fixed budget, whatever the backends do.

A backend check (a gallery count, a Redis ping) can hang for as long as the backend's own timeout, and a
stalled PostgreSQL or Redis made ``/readyz`` take 2–20 s: longer than a Kubernetes probe waits, so every
replica would be taken out of service at once. Here each check runs in a background thread, at most one
at a time per check; ``/readyz`` starts a check whose cached answer is older than ``max_age_s``, waits at
most ``budget_s`` for the checks it is waiting on, and reports a check that has not answered as
unavailable ("no answer within …") while it keeps running in the background.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import wait as wait_for
from dataclasses import dataclass
from typing import TYPE_CHECKING

from common.errors import ServiceError

if TYPE_CHECKING:
    from gallery.sync import GallerySync

__all__ = ["STOPPED", "Readiness", "sync_check"]

#: How a check that makes the replica NOT ready starts (others starting "unavailable" make it degraded).
STOPPED = "stopped"


@dataclass(slots=True)
class _Check:
    probe: Callable[[], object]
    result: str = "unknown"
    checked_at: float = float("-inf")
    running: Future[str] | None = None
    started_at: float = 0.0


class Readiness:
    """Cached backend checks with a time budget. Thread-safe.

    Usage::

        readiness = Readiness({"gallery_store": gallery.count_faces}, budget_s=0.5)
        checks = readiness.report()        # {"gallery_store": "ok"} or "unavailable: ..."
        readiness.close()
    """

    def __init__(
        self,
        probes: Mapping[str, Callable[[], object]],
        *,
        budget_s: float,
        max_age_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._checks = {name: _Check(probe) for name, probe in probes.items()}
        self._budget_s = budget_s
        self._max_age_s = max_age_s
        self._clock = clock
        self._lock = threading.Lock()
        self._executor = ThreadPoolExecutor(
            max_workers=max(1, len(self._checks)), thread_name_prefix="readiness"
        )

    def report(self) -> dict[str, str]:
        """Every check's latest answer, taking at most ``budget_s`` (plus scheduling)."""
        deadline = self._clock() + self._budget_s
        with self._lock:
            now = self._clock()
            for check in self._checks.values():
                if check.running is None and now - check.checked_at > self._max_age_s:
                    check.running = self._executor.submit(_run, check.probe)
                    check.started_at = now
            waiting = [c.running for c in self._checks.values() if c.running is not None]
        if waiting:
            wait_for(waiting, timeout=max(0.0, deadline - self._clock()))
        out: dict[str, str] = {}
        with self._lock:
            now = self._clock()
            for name, check in self._checks.items():
                running = check.running
                if running is not None and running.done():
                    check.result, check.checked_at, check.running = running.result(), now, None
                if check.running is not None:
                    out[name] = f"unavailable: no answer within {now - check.started_at:.1f} s"
                else:
                    out[name] = check.result
        return out

    def close(self) -> None:
        # A check stuck on a stalled backend must not hold shutdown; its thread ends with the backend.
        self._executor.shutdown(wait=False, cancel_futures=True)


def _run(probe: Callable[[], object]) -> str:
    try:
        probe()
    except Exception as exc:  # readiness reports a backend failure instead of raising
        # The SQLSTATE says why (55P03: a lock wait timed out, 25006: a read-only server) without
        # naming hosts or databases: /readyz answers without a key.
        sqlstate = exc.detail.get("sqlstate") if isinstance(exc, ServiceError) else None
        return f"unavailable: {type(exc).__name__}" + (f" (sqlstate {sqlstate})" if sqlstate else "")
    return "ok"


def sync_check(sync: GallerySync, *, stale_after_s: float, now: float | None = None) -> str:
    """The follower of the shared gallery, as a readiness check (read from memory: no backend call).

    ``stopped ...`` when its thread is gone: this replica's index no longer follows the store, so it must
    not be ready. ``unavailable ...`` (degraded) while disconnected, or when it has not read the feed for
    ``stale_after_s`` (a healthy follower reads at least every poll interval).
    """
    status = sync.status
    if not sync.alive:
        return f"{STOPPED}: the follower thread is not running" + (
            f" ({status.last_error})" if status.last_error else ""
        )
    if not status.connected:
        return "unavailable: disconnected from the change feed, retrying"
    at = status.last_catch_up_at
    age = float("inf") if at is None else (time.time() if now is None else now) - at
    if age > stale_after_s:
        return f"unavailable: no read of the change feed for {age:.1f} s"
    behind = (status.head or 0) - (status.position or 0)
    return f"ok (seq {status.position}, {max(0, behind)} behind)"
