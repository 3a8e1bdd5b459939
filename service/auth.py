"""API keys with roles, stored only as salted hashes, and a per-key token-bucket rate limit.

A key is configured as ``<key_id>:<role>:<salt_hex>:<hmac_hex>`` where ``hmac = HMAC-SHA256(salt, key)``;
``activeface hash-key --role robot`` prints a fresh random key and that line. Keys are high-entropy
random tokens, so one fast keyed hash is the right cost (a password KDF would add ~50 ms per robot frame
without adding security). Every configured key is compared with ``hmac.compare_digest`` so the time taken
does not reveal which key, or how much of one, matched.

Roles are ordered: ``robot`` (recognize, synthesize, next-move, sessions) < ``operator`` (+ gallery
writes and reads) < ``admin`` (+ metrics). Nothing here imports FastAPI.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
import time
from dataclasses import dataclass
from enum import IntEnum

from common.errors import Forbidden, RateLimited, Unauthorized

__all__ = [
    "ANONYMOUS",
    "ApiKey",
    "KeyRing",
    "Principal",
    "RateLimiter",
    "Role",
    "generate_key",
    "hash_key_line",
]


class Role(IntEnum):
    robot = 1
    operator = 2
    admin = 3


@dataclass(frozen=True, slots=True)
class ApiKey:
    key_id: str
    role: Role
    salt: bytes
    digest: bytes

    @classmethod
    def parse(cls, line: str) -> ApiKey:
        """Parse ``key_id:role:salt_hex:hmac_hex``; raises ValueError with the key id (never the secret)."""
        parts = line.strip().split(":")
        if len(parts) != 4:
            raise ValueError("an API key entry must be key_id:role:salt_hex:hmac_hex")
        key_id, role, salt_hex, digest_hex = parts
        if not key_id or role not in Role.__members__:
            raise ValueError(f"API key {key_id!r}: role must be one of {', '.join(Role.__members__)}")
        try:
            salt, digest = bytes.fromhex(salt_hex), bytes.fromhex(digest_hex)
        except ValueError as exc:
            raise ValueError(f"API key {key_id!r}: salt and hmac must be hex") from exc
        if len(salt) < 8 or len(digest) != 32:
            raise ValueError(f"API key {key_id!r}: salt must be ≥ 8 bytes and hmac a SHA-256 digest")
        return cls(key_id=key_id, role=Role[role], salt=salt, digest=digest)


@dataclass(frozen=True, slots=True)
class Principal:
    """Who is calling: the key id (safe to log) and its role."""

    key_id: str
    role: Role


# The caller when no keys are configured (allowed only on a loopback bind, see Settings).
ANONYMOUS = Principal(key_id="anonymous", role=Role.admin)


def _hmac(salt: bytes, key: str) -> bytes:
    return hmac.new(salt, key.encode("utf-8"), hashlib.sha256).digest()


def generate_key() -> str:
    """A new random API key (256 bits, URL-safe)."""
    return "afk_" + secrets.token_urlsafe(32)


def hash_key_line(*, key_id: str, role: str, key: str) -> str:
    """The configuration line for ``key`` (what goes into ACTIVEFACE_API_KEYS or the keys file)."""
    if role not in Role.__members__:
        raise ValueError(f"role must be one of {', '.join(Role.__members__)}")
    salt = secrets.token_bytes(16)
    return f"{key_id}:{role}:{salt.hex()}:{_hmac(salt, key).hex()}"


class KeyRing:
    """The configured keys. ``authenticate`` maps a presented key to a :class:`Principal`.

    Usage::

        ring = KeyRing.from_lines(["robot-7:robot:ab12…:9f…"])
        principal = ring.authenticate(presented)   # raises Unauthorized
        ring.require(principal, Role.operator)     # raises Forbidden
    """

    def __init__(self, keys: list[ApiKey]) -> None:
        ids = [k.key_id for k in keys]
        if len(ids) != len(set(ids)):
            raise ValueError("API key ids must be unique")
        self._keys = tuple(keys)

    @classmethod
    def from_lines(cls, lines: list[str]) -> KeyRing:
        return cls(
            [ApiKey.parse(line) for line in lines if line.strip() and not line.lstrip().startswith("#")]
        )

    @property
    def enabled(self) -> bool:
        return bool(self._keys)

    def authenticate(self, presented: str | None) -> Principal:
        if not self._keys:
            return ANONYMOUS
        if not presented:
            raise Unauthorized("an API key is required (Authorization: Bearer <key> or X-API-Key)")
        match: ApiKey | None = None
        # Compare against every key, always, so timing does not depend on which entry matched.
        for key in self._keys:
            if hmac.compare_digest(_hmac(key.salt, presented), key.digest):
                match = key
        if match is None:
            raise Unauthorized("the API key is not valid")
        return Principal(key_id=match.key_id, role=match.role)

    @staticmethod
    def require(principal: Principal, role: Role) -> None:
        if principal.role < role:
            raise Forbidden(
                f"key {principal.key_id!r} has role {principal.role.name}; this needs {role.name}",
                detail={"role": principal.role.name, "required": role.name},
            )


class RateLimiter:
    """Token bucket per key id: ``rate`` requests/s sustained, ``burst`` at once. Thread-safe.

    ``rate <= 0`` disables limiting. Buckets of keys not seen for a while are dropped so the table
    stays bounded.
    """

    def __init__(self, *, rate: float, burst: int) -> None:
        self.rate = rate
        self.burst = max(1, burst)
        self._buckets: dict[str, tuple[float, float]] = {}
        self._lock = threading.Lock()

    def check(self, key_id: str, *, now: float | None = None) -> None:
        """Take one token for ``key_id``; raises :class:`RateLimited` with ``retry_after`` when empty."""
        if self.rate <= 0:
            return
        t = time.monotonic() if now is None else now
        with self._lock:
            tokens, last = self._buckets.get(key_id, (float(self.burst), t))
            tokens = min(float(self.burst), tokens + (t - last) * self.rate)
            if tokens < 1.0:
                retry = (1.0 - tokens) / self.rate
                self._buckets[key_id] = (tokens, t)
                raise RateLimited(
                    f"rate limit of {self.rate:g} requests/s exceeded for key {key_id!r}",
                    detail={"retry_after_s": round(retry, 3)},
                    retry_after=retry,
                )
            self._buckets[key_id] = (tokens - 1.0, t)
            if len(self._buckets) > 10_000:
                idle = t - 60.0
                for k in [k for k, (_, seen) in self._buckets.items() if seen < idle]:
                    del self._buckets[k]
