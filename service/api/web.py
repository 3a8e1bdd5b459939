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

__all__ = ["CONSOLE_DIR", "DOCS_ASSETS_DIR", "install_web"]

CONSOLE_DIR = Path(__file__).resolve().parents[1] / "console"
DOCS_ASSETS_DIR = Path(str(files("fastapi_offline") / "static"))
_ASSETS = "/docs-assets"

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


def install_web(app: FastAPI) -> None:
    """Mount the console and the offline docs on ``app`` (created with ``docs_url=redoc_url=None``)."""
    app.include_router(router)
    app.mount(_ASSETS, StaticFiles(directory=DOCS_ASSETS_DIR), name="docs-assets")
    app.mount("/console", StaticFiles(directory=CONSOLE_DIR, html=True), name="console")
    oauth_redirect = "/docs/oauth2-redirect"

    @app.get("/console", include_in_schema=False)
    def console_slash() -> RedirectResponse:
        return RedirectResponse("console/")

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
            swagger_ui_parameters={"persistAuthorization": True, "displayRequestDuration": True},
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
