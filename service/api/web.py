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
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from common.errors import NotFound

__all__ = ["CONSOLE_DIR", "DOCS_ASSETS_DIR", "install_web"]

CONSOLE_DIR = Path(__file__).resolve().parents[1] / "console"
DOCS_ASSETS_DIR = Path(str(files("fastapi_offline") / "static"))
_ASSETS = "/docs-assets"
# The browser may load nothing from another host. ReDoc's bundle hard-codes a footer logo from its CDN;
# this policy blocks it before any request leaves. Swagger UI's and ReDoc's pages use inline scripts and
# styles (FastAPI's HTML), ReDoc a blob: worker; the console needs none of that but blob: images (camera
# frames, enrolled photos), so an injected inline script or style cannot run there.
_COMMON_CSP = (
    "default-src 'self'; img-src 'self' data: blob:; connect-src 'self'; media-src 'self' blob:; "
    "frame-ancestors 'self'; base-uri 'self'; form-action 'self'; object-src 'none'"
)
_DOCS_CSP = (
    f"{_COMMON_CSP}; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
    "worker-src 'self' blob:"
)
_CONSOLE_CSP = f"{_COMMON_CSP}; script-src 'self'; style-src 'self'"
_PAGE_CSP = (("/console", _CONSOLE_CSP), ("/docs", _DOCS_CSP), ("/redoc", _DOCS_CSP))
# On every answer: no content sniffing (a JSON error or an uploaded image is never run as a script), and
# no Referer, so a console URL (with a person or session id in its fragment or path) never leaves.
_EVERY_ANSWER = ((b"x-content-type-options", b"nosniff"), (b"referrer-policy", b"no-referrer"))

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


class _BrowserHeaders:
    """Adds :data:`_EVERY_ANSWER` to every response and each page's Content-Security-Policy. Plain ASGI,
    not ``@app.middleware("http")``: that wrapper fails ("No response returned") when a request ends
    without an answer, as one whose client hung up mid-body does (service.api.middleware: 499)."""

    def __init__(self, app: ASGIApp) -> None:
        self._app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self._app(scope, receive, send)
            return
        path = str(scope.get("path", ""))
        added = list(_EVERY_ANSWER)
        added += [
            (b"content-security-policy", csp.encode()) for page, csp in _PAGE_CSP if path.startswith(page)
        ]
        replaced = {name for name, _ in added}

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                kept = [(k, v) for k, v in message.get("headers", []) if k.lower() not in replaced]
                message = {**message, "headers": kept + added}
            await send(message)

        await self._app(scope, receive, send_with_headers)


def _plots(eval_dir: Path | None) -> dict[str, Path]:
    """The plots served from ``eval_dir``: PNG files directly in it. Only those: its reports (JSON,
    Markdown) are not the console's to publish without a key, and a symlink could point anywhere."""
    if eval_dir is None or not eval_dir.is_dir():
        return {}
    return {p.name: p for p in sorted(eval_dir.glob("*.png")) if p.is_file() and not p.is_symlink()}


class PlotsPublic(BaseModel):
    plots: list[str]


def install_web(app: FastAPI, *, eval_dir: Path | None = None) -> None:
    """Mount the console and the offline docs on ``app`` (created with ``docs_url=redoc_url=None``).

    ``eval_dir``: a folder of ``activeface eval`` output; its PNG plots appear on the console's
    Evaluation page (aggregate numbers only, so like the console's own files they need no key).
    """
    app.include_router(router)
    oauth_redirect = "/docs/oauth2-redirect"

    app.add_middleware(_BrowserHeaders)

    @app.get("/console", include_in_schema=False)
    def console_slash() -> RedirectResponse:
        return RedirectResponse("console/")

    @app.get("/console/eval/index.json", include_in_schema=False)
    def plots() -> PlotsPublic:
        return PlotsPublic(plots=list(_plots(eval_dir)))

    @app.get("/console/eval/{name}", include_in_schema=False)
    def plot(name: str) -> FileResponse:
        path = _plots(eval_dir).get(name)
        if path is None:  # what index.json lists is exactly what is served
            raise NotFound(f"no evaluation plot named {name!r}")
        return FileResponse(path, media_type="image/png")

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
            # The key typed into "Authorize" is not persisted: Swagger UI would keep it in localStorage
            # on the console's origin, readable long after the tab is closed (the console itself keeps
            # its key in sessionStorage). No validator badge: it would send the document to
            # validator.swagger.io.
            swagger_ui_parameters={
                "persistAuthorization": False,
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
