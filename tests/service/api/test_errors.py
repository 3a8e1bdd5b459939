"""Every ServiceError subclass renders as the one documented error shape with its status and code."""

from __future__ import annotations

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

import common.errors as errors_module
from common.errors import ServiceError
from service.api.errors import install_error_handlers


def _all_subclasses(cls: type) -> list[type]:
    out = []
    for sub in cls.__subclasses__():
        out.append(sub)
        out.extend(_all_subclasses(sub))
    return out


SUBCLASSES = _all_subclasses(ServiceError)


def _app() -> FastAPI:
    app = FastAPI()
    install_error_handlers(app)

    @app.get("/raise/{name}")
    def raise_it(name: str) -> None:
        raise getattr(errors_module, name)(f"boom {name}", detail={"k": 1})

    @app.get("/bug")
    def bug() -> None:
        raise RuntimeError("secret internals")

    @app.get("/typed/{n}")
    def typed(n: int) -> int:
        return n

    return app


def test_every_error_is_exported_and_distinct() -> None:
    assert {c.__name__ for c in SUBCLASSES} <= set(errors_module.__all__)
    codes = [c.code for c in SUBCLASSES]
    assert len(codes) == len(set(codes)), "error codes must be unique"
    assert all(400 <= c.status_code < 600 for c in SUBCLASSES)


@pytest.mark.parametrize("cls", SUBCLASSES, ids=lambda c: c.__name__)
def test_error_shape(cls: type[ServiceError]) -> None:
    client = TestClient(_app(), raise_server_exceptions=False)
    response = client.get(f"/raise/{cls.__name__}")
    assert response.status_code == cls.status_code
    body = response.json()
    assert body["error"] == {"code": cls.code, "message": f"boom {cls.__name__}", "detail": {"k": 1}}
    assert "request_id" in body
    if cls.status_code == 503:
        assert response.headers["retry-after"]


def test_unknown_exception_is_500_without_internals() -> None:
    client = TestClient(_app(), raise_server_exceptions=False)
    response = client.get("/bug")
    assert response.status_code == 500
    assert response.json()["error"]["code"] == "internal_error"
    assert "secret" not in response.text


def test_validation_and_routing_errors_share_the_shape() -> None:
    client = TestClient(_app())
    response = client.get("/typed/notanint")
    assert response.status_code == 422
    assert response.json()["error"]["code"] == "validation_error"
    assert response.json()["error"]["detail"][0]["loc"] == ["path", "n"]
    missing = client.get("/nowhere")
    assert missing.status_code == 404 and missing.json()["error"]["code"] == "not_found"
