"""Python SDK for the ActiveFace HTTP API.

Usage::

    from pathlib import Path
    from clients.sdk import ActiveFaceClient, InvalidInput

    with ActiveFaceClient("http://127.0.0.1:8080", api_key="...") as client:
        person = client.create_person("alice")
        try:
            client.add_face(person.id, Path("alice.jpg"))
        except InvalidInput as exc:
            print("rejected:", exc.code)
        print(client.recognize(Path("frame.jpg")).faces)

:class:`AsyncActiveFaceClient` has the same methods, awaited. Answers are the SDK's own response models
(``clients.sdk._schemas``, generated from the server's OpenAPI, so the SDK needs none of the server's code);
errors form the tree documented in :mod:`clients.sdk._exceptions`.
"""

from clients.sdk._client import ActiveFaceClient, AsyncActiveFaceClient
from clients.sdk._config import DEFAULT_TIMEOUT, RetryPolicy
from clients.sdk._exceptions import (
    ActiveFaceError,
    APIError,
    Conflict,
    Forbidden,
    InvalidInput,
    NotFound,
    RateLimited,
    ServerError,
    TransportError,
    Unauthorized,
)
from clients.sdk._models import ImageInput
from clients.sdk._schemas import (
    FacePublic,
    NextMoveResponse,
    PersonPublic,
    RecognizeResponse,
    SessionPublic,
    SynthesizeResponse,
)

__all__ = [
    "DEFAULT_TIMEOUT",
    "APIError",
    "ActiveFaceClient",
    "ActiveFaceError",
    "AsyncActiveFaceClient",
    "Conflict",
    "FacePublic",
    "Forbidden",
    "ImageInput",
    "InvalidInput",
    "NextMoveResponse",
    "NotFound",
    "PersonPublic",
    "RateLimited",
    "RecognizeResponse",
    "RetryPolicy",
    "ServerError",
    "SessionPublic",
    "SynthesizeResponse",
    "TransportError",
    "Unauthorized",
]

# Show users ``clients.sdk.ActiveFaceClient`` in reprs and tracebacks, not the private module (as httpx does).
for _name in __all__:
    _obj = globals()[_name]
    if isinstance(_obj, type):
        _obj.__module__ = __name__
del _name, _obj
