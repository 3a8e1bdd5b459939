"""A real uvicorn server in a thread, for tests that need sockets (browsers, load tests, HTTP edge cases)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import uvicorn
from fastapi import FastAPI

__all__ = ["serving"]


@contextmanager
def serving(app: FastAPI, *, host: str = "127.0.0.1", log_level: str = "warning") -> Iterator[int]:
    """Run ``app`` under uvicorn on a free port of ``host`` in a thread; yields the port."""
    server = uvicorn.Server(uvicorn.Config(app, host=host, port=0, log_level=log_level, lifespan="on"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.02)
    try:
        yield int(server.servers[0].sockets[0].getsockname()[1])
    finally:
        server.should_exit = True
        thread.join(timeout=15)
