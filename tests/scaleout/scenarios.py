"""The scale-out scenarios, each a function returning a result record: run in full by
``python -m bench.scaleout`` (which prints the tables) and at reduced size by ``tests/scaleout`` (which
asserts on the records).

* :func:`baseline` — the decisions of a single embedded process (SQLite, in-memory sessions).
* :func:`consistency` — robots whose consecutive frames go to different replicas decide the same.
* :func:`propagation` — enroll through one replica, recognized by the others; delete, gone everywhere.
* :func:`replica_kill` — ``kill -9`` one replica under load: failover, no session lost, then restart.
* :func:`redis_outage` — session endpoints 503 + Retry-After while recognition keeps answering.
* :func:`postgres_outage` — recognition from the in-memory index, enrollment 503, catch-up after.
* :func:`postgres_freeze` — one replica's connection frozen mid-write holding the ``changes`` lock: the
  others' writes come back within the server-side bound, the frozen replica's readiness says so.
* :func:`durability` — ``kill -9`` during an enrollment burst, restart: every acknowledged write present.
* :func:`throughput` — frames/s with the same robots on 1 and on N replicas.

A :class:`Cluster` is N replicas sharing one PostgreSQL schema and one Redis key prefix.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import random
import statistics
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import httpx
import numpy as np

from clients.sdk import ActiveFaceClient, APIError, RetryPolicy, TransportError
from evaluation.datasets import Dataset
from tests.scaleout.fleet import (
    GALLERY_IMAGES,
    Fleet,
    RobotSpec,
    SessionLost,
    SessionOutcome,
    Step,
    enroll_gallery,
    run_session,
)
from tests.scaleout.harness import (
    POSTGRES_URL,
    REDIS_URL,
    PostgresSchema,
    RedisPrefix,
    RedisServer,
    Replica,
    TcpProxy,
)

__all__ = [
    "Cluster",
    "ConsistencyResult",
    "DuplicateResult",
    "DurabilityResult",
    "KillResult",
    "PostgresFreezeResult",
    "PostgresOutageResult",
    "Probe",
    "PropagationResult",
    "RedisOutageResult",
    "ThroughputResult",
    "astronaut_jpeg",
    "baseline",
    "consistency",
    "duplicate_enrolment",
    "durability",
    "postgres_freeze",
    "postgres_outage",
    "propagation",
    "redis_outage",
    "replica_kill",
    "start_cluster",
    "throughput",
]

_NO_RETRY = RetryPolicy(attempts=1)
_TIMEOUT = httpx.Timeout(30.0, connect=2.0)


def astronaut_jpeg() -> bytes:
    """A real face that is none of the fixture persons (scikit-image's bundled photo), as JPEG."""
    from skimage import data

    ok, encoded = cv2.imencode(".jpg", cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2BGR))  # type: ignore[no-untyped-call]
    assert ok
    return encoded.tobytes()


# --- clusters ---------------------------------------------------------------------------------------------


@dataclass
class Cluster:
    """Replicas sharing one gallery schema and one session key prefix (plus what they were started with)."""

    replicas: list[Replica]
    schema: PostgresSchema
    sessions: RedisPrefix
    proxies: list[TcpProxy] = field(default_factory=list)  # per replica, when started with pg_proxies
    redis: RedisServer | None = None  # the private redis-server, when started with private_redis
    person_ids: dict[str, str] = field(default_factory=dict)
    ready_s: float = 0.0

    @property
    def urls(self) -> list[str]:
        return [r.url for r in self.replicas]

    def client(self, index: int) -> ActiveFaceClient:
        return ActiveFaceClient(self.replicas[index].url, retry=_NO_RETRY, timeout=_TIMEOUT)


@contextmanager
def start_cluster(
    *,
    run_dir: Path,
    models_dir: Path,
    replicas: int,
    dataset: Dataset,
    postgres_url: str = POSTGRES_URL,
    redis_url: str = REDIS_URL,
    private_redis: bool = False,
    pg_proxies: bool = False,
    name: str = "replica",
) -> Iterator[Cluster]:
    """Start ``replicas`` processes on one fresh schema and key prefix, enroll the fixture gallery through
    replica 0 and wait until every replica recognizes it. Everything is stopped and dropped on exit.

    ``private_redis`` runs the sessions on a redis-server of our own (so it can be killed);
    ``pg_proxies`` puts a :class:`TcpProxy` between each replica and PostgreSQL (so its link can be cut).
    """
    with ExitStack() as stack:
        schema = stack.enter_context(PostgresSchema(postgres_url))
        redis_server: RedisServer | None = None
        if private_redis:
            redis_server = RedisServer(run_dir=run_dir)
            redis_server.start()
            stack.callback(redis_server.kill)
            redis_url = redis_server.url
        prefix = stack.enter_context(RedisPrefix(redis_url))
        proxies: list[TcpProxy] = []
        procs: list[Replica] = []
        pg = httpx.URL(postgres_url)
        for i in range(replicas):
            gallery_url = schema.url()
            if pg_proxies:
                proxy = stack.enter_context(TcpProxy(target_host=pg.host, target_port=pg.port or 5432))
                proxies.append(proxy)
                gallery_url = schema.url(host="127.0.0.1", port=proxy.port)
            procs.append(
                Replica(
                    f"{name}{i + 1}",
                    run_dir=run_dir,
                    models_dir=models_dir,
                    env={
                        "ACTIVEFACE_GALLERY_URL": gallery_url,
                        "ACTIVEFACE_SESSIONS_URL": redis_url,
                        "ACTIVEFACE_SESSIONS_KEY_PREFIX": prefix.prefix,
                    },
                )
            )
        # Stop in reverse (after the schema drop is registered, so it runs last).
        for replica in procs:
            stack.callback(replica.stop)
        started = time.monotonic()
        # Replica 0 first: it migrates the schema; the others then start together.
        procs[0].start()
        procs[0].wait_ready()
        for replica in procs[1:]:
            replica.start()
        for replica in procs[1:]:
            replica.wait_ready()
        cluster = Cluster(
            replicas=procs, schema=schema, sessions=prefix, proxies=proxies, redis=redis_server,
            ready_s=time.monotonic() - started,
        )  # fmt: skip
        with cluster.client(0) as client:
            cluster.person_ids = enroll_gallery(client, dataset)
        for i in range(replicas):
            wait_recognized(cluster, i, dataset, timeout=10.0)
        yield cluster


def wait_recognized(cluster: Cluster, index: int, dataset: Dataset, *, timeout: float) -> None:
    """Block until replica ``index`` recognizes every gallery person (its index has synced)."""
    deadline = time.monotonic() + timeout
    with cluster.client(index) as client:
        for name, relative in GALLERY_IMAGES.items():
            while _recognized_name(client, (dataset.root / relative).read_bytes()) != name:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{cluster.replicas[index]!r} does not recognize {name}")
                time.sleep(0.05)


def _recognized_name(client: ActiveFaceClient, image: bytes) -> str | None:
    faces = client.recognize(image).faces
    return faces[0].identity.name if faces and faces[0].identity else None


def _recognized_id(client: ActiveFaceClient, image: bytes) -> str | None:
    faces = client.recognize(image).faces
    return faces[0].identity.person_id if faces and faces[0].identity else None


# --- decisions --------------------------------------------------------------------------------------------


def baseline(
    *, run_dir: Path, models_dir: Path, dataset: Dataset, specs: Sequence[RobotSpec]
) -> dict[str, tuple[Step, ...]]:
    """Every spec's decisions from ONE embedded process (SQLite gallery, in-memory sessions), in turn."""
    replica = Replica("single", run_dir=run_dir, models_dir=models_dir)
    replica.start()
    try:
        replica.wait_ready()
        with ActiveFaceClient(replica.url, retry=_NO_RETRY, timeout=_TIMEOUT) as client:
            enroll_gallery(client, dataset)
        with Fleet([replica.url]) as fleet:
            return {s.key: run_session(fleet, dataset, s).steps for s in specs}
    finally:
        replica.stop()


@dataclass(frozen=True, slots=True)
class ConsistencyResult:
    robots: int
    replicas: int
    sessions: int
    frames: int
    matching: int  # sessions whose every decision equals the single-process run's
    mismatched: tuple[str, ...]
    round_robin_ok: bool  # no two consecutive frames of a session answered by the same replica
    replicas_used: tuple[int, ...]  # frames answered per replica
    sessions_in_redis: int
    seconds: float


def consistency(
    cluster: Cluster,
    dataset: Dataset,
    specs: Sequence[RobotSpec],
    expected: dict[str, tuple[Step, ...]],
    *,
    robots: int,
    sessions_per_robot: int = 1,
) -> ConsistencyResult:
    """All robots at once, each running its sessions back to back; robot ``i``'s frame ``k`` of its
    session ``j`` goes to replica ``(i + j + k) % n``."""
    plans = _plans(specs, robots=robots, sessions_per_robot=sessions_per_robot)
    started = time.perf_counter()
    outcomes, lost = _run_robots(cluster.urls, dataset, plans)
    elapsed = time.perf_counter() - started
    n = len(cluster.replicas)
    used = [0] * n
    for o in outcomes:
        for r in o.replicas:
            used[r] += 1
    mismatched = tuple(o.spec.key for o in outcomes if o.steps != expected[o.spec.key]) + tuple(lost)
    return ConsistencyResult(
        robots=robots,
        replicas=n,
        sessions=len(outcomes),
        frames=sum(len(o.steps) for o in outcomes),
        matching=len(outcomes) - len(mismatched),
        mismatched=mismatched,
        round_robin_ok=n == 1 or all(a != b for o in outcomes for a, b in itertools.pairwise(o.replicas)),
        replicas_used=tuple(used),
        sessions_in_redis=cluster.sessions.keys(),
        seconds=elapsed,
    )


def _plans(specs: Sequence[RobotSpec], *, robots: int, sessions_per_robot: int) -> list[list[RobotSpec]]:
    """Robot ``i``'s sessions: consecutive specs from ``i * sessions_per_robot``, wrapping around."""
    return [
        [specs[(i * sessions_per_robot + j) % len(specs)] for j in range(sessions_per_robot)]
        for i in range(robots)
    ]


def _run_robots(
    urls: Sequence[str],
    dataset: Dataset,
    plans: Sequence[Sequence[RobotSpec]],
    *,
    on_frame: Callable[[], None] | None = None,
) -> tuple[list[SessionOutcome], list[str]]:
    """Robot ``i`` runs the sessions ``plans[i]`` one after the other, all robots concurrently.

    Returns the finished sessions and the keys of the lost ones (a robot goes on after a lost session).
    """

    def robot(i: int) -> tuple[list[SessionOutcome], list[str]]:
        done: list[SessionOutcome] = []
        lost: list[str] = []
        with Fleet(urls) as fleet:
            for j, spec in enumerate(plans[i]):
                try:
                    done.append(run_session(fleet, dataset, spec, offset=i + j, on_frame=on_frame))
                except SessionLost as exc:
                    lost.append(f"{spec.key}: {exc}")
        return done, lost

    with ThreadPoolExecutor(max_workers=len(plans)) as pool:
        results = list(pool.map(robot, range(len(plans))))
    return [o for done, _ in results for o in done], [k for _, lost in results for k in lost]


# --- propagation ------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PropagationResult:
    rounds: int
    enroll_to_visible_s: tuple[float, ...]  # per round, the slowest of the other replicas
    delete_to_gone_s: tuple[float, ...]
    max_enroll_s: float
    max_delete_s: float


def propagation(cluster: Cluster, *, rounds: int = 1, timeout: float = 5.0) -> PropagationResult:
    """Enroll a new face through replica 0, poll the others' ``/v1/recognize`` until they name it; then
    delete it through the last replica and poll the others until they no longer do."""
    image = astronaut_jpeg()
    n = len(cluster.replicas)
    enroll_s: list[float] = []
    delete_s: list[float] = []
    with ExitStack() as stack:
        clients = [stack.enter_context(cluster.client(i)) for i in range(n)]
        for _ in range(rounds):
            person = clients[0].create_person(f"astronaut-{uuid.uuid4().hex[:8]}")
            clients[0].add_face(person.id, image)
            t0 = time.perf_counter()
            enroll_s.append(_wait_all(clients[1:], image, person.id, present=True, t0=t0, timeout=timeout))
            clients[-1].delete_person(person.id)
            t0 = time.perf_counter()
            delete_s.append(_wait_all(clients[:-1], image, person.id, present=False, t0=t0, timeout=timeout))
    return PropagationResult(
        rounds=rounds,
        enroll_to_visible_s=tuple(enroll_s),
        delete_to_gone_s=tuple(delete_s),
        max_enroll_s=max(enroll_s),
        max_delete_s=max(delete_s),
    )


def _wait_all(
    clients: Sequence[ActiveFaceClient],
    image: bytes,
    person_id: str,
    *,
    present: bool,
    t0: float,
    timeout: float,
) -> float:
    """Seconds from ``t0`` until every client's ``/v1/recognize`` of ``image`` names ``person_id``
    (``present``) or no longer does; polled in parallel; inf on timeout."""

    def one(client: ActiveFaceClient) -> float:
        while time.perf_counter() - t0 < timeout:
            if (_recognized_id(client, image) == person_id) == present:
                return time.perf_counter() - t0
            time.sleep(0.01)
        return float("inf")

    with ThreadPoolExecutor(max_workers=len(clients)) as pool:
        return max(pool.map(one, clients))


# --- kill -9 a replica under load -------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class KillResult:
    robots: int
    sessions: int
    completed: int
    lost: int
    mismatched: tuple[str, ...]
    frames: int
    frames_before_kill: int
    failovers: int  # frames sent to another replica because their round-robin one failed
    recovered: int  # answers read back from Redis after the connection died mid-frame
    victim: str
    restart_ready_s: float
    restarted_serves: bool  # the restarted replica loaded the gallery and ran a session correctly


def replica_kill(
    cluster: Cluster,
    dataset: Dataset,
    specs: Sequence[RobotSpec],
    expected: dict[str, tuple[Step, ...]],
    *,
    robots: int,
    sessions_per_robot: int,
    kill_after_frames: int,
    victim: int = 1,
    via: Sequence[str] | None = None,
) -> KillResult:
    """Robots run sessions back to back; after ``kill_after_frames`` answered frames, SIGKILL ``victim``.

    The robots send each frame to the next replica themselves, or, with ``via=[url]``, everything to one
    load balancer (nginx) that spreads them.
    """
    plans = _plans(specs, robots=robots, sessions_per_robot=sessions_per_robot)
    lock = threading.Lock()
    frames = [0]
    killed_at = [0]
    target = cluster.replicas[victim]

    def on_frame() -> None:
        with lock:
            frames[0] += 1
            if frames[0] == kill_after_frames:
                target.kill()
                killed_at[0] = frames[0]

    outcomes, lost = _run_robots(list(via) if via else cluster.urls, dataset, plans, on_frame=on_frame)
    if target.running:  # the load ended before the kill frame: kill now, so the restart is still shown
        target.kill()
    mismatched = tuple(o.spec.key for o in outcomes if o.steps != expected[o.spec.key])
    target.start()
    ready_s = target.wait_ready()
    wait_recognized(cluster, victim, dataset, timeout=10.0)
    # A session driven only by the restarted replica, compared with the single-process run.
    with Fleet([target.url]) as fleet:
        again = run_session(fleet, dataset, specs[0])
    return KillResult(
        robots=robots,
        sessions=robots * sessions_per_robot,
        completed=len(outcomes),
        lost=len(lost),
        mismatched=mismatched + tuple(lost),
        frames=sum(len(o.steps) for o in outcomes),
        frames_before_kill=killed_at[0],
        failovers=sum(o.failovers for o in outcomes),
        recovered=sum(o.recovered for o in outcomes),
        victim=target.name,
        restart_ready_s=ready_s,
        restarted_serves=again.steps == expected[specs[0].key],
    )


# --- backend outages --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Probe:
    """One request during an outage: its status and Retry-After (None when absent)."""

    what: str
    status: int
    retry_after: str | None
    code: str | None = None


def _probe(what: str, response: httpx.Response) -> Probe:
    code = None
    if response.status_code >= 400:
        try:
            code = response.json()["error"]["code"]
        except (ValueError, KeyError, TypeError):
            code = None
    return Probe(what, response.status_code, response.headers.get("retry-after"), code)


def _upload(path: Path | None = None, *, data: bytes | None = None) -> dict[str, tuple[str, bytes, str]]:
    return {
        "image": ("frame.jpg", data if data is not None else path.read_bytes() if path else b"", "image/jpeg")
    }


def _first_name(response: httpx.Response, key: str = "name") -> str | None:
    """The ``identity[key]`` of the first face of a recognize answer (None: no face, unknown, or an error)."""
    if response.status_code != 200:
        return None
    faces = response.json()["faces"]
    return (faces[0]["identity"] or {}).get(key) if faces else None


@dataclass(frozen=True, slots=True)
class RedisOutageResult:
    during: tuple[Probe, ...]
    recognize_identity_during: str | None
    metrics_during: tuple[int, ...]  # GET /metrics status per replica (informational)
    recovered_after_s: float  # from redis-server restart to the first 200 from /v1/next-move
    old_session_after: Probe  # a session from before the outage (Redis kept no data: expected 404)


def redis_outage(cluster: Cluster, dataset: Dataset) -> RedisOutageResult:
    """Kill the cluster's private redis-server, probe every replica, restart it, time the recovery."""
    if cluster.redis is None:
        raise ValueError("redis_outage needs a cluster started with private_redis=True")
    frontal = dataset.root / GALLERY_IMAGES["person02"]
    start = dataset.lookup("person02", "1", tilt_deg=0, yaw_deg=30.0)
    assert start is not None
    with httpx.Client(timeout=_TIMEOUT) as http:
        first = http.post(f"{cluster.urls[0]}/v1/next-move", files=_upload(start.path))
        first.raise_for_status()
        sid = first.json()["session_id"]
        cluster.redis.kill()
        during: list[Probe] = []
        identity = None
        metrics: list[int] = []
        for i, url in enumerate(cluster.urls):
            r = f"r{i + 1}"
            move = f"{url}/v1/next-move"
            during.append(_probe(f"{r} POST /v1/next-move (new)", http.post(move, files=_upload(start.path))))
            during.append(
                _probe(
                    f"{r} POST /v1/next-move (session)",
                    http.post(move, files=_upload(start.path), data={"session_id": sid}),
                )
            )
            during.append(_probe(f"{r} GET /v1/sessions/{{id}}", http.get(f"{url}/v1/sessions/{sid}")))
            during.append(_probe(f"{r} DELETE /v1/sessions/{{id}}", http.delete(f"{url}/v1/sessions/{sid}")))
            recognized = http.post(f"{url}/v1/recognize", files=_upload(frontal))
            during.append(_probe(f"{r} POST /v1/recognize", recognized))
            identity = identity or _first_name(recognized)
            metrics.append(http.get(f"{url}/metrics").status_code)
        cluster.redis.start()
        restarted = time.perf_counter()
        recovered_s = float("inf")
        while time.perf_counter() - restarted < 10:
            if http.post(f"{cluster.urls[0]}/v1/next-move", files=_upload(start.path)).status_code == 200:
                recovered_s = time.perf_counter() - restarted
                break
            time.sleep(0.05)
        old = _probe("GET old session after restart", http.get(f"{cluster.urls[1]}/v1/sessions/{sid}"))
    return RedisOutageResult(
        during=tuple(during),
        recognize_identity_during=identity,
        metrics_during=tuple(metrics),
        recovered_after_s=recovered_s,
        old_session_after=old,
    )


@dataclass(frozen=True, slots=True)
class PostgresOutageResult:
    during_all: tuple[Probe, ...]  # every replica's link cut
    recognize_identity_during: tuple[str | None, ...]
    new_person_enrolled_via_other: bool  # replica 2 restored, replica 1 still cut: enroll through 2
    stale_on_cut_replica: bool  # replica 1 does not know that person while cut
    catch_up_s: float  # replica 1 restored -> it recognizes the person enrolled meanwhile
    enroll_after_restore: int  # status of an enrollment through replica 1 once restored
    readyz_during: tuple[int, ...]
    metrics_during: tuple[int, ...]  # GET /metrics status per replica (informational)


def postgres_outage(cluster: Cluster, dataset: Dataset, *, outage_s: float = 2.0) -> PostgresOutageResult:
    """Cut every replica's PostgreSQL link; probe; restore replica 2 and enroll through it; restore
    replica 1 and time how long until it recognizes that person."""
    if len(cluster.proxies) < 2:
        raise ValueError("postgres_outage needs >= 2 replicas started with pg_proxies=True")
    frontal = dataset.root / GALLERY_IMAGES["person03"]
    start = dataset.lookup("person03", "1", tilt_deg=0, yaw_deg=15.0)
    assert start is not None
    newcomer = astronaut_jpeg()
    known = cluster.person_ids["person03"]
    with httpx.Client(timeout=_TIMEOUT) as http:
        for proxy in cluster.proxies:
            proxy.cut()
        during: list[Probe] = []
        identities: list[str | None] = []
        readyz: list[int] = []
        metrics: list[int] = []
        for i, url in enumerate(cluster.urls):
            r = f"r{i + 1}"
            recognized = http.post(f"{url}/v1/recognize", files=_upload(frontal))
            during.append(_probe(f"{r} POST /v1/recognize", recognized))
            identities.append(_first_name(recognized))
            during.append(_probe(f"{r} POST /v1/persons", http.post(f"{url}/v1/persons", json={"name": "x"})))
            added = http.post(f"{url}/v1/persons/{known}/faces", files=_upload(frontal))
            during.append(_probe(f"{r} POST /v1/persons/{{id}}/faces", added))
            during.append(
                _probe(f"{r} POST /v1/next-move", http.post(f"{url}/v1/next-move", files=_upload(start.path)))
            )
            readyz.append(http.get(f"{url}/readyz").status_code)
            metrics.append(http.get(f"{url}/metrics").status_code)
        time.sleep(outage_s)
        # Replica 2 gets its database back; replica 1 is still cut off.
        cluster.proxies[1].restore()
        person_id = ""
        enrolled = False
        deadline = time.monotonic() + 10
        while not enrolled and time.monotonic() < deadline:
            created = http.post(
                f"{cluster.urls[1]}/v1/persons", json={"name": f"newcomer-{uuid.uuid4().hex[:6]}"}
            )
            if created.status_code != 201:
                time.sleep(0.1)
                continue
            person_id = created.json()["id"]
            face = http.post(f"{cluster.urls[1]}/v1/persons/{person_id}/faces", files=_upload(data=newcomer))
            enrolled = face.status_code == 201

        def r1_knows_newcomer() -> bool:
            answer = http.post(f"{cluster.urls[0]}/v1/recognize", files=_upload(data=newcomer))
            return _first_name(answer, "person_id") == person_id

        stale = not r1_knows_newcomer()
        cluster.proxies[0].restore()
        restored = time.perf_counter()
        catch_up = float("inf")
        while time.perf_counter() - restored < 15:
            if r1_knows_newcomer():
                catch_up = time.perf_counter() - restored
                break
            time.sleep(0.05)
        after = http.post(f"{cluster.urls[0]}/v1/persons", json={"name": "after-restore"})
        if after.status_code == 201:
            http.delete(f"{cluster.urls[0]}/v1/persons/{after.json()['id']}")
        if person_id:
            http.delete(f"{cluster.urls[1]}/v1/persons/{person_id}")
    return PostgresOutageResult(
        during_all=tuple(during),
        recognize_identity_during=tuple(identities),
        new_person_enrolled_via_other=enrolled,
        stale_on_cut_replica=stale,
        catch_up_s=catch_up,
        enroll_after_restore=after.status_code,
        readyz_during=tuple(readyz),
        metrics_during=tuple(metrics),
    )


@dataclass(frozen=True, slots=True)
class Attempt:
    """One write during a freeze: when it started (seconds after the freeze), its status, how long it took."""

    at_s: float
    status: int
    took_s: float
    code: str | None = None


@dataclass(frozen=True, slots=True)
class PostgresFreezeResult:
    froze: bool  # the proxy saw the frozen replica's LOCK TABLE changes and froze
    others: tuple[Attempt, ...]  # the other replica's writes from the freeze to the first 201
    writes_back_after_s: float  # freeze -> the first 201 through the other replica
    frozen_write: Probe  # the write that froze (answered by the client-side deadline)
    frozen_write_s: float
    frozen_readyz: dict[str, object]  # the frozen replica's /readyz while frozen
    frozen_readyz_after_s: float  # freeze -> its gallery_store check says unavailable
    other_readyz_after: dict[str, object]  # the other replica's /readyz once its writes are back
    frozen_back_after_s: float  # restore -> the frozen replica writes again


def postgres_freeze(cluster: Cluster, *, timeout: float = 20.0) -> PostgresFreezeResult:
    """Freeze replica 1's link to PostgreSQL right after it sends ``LOCK TABLE changes IN EXCLUSIVE MODE``
    (its session is left idle in transaction, holding the lock every write needs), write through replica
    2 until it succeeds, read both replicas' readiness, then restore the link."""
    if len(cluster.proxies) < 2:
        raise ValueError("postgres_freeze needs >= 2 replicas started with pg_proxies=True")
    frozen_url, other_url = cluster.urls[0], cluster.urls[1]
    created: list[tuple[str, str]] = []
    with httpx.Client(timeout=_TIMEOUT) as http:
        cluster.proxies[0].freeze_after(b"LOCK TABLE changes IN EXCLUSIVE MODE")
        victim: list[tuple[Probe, float]] = []

        def write_frozen() -> None:
            started = time.monotonic()
            answer = http.post(f"{frozen_url}/v1/persons", json={"name": "frozen-write"})
            victim.append((_probe("r1 POST /v1/persons (frozen)", answer), time.monotonic() - started))

        writer = threading.Thread(target=write_frozen)
        writer.start()
        froze = cluster.proxies[0].wait_frozen(10.0)
        frozen_at = cluster.proxies[0].frozen_at or time.monotonic()
        attempts: list[Attempt] = []
        back_s = float("inf")
        while time.monotonic() - frozen_at < timeout:
            started = time.monotonic()
            answer = http.post(f"{other_url}/v1/persons", json={"name": f"during-freeze-{len(attempts)}"})
            probe = _probe("r2 POST /v1/persons", answer)
            attempts.append(
                Attempt(started - frozen_at, answer.status_code, time.monotonic() - started, probe.code)
            )
            if answer.status_code == 201:
                created.append((other_url, answer.json()["id"]))
                back_s = time.monotonic() - frozen_at
                break
            time.sleep(0.05)
        other_ready = http.get(f"{other_url}/readyz").json()
        frozen_ready: dict[str, object] = {}
        ready_s = float("inf")
        while froze and time.monotonic() - frozen_at < timeout:
            frozen_ready = http.get(f"{frozen_url}/readyz").json()
            if str(frozen_ready.get("checks", {}).get("gallery_store", "")).startswith("unavailable"):
                ready_s = time.monotonic() - frozen_at
                break
            time.sleep(0.1)
        writer.join(timeout)
        cluster.proxies[0].restore()
        restored = time.monotonic()
        frozen_back = float("inf")
        while time.monotonic() - restored < timeout:
            answer = http.post(f"{frozen_url}/v1/persons", json={"name": "after-freeze"})
            if answer.status_code == 201:
                created.append((frozen_url, answer.json()["id"]))
                frozen_back = time.monotonic() - restored
                break
            time.sleep(0.1)
        for url, person_id in created:
            http.delete(f"{url}/v1/persons/{person_id}")
    probe, took = victim[0] if victim else (Probe("r1 POST /v1/persons (frozen)", 0, None), float("inf"))
    return PostgresFreezeResult(
        froze=froze,
        others=tuple(attempts),
        writes_back_after_s=back_s,
        frozen_write=probe,
        frozen_write_s=took,
        frozen_readyz=frozen_ready,
        frozen_readyz_after_s=ready_s,
        other_readyz_after=other_ready,
        frozen_back_after_s=frozen_back,
    )


@dataclass(frozen=True, slots=True)
class DuplicateResult:
    pairs: tuple[tuple[int, int], ...]  # (status via replica 1, status via replica 2) per image
    stored: int  # new samples of the person afterwards
    elsewhere_warned: bool  # the same bytes enrolled under another person came with same_image_elsewhere


def duplicate_enrolment(cluster: Cluster, dataset: Dataset, *, pairs: int = 10) -> DuplicateResult:
    """Send each of ``pairs`` new images of one person to two replicas at the same moment (issue 25:
    9 of 10 pairs were stored twice), count what was stored, then enrol one of them under another
    person; every sample added is deleted again."""
    pixels = cv2.imread(str(dataset.root / GALLERY_IMAGES["person01"]))
    # The same face at different JPEG qualities: different bytes, so each pair is a new image.
    images = [
        cv2.imencode(".jpg", pixels, [cv2.IMWRITE_JPEG_QUALITY, 70 + q])[1].tobytes() for q in range(pairs)
    ]
    person = cluster.person_ids["person01"]
    other = cluster.person_ids["person02"]
    a, b = cluster.urls[0], cluster.urls[1]
    results: list[tuple[int, int]] = []
    with httpx.Client(timeout=_TIMEOUT) as http, ThreadPoolExecutor(2) as pool:
        before = {f["id"] for f in http.get(f"{a}/v1/persons/{person}/faces").json()["items"]}
        for image in images:
            barrier = threading.Barrier(2)

            def send(url: str, data: bytes = image, gate: threading.Barrier = barrier) -> int:
                gate.wait()
                return http.post(f"{url}/v1/persons/{person}/faces", files=_upload(data=data)).status_code

            first, second = pool.submit(send, a), pool.submit(send, b)
            results.append((first.result(), second.result()))
        added = [
            f for f in http.get(f"{b}/v1/persons/{person}/faces").json()["items"] if f["id"] not in before
        ]
        shared = http.post(f"{b}/v1/persons/{other}/faces", files=_upload(data=images[0]))
        warned = shared.status_code == 201 and [
            s["person_id"] for s in shared.json()["same_image_elsewhere"]
        ] == [person]
        if shared.status_code == 201:
            http.delete(f"{b}/v1/persons/{other}/faces/{shared.json()['id']}")
        for face in added:
            http.delete(f"{a}/v1/persons/{person}/faces/{face['id']}")
    return DuplicateResult(pairs=tuple(results), stored=len(added), elsewhere_warned=warned)


# --- durability -------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class DurabilityResult:
    backend: str
    trials: int
    acknowledged: int  # faces answered 201 before the kill, over all trials
    present: int  # of those, present after the restarts (checked through the API and in the store)
    lost: int
    persons_acknowledged: int
    persons_lost: int
    unacknowledged_present: int  # in flight at the kill and committed anyway (allowed: the reply was lost)
    half_written: int  # faces without image, digest mismatch, bad vector, orphan, or not what was sent
    integrity_errors: tuple[str, ...]
    index_mismatch: int  # trials where the restarted replica's counts/search disagree with the store
    kill_after_s: tuple[float, ...]


def durability(
    *,
    backend: str,
    run_dir: Path,
    models_dir: Path,
    dataset: Dataset,
    trials: int,
    workers: int = 4,
    postgres_url: str = POSTGRES_URL,
    seed: int = 0,
) -> DurabilityResult:
    """``trials`` times: start one replica, burst enrollments from ``workers`` threads, SIGKILL it at a random
    moment, restart it, and check every acknowledged write against the API and the store itself. The data
    accumulate over the trials, so later crashes are checked not to damage earlier writes either."""
    if backend not in ("sqlite", "postgres"):
        raise ValueError(backend)
    rng = random.Random(seed)
    images = [p.read_bytes() for p in sorted(dataset.root.glob("Person*/*.jpg"))]
    digests = [hashlib.sha256(b).hexdigest() for b in images]
    with ExitStack() as stack:
        env: dict[str, str] = {}
        schema: PostgresSchema | None = None
        if backend == "postgres":
            schema = stack.enter_context(PostgresSchema(postgres_url))
            env["ACTIVEFACE_GALLERY_URL"] = schema.url()
        replica = Replica(f"durable-{backend}", run_dir=run_dir, models_dir=models_dir, env=env)
        stack.callback(replica.stop)
        acked_faces: dict[str, tuple[str, str]] = {}  # face id -> (person id, digest)
        acked_persons: set[str] = set()
        sent: dict[str, set[str]] = {}  # person id -> digests uploaded (acknowledged or not)
        kill_after: list[float] = []
        index_mismatch = 0
        api_missing: set[str] = set()  # acknowledged faces the restarted replica does not list
        for _ in range(trials):
            replica.start()
            replica.wait_ready()
            burst = _Burst(url=replica.url, images=images, digests=digests, seed=rng.random())
            threads = burst.start(workers)
            burst.first_ack.wait(30)
            delay = rng.uniform(0.1, 1.0)
            time.sleep(delay)
            kill_after.append(delay)
            replica.kill()
            burst.stop.set()
            for t in threads:
                t.join(30)
            trial_faces = burst.faces
            acked_persons.update(burst.persons)
            for pid, sent_digests in burst.sent.items():
                sent.setdefault(pid, set()).update(sent_digests)
            acked_faces.update(trial_faces)
            # Restart and check through the API: this trial's acknowledged faces are listed.
            replica.start()
            replica.wait_ready()
            with ActiveFaceClient(replica.url, retry=_NO_RETRY, timeout=_TIMEOUT) as client:
                by_person: dict[str, set[str]] = {}
                for face_id, (pid, _) in trial_faces.items():
                    by_person.setdefault(pid, set()).add(face_id)
                for pid, face_ids in by_person.items():
                    listed = {f.id for f in client.list_faces(pid).items}
                    api_missing.update(face_ids - listed)
                # The restarted replica's index was rebuilt from the store: an acknowledged image is found.
                if trial_faces:
                    face_id, (pid, digest) = next(iter(trial_faces.items()))
                    image = images[digests.index(digest)]
                    faces = client.recognize(image).faces
                    if not faces or faces[0].distance is None or faces[0].distance > 1e-3:
                        index_mismatch += 1
                total = client.list_persons(limit=1).total
            replica.stop()
            # And in the store itself, with the server stopped.
            store_persons = _store_person_count(backend, replica, schema)
            if store_persons != total:
                index_mismatch += 1
        report = _check_store(backend, replica, schema, acked_faces, acked_persons, sent, api_missing)
    return dataclasses.replace(
        report,
        trials=trials,
        index_mismatch=index_mismatch,
        kill_after_s=tuple(kill_after),
    )


class _Burst:
    """One enrollment burst: threads create a person and add two faces to it, again and again, until
    ``stop`` is set or the server dies; what was acknowledged (and what was sent) is recorded."""

    def __init__(self, *, url: str, images: Sequence[bytes], digests: Sequence[str], seed: float) -> None:
        self.url = url
        self.images = images
        self.digests = digests
        self.seed = seed
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.first_ack = threading.Event()
        self.persons: set[str] = set()  # answered 201
        self.sent: dict[str, set[str]] = {}  # person id -> digests uploaded, acknowledged or not
        self.faces: dict[str, tuple[str, str]] = {}  # face id answered 201 -> (person id, digest)

    def start(self, workers: int) -> list[threading.Thread]:
        threads = [threading.Thread(target=self._worker, args=(w,)) for w in range(workers)]
        for t in threads:
            t.start()
        return threads

    def _worker(self, w: int) -> None:
        local = random.Random(self.seed + w)
        with ActiveFaceClient(self.url, retry=_NO_RETRY, timeout=_TIMEOUT) as client:
            while not self.stop.is_set():
                try:
                    person = client.create_person(f"burst-{w}-{uuid.uuid4().hex[:8]}")
                    with self.lock:
                        self.persons.add(person.id)
                        self.sent.setdefault(person.id, set())
                    # Two different images: one image twice is refused (409 duplicate_face).
                    for k in local.sample(range(len(self.images)), 2):
                        with self.lock:
                            self.sent[person.id].add(self.digests[k])
                        face = client.add_face(person.id, self.images[k])
                        with self.lock:
                            self.faces[face.id] = (person.id, self.digests[k])
                        self.first_ack.set()
                except (TransportError, APIError):
                    return  # the server died under us


def _open_store(backend: str, replica: Replica, schema: PostgresSchema | None):  # type: ignore[no-untyped-def]
    if backend == "sqlite":
        from gallery.store.sqlite import SqliteStore

        return SqliteStore(replica.data_dir / "gallery.db")
    from gallery.store.postgres import PostgresStore

    assert schema is not None
    return PostgresStore(schema.url())


def _store_person_count(backend: str, replica: Replica, schema: PostgresSchema | None) -> int:
    store = _open_store(backend, replica, schema)
    try:
        return int(store.count_persons())
    finally:
        store.close()


def _check_store(
    backend: str,
    replica: Replica,
    schema: PostgresSchema | None,
    acked_faces: dict[str, tuple[str, str]],
    acked_persons: set[str],
    sent: dict[str, set[str]],
    api_missing: set[str],
) -> DurabilityResult:
    integrity: list[str] = []
    if backend == "sqlite":
        import sqlite3

        conn = sqlite3.connect(replica.data_dir / "gallery.db")
        try:
            result = conn.execute("PRAGMA integrity_check").fetchone()[0]
            if result != "ok":
                integrity.append(f"integrity_check: {result}")
            orphans = conn.execute("PRAGMA foreign_key_check").fetchall()
            if orphans:
                integrity.append(f"foreign_key_check: {len(orphans)} rows")
        finally:
            conn.close()
    store = _open_store(backend, replica, schema)
    try:
        persons = {p.id for p in store.iter_all_persons()}
        present: dict[str, tuple[str, str]] = {}
        half = 0
        for face in store.iter_all_faces():
            present[face.id] = (face.person_id, face.image_digest)
            vector = np.asarray(face.embedding, dtype=np.float64)
            image = store.get_face_image(face_id=face.id)
            ok = (
                face.person_id in persons
                and image is not None
                and hashlib.sha256(image).hexdigest() == face.image_digest
                and bool(np.all(np.isfinite(vector)))
                and abs(float(np.linalg.norm(vector)) - 1.0) < 1e-3
                and face.image_digest in sent.get(face.person_id, set())
            )
            half += not ok
    finally:
        store.close()
    # Present = in the store with the right person and digest AND listed by the restarted replica's API.
    found = sum(1 for fid, what in acked_faces.items() if present.get(fid) == what and fid not in api_missing)
    return DurabilityResult(
        backend=backend,
        trials=0,
        acknowledged=len(acked_faces),
        present=found,
        lost=len(acked_faces) - found,
        persons_acknowledged=len(acked_persons),
        persons_lost=len(acked_persons - persons),
        unacknowledged_present=len(set(present) - set(acked_faces)),
        half_written=half,
        integrity_errors=tuple(integrity),
        index_mismatch=0,
        kill_after_s=(),
    )


# --- throughput -------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ThroughputResult:
    replicas: int
    robots: int
    seconds: float
    sessions: int
    frames: int
    frames_per_s: float
    p50_ms: float
    p95_ms: float


def throughput(
    urls: Sequence[str], dataset: Dataset, specs: Sequence[RobotSpec], *, robots: int, sessions_per_robot: int
) -> ThroughputResult:
    """``robots`` robots each run ``sessions_per_robot`` sessions back to back over ``urls``."""
    plans = _plans(specs, robots=robots, sessions_per_robot=sessions_per_robot)
    started = time.perf_counter()
    outcomes, lost = _run_robots(urls, dataset, plans)
    elapsed = time.perf_counter() - started
    if lost:
        raise SessionLost(f"throughput run lost sessions: {lost}")
    latencies = sorted(s * 1e3 for o in outcomes for s in o.latencies_s)
    frames = len(latencies)
    return ThroughputResult(
        replicas=len(urls),
        robots=robots,
        seconds=elapsed,
        sessions=len(outcomes),
        frames=frames,
        frames_per_s=frames / elapsed,
        p50_ms=statistics.median(latencies),
        p95_ms=latencies[min(frames - 1, int(0.95 * frames))],
    )
