"""Run the faces of concurrent requests through one forward pass: a bounded wait, a bounded queue.

Why: a forward pass has a fixed cost whatever its batch (per-op dispatch, SFace's fully connected weight
streamed from memory once per call), so faces from several robots that arrive together are cheaper in one
batch than one by one.

How, with no thread of its own: a caller queues its rows and, while fewer than ``concurrency`` passes run,
becomes the *leader* of the next one: it takes queued rows from the front, up to ``max_batch``, runs them
and hands every caller its own rows back. A pass starts at once when nothing else is running, so a lone
robot never waits; when another pass is already running (the replica is under load) the leader waits up
to ``max_wait_s`` for the batch to fill. Batches also form by themselves: requests that arrive while every
slot is busy queue up and leave together. The queue holds at most ``max_queue`` rows: beyond that a caller
waits up to ``queue_wait_s`` for room, then gets :class:`common.errors.Overloaded` (503, retry), so a burst
is pushed back to the clients instead of growing memory and latency without bound.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from common.errors import Overloaded

__all__ = ["BatchRunner"]

Forward = Callable[[npt.NDArray[np.float32]], npt.NDArray[np.float32]]


@dataclass(slots=True, eq=False)
class _Job:
    rows: npt.NDArray[np.float32]
    done: bool = False
    result: npt.NDArray[np.float32] | None = None
    error: BaseException | None = None


class BatchRunner:
    """Batch the calls of several threads to one row-wise ``forward`` function.

    Usage::

        runner = BatchRunner(session_forward, max_batch=16, max_wait_s=0.002, concurrency=2)
        out = runner.run(blob)  # from any thread; (n, ...) rows in, forward's (n, ...) rows out

    Args:
        forward: maps an ``(n, ...)`` array to an ``(n, ...)`` array, row ``i`` depending on input row ``i``
            only (true of an embedder in inference mode); called from the callers' threads.
        max_batch: most rows per pass; a call with more is split.
        max_wait_s: how long a leader waits for the batch to fill when another pass is running (0: never).
        concurrency: passes allowed at once (one per core at one onnxruntime thread each).
        max_queue: rows waiting at most; more wait for room.
        queue_wait_s: how long a caller waits for room before :class:`Overloaded`.
    """

    def __init__(
        self,
        forward: Forward,
        *,
        max_batch: int = 16,
        max_wait_s: float = 0.002,
        concurrency: int = 1,
        max_queue: int = 256,
        queue_wait_s: float = 2.0,
    ) -> None:
        if max_batch < 1 or concurrency < 1 or max_queue < max_batch:
            raise ValueError("need max_batch >= 1, concurrency >= 1 and max_queue >= max_batch")
        self._forward = forward
        self.max_batch = max_batch
        self.max_wait_s = max(0.0, max_wait_s)
        self.concurrency = concurrency
        self.max_queue = max_queue
        self.queue_wait_s = queue_wait_s
        self._cond = threading.Condition()
        self._queue: deque[_Job] = deque()
        self._queued_rows = 0
        self._running = 0
        # Counters for /metrics-style inspection and the benchmarks: passes run, rows embedded.
        self.passes = 0
        self.rows = 0

    def run(self, rows: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """``forward(rows)``, computed in one or more passes shared with other callers."""
        if len(rows) == 0:
            return self._forward(rows)
        parts = [self._run_one(rows[i : i + self.max_batch]) for i in range(0, len(rows), self.max_batch)]
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    def _run_one(self, rows: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        job = _Job(rows)
        with self._cond:
            self._enqueue(job)
            while not job.done:
                if self._running < self.concurrency and self._queue:
                    self._lead()
                else:
                    self._cond.wait()
        if job.error is not None:
            raise job.error
        assert job.result is not None
        return job.result

    def _enqueue(self, job: _Job) -> None:
        """Queue ``job`` (lock held), waiting for room first: the back-pressure."""
        deadline = time.monotonic() + self.queue_wait_s
        while self._queued_rows and self._queued_rows + len(job.rows) > self.max_queue:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise Overloaded(
                    f"{self._queued_rows} faces are waiting to be embedded; retry shortly",
                    detail={"queued_faces": self._queued_rows, "queue_faces": self.max_queue},
                )
            self._cond.wait(remaining)
        self._queue.append(job)
        self._queued_rows += len(job.rows)
        self._cond.notify_all()

    def _lead(self) -> None:
        """Take a batch from the queue and run it (lock held on entry and exit, released meanwhile)."""
        self._running += 1
        try:
            if self._running > 1 and self.max_wait_s > 0:
                # Under load only: a lone caller never pays the wait.
                deadline = time.monotonic() + self.max_wait_s
                while self._queued_rows < self.max_batch:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        break
                    self._cond.wait(remaining)
            batch: list[_Job] = []
            size = 0
            while self._queue and size + len(self._queue[0].rows) <= self.max_batch:
                job = self._queue.popleft()
                batch.append(job)
                size += len(job.rows)
            if not batch:  # another leader took them while this one waited
                return
            self._queued_rows -= size
            self._cond.notify_all()  # room in the queue for callers held back
            self._cond.release()
            try:
                self._compute(batch)
            finally:
                self._cond.acquire()
            self.passes += 1
            self.rows += size
        finally:
            self._running -= 1
            self._cond.notify_all()

    def _compute(self, batch: list[_Job]) -> None:
        """Run ``batch`` in one pass (no lock held) and give each job its rows or the error."""
        try:
            rows = batch[0].rows if len(batch) == 1 else np.concatenate([job.rows for job in batch])
            out = self._forward(rows)
        except BaseException as exc:  # every caller of the batch sees the failure, not only the leader
            for job in batch:
                job.error, job.done = exc, True
            return
        start = 0
        for job in batch:
            job.result = out[start : start + len(job.rows)]
            job.done = True
            start += len(job.rows)
