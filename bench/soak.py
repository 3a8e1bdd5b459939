"""Soak test: a live server under a robot fleet for minutes; no errors and no memory growth allowed.

    python bench/soak.py [--robots 16] [--duration 120] [--recognize-duration 30] [--json]

Starts ``python -m service`` on a free loopback port with a temporary ``ACTIVEFACE_DATA_DIR``, enrolls
the three fixture people (``tests/fixtures/pointing04``, frontal frame ``person0X146+0+0.jpg``), warms
the server up, then runs :func:`clients.loadtest.run_loadtest` twice with ``--robots`` virtual robots:
the ``next-move`` scenario for ``--duration`` seconds, then ``recognize`` for ``--recognize-duration``.
The server's RSS (``VmRSS`` of ``/proc/<pid>/status``) is sampled every ``--sample-every`` seconds.

Prints each load test's table, then RSS at the start of the measured load (after warm-up: thread
pools, onnxruntime arenas and allocator caches reach their working size), its peak, and at the end.
Exits 1 if any request failed or RSS grew by ``--max-growth`` (default 10 %) or more from start to
end; 2 if the server could not be started. Loopback only, and bounded: each phase by its duration
(at most 30 minutes), server start-up by ``--startup-timeout``; the server is stopped in every case.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import httpx

from clients.loadtest import LoadTestConfig, LoadTestReport, find_images, run_loadtest
from clients.sdk import ActiveFaceClient

REPO = Path(__file__).resolve().parents[1]

HOST = "127.0.0.1"
FIXTURES = REPO / "tests" / "fixtures" / "pointing04"
PEOPLE = ("person01146+0+0.jpg", "person02146+0+0.jpg", "person03146+0+0.jpg")
MAX_PHASE_S = 1800.0
# Warm-up lasts at least one session TTL longer than this, so the number of live (kept) sessions has
# reached its steady state before the start RSS is taken; otherwise their growth reads as a leak.
WARMUP_MIN_S = 10.0


@dataclass(slots=True)
class RssSamples:
    """RSS of one process over time, in MB, with the index where the measured load starts."""

    pid: int
    values: list[float] = field(default_factory=list)
    times: list[float] = field(default_factory=list)
    start_index: int = 0

    def sample(self) -> float:
        value = rss_mb(self.pid)
        self.values.append(value)
        self.times.append(time.monotonic())
        return value

    def mark_start(self) -> None:
        self.sample()
        self.start_index = len(self.values) - 1

    @property
    def start(self) -> float:
        return self.values[self.start_index]

    @property
    def peak(self) -> float:
        return max(self.values[self.start_index :])

    @property
    def end(self) -> float:
        return self.values[-1]

    @property
    def growth(self) -> float:
        """Relative growth from the start of the measured load to the end."""
        return (self.end - self.start) / self.start


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for process {pid}")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((HOST, 0))
        return int(sock.getsockname()[1])


def fixture_path(name: str) -> Path:
    matches = sorted(FIXTURES.glob(f"*/{name}"))
    if not matches:
        raise FileNotFoundError(f"fixture {name} missing under {FIXTURES}")
    return matches[0]


def start_server(data_dir: Path, port: int, log: Path, *, session_ttl_s: float) -> subprocess.Popen[bytes]:
    env = {
        **os.environ,
        "ACTIVEFACE_DATA_DIR": str(data_dir),
        "ACTIVEFACE_HOST": HOST,
        # Finished sessions are kept until their TTL; a TTL well inside the run lets the session store
        # reach its steady size, so RSS growth measures leaks, not retention the service is designed for.
        "ACTIVEFACE_SESSION_TTL_S": str(session_ttl_s),
        # One JSON line per request would make the log, not the service, the bottleneck.
        "ACTIVEFACE_LOG_LEVEL": "WARNING",
    }
    env.pop("ACTIVEFACE_API_KEYS", None)
    env.pop("ACTIVEFACE_API_KEYS_FILE", None)
    with log.open("wb") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "service", "--host", HOST, "--port", str(port)],
            cwd=REPO,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
        )


def wait_ready(url: str, server: subprocess.Popen[bytes], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise RuntimeError(f"the server exited with status {server.returncode} while starting")
        try:
            if httpx.get(f"{url}/readyz", timeout=2.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise RuntimeError(f"the server was not ready within {timeout_s:g} s")


def stop_server(server: subprocess.Popen[bytes]) -> None:
    if server.poll() is None:
        server.terminate()
        try:
            server.wait(timeout=15)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait(timeout=5)


def active_sessions(url: str) -> int | None:
    """The server's ``activeface_active_sessions`` gauge (None when /metrics does not answer)."""
    try:
        text = httpx.get(f"{url}/metrics", timeout=5.0).text
    except httpx.HTTPError:
        return None
    for line in text.splitlines():
        if line.startswith("activeface_active_sessions "):
            return int(float(line.split()[1]))
    return None


def enroll_people(url: str) -> list[str]:
    with ActiveFaceClient(url) as client:
        ids = []
        for image in PEOPLE:
            person = client.create_person(image.split("146")[0])
            client.add_face(person.id, fixture_path(image))
            ids.append(person.id)
        return ids


async def _sampled(samples: RssSamples, every_s: float, work: Any) -> Any:
    """Await ``work`` while sampling RSS every ``every_s`` seconds; one last sample after it ends."""

    async def sampler() -> None:
        while True:
            await asyncio.sleep(every_s)
            samples.sample()

    task = asyncio.create_task(sampler())
    try:
        return await work
    finally:
        task.cancel()
        samples.sample()


async def soak(args: argparse.Namespace, url: str, samples: RssSamples) -> list[LoadTestReport]:
    images = find_images(FIXTURES)

    def config(scenario: Literal["recognize", "next-move"], duration_s: float) -> LoadTestConfig:
        return LoadTestConfig(
            url=url, robots=args.robots, duration_s=duration_s, images=images, scenario=scenario
        )

    warmup = await run_loadtest(config("next-move", max(WARMUP_MIN_S, args.session_ttl + 10.0)))
    if warmup.errors:
        print(f"warm-up failed: {dict(warmup.errors)}", file=sys.stderr)
    samples.mark_start()
    reports = [warmup]
    phases: list[tuple[Literal["recognize", "next-move"], float]] = [
        ("next-move", args.duration),
        ("recognize", args.recognize_duration),
    ]
    for scenario, duration in phases:
        if duration > 0:
            reports.append(
                await _sampled(samples, args.sample_every, run_loadtest(config(scenario, duration)))
            )
    return reports


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench/soak.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", type=int, default=16, help="virtual robots per load phase")
    parser.add_argument("--duration", type=float, default=120.0, help="seconds of the next-move phase")
    parser.add_argument(
        "--recognize-duration", type=float, default=30.0, help="seconds of the recognize phase"
    )
    parser.add_argument("--sample-every", type=float, default=3.0, help="seconds between RSS samples")
    parser.add_argument("--max-growth", type=float, default=0.10, help="RSS growth (start→end) that fails")
    parser.add_argument("--session-ttl", type=float, default=20.0, help="server session TTL in seconds")
    parser.add_argument("--startup-timeout", type=float, default=120.0, help="seconds to wait for /readyz")
    parser.add_argument("--json", action="store_true", help="also print the results as one JSON object")
    args = parser.parse_args(argv)
    for name in ("duration", "recognize_duration"):
        if not 0 <= getattr(args, name) <= MAX_PHASE_S:
            parser.error(f"--{name.replace('_', '-')} must be in [0, {MAX_PHASE_S:g}]")
    if not 0.5 <= args.sample_every <= 60:
        parser.error("--sample-every must be in [0.5, 60]")

    port = free_port()
    url = f"http://{HOST}:{port}"
    with tempfile.TemporaryDirectory(prefix="activeface-soak-") as tmp:
        log = Path(tmp) / "server.log"
        server = start_server(Path(tmp) / "data", port, log, session_ttl_s=args.session_ttl)
        try:
            try:
                wait_ready(url, server, args.startup_timeout)
            except RuntimeError as exc:
                print(f"soak: {exc}\n{log.read_text(errors='replace')[-4000:]}", file=sys.stderr)
                return 2
            enroll_people(url)
            samples = RssSamples(pid=server.pid)
            samples.sample()
            reports = asyncio.run(soak(args, url, samples))
            alive = server.poll() is None
            sessions = active_sessions(url)
        finally:
            stop_server(server)
        server_log = log.read_text(errors="replace")

    warmup, measured = reports[0], reports[1:]
    for report in measured:
        print(report.format_text(), end="\n\n")
    print(f"warm-up: next-move, {args.robots} robots, {warmup.elapsed_s:.1f} s, {warmup.requests} requests")
    print(
        f"server RSS (MB): idle {samples.values[0]:.1f}, start {samples.start:.1f}, peak {samples.peak:.1f}, "
        f"end {samples.end:.1f}; growth {samples.growth * 100:+.1f} % "
        f"(limit {args.max_growth * 100:.0f} %, {len(samples.values) - samples.start_index} samples)"
    )
    trace = " ".join(f"{v:.0f}" for v in samples.values[samples.start_index :])
    print(f"RSS samples (MB, every {args.sample_every:g} s): {trace}")
    print(f"sessions live at the end: {sessions} (TTL {args.session_ttl:g} s)")
    errors = {f"{r.scenario}:{k}": v for r in measured for k, v in r.errors.items()}
    failures = []
    if errors:
        failures.append(f"request errors {errors}")
    if samples.growth >= args.max_growth:
        failures.append(f"RSS grew {samples.growth * 100:.1f} %")
    if not alive:
        failures.append("the server died during the run")
    if args.json:
        print(
            json.dumps(
                {
                    "robots": args.robots,
                    "reports": [r.to_dict() for r in measured],
                    "rss_mb": {
                        "idle": samples.values[0],
                        "start": samples.start,
                        "peak": samples.peak,
                        "end": samples.end,
                        "samples": [round(v, 1) for v in samples.values],
                    },
                    "rss_growth": round(samples.growth, 4),
                    "active_sessions": sessions,
                    "failures": failures,
                },
                indent=2,
            )
        )
    if failures:
        tail = "\n".join(server_log.splitlines()[-40:])
        print(f"soak FAILED: {'; '.join(failures)}\n--- server log (tail) ---\n{tail}", file=sys.stderr)
        return 1
    print("soak OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
