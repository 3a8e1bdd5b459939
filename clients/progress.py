"""A progress bar on stderr for the bulk commands (``activeface import``, ``export``).

Hand-written rather than a dependency: one bar, two renderings, thread-safe counters. On a terminal the
bar is redrawn in place (at most :data:`REDRAW_S` apart); into a file or pipe (a log, CI, a test) it
prints one line every ``every`` items and at the end, so a log shows progress without carriage returns.

Usage::

    bar = ProgressBar(total=len(photos), unit="photos")
    for photo in photos:
        ...
        bar.advance("imported")      # or "skipped" / "refused": counted beside the bar
    bar.close()
"""

from __future__ import annotations

import sys
import threading
import time
from typing import TextIO

__all__ = ["ProgressBar"]

#: Seconds between two redraws on a terminal (more often only costs CPU).
REDRAW_S = 0.1
_WIDTH = 24


class ProgressBar:
    """Counts items done by outcome and draws ``[#####-----] done/total unit  outcome n …  rate  ETA``.

    ``total`` may be ``None`` (unknown, e.g. an archive being read): then no bar or ETA, only counts.
    Safe to advance from several threads.
    """

    def __init__(
        self,
        *,
        total: int | None,
        unit: str,
        stream: TextIO | None = None,
        every: int = 50,
        label: str = "",
        scale: int = 1,
    ) -> None:
        self._total = total
        self._unit = unit
        self._stream = stream if stream is not None else sys.stderr
        self._tty = self._stream.isatty()
        self._every = max(1, every)
        self._label = label
        # Items per shown unit (e.g. 2**20 to count bytes and show MiB).
        self._scale = scale
        self._counts: dict[str, int] = {}
        self._done = 0
        self._started = time.monotonic()
        self._drawn = 0.0
        self._lock = threading.Lock()
        self._closed = False

    @property
    def done(self) -> int:
        return self._done

    def advance(self, outcome: str, n: int = 1) -> None:
        """``n`` more items finished with ``outcome`` (shown as a count beside the bar)."""
        with self._lock:
            self._done += n
            self._counts[outcome] = self._counts.get(outcome, 0) + n
            now = time.monotonic()
            if self._tty:
                if now - self._drawn >= REDRAW_S:
                    self._draw(now, end="")
            elif self._done % self._every == 0:
                self._draw(now, end="\n")

    def close(self) -> None:
        """Draw the final state (once) and end the line."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._draw(time.monotonic(), end="\n")

    def line(self, now: float | None = None) -> str:
        """The bar's text as it would be drawn now."""
        elapsed = max((now if now is not None else time.monotonic()) - self._started, 1e-9)
        rate = self._done / elapsed
        parts = [self._label] if self._label else []
        done = self._shown(self._done)
        if self._total:
            filled = min(_WIDTH, _WIDTH * self._done // self._total)
            total = self._shown(self._total)
            parts.append(f"[{'#' * filled}{'-' * (_WIDTH - filled)}] {done}/{total} {self._unit}")
        else:
            parts.append(f"{done} {self._unit}")
        if len(self._counts) > 1 or self._scale == 1:
            parts.extend(f"{name} {self._shown(count)}" for name, count in self._counts.items())
        parts.append(f"{self._shown(rate)}/s" if self._scale != 1 else f"{rate:.1f}/s")
        if self._total and self._done and self._done < self._total:
            parts.append(f"ETA {_duration((self._total - self._done) / rate)}")
        else:
            parts.append(f"in {_duration(elapsed)}")
        return "  ".join(parts)

    def _shown(self, value: float) -> str:
        return str(value) if self._scale == 1 else f"{value / self._scale:.1f}"

    def _draw(self, now: float, *, end: str) -> None:
        self._drawn = now
        prefix = "\r\x1b[2K" if self._tty else ""
        self._stream.write(prefix + self.line(now) + end)
        self._stream.flush()


def _duration(value: float) -> str:
    seconds = round(value)
    if seconds < 60:
        return f"{seconds}s"
    minutes, seconds = divmod(seconds, 60)
    if minutes < 60:
        return f"{minutes}m{seconds:02d}s"
    hours, minutes = divmod(minutes, 60)
    return f"{hours}h{minutes:02d}m"
