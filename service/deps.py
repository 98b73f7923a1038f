"""Annotated dependencies of the routes: database session, caller, role checks, pagination.

The views import them all from here. They live where they belong: the caller
and the role checks in :mod:`service.auth.deps`, the request's database
session, settings, page, request id and Idempotency-Key header in
:mod:`service.common.http` (so that the auth routes use them without a cycle
through this module).
"""

from __future__ import annotations

from service.auth.deps import Admin, Deployer, Operator, Viewer, get_principal, require
from service.common.http import (
    AppSettings,
    DbSession,
    IdemKey,
    Pagination,
    RequestId,
    get_database,
    get_page,
    get_session,
    get_settings,
    request_id,
)

__all__ = [
    "Admin",
    "AppSettings",
    "DbSession",
    "Deployer",
    "IdemKey",
    "Operator",
    "Pagination",
    "RequestId",
    "Viewer",
    "get_database",
    "get_page",
    "get_principal",
    "get_session",
    "get_settings",
    "request_id",
    "require",
]
