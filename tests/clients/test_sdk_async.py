"""The async SDK against the real app in-process over ``httpx.ASGITransport``."""

from __future__ import annotations

from collections.abc import AsyncIterator

import cv2
import httpx
import pytest

from clients.sdk import AsyncActiveFaceClient, InvalidInput, NotFound
from service.app import create_app
from service.config import Settings
from service.core import Core
from tests.conftest import fixture_image

pytestmark = pytest.mark.anyio

FRONT = fixture_image("person02146+0+0.jpg")


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


@pytest.fixture
async def sdk(settings: Settings, core: Core) -> AsyncIterator[AsyncActiveFaceClient]:
    app = create_app(settings, core=core)
    # ASGITransport does not run the lifespan (which installs the core): run it around the client.
    transport = httpx.ASGITransport(app=app)
    async with (
        app.router.lifespan_context(app),
        AsyncActiveFaceClient("http://app", transport=transport) as client,
    ):
        yield client


async def test_health(sdk: AsyncActiveFaceClient) -> None:
    assert (await sdk.health()).status == "ok"
    assert (await sdk.ready()).status == "ready"


async def test_persons_faces_recognize(sdk: AsyncActiveFaceClient) -> None:
    bob = await sdk.create_person("bob", metadata={"k": "v"})
    carol = await sdk.create_person("carol")
    assert [p.id async for p in sdk.iter_persons(page_size=1)] == [bob.id, carol.id]
    assert (await sdk.list_persons(limit=1)).total == 2
    assert (await sdk.get_person(bob.id)).metadata == {"k": "v"}
    assert (await sdk.update_person(carol.id, name="caroline")).name == "caroline"

    face = await sdk.add_face(bob.id, FRONT)
    bgr = cv2.imread(str(fixture_image("person02145+0-15.jpg")))
    assert bgr is not None
    await sdk.add_face(bob.id, bgr)
    assert (await sdk.list_faces(bob.id)).total == 2
    top = (await sdk.recognize(fixture_image("person02246+0+0.jpg").read_bytes())).faces[0]
    assert top.identity is not None and top.identity.person_id == bob.id

    await sdk.delete_face(bob.id, face.id)
    await sdk.delete_person(carol.id)
    with pytest.raises(NotFound) as caught:
        await sdk.get_person(carol.id)
    assert caught.value.code == "identity_not_found"
    with pytest.raises(InvalidInput) as invalid:
        await sdk.create_person("", metadata={})
    assert invalid.value.code == "validation_error"


async def test_synthesize_next_move_sessions(sdk: AsyncActiveFaceClient) -> None:
    person = await sdk.create_person("person02")
    await sdk.add_face(person.id, FRONT)
    synth = await sdk.synthesize(FRONT, yaw_deltas=[15.0])
    assert len(synth.views) == 1 and synth.views[0].ok
    answer = await sdk.next_move(fixture_image("person02144+0-30.jpg"))
    assert (await sdk.get_session(answer.session_id)).frames == 1
    await sdk.delete_session(answer.session_id)
    with pytest.raises(NotFound):
        await sdk.delete_session(answer.session_id)
    named = await sdk.next_move(FRONT)
    assert named.identity is not None
    made = await sdk.correct_session(named.session_id)
    assert (made.person_id, made.origin) == (person.id, "session")


async def test_closed_client_refuses() -> None:
    client = AsyncActiveFaceClient("http://app", transport=httpx.MockTransport(lambda r: httpx.Response(200)))
    await client.aclose()
    with pytest.raises(RuntimeError, match="closed"):
        await client.health()
