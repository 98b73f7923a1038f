"""Request and response bodies of the token and audit routes."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Literal

from pydantic import Field

from service.common.schemas import FreeForm, RequestBody, ResponseBody

#: A role's name (each includes the rights of the ones before it).
RoleName = Annotated[
    Literal["viewer", "operator", "deployer", "admin"],
    Field(description="viewer, operator, deployer or admin"),
]


class TokenCreate(RequestBody):
    name: str = Field(min_length=1, max_length=200, examples=["ci-pipeline"])
    role: RoleName = Field(examples=["operator"])


class TokenMe(ResponseBody):
    """The calling token."""

    id: int
    name: str
    role: RoleName


class TokenOut(ResponseBody):
    """A token (never its secret)."""

    id: int
    name: str
    role: RoleName
    kind: str = Field(description="generated, or bootstrap (PARCAL_BOOTSTRAP_TOKEN)")
    prefix: str | None = Field(description="the public part of the token, pcl_<prefix>_...")
    created_at: dt.datetime
    created_by: int | None
    revoked_at: dt.datetime | None


class TokenCreated(TokenOut):
    """A new token with its secret: shown this once."""

    token: str = Field(description="the bearer token (shown once)")


class AuditEventOut(ResponseBody):
    id: int
    at: dt.datetime
    actor: str
    actor_token_id: int | None
    action: str
    resource: str
    details: FreeForm = Field(description="what the action changed (per action)")
    request_id: str | None
