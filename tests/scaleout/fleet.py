"""Virtual robots driving sessions over several replicas, each frame to the next replica (round robin).

A robot is a :class:`~evaluation.simulator.VirtualRobot` over the Pointing'04 fixture manifest; it talks to
the replicas through the SDK, one :class:`~clients.sdk.ActiveFaceClient` per replica. The SDK binds a
client to one URL and never replays ``next_move`` (each frame advances the session), so failing over to
another replica is done here, the way a robot (or a load balancer) has to:

* the frame never reached a replica (connection refused) or a replica answered 503 → send it to the
  next replica;
* the connection died after the frame was sent (``kill -9`` mid-request) → the frame may or may not
  have been applied. Ask another replica for the session (``GET /v1/sessions/{id}``): if it has consumed
  one more frame than this robot has seen answered, the answer is its ``last_decision``; otherwise resend.
  A 409 on the resend means the lost write landed meanwhile: read the session again.

So a session survives any one replica dying, and no frame is counted twice; the decisions then equal
those of a single-process run, which is what the scenarios compare.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import ExitStack
from dataclasses import dataclass
from typing import Any

import httpx

from clients.sdk import ActiveFaceClient, Conflict, RetryPolicy, ServerError, TransportError
from evaluation.datasets import Dataset, DatasetImage, load_manifest
from evaluation.simulator import VirtualRobot
from service.api.schemas import NextMoveResponse
from tests.scaleout.harness import REPO

__all__ = [
    "FIXTURE_MANIFEST",
    "GALLERY_IMAGES",
    "Fleet",
    "RobotSpec",
    "SessionLost",
    "SessionOutcome",
    "Step",
    "enroll_gallery",
    "load_fixture_dataset",
    "robot_specs",
    "run_session",
]

FIXTURE_MANIFEST = REPO / "tests" / "fixtures" / "pointing04" / "manifest.csv"
# Gallery: one frontal sample per person from series 2; robots start from series 1 (other photos).
GALLERY_IMAGES = {
    "person01": "Person01/person01246+0+0.jpg",
    "person02": "Person02/person02246+0+0.jpg",
    "person03": "Person03/person03246+0+0.jpg",
}
# Deterministic policies only ("random" draws its side from a per-session server seed). pose-steps and
# frontal-jump move on most starts of the fixture; synthesis mostly answers from the first frame.
POLICIES = ("pose-steps", "frontal-jump", "synthesis")
# The SDK's own retries would hit the same (dead) replica again; failover here is immediate instead.
_NO_RETRY = RetryPolicy(attempts=1)
_TIMEOUT = httpx.Timeout(30.0, connect=2.0)
# Failures after which the frame certainly never reached the handler.
_NOT_SENT = (httpx.ConnectError, httpx.ConnectTimeout, httpx.PoolTimeout)


def load_fixture_dataset() -> Dataset:
    return load_manifest(FIXTURE_MANIFEST)


@dataclass(frozen=True, slots=True)
class RobotSpec:
    """Where a robot starts and which policy its session runs."""

    identity: str
    yaw_deg: float
    policy: str
    series: str = "1"
    # The paper's stop rule with a demanding FRC target and 3 moves: most sessions move (several frames
    # each), which is what exercises frames of one session landing on different replicas (the calibrated
    # "settled" rule would answer most fixture faces on their first frame).
    max_steps: int = 3
    threshold_t: float = 0.9
    stop: str = "paper"

    @property
    def key(self) -> str:
        return f"{self.identity}@{self.yaw_deg:+.0f}/{self.policy}"


def robot_specs(dataset: Dataset, count: int) -> list[RobotSpec]:
    """``count`` distinct (start, policy) pairs, policies interleaved so any prefix mixes them."""
    starts = sorted(
        {(im.identity, im.yaw_deg) for im in dataset if im.series == "1" and im.tilt_deg == 0},
        key=lambda s: (s[1], s[0]),
    )
    # Policies interleaved: spec 0 pose-steps, 1 frontal-jump, 2 synthesis, 3 pose-steps, ...
    mixed = [RobotSpec(identity=i, yaw_deg=y, policy=p) for i, y in starts for p in POLICIES]
    if count > len(mixed):
        raise ValueError(f"only {len(mixed)} distinct robot starts in the fixture, asked {count}")
    return mixed[:count]


@dataclass(frozen=True, slots=True)
class Step:
    """One decision, in the fields a robot acts on (what must match a single-process run)."""

    action: str
    yaw_change_deg: float
    done: bool
    reason: str
    step: int
    identity: str | None
    frc: float

    @classmethod
    def from_response(cls, r: NextMoveResponse) -> Step:
        return cls(
            action=r.action,
            yaw_change_deg=r.yaw_change_deg,
            done=r.done,
            reason=r.reason,
            step=r.step,
            identity=r.identity.name if r.identity else None,
            frc=round(r.frc, 6),
        )

    @classmethod
    def from_decision(cls, d: Mapping[str, Any]) -> Step:
        # The session's last_decision: named exactly as /v1/next-move names (from_response), i.e. only
        # when recognized (confidence at the operating point), not whenever the FRC is above 0.
        identity = d.get("identity") if d.get("recognized") else None
        return cls(
            action=str(d["action"]),
            yaw_change_deg=float(d["yaw_change_deg"]),
            done=bool(d["done"]),
            reason=str(d["reason"]),
            step=int(d["step"]),
            identity=str(identity["name"]) if identity else None,
            frc=round(float(d["frc"]), 6),
        )


@dataclass(frozen=True, slots=True)
class SessionOutcome:
    """One finished session: its decisions, which replica answered each frame, and the failovers."""

    spec: RobotSpec
    steps: tuple[Step, ...]
    replicas: tuple[int, ...]
    failovers: int  # frames that had to go to another replica than their round-robin one
    recovered: int  # answers read back from the stored session after the connection died mid-frame
    latencies_s: tuple[float, ...]


class SessionLost(RuntimeError):
    """A session could not be continued on any replica."""


class Fleet:
    """One SDK client per replica URL; frame ``k`` of a robot with offset ``o`` goes to replica ``(o+k) % n``.

    Usage::

        with Fleet([r.url for r in replicas]) as fleet:
            outcome = run_session(fleet, dataset, spec, offset=3)
    """

    def __init__(self, urls: Sequence[str], *, api_key: str | None = None) -> None:
        if not urls:
            raise ValueError("need at least one replica URL")
        self.urls = list(urls)
        self._stack = ExitStack()
        self.clients = [
            self._stack.enter_context(ActiveFaceClient(u, api_key=api_key, retry=_NO_RETRY, timeout=_TIMEOUT))
            for u in self.urls
        ]

    def __enter__(self) -> Fleet:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        self._stack.close()

    def order(self, first: int) -> Iterator[int]:
        n = len(self.clients)
        return ((first + i) % n for i in range(n))

    def session(self, session_id: str, *, avoid: int) -> Any:
        """The stored session, from any replica but ``avoid`` (the one that just failed)."""
        errors: list[Exception] = []
        for _ in range(2):  # a second round, in case the first hit a replica dying too
            for index in self.order(avoid + 1):
                if index == avoid and len(self.clients) > 1:
                    continue
                try:
                    return self.clients[index].get_session(session_id)
                except (TransportError, ServerError) as exc:
                    errors.append(exc)
            time.sleep(0.2)
        raise SessionLost(f"session {session_id} unreadable on every replica: {errors[-1]!r}")


def _next_move(
    fleet: Fleet,
    *,
    first: int,
    frame: DatasetImage,
    session_id: str | None,
    answered: int,
    moved_deg: float | None,
    moved: bool,
    spec: RobotSpec,
) -> tuple[Step, str, int, bool, bool]:
    """Send one frame with failover; returns (step, session id, replica, failed over, recovered)."""
    last_error: Exception | None = None
    n = len(fleet.clients)
    # Every replica once, and at least 3 tries: with one URL (a load balancer) retries go through it.
    for attempt in range(max(n, 3)):
        index = (first + attempt) % n
        client = fleet.clients[index]
        if attempt >= n:
            time.sleep(0.2 * attempt)
        try:
            first_frame = session_id is None
            answer = client.next_move(
                frame.path,
                session_id=session_id,
                moved_deg=moved_deg,
                moved=moved,
                policy=spec.policy if first_frame else None,
                max_steps=spec.max_steps if first_frame else None,
                threshold_t=spec.threshold_t if first_frame else None,
                stop=spec.stop if first_frame else None,
            )
            return Step.from_response(answer), answer.session_id, index, attempt > 0, False
        except TransportError as exc:
            last_error = exc
            if session_id is None or isinstance(exc.__cause__, _NOT_SENT):
                continue  # never processed (or a first frame: an orphan session at worst, it expires)
            time.sleep(0.05)  # let a write the dying replica had already handed to Redis land first
            state = fleet.session(session_id, avoid=index)
            if state.frames > answered and state.last_decision is not None:
                return Step.from_decision(state.last_decision), session_id, index, True, True
        except Conflict as exc:
            # A resend raced the lost write of the frame: the session already holds this frame's answer.
            last_error = exc
            if session_id is None or exc.code != "session_conflict":
                raise
            state = fleet.session(session_id, avoid=-1)
            if state.frames > answered and state.last_decision is not None:
                return Step.from_decision(state.last_decision), session_id, index, True, True
        except ServerError as exc:
            last_error = exc
            if exc.status == 503:
                continue  # this replica's backend is unavailable: another one may do
            if exc.status not in (502, 504):
                raise
            # A load balancer's 502/504: its upstream died or stalled with the frame, maybe after applying it.
            if session_id is None:
                continue
            state = fleet.session(session_id, avoid=index)
            if state.frames > answered and state.last_decision is not None:
                return Step.from_decision(state.last_decision), session_id, index, True, True
    raise SessionLost(f"frame {frame.path.name} failed on every replica: {last_error!r}")


def run_session(
    fleet: Fleet,
    dataset: Dataset,
    spec: RobotSpec,
    *,
    offset: int = 0,
    max_frames: int = 12,
    on_frame: Callable[[], None] | None = None,
) -> SessionOutcome:
    """Drive one session to ``done``; frame ``k`` goes first to replica ``(offset + k) % n``.

    ``on_frame`` is called after every answered frame (the kill scenario counts frames with it).
    """
    start = dataset.lookup(spec.identity, spec.series, tilt_deg=0, yaw_deg=spec.yaw_deg)
    if start is None:
        raise ValueError(f"no fixture image for {spec}")
    robot = VirtualRobot(dataset, start=start)
    session_id: str | None = None
    moved: float | None = None
    blocked = False
    steps: list[Step] = []
    replicas: list[int] = []
    latencies: list[float] = []
    failovers = recovered = 0
    for k in range(max_frames):
        t0 = time.perf_counter()
        step, session_id, index, failed_over, was_recovered = _next_move(
            fleet,
            first=offset + k,
            frame=robot.current,
            session_id=session_id,
            answered=len(steps),
            moved_deg=moved,
            moved=not blocked,
            spec=spec,
        )
        latencies.append(time.perf_counter() - t0)
        steps.append(step)
        replicas.append(index)
        failovers += failed_over
        recovered += was_recovered
        if on_frame is not None:
            on_frame()
        if step.done:
            return SessionOutcome(
                spec=spec,
                steps=tuple(steps),
                replicas=tuple(replicas),
                failovers=failovers,
                recovered=recovered,
                latencies_s=tuple(latencies),
            )
        move = robot.move(step.yaw_change_deg)
        moved, blocked = (None if move.could_not_move else move.moved_deg), move.could_not_move
    raise SessionLost(f"{spec.key}: not done after {max_frames} frames")


def enroll_gallery(client: ActiveFaceClient, dataset: Dataset) -> dict[str, str]:
    """Create the fixture persons and enroll their gallery image; returns name -> person id."""
    ids: dict[str, str] = {}
    for name, relative in GALLERY_IMAGES.items():
        person = client.create_person(name)
        client.add_face(person.id, dataset.root / relative)
        ids[name] = person.id
    return ids
