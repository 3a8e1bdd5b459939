"""Private PostgreSQL and Redis servers for stall tests: started on a free loopback port, then SIGSTOPped.

Never the shared system services: a stopped server stalls every client, so each test suite stops only
processes it started itself (a cluster in a temporary directory, a redis-server with no persistence).
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path

__all__ = ["PrivateServer", "free_port", "private_postgres", "private_redis", "stopped"]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@dataclass(frozen=True, slots=True)
class PrivateServer:
    url: str
    pid: int  # the server's main process; its children are stopped with it


def _children(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        # "pid (comm) state ppid ...": comm may hold spaces, so split after the closing parenthesis.
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            found.append(int(entry.name))
    return found


@contextmanager
def stopped(server: PrivateServer) -> Iterator[None]:
    """SIGSTOP the server and its worker processes; SIGCONT them afterwards, whatever happens."""
    pids = [server.pid, *_children(server.pid)]
    for pid in pids:
        os.kill(pid, signal.SIGSTOP)
    try:
        yield
    finally:
        for pid in pids:
            with suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)


def _wait_port(port: int, *, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return
        except OSError:
            time.sleep(0.05)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout} s")


@contextmanager
def private_redis() -> Iterator[PrivateServer]:
    binary = shutil.which("redis-server")
    if binary is None:
        raise FileNotFoundError("redis-server is not installed")
    port = free_port()
    process = subprocess.Popen(
        [binary, "--port", str(port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        _wait_port(port, timeout=10)
        yield PrivateServer(url=f"redis://127.0.0.1:{port}/0", pid=process.pid)
    finally:
        os.kill(process.pid, signal.SIGCONT)
        process.terminate()
        process.wait(timeout=10)


def _as_postgres_user(command: list[str]) -> list[str]:
    # initdb and postgres refuse to run as root; run them as the postgres (or nobody) account then.
    if os.geteuid() != 0:
        return command
    for user in ("postgres", "nobody"):
        try:
            import pwd

            pwd.getpwnam(user)
        except KeyError:
            continue
        return ["runuser", "-u", user, "--", *command]
    raise PermissionError("running as root and no unprivileged user to run PostgreSQL as")


@contextmanager
def private_postgres() -> Iterator[PrivateServer]:
    """A fresh cluster in a temporary directory (trust auth, user ``postgres``), on loopback only."""
    initdb, pg_ctl = shutil.which("initdb"), shutil.which("pg_ctl")
    if initdb is None or pg_ctl is None:
        raise FileNotFoundError("initdb / pg_ctl are not installed")
    # Not pytest's tmp_path: its parents are private to the test user, and the server may run as another.
    root = Path(tempfile.mkdtemp(prefix="activeface-pg-"))
    root.chmod(0o777)
    data = root / "data"
    port = free_port()
    subprocess.run(
        _as_postgres_user([initdb, "-D", str(data), "-U", "postgres", "-A", "trust", "--no-sync"]),
        check=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        timeout=120,
    )
    options = f"-p {port} -c listen_addresses=127.0.0.1 -k {root} -c fsync=off"
    subprocess.run(
        _as_postgres_user([pg_ctl, "-D", str(data), "-o", options, "-l", str(root / "log"), "-w", "start"]),
        check=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        timeout=120,
    )
    try:
        pid = int((data / "postmaster.pid").read_text().splitlines()[0])
        yield PrivateServer(url=f"postgresql://postgres@127.0.0.1:{port}/postgres", pid=pid)
    finally:
        with suppress(ProcessLookupError, UnboundLocalError):
            os.kill(pid, signal.SIGCONT)
        subprocess.run(
            _as_postgres_user([pg_ctl, "-D", str(data), "-m", "immediate", "stop"]),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            timeout=60,
            check=False,
        )
        shutil.rmtree(root, ignore_errors=True)
