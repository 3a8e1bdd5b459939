"""Several base URLs: which calls move to another replica, when, and what they send there.

Driven by ``httpx.MockTransport`` (no app, no sleeping). The server side of ``seq`` (replaying an
already-applied frame from the session) is the service's; here only the client's half is checked.
"""

from __future__ import annotations

from collections.abc import Callable

import anyio
import httpx
import pytest

from clients.sdk import ActiveFaceClient, AsyncActiveFaceClient, RetryPolicy, TransportError

FAST = RetryPolicy(attempts=3, backoff_s=0.0, max_backoff_s=0.0)
HEALTH = {"status": "ok", "checks": {}}
JPEG = b"\xff\xd8fake\xff\xd9"
URLS = ("http://a", "http://b", "http://c")
NEXT_MOVE = {
    "session_id": "s1",
    "action": "stay",
    "yaw_change_deg": 0.0,
    "done": True,
    "identity": None,
    "frc": 0.0,
    "distance": None,
    "step": 0,
    "reason": "confident",
    "policy": "pose-steps",
    "real_frc": None,
    "synth_frcs": [],
    "face": None,
    "faces_in_frame": 0,
    "total_yaw_change_deg": 0.0,
    "timings_ms": {},
    "seq": 1,
}

Behaviour = Callable[[httpx.Request], httpx.Response]


class Fleet:
    """Replicas by host: each a behaviour, or down (connection refused). Records (host, request)."""

    def __init__(self, **replicas: Behaviour | None) -> None:
        self.replicas = replicas
        self.seen: list[tuple[str, httpx.Request]] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        host = request.url.host
        self.seen.append((host, request))
        behaviour = self.replicas[host]
        if behaviour is None:
            raise httpx.ConnectError("connection refused", request=request)
        return behaviour(request)

    @property
    def hosts(self) -> list[str]:
        return [host for host, _ in self.seen]


def ok(body: dict[str, object]) -> Behaviour:
    return lambda request: httpx.Response(200, json=body)


def status(code: int) -> Behaviour:
    body = {"error": {"code": "x", "message": "x", "detail": {}}, "request_id": None}
    return lambda request: httpx.Response(code, json=body, headers={"Retry-After": "0"})


def drops_after_send(request: httpx.Request) -> httpx.Response:
    # The request reached the server, the answer never came back (a replica killed mid-request).
    raise httpx.ReadError("connection reset", request=request)


def _client(fleet: Fleet, **kwargs: object) -> ActiveFaceClient:
    return ActiveFaceClient(
        URLS[0],
        failover_urls=URLS[1:],
        retry=FAST,
        transport=httpx.MockTransport(fleet),
        **kwargs,  # type: ignore[arg-type]
    )


def test_a_refused_connection_moves_to_the_next_replica_and_stays_there() -> None:
    fleet = Fleet(a=None, b=ok(HEALTH), c=ok(HEALTH))
    with _client(fleet) as client:
        client.health()
        client.health()
        assert client.base_url == "http://b"
    assert fleet.hosts == ["a", "b", "b"]


def test_503_moves_an_idempotent_call_on() -> None:
    fleet = Fleet(a=status(503), b=status(503), c=ok(HEALTH))
    with _client(fleet) as client:
        client.health()
    assert fleet.hosts == ["a", "b", "c"]


def test_429_is_fleet_wide_so_it_waits_on_the_same_replica() -> None:
    answers = iter([status(429), ok(HEALTH)])
    fleet = Fleet(a=lambda r: next(answers)(r), b=ok(HEALTH), c=ok(HEALTH))
    with _client(fleet) as client:
        client.health()
    assert fleet.hosts == ["a", "a"]


def test_every_replica_is_tried_once_even_with_fewer_attempts() -> None:
    fleet = Fleet(a=None, b=None, c=None)
    with (
        ActiveFaceClient(
            URLS[0],
            failover_urls=URLS[1:],
            retry=RetryPolicy(attempts=1),
            transport=httpx.MockTransport(fleet),
        ) as client,
        pytest.raises(TransportError),
    ):
        client.health()
    assert fleet.hosts == ["a", "b", "c"]


def test_a_numbered_frame_is_replayed_on_another_replica_with_the_same_seq() -> None:
    fleet = Fleet(a=drops_after_send, b=ok(NEXT_MOVE), c=ok(NEXT_MOVE))
    with _client(fleet) as client:
        answer = client.next_move(JPEG, session_id="s1", seq=4)
    assert answer.session_id == "s1"
    assert fleet.hosts == ["a", "b"]
    bodies = [request.content for _, request in fleet.seen]
    assert all(b'name="seq"\r\n\r\n4\r\n' in body for body in bodies)
    assert all(b'name="session_id"\r\n\r\ns1\r\n' in body for body in bodies)


def test_an_unnumbered_frame_is_never_replayed_once_sent() -> None:
    fleet = Fleet(a=drops_after_send, b=ok(NEXT_MOVE), c=ok(NEXT_MOVE))
    with _client(fleet) as client, pytest.raises(TransportError):
        client.next_move(JPEG, session_id="s1")
    assert fleet.hosts == ["a"]


def test_the_first_frame_moves_on_only_if_it_was_never_sent() -> None:
    # Replaying a sent first frame could open a second session; a refused connection sent nothing.
    refused = Fleet(a=None, b=ok(NEXT_MOVE), c=ok(NEXT_MOVE))
    with _client(refused) as client:
        client.next_move(JPEG, seq=1)
    assert refused.hosts == ["a", "b"]
    dropped = Fleet(a=drops_after_send, b=ok(NEXT_MOVE), c=ok(NEXT_MOVE))
    with _client(dropped) as client, pytest.raises(TransportError):
        client.next_move(JPEG, seq=1)
    assert dropped.hosts == ["a"]


def test_a_create_is_not_replayed_after_a_503() -> None:
    fleet = Fleet(a=status(503), b=ok({}), c=ok({}))
    with _client(fleet) as client, pytest.raises(Exception, match="x"):
        client.create_person("ada")
    assert fleet.hosts == ["a"]


def test_seq_must_be_positive() -> None:
    with _client(Fleet()) as client, pytest.raises(ValueError, match="seq"):
        client.next_move(JPEG, session_id="s1", seq=0)


def test_urls_are_checked() -> None:
    with pytest.raises(TypeError):
        ActiveFaceClient(URLS[0], failover_urls="http://b")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="differ"):
        ActiveFaceClient(URLS[0], failover_urls=[URLS[0] + "/"])
    with pytest.raises(ValueError, match="http"):
        ActiveFaceClient(URLS[0], failover_urls=["ftp://b"])
    client = ActiveFaceClient(URLS[0], failover_urls=URLS[1:])
    assert client.urls == URLS
    client.close()


def test_async_twin_fails_over_too() -> None:
    fleet = Fleet(a=None, b=drops_after_send, c=ok(NEXT_MOVE))

    async def main() -> None:
        async with AsyncActiveFaceClient(
            URLS[0], failover_urls=URLS[1:], retry=FAST, transport=httpx.MockTransport(fleet)
        ) as client:
            await client.next_move(JPEG, session_id="s1", seq=2)
            assert client.base_url == "http://c"

    anyio.run(main)
    assert fleet.hosts == ["a", "b", "c"]
