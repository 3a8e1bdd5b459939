"""Authentication and authorisation as FastAPI dependencies, declared on each router.

Every router except health carries a role requirement, so a new route is protected by default.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from fastapi import Request

from service.auth import KeyRing, Principal, RateLimiter, Role

__all__ = ["Security", "require_role"]


@dataclass(frozen=True, slots=True)
class Security:
    """What the app checks on each request; built from Settings in ``create_app``."""

    keyring: KeyRing
    limiter: RateLimiter


def _presented_key(request: Request) -> str | None:
    header = request.headers.get("authorization", "")
    if header.lower().startswith("bearer "):
        return header[7:].strip() or None
    return request.headers.get("x-api-key") or None


def require_role(role: Role) -> Callable[[Request], Principal]:
    """Dependency: authenticate, check ``role``, take a rate-limit token; the principal is kept for logs."""

    def dependency(request: Request) -> Principal:
        security: Security = request.app.state.security
        principal = security.keyring.authenticate(_presented_key(request))
        request.state.key_id = principal.key_id
        security.keyring.require(principal, role)
        security.limiter.check(principal.key_id)
        return principal

    dependency.__name__ = f"require_{role.name}"
    return dependency
