"""Authentication and authorisation as FastAPI dependencies, declared on each router.

``create_app`` includes every router except health (and the docs/console pages) under one parent router
that requires a key (:func:`require_key`), so a new route is protected by default, even one whose router
forgets its role; each router then names the role it needs (:func:`require_role`). The key
itself is checked earlier, by :class:`service.api.middleware.RequestGuard`, before any body is read
(a keyless 1 GB upload must cost nothing); the dependency then checks the role and takes a rate-limit
token for the principal the guard found.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, Request

from common.errors import Unauthorized
from service.auth import KeyRing, Limiter, Principal, Role

__all__ = [
    "Caller",
    "Security",
    "authenticate",
    "caller",
    "presented_key",
    "require_key",
    "require_role",
    "requires_role",
]

# Marks the dependencies made by require_role, so the guard can tell protected routes from open ones.
_ROLE_ATTRIBUTE = "__activeface_role__"


@dataclass(frozen=True, slots=True)
class Security:
    """What the app checks on each request; built from Settings in ``create_app``."""

    keyring: KeyRing
    limiter: Limiter


def presented_key(headers: Mapping[str, str]) -> str | None:
    """The key a request presents (``Authorization: Bearer`` or ``X-API-Key``); lower-case names."""
    header = headers.get("authorization", "")
    if header.lower().startswith("bearer "):
        return header[7:].strip() or None
    return headers.get("x-api-key") or None


def authenticate(keyring: KeyRing, headers: Mapping[str, str]) -> Principal:
    """The caller of a request (lower-case header names); raises Unauthorized.

    With keys configured, a request presenting two different keys (Bearer and X-API-Key, an empty one
    included) is refused: which one it acts, is logged and rate-limited as would be a silent choice, and a
    valid key must not carry a garbage one past the check. With none, every caller is anonymous.
    """
    if not keyring.enabled:
        return keyring.authenticate(None)
    header = headers.get("authorization", "")
    bearer = header[7:].strip() if header.lower().startswith("bearer ") else ""
    api_key = headers.get("x-api-key")
    if bearer and api_key is not None and bearer != api_key:  # both the client's: no secret compared
        raise Unauthorized("two different API keys were presented; send one, as Bearer or X-API-Key")
    return keyring.authenticate(presented_key(headers))


def requires_role(dependencies: Sequence[Any]) -> bool:
    """Whether a router's or route's ``dependencies`` include a :func:`require_role` check."""
    return any(
        getattr(getattr(d, "dependency", None), _ROLE_ATTRIBUTE, None) is not None for d in dependencies
    )


def _principal(request: Request) -> Principal:
    found = getattr(request.state, "principal", None)
    if isinstance(found, Principal):
        return found
    # Not authenticated by the guard (an app without it, e.g. a bare router under test): do it here.
    security: Security = request.app.state.security
    principal = authenticate(security.keyring, request.headers)
    request.state.principal = principal
    request.state.key_id = principal.key_id
    return principal


def require_role(role: Role) -> Callable[[Request], Principal]:
    """Dependency: authenticate, check ``role``, take a rate-limit token; the principal is kept for logs."""

    def dependency(request: Request) -> Principal:
        security: Security = request.app.state.security
        principal = _principal(request)
        security.keyring.require(principal, role)
        security.limiter.check(principal.key_id)
        return principal

    dependency.__name__ = f"require_{role.name}"
    setattr(dependency, _ROLE_ATTRIBUTE, role)
    return dependency


def require_key(request: Request) -> Principal:
    """Dependency of the parent router: a key with at least the lowest role (no rate-limit token: the
    route's own :func:`require_role` takes it, so a request costs one token, not two)."""
    security: Security = request.app.state.security
    principal = _principal(request)
    security.keyring.require(principal, Role.robot)
    return principal


setattr(require_key, _ROLE_ATTRIBUTE, Role.robot)


def caller(request: Request) -> Principal:
    """Dependency: the principal already authenticated for this request (no second rate-limit token)."""
    return _principal(request)


Caller = Annotated[Principal, Depends(caller)]
