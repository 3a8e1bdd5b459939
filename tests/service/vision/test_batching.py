"""The cross-request batcher: rows come back to their callers, passes are shared, the queue is bounded."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from common.errors import Overloaded
from service.vision.batching import BatchRunner


def _double(calls: list[int], delay: float = 0.0) -> BatchRunner:
    def forward(rows: np.ndarray) -> np.ndarray:
        calls.append(len(rows))
        time.sleep(delay)
        return rows * 2.0

    return BatchRunner(forward, max_batch=8, max_wait_s=0.002, concurrency=1, max_queue=16, queue_wait_s=0.05)


def test_a_lone_caller_runs_at_once_in_its_own_pass() -> None:
    calls: list[int] = []
    runner = _double(calls)
    rows = np.arange(6, dtype=np.float32).reshape(3, 2)
    np.testing.assert_array_equal(runner.run(rows), rows * 2)
    assert calls == [3]


def test_concurrent_callers_get_their_own_rows_and_share_passes() -> None:
    calls: list[int] = []
    runner = _double(calls, delay=0.02)  # a slow pass, so the others queue behind the first
    results: dict[int, np.ndarray] = {}

    def call(i: int) -> None:
        results[i] = runner.run(np.full((1, 4), i, np.float32))

    threads = [threading.Thread(target=call, args=(i,)) for i in range(12)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i in range(12):
        np.testing.assert_array_equal(results[i], np.full((1, 4), 2 * i, np.float32))
    assert sum(calls) == 12 and len(calls) < 12 and max(calls) <= 8


def test_more_rows_than_a_batch_are_split() -> None:
    calls: list[int] = []
    rows = np.ones((20, 2), np.float32)
    np.testing.assert_array_equal(_double(calls).run(rows), rows * 2)
    assert calls == [8, 8, 4]


def test_a_failing_pass_fails_every_caller_in_it() -> None:
    def forward(rows: np.ndarray) -> np.ndarray:
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        BatchRunner(forward).run(np.ones((2, 2), np.float32))


def test_a_full_queue_pushes_back_with_overloaded() -> None:
    started, release = threading.Event(), threading.Event()

    def forward(rows: np.ndarray) -> np.ndarray:
        started.set()
        release.wait(5)
        return rows

    runner = BatchRunner(forward, max_batch=8, concurrency=1, max_queue=8, queue_wait_s=0.05)
    first = threading.Thread(target=runner.run, args=(np.ones((1, 1), np.float32),))
    first.start()
    started.wait(5)  # the only slot is busy: the next rows queue, and the queue then is full
    queued = threading.Thread(target=runner.run, args=(np.ones((8, 1), np.float32),))
    queued.start()
    time.sleep(0.05)
    with pytest.raises(Overloaded):
        runner.run(np.ones((1, 1), np.float32))
    release.set()
    first.join()
    queued.join()
