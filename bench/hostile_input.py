"""Hostile input against a live server: what a 1 GB body and a burst of huge decodes cost in memory.

    python bench/hostile_input.py [--body-mb 1024] [--decodes 8] [--side 6000] [--json]

Starts ``python -m service`` (API keys configured) on a free loopback port with a temporary data dir and
measures the server's peak RSS (``VmHWM`` of ``/proc/<pid>/status``) around each attack:

1. **Keyless bodies.** ``--body-mb`` MB streamed without a key to every route that takes a body, once
   with ``Content-Length`` and once chunked. The server must answer 401 (413 for a declared length past
   the limit) before reading the body, so its peak RSS must not grow (target < 50 MB).
2. **A keyed chunked body past the limit** (``--body-mb`` MB to ``/v1/persons``): cut at the limit, 413.
3. **Concurrent huge decodes.** ``--decodes`` concurrent ``/v1/recognize`` uploads of a flat
   ``--side``×``--side`` JPEG (36 MP for 6000), once with the default decode memory budget (512 MB) and
   once with the budget effectively off (in a second server), side by side in one run.

Prints one table (or JSON). Loopback only; every server is stopped on exit.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np

from service.auth import generate_key, hash_key_line

REPO = Path(__file__).resolve().parents[1]

HOST = "127.0.0.1"
ROUTES = ("/v1/persons", "/v1/persons/abc", "/v1/recognize", "/v1/next-move", "/v1/persons/abc/faces")


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind((HOST, 0))
        return int(sock.getsockname()[1])


def _status_mb(pid: int, field: str) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"{field} missing for pid {pid}")


@contextmanager
def server(*, key: str, env: dict[str, str]) -> Iterator[tuple[str, int]]:
    port = _free_port()
    with tempfile.TemporaryDirectory(prefix="activeface-hostile-") as data:
        environment = {
            **os.environ,
            "ACTIVEFACE_DATA_DIR": data,
            "ACTIVEFACE_MODEL_CACHE_DIR": str(REPO / ".activeface" / "models"),
            "ACTIVEFACE_API_KEYS": json.dumps([hash_key_line(key_id="op", role="operator", key=key)]),
            "ACTIVEFACE_LOG_LEVEL": "WARNING",
            "OMP_NUM_THREADS": "1",
            **env,
        }
        process = subprocess.Popen(
            [sys.executable, "-m", "service", "--host", HOST, "--port", str(port)],
            cwd=REPO,
            env=environment,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            url = f"http://{HOST}:{port}"
            deadline = time.monotonic() + 180
            while True:
                try:
                    if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
                if process.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("the server did not start")
                time.sleep(0.3)
            yield url, process.pid
        finally:
            process.terminate()
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                process.kill()


def _stream(port_url: str, path: str, *, megabytes: int, chunked: bool, headers: dict[str, str]) -> int:
    """Send a body of ``megabytes`` MB over a raw socket; returns the status the server answered."""
    host, port = port_url.removeprefix("http://").split(":")
    total = megabytes << 20
    lines = [f"POST {path} HTTP/1.1", f"Host: {host}", "Content-Type: application/json"]
    lines += [f"{k}: {v}" for k, v in headers.items()]
    lines.append("Transfer-Encoding: chunked" if chunked else f"Content-Length: {total}")
    block = b"x" * (1 << 20)
    with socket.create_connection((host, int(port)), timeout=30) as sock:
        sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        sent = 0
        try:
            while sent < total:
                payload = (b"%x\r\n" % len(block)) + block + b"\r\n" if chunked else block
                sock.sendall(payload)
                sent += len(block)
            if chunked:
                sock.sendall(b"0\r\n\r\n")
        except OSError:
            pass  # the server answered and closed without reading the rest: the point
        sock.settimeout(10)
        answer = b""
        try:
            while b"\r\n" not in answer:
                chunk = sock.recv(4096)
                if not chunk:
                    break
                answer += chunk
        except OSError:
            pass
    return int(answer.split(b" ", 2)[1]) if answer.startswith(b"HTTP/") else 0


def _flat_jpeg(side: int) -> bytes:
    image = np.full((side, side, 3), 128, np.uint8)
    return bytes(cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 50])[1].tobytes())


def _concurrent_decodes(url: str, pid: int, *, key: str, data: bytes, count: int) -> dict[str, Any]:
    before = _status_mb(pid, "VmHWM")
    statuses: list[int] = []
    lock = threading.Lock()

    def one() -> None:
        response = httpx.post(
            f"{url}/v1/recognize",
            files={"image": ("big.jpg", data, "image/jpeg")},
            headers={"X-API-Key": key},
            timeout=120,
        )
        with lock:
            statuses.append(response.status_code)

    threads = [threading.Thread(target=one) for _ in range(count)]
    start = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return {
        "peak_growth_mb": round(_status_mb(pid, "VmHWM") - before, 1),
        "seconds": round(time.perf_counter() - start, 2),
        "statuses": sorted(statuses),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--body-mb", type=int, default=1024)
    parser.add_argument("--decodes", type=int, default=8)
    parser.add_argument("--side", type=int, default=6000)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    key = generate_key()
    rows: list[dict[str, Any]] = []
    with server(key=key, env={}) as (url, pid):
        for chunked in (False, True):
            for path in ROUTES:
                before = _status_mb(pid, "VmHWM")
                status = _stream(url, path, megabytes=args.body_mb, chunked=chunked, headers={})
                rows.append(
                    {
                        "attack": f"keyless {args.body_mb} MB {'chunked' if chunked else 'declared'}",
                        "route": path,
                        "status": status,
                        "peak_rss_growth_mb": round(_status_mb(pid, "VmHWM") - before, 1),
                    }
                )
        before = _status_mb(pid, "VmHWM")
        status = _stream(url, "/v1/persons", megabytes=args.body_mb, chunked=True, headers={"X-API-Key": key})
        rows.append(
            {
                "attack": f"keyed {args.body_mb} MB chunked",
                "route": "/v1/persons",
                "status": status,
                "peak_rss_growth_mb": round(_status_mb(pid, "VmHWM") - before, 1),
            }
        )
        data = _flat_jpeg(args.side)
        budgeted = _concurrent_decodes(url, pid, key=key, data=data, count=args.decodes)
    with server(key=key, env={"ACTIVEFACE_DECODE_MEMORY_BUDGET_MB": str(1 << 20)}) as (url, pid):
        unbounded = _concurrent_decodes(url, pid, key=key, data=data, count=args.decodes)
    decodes = [
        {"budget": "512 MB (default)", **budgeted},
        {"budget": "off (1 TB)", **unbounded},
    ]
    if args.json:
        print(json.dumps({"bodies": rows, "decodes": decodes, "jpeg_bytes": len(data)}, indent=2))
        return 0
    print("| attack | route | status | peak RSS growth MB |")
    print("| :--- | :--- | ---: | ---: |")
    for row in rows:
        print(f"| {row['attack']} | `{row['route']}` | {row['status']} | {row['peak_rss_growth_mb']} |")
    print()
    side = args.side
    print(f"{args.decodes} concurrent /v1/recognize of a {side}×{side} flat JPEG ({len(data) // 1024} KB):")
    print()
    print("| decode budget | peak RSS growth MB | seconds | statuses |")
    print("| :--- | ---: | ---: | :--- |")
    for row in decodes:
        print(f"| {row['budget']} | {row['peak_growth_mb']} | {row['seconds']} | {row['statuses']} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
