"""What a browser opens: the operator console (``/console/``), Swagger UI (``/docs``), ReDoc (``/redoc``).

Everything is served by this process; no page references another host, because robot networks usually
have no internet (``tests/service/api/test_web.py`` checks every asset reference). The Swagger UI and
ReDoc bundles come from the ``fastapi-offline`` package (the only maintained one shipping both), the
console is plain HTML/JS/CSS in ``service/console/`` with no build step.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from fastapi import APIRouter, FastAPI, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import HTMLResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel
from starlette.types import ASGIApp, Message, Receive, Scope, Send

__all__ = ["CONSOLE_DIR", "DOCS_ASSETS_DIR", "install_web"]

CONSOLE_DIR = Path(__file__).resolve().parents[1] / "console"
DOCS_ASSETS_DIR = Path(str(files("fastapi_offline") / "static"))
_ASSETS = "/docs-assets"
_PAGES = ("/docs", "/redoc", "/console")
# The browser may load nothing from another host. ReDoc's bundle hard-codes a footer logo from its CDN;
# this policy blocks it before any request leaves. Swagger UI's and ReDoc's pages use inline scripts and
# styles (FastAPI's HTML), ReDoc a blob: worker; the console needs none of that but blob: images.
_CSP = (
    "default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data: blob:; worker-src 'self' blob:; connect-src 'self'; media-src 'self' blob:; "
    "frame-ancestors 'self'; base-uri 'self'; form-action 'self'"
)

router = APIRouter(tags=["meta"])


class RootPublic(BaseModel):
    service: str
    version: str
    console: str
    docs: str
    redoc: str
    openapi: str


@router.get("/", summary="Where to go: console, docs, OpenAPI")
def root(request: Request) -> RootPublic:
    """Links to the operator console and the API documentation (all served offline by this process)."""
    prefix = request.scope.get("root_path", "")
    return RootPublic(
        service=request.app.title,
        version=request.app.version,
        console=f"{prefix}/console/",
        docs=f"{prefix}/docs",
        redoc=f"{prefix}/redoc",
        openapi=f"{prefix}{request.app.openapi_url}",
    )


class _PageHeaders:
    """Adds the pages' Content-Security-Policy. Plain ASGI, not ``@app.middleware("http")``: that wrapper
    fails ("No response returned") when a request ends without an answer, as one whose client hung up
    mid-body does (service.api.middleware counts those as 499)."""

    def __init__(self, app: ASGIApp) -> None:
        self._app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not str(scope.get("path", "")).startswith(_PAGES):
            await self._app(scope, receive, send)
            return

        async def send_with_policy(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = [
                    (k, v) for k, v in message.get("headers", []) if k.lower() != b"content-security-policy"
                ]
                headers.append((b"content-security-policy", _CSP.encode()))
                message = {**message, "headers": headers}
            await send(message)

        await self._app(scope, receive, send_with_policy)


class PlotsPublic(BaseModel):
    plots: list[str]


def install_web(app: FastAPI, *, eval_dir: Path | None = None) -> None:
    """Mount the console and the offline docs on ``app`` (created with ``docs_url=redoc_url=None``).

    ``eval_dir``: a folder of ``activeface eval`` output; its PNG plots appear on the console's
    Evaluation page (aggregate numbers only, so like the console's own files they need no key).
    """
    app.include_router(router)
    oauth_redirect = "/docs/oauth2-redirect"

    app.add_middleware(_PageHeaders)

    @app.get("/console", include_in_schema=False)
    def console_slash() -> RedirectResponse:
        return RedirectResponse("console/")

    @app.get("/console/eval/index.json", include_in_schema=False)
    def plots() -> PlotsPublic:
        found = sorted(p.name for p in eval_dir.glob("*.png")) if eval_dir and eval_dir.is_dir() else []
        return PlotsPublic(plots=found)

    if eval_dir is not None:
        app.mount("/console/eval", StaticFiles(directory=eval_dir, check_dir=False), name="console-eval")
    app.mount(_ASSETS, StaticFiles(directory=DOCS_ASSETS_DIR), name="docs-assets")
    app.mount("/console", StaticFiles(directory=CONSOLE_DIR, html=True), name="console")

    @app.get("/docs", include_in_schema=False)
    def swagger_ui(request: Request) -> HTMLResponse:
        prefix = request.scope.get("root_path", "")
        return get_swagger_ui_html(
            openapi_url=f"{prefix}{app.openapi_url}",
            title=f"{app.title} — API",
            oauth2_redirect_url=f"{prefix}{oauth_redirect}",
            swagger_js_url=f"{prefix}{_ASSETS}/swagger-ui-bundle.js",
            swagger_css_url=f"{prefix}{_ASSETS}/swagger-ui.css",
            swagger_favicon_url=f"{prefix}{_ASSETS}/favicon.png",
            # The key typed into "Authorize" survives a reload of the page (browser storage only).
            # No validator badge: it would send the document to validator.swagger.io.
            swagger_ui_parameters={
                "persistAuthorization": True,
                "displayRequestDuration": True,
                "validatorUrl": None,
            },
        )

    @app.get(oauth_redirect, include_in_schema=False)
    def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @app.get("/redoc", include_in_schema=False)
    def redoc(request: Request) -> HTMLResponse:
        prefix = request.scope.get("root_path", "")
        return get_redoc_html(
            openapi_url=f"{prefix}{app.openapi_url}",
            title=f"{app.title} — API reference",
            redoc_js_url=f"{prefix}{_ASSETS}/redoc.standalone.js",
            redoc_favicon_url=f"{prefix}{_ASSETS}/favicon.png",
            with_google_fonts=False,
        )
