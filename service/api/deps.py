"""FastAPI dependencies as ``Annotated`` aliases, so a route's signature says what it needs."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from common.errors import ModelError
from gallery.service import Gallery
from service.core import Core
from service.observability import Metrics

__all__ = ["CoreDep", "GalleryDep", "MetricsDep", "get_core"]


def get_core(request: Request) -> Core:
    core: Core | None = getattr(request.app.state, "core", None)
    if core is None:
        raise ModelError("the service is still starting")
    return core


def get_gallery(core: Annotated[Core, Depends(get_core)]) -> Gallery:
    return core.gallery


def get_metrics(request: Request) -> Metrics:
    metrics: Metrics = request.app.state.metrics
    return metrics


CoreDep = Annotated[Core, Depends(get_core)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
GalleryDep = Annotated[Gallery, Depends(get_gallery)]
