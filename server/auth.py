"""Bearer tokens with roles; secrets are never stored, only their SHA-256.

Roles and what they may do:

============  =======================================================================
driver        the status, start and stop (the cab tablet or phone)
office        read everything (status included), no start/stop, no changes
admin         everything: the above plus changes such as promoting a reference
============  =======================================================================

The presented secret is hashed and compared with every configured hash by ``hmac.compare_digest``, all of
them each time, so neither the comparison nor the loop tells how close a guess came.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from server.errors import ApiError
from server.settings import Token

ROLES = ("driver", "office", "admin")
SECRET_PREFIX = "vm_"


class Permission(StrEnum):
    STATUS = "status"  # GET /status
    CONTROL = "control"  # start and stop a row
    READ = "read"  # every other GET
    ADMIN = "admin"  # changes


GRANTS: dict[str, frozenset[Permission]] = {
    "driver": frozenset({Permission.STATUS, Permission.CONTROL}),
    "office": frozenset({Permission.STATUS, Permission.READ}),
    "admin": frozenset(Permission),
}


@dataclass(frozen=True)
class Principal:
    """Who made the request: the token's name and role."""

    name: str
    role: str


def new_secret() -> str:
    """A fresh token secret (256 bits, URL-safe)."""
    return SECRET_PREFIX + secrets.token_urlsafe(32)


def hash_secret(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def authenticate(tokens: list[Token], secret: str) -> Token | None:
    """The configured token whose hash matches ``secret``, or ``None``; constant time over all tokens."""
    presented = hash_secret(secret).encode()
    found: Token | None = None
    for token in tokens:
        if hmac.compare_digest(presented, token.sha256.lower().encode()) and found is None:
            found = token
    return found


_bearer = HTTPBearer(auto_error=False, description="API token from `vinemap token create`.")
_UNAUTHORIZED = {"WWW-Authenticate": "Bearer"}


def requires(permission: Permission) -> Callable[..., Principal]:
    """A dependency admitting only tokens whose role grants ``permission``."""

    def dependency(
        request: Request, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
    ) -> Principal:
        if credentials is None or not credentials.credentials:
            raise ApiError(401, "a bearer token is required", headers=_UNAUTHORIZED)
        token = authenticate(request.app.state.ctx.settings.tokens, credentials.credentials)
        if token is None:
            raise ApiError(401, "unknown token", headers=_UNAUTHORIZED)
        if permission not in GRANTS.get(token.role, frozenset()):
            raise ApiError(403, f"role {token.role} may not {permission.value}")
        return Principal(name=token.name, role=token.role)

    dependency.__name__ = f"requires_{permission.value}"
    return dependency


CanSeeStatus = Annotated[Principal, Depends(requires(Permission.STATUS))]
CanControl = Annotated[Principal, Depends(requires(Permission.CONTROL))]
CanRead = Annotated[Principal, Depends(requires(Permission.READ))]
IsAdmin = Annotated[Principal, Depends(requires(Permission.ADMIN))]
