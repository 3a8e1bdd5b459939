"""Processes and plumbing for the scale-out scenarios: service replicas, a private redis-server, a TCP
proxy that can be cut, and a unique PostgreSQL schema / Redis key prefix per run.

Everything binds 127.0.0.1. Every process started here is started by this module, in its own process
group, and ended by its own pid (:meth:`Replica.kill`, :meth:`RedisServer.kill`); nothing is ended by name.

Usage::

    models = prepare_models(run_dir / "models")
    with PostgresSchema(PG_URL) as schema, RedisPrefix(REDIS_URL) as prefix:
        replica = Replica(
            "r1", run_dir=run_dir, models_dir=models,
            env={"ACTIVEFACE_GALLERY_URL": schema.url, "ACTIVEFACE_SESSIONS_URL": REDIS_URL,
                 "ACTIVEFACE_SESSIONS_KEY_PREFIX": prefix.prefix},
        )
        replica.start(); replica.wait_ready()
        ...
        replica.kill()            # SIGKILL: no shutdown hook runs
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType

import httpx

__all__ = [
    "POSTGRES_URL",
    "PYTHON",
    "REDIS_URL",
    "REPO",
    "BackendMissing",
    "Nginx",
    "PostgresSchema",
    "RedisPrefix",
    "RedisServer",
    "Replica",
    "TcpProxy",
    "check_postgres",
    "check_redis",
    "free_port",
    "prepare_models",
    "render_nginx_conf",
    "url_with_host_port",
]

REPO = Path(__file__).resolve().parents[2]
# The interpreter running the tests / the bench is the venv's: replicas run on the same one.
PYTHON = sys.executable
POSTGRES_URL = os.environ.get("ACTIVEFACE_TEST_POSTGRES_URL", "postgresql://postgres@127.0.0.1:5432/test")
REDIS_URL = os.environ.get("ACTIVEFACE_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")


class BackendMissing(RuntimeError):
    """A server or binary a scenario needs is not reachable here."""


def free_port() -> int:
    """A loopback TCP port nobody listens on right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def url_with_host_port(url: str, *, host: str, port: int) -> str:
    """``url`` with its host:port replaced (user, password, path and query kept)."""
    parts = httpx.URL(url)
    return str(parts.copy_with(host=host, port=port))


def check_postgres(url: str = POSTGRES_URL) -> None:
    import psycopg

    try:
        psycopg.connect(url, connect_timeout=3).close()
    except psycopg.OperationalError as exc:
        raise BackendMissing(f"PostgreSQL at {httpx.URL(url).host}:{httpx.URL(url).port}: {exc}") from exc


def check_redis(url: str = REDIS_URL) -> None:
    import redis

    client = redis.Redis.from_url(url, socket_connect_timeout=2, socket_timeout=2)
    try:
        client.ping()
    except redis.exceptions.RedisError as exc:
        raise BackendMissing(f"Redis at {url}: {exc}") from exc
    finally:
        client.close()


def prepare_models(cache_dir: Path) -> Path:
    """Convert the shipped models once into ``cache_dir`` (replicas then only read them)."""
    from service.vision.models import MANIFEST, prepare_model

    for spec in MANIFEST.values():
        prepare_model(spec, cache_dir=cache_dir)
    return cache_dir


def _clean_env(extra: Mapping[str, str]) -> dict[str, str]:
    # The caller's own ACTIVEFACE_* settings must not leak into a replica's configuration.
    env = {k: v for k, v in os.environ.items() if not k.startswith("ACTIVEFACE_")}
    env.update(extra)
    return env


class Replica:
    """One ``python -m service`` process on a loopback port; its log goes to ``<run_dir>/<name>.log``.

    ``env`` holds the ``ACTIVEFACE_*`` settings (gallery and sessions URLs, key prefix ...); the data dir,
    model cache, one onnxruntime thread and INFO logs are set here. :meth:`start` may be called again after
    :meth:`kill` / :meth:`stop`: same port, same data dir (a restart).
    """

    def __init__(
        self,
        name: str,
        *,
        run_dir: Path,
        models_dir: Path,
        env: Mapping[str, str] | None = None,
        port: int | None = None,
        threads: int = 1,
    ) -> None:
        self.name = name
        self.port = port or free_port()
        self.data_dir = run_dir / name
        self.log_path = run_dir / f"{name}.log"
        self._env = _clean_env(
            {
                "ACTIVEFACE_DATA_DIR": str(self.data_dir),
                "ACTIVEFACE_MODEL_CACHE_DIR": str(models_dir),
                "ACTIVEFACE_THREADS": str(threads),
                "ACTIVEFACE_LOG_LEVEL": "INFO",
                **(env or {}),
            }
        )
        self._proc: subprocess.Popen[bytes] | None = None
        self.starts = 0

    def __repr__(self) -> str:
        return f"Replica({self.name!r}, port={self.port}, pid={self.pid})"

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def start(self) -> None:
        if self.running:
            raise RuntimeError(f"{self!r} is already running")
        self.data_dir.mkdir(parents=True, exist_ok=True)
        log = self.log_path.open("ab")
        log.write(f"--- start {self.starts + 1} at {time.time():.3f}\n".encode())
        log.flush()
        self._proc = subprocess.Popen(
            [PYTHON, "-m", "service", "--host", "127.0.0.1", "--port", str(self.port)],
            cwd=REPO,
            env=self._env,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # its own process group: our signals never reach the caller
        )
        log.close()
        self.starts += 1

    def wait_ready(self, *, timeout: float = 90.0) -> float:
        """Poll ``/readyz`` until 200; returns the seconds waited. Raises if the process exits or hangs."""
        started = time.monotonic()
        deadline = started + timeout
        with httpx.Client(timeout=2.0) as client:
            while True:
                if self._proc is None or self._proc.poll() is not None:
                    raise RuntimeError(
                        f"{self!r} exited during start-up; see {self.log_path}:\n{self.log_tail()}"
                    )
                try:
                    if client.get(f"{self.url}/readyz").status_code == 200:
                        return time.monotonic() - started
                except httpx.HTTPError:
                    pass
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{self!r} not ready after {timeout:.0f} s; see {self.log_path}")
                time.sleep(0.05)

    def kill(self) -> None:
        """SIGKILL (``kill -9``) and reap: no lifespan shutdown, no flush, nothing graceful."""
        if self._proc is not None and self._proc.poll() is None:
            os.kill(self._proc.pid, signal.SIGKILL)
            self._proc.wait(timeout=10)

    def stop(self, *, timeout: float = 15.0) -> None:
        """SIGTERM (uvicorn's graceful shutdown), then SIGKILL if it has not exited within ``timeout``."""
        if self._proc is not None and self._proc.poll() is None:
            os.kill(self._proc.pid, signal.SIGTERM)
            try:
                self._proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.kill()

    def log_tail(self, lines: int = 30) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


class RedisServer:
    """A private ``redis-server`` on a loopback port, with no persistence, that can be killed and restarted.

    Other users of the machine's Redis are unaffected: this is a separate process on its own port.
    """

    def __init__(self, *, run_dir: Path, port: int | None = None, binary: str = "redis-server") -> None:
        self.port = port or free_port()
        self._binary = binary
        self._log = run_dir / f"redis-{self.port}.log"
        self._proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self, *, timeout: float = 10.0) -> None:
        import redis

        with self._log.open("ab") as log:
            try:
                self._proc = subprocess.Popen(
                    [
                        self._binary, "--port", str(self.port), "--bind", "127.0.0.1",
                        "--save", "", "--appendonly", "no", "--daemonize", "no",
                    ],
                    stdin=subprocess.DEVNULL,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    start_new_session=True,
                )  # fmt: skip
            except FileNotFoundError as exc:
                raise BackendMissing(f"{self._binary} is not installed") from exc
        deadline = time.monotonic() + timeout
        client = redis.Redis(host="127.0.0.1", port=self.port, socket_connect_timeout=0.5)
        try:
            while True:
                try:
                    client.ping()
                    return
                except redis.exceptions.ConnectionError:
                    if self._proc.poll() is not None or time.monotonic() > deadline:
                        raise BackendMissing(f"private redis-server did not start; see {self._log}") from None
                    time.sleep(0.05)
        finally:
            client.close()

    def pause(self) -> None:
        """SIGSTOP: a stalled server. Connections stay open and commands are never answered."""
        if self._proc is not None and self._proc.poll() is None:
            os.kill(self._proc.pid, signal.SIGSTOP)

    def resume(self) -> None:
        """SIGCONT after :meth:`pause`: the server answers again (what was queued, then the rest)."""
        if self._proc is not None and self._proc.poll() is None:
            os.kill(self._proc.pid, signal.SIGCONT)

    def kill(self) -> None:
        """SIGKILL: every connection drops, every key is gone (no persistence)."""
        if self._proc is not None and self._proc.poll() is None:
            os.kill(self._proc.pid, signal.SIGKILL)
            self._proc.wait(timeout=10)


class TcpProxy:
    """A loopback TCP forwarder ``127.0.0.1:port -> target`` whose link can be cut, frozen and restored.

    :meth:`cut` stops listening and aborts every open connection (the peers see a reset, new connections
    are refused): from the client's side this is the server stopping. :meth:`freeze_after` arms a
    partition instead: once a client sends bytes containing a pattern (say ``LOCK TABLE changes``), those
    are forwarded and then nothing more, in either direction, on any connection; closes are not passed on
    either, and new connections are accepted and black-holed. The server is left holding a session that
    never hears from its client again, as in a network partition or a replica paused by its VM.
    :meth:`restore` ends a freeze (aborting what it held) and listens again. It runs an asyncio loop on a
    thread of its own.
    """

    def __init__(self, *, target_host: str, target_port: int, port: int | None = None) -> None:
        self.port = port or free_port()
        self._target = (target_host, target_port)
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name=f"proxy-{self.port}", daemon=True)
        self._server: asyncio.AbstractServer | None = None
        self._writers: set[asyncio.StreamWriter] = set()
        self.connections = 0
        self._freeze_on: bytes | None = None
        self._frozen = threading.Event()
        #: time.monotonic() when the freeze began (None: not frozen).
        self.frozen_at: float | None = None

    def __enter__(self) -> TcpProxy:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def start(self) -> None:
        self._thread.start()
        self.restore()

    def cut(self) -> None:
        self._call(self._cut())

    def restore(self) -> None:
        self._call(self._unfreeze())
        self._call(self._listen())

    def freeze_after(self, pattern: bytes) -> None:
        """Freeze every connection right after the next client bytes containing ``pattern`` are forwarded."""
        self._freeze_on = pattern

    def wait_frozen(self, timeout: float) -> bool:
        return self._frozen.wait(timeout)

    def close(self) -> None:
        if self._thread.is_alive():
            self._call(self._cut())
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(5)
        self._loop.close()

    # --- on the loop ----------------------------------------------------------------------------------------
    def _call(self, coro: object) -> None:
        asyncio.run_coroutine_threadsafe(coro, self._loop).result(10)  # type: ignore[arg-type]

    async def _listen(self) -> None:
        if self._server is None:
            self._server = await asyncio.start_server(
                self._handle, "127.0.0.1", self.port, reuse_address=True
            )

    async def _cut(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None
        for writer in list(self._writers):
            writer.transport.abort()  # RST, not FIN: like a server process that died
        self._writers.clear()

    async def _unfreeze(self) -> None:
        if self._frozen.is_set():
            for writer in list(self._writers):
                writer.transport.abort()
            self._writers.clear()
            self._frozen.clear()
            self.frozen_at = None

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self._frozen.is_set():
            # Partitioned: the connection is accepted (the kernel did) and then hears nothing, ever.
            self._writers.add(writer)
            with contextlib.suppress(ConnectionError, OSError):
                while await reader.read(65536):
                    pass
            return
        try:
            up_reader, up_writer = await asyncio.open_connection(*self._target)
        except OSError:
            writer.transport.abort()
            return
        self.connections += 1
        self._writers.update((writer, up_writer))

        async def pipe(src: asyncio.StreamReader, dst: asyncio.StreamWriter, *, upstream: bool) -> None:
            try:
                while data := await src.read(65536):
                    if self._frozen.is_set():
                        continue  # read and dropped: neither side hears the other again
                    if upstream and self._freeze_on is not None and self._freeze_on in data:
                        # Frozen before forwarding, so the server's answer to these bytes is dropped too.
                        self._freeze_on = None
                        self.frozen_at = time.monotonic()
                        self._frozen.set()
                    dst.write(data)
                    await dst.drain()
            except (ConnectionError, OSError):
                pass
            finally:
                if not self._frozen.is_set():  # a partition passes no close on
                    with contextlib.suppress(Exception):
                        dst.close()

        await asyncio.gather(pipe(reader, up_writer, upstream=True), pipe(up_reader, writer, upstream=False))
        if not self._frozen.is_set():
            self._writers.discard(writer)
            self._writers.discard(up_writer)


class PostgresSchema:
    """A schema name unique to this run (the store creates it); dropped with everything in it on exit."""

    def __init__(self, base_url: str = POSTGRES_URL, *, prefix: str = "activeface_scaleout") -> None:
        self.base_url = base_url
        self.name = f"{prefix}_{uuid.uuid4().hex[:12]}"

    def __enter__(self) -> PostgresSchema:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.drop()

    def url(self, *, host: str | None = None, port: int | None = None) -> str:
        """The gallery URL (``?schema=``), optionally through another host:port (a proxy)."""
        base = self.base_url
        if host is not None and port is not None:
            base = url_with_host_port(base, host=host, port=port)
        return f"{base}{'&' if '?' in base else '?'}schema={self.name}"

    def drop(self) -> None:
        import psycopg
        from psycopg import sql

        with psycopg.connect(self.base_url, autocommit=True, connect_timeout=5) as conn:
            conn.execute(sql.SQL("DROP SCHEMA IF EXISTS {} CASCADE").format(sql.Identifier(self.name)))


class RedisPrefix:
    """A session key prefix unique to this run; its keys are deleted on exit."""

    def __init__(self, url: str = REDIS_URL) -> None:
        self.url = url
        self.prefix = f"activeface:scaleout:{uuid.uuid4().hex[:12]}:"

    def __enter__(self) -> RedisPrefix:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.drop()

    def keys(self) -> int:
        import redis

        client = redis.Redis.from_url(self.url, socket_timeout=5)
        try:
            return sum(1 for _ in client.scan_iter(match=self.prefix + "*", count=1000))
        finally:
            client.close()

    def drop(self) -> None:
        import redis

        client = redis.Redis.from_url(self.url, socket_timeout=5)
        try:
            keys = list(client.scan_iter(match=self.prefix + "*", count=1000))
            if keys:
                client.delete(*keys)
        except redis.exceptions.RedisError:
            pass  # the shared Redis is gone: nothing of ours can be left to delete there either
        finally:
            client.close()


NGINX_CONF = REPO / "deploy" / "nginx.conf"
# The one upstream server line of deploy/nginx.conf (compose's service name "api").
_NGINX_UPSTREAM = "server api:8080 max_fails=1 fail_timeout=5s;"


def render_nginx_conf(
    *, upstreams: list[str], listen_port: int, work_dir: Path, source: Path = NGINX_CONF
) -> str:
    """``deploy/nginx.conf`` for a local run: the compose upstream replaced by ``upstreams`` (host:port),
    listening on 127.0.0.1 only, temp files under ``work_dir``. Everything else is the file as shipped."""
    conf = source.read_text()
    if _NGINX_UPSTREAM not in conf or "listen 8080;" not in conf or "\nhttp {" not in conf:
        raise ValueError(f"{source} no longer has the lines this renderer replaces; update render_nginx_conf")
    servers = "\n        ".join(f"server {u} max_fails=1 fail_timeout=5s;" for u in upstreams)
    temp = " ".join(
        f"{kind}_temp_path {work_dir / kind};"
        for kind in ("client_body", "proxy", "fastcgi", "uwsgi", "scgi")
    )
    conf = conf.replace(_NGINX_UPSTREAM, servers).replace("listen 8080;", f"listen 127.0.0.1:{listen_port};")
    return conf.replace("\nhttp {", f"\nhttp {{\n    {temp}", 1)


class Nginx:
    """nginx running ``deploy/nginx.conf`` in front of local replicas (a binary found on PATH or given)."""

    def __init__(self, *, binary: str, run_dir: Path, upstreams: list[str], port: int | None = None) -> None:
        self.binary = binary
        self.port = port or free_port()
        self.dir = run_dir / f"nginx-{self.port}"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.conf = self.dir / "nginx.conf"
        self.conf.write_text(render_nginx_conf(upstreams=upstreams, listen_port=self.port, work_dir=self.dir))
        self._proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def _cmd(self, *extra: str) -> list[str]:
        return [
            self.binary, "-p", str(self.dir), "-c", str(self.conf), "-e", str(self.dir / "error.log"),
            "-g", f"pid {self.dir / 'nginx.pid'}; daemon off;", *extra,
        ]  # fmt: skip

    def test_config(self) -> subprocess.CompletedProcess[str]:
        """``nginx -t``: parse the rendered configuration, resolve the upstreams, open nothing."""
        return subprocess.run(self._cmd("-t"), capture_output=True, text=True, timeout=30, check=False)

    def start(self, *, timeout: float = 10.0) -> None:
        log = (self.dir / "stdout.log").open("ab")
        self._proc = subprocess.Popen(
            self._cmd(),
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        log.close()
        deadline = time.monotonic() + timeout
        with httpx.Client(timeout=1.0) as client:
            while True:
                try:
                    if client.get(f"{self.url}/nginx-health").status_code == 200:
                        return
                except httpx.HTTPError:
                    pass
                if self._proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"nginx did not start; see {self.dir}")
                time.sleep(0.05)

    def stop(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            os.kill(self._proc.pid, signal.SIGQUIT)  # graceful: the master waits for its workers
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(self._proc.pid, signal.SIGKILL)  # our own process group (master + workers)
                self._proc.wait(timeout=10)
