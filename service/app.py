"""The FastAPI application: :func:`create_app` wires settings, database, routes and middleware.

The schema must exist (``parcal db upgrade``; ``parcal serve`` upgrades on
start); the app itself never creates tables.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from sqlalchemy import inspect

from service.auth.authn import Authenticator, FailureLimiter, TokenCache, install_bootstrap
from service.auth.views import audit_router
from service.auth.views import router as auth_router
from service.common.examples import RESPONSE_EXAMPLES, STATUS_EXAMPLES
from service.common.schemas import openapi_components
from service.compute.views import router as compute_router
from service.console.ops_pages import router as console_ops_router
from service.console.robot_pages import router as console_robot_router
from service.console.views import mount_static as mount_console_static
from service.console.views import router as console_router
from service.db import Database
from service.deployments.views import router as deployments_router
from service.jobs.views import router as jobs_router
from service.ops.middleware import Metrics, RequestMiddleware, configure_logging
from service.ops.views import router as ops_router
from service.problems import install_handlers
from service.robots.views import router as robots_router
from service.sessions.tracker_views import router as tracker_router
from service.sessions.views import router as sessions_router
from service.settings import Settings
from service.versions.service import VersionCache
from service.versions.views import router as versions_router

PUBLIC_PATHS = ("/health", "/health/live", "/health/ready")

DESCRIPTION = """\
Calibration service for modular reconfigurable parallel robots: robots and their
configurations, measurement sessions, calibration jobs and a versioned model registry.

Every route except `/health/*` and the docs needs `Authorization: Bearer <token>`.
Errors are RFC 9457 `application/problem+json` documents whose `errors` list names each
offending field. Floats are written with full float64 precision (round trips are exact).
"""


class SchemaMissing(RuntimeError):
    """The database has no parcal schema: run ``parcal db upgrade`` first."""


#: The OpenAPI document's tags, in the order the document lists them.
OPENAPI_TAGS: list[dict[str, Any]] = [
    {"name": "robots", "description": "Robots and configurations (assemblies)"},
    {"name": "sessions", "description": "Measurement sessions (immutable)"},
    {"name": "jobs", "description": "Calibration jobs"},
    {"name": "versions", "description": "Model registry: versions, aliases, tags"},
    {"name": "deployments", "description": "Deployments to controllers, collections"},
    {"name": "kinematics", "description": "FK, IK and workspace on a model"},
    {"name": "tokens", "description": "API tokens (admin)"},
    {"name": "audit", "description": "Audit trail"},
    {"name": "operations", "description": "Health, readiness, metrics"},
]


def create_app(
    settings: Settings | None = None,
    *,
    dispatch_job: Callable[[int], None] | None = None,
    database: Database | None = None,
) -> FastAPI:
    """Build the app for ``settings``.

    ``dispatch_job`` is called with a new job's id after it is committed: the
    hook for the workers (the default leaves jobs queued for them).
    """
    settings = settings or Settings()
    configure_logging(settings.log_format, settings.log_level)
    db = database or Database(settings)
    if not inspect(db.engine).has_table("alembic_version"):
        raise SchemaMissing(
            f"no parcal schema in {db.engine.url.render_as_string(hide_password=True)}: "
            "run `parcal db upgrade` (or `parcal serve`, which upgrades on start)"
        )
    auth = Authenticator(
        TokenCache(settings.token_cache_seconds),
        FailureLimiter(settings.auth_failure_burst, settings.auth_failure_rate),
    )
    if settings.bootstrap_token:
        with db.transaction() as session:
            boot_id = install_bootstrap(session, settings.bootstrap_token)
        auth.set_bootstrap(settings.bootstrap_token, boot_id)

    app = FastAPI(
        title="parcal",
        version=_version(),
        description=DESCRIPTION,
        docs_url=None,  # /docs and /redoc: the console's routes, from vendored assets
        redoc_url=None,
        openapi_tags=OPENAPI_TAGS,
    )
    app.state.settings = settings
    app.state.db = db
    app.state.auth = auth
    app.state.token_cache = auth.cache
    app.state.metrics = Metrics()
    app.state.version_cache = VersionCache(settings.version_labels_cache_seconds)
    app.state.dispatch_job = dispatch_job
    app.state.dispatch_deployment = None  # hook for the gateway issue
    install_handlers(app)
    # versions first: GET /versions/{id} is the hot path and routes are matched in order
    for router in (
        versions_router,
        ops_router,
        auth_router,
        robots_router,
        sessions_router,
        tracker_router,
        jobs_router,
        compute_router,
        audit_router,
        deployments_router,
    ):
        app.include_router(router)
    _include_worker_routers(app)
    from service.workflows.views import router as workflows_router  # reconfiguration workflow

    app.include_router(workflows_router)
    app.include_router(console_router)  # the operator console at / and the API docs
    app.include_router(console_robot_router)  # robots, configurations, sessions
    app.include_router(console_ops_router)  # versions, deployments, workflows, schedules
    mount_console_static(app)
    app.add_middleware(
        RequestMiddleware,
        max_body=settings.max_request_bytes,
        metrics=app.state.metrics,
        body_timeout=settings.body_timeout_seconds,
    )
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app


def _include_worker_routers(app: FastAPI) -> None:
    """Routes of the workers issue: job event stream, schedules, acceptance rules, drift."""
    from service.jobs.stream import router as stream_router
    from service.schedules.views import router as schedules_router

    app.include_router(stream_router)
    app.include_router(schedules_router)


def _version() -> str:
    from service.versions.service import parcal_version

    return parcal_version()


def _route_roles(app: FastAPI) -> dict[tuple[str, str], str] | None:
    """(path, method) -> the role a route needs ("viewer", ...), None if unknown."""
    try:
        from fastapi.routing import APIRoute, iter_route_contexts
    except ImportError:  # pragma: no cover - FastAPI internals moved: declare 403 everywhere
        return None
    out: dict[tuple[str, str], str] = {}
    for rc in iter_route_contexts(app.routes):
        route = rc.original_route
        if not isinstance(route, APIRoute):
            continue
        for dep in route.dependant.dependencies:
            name = getattr(dep.call, "__name__", "")
            if name.startswith("require_"):
                for m in route.methods or ():
                    out[(str(rc.path), m.lower())] = name.removeprefix("require_")
    return out


def _problem_codes(
    path: str, method: str, op: dict[str, Any], roles: dict[tuple[str, str], str] | None
) -> list[tuple[str, str]]:
    """The problem responses an operation can give, from what it takes."""
    codes: list[tuple[str, str]] = []
    params = op.get("parameters", [])
    if op.get("requestBody"):
        codes += [
            ("400", "the body is not valid JSON (or nests deeper than 64 levels)"),
            ("408", "the body did not arrive within PARCAL_BODY_TIMEOUT_SECONDS"),
            ("413", "the body is larger than PARCAL_MAX_REQUEST_BYTES"),
        ]
    if path not in PUBLIC_PATHS:
        codes.append(("401", "no or unknown token"))
        role = roles.get((path, method)) if roles is not None else "unknown"
        if role != "viewer":
            codes.append(("403", f"the token's role is below {role or 'the one needed'}"))
    if "{" in path:
        codes.append(("404", "a resource named in the path does not exist"))
    if any(
        p.get("in") == "header" and p.get("name", "").lower() == "idempotency-key" for p in params
    ):
        codes.append(("409", "the Idempotency-Key was used for another request"))
    if params or op.get("requestBody"):
        codes.append(("422", "invalid input: the errors name each field and the reason"))
    if path not in PUBLIC_PATHS:
        # the failed-auth limiter (service.auth.authn): before the token is looked up
        codes.append(("429", "too many failed authentications from this address (Retry-After)"))
    if path not in PUBLIC_PATHS or path == "/health/ready":
        # every authenticated operation reads the database (at least the token)
        codes.append(
            (
                "503",
                "the database connection was lost or refused, or a dependency is busy "
                "(Retry-After)",
            )
        )
    return codes


def _add_examples(responses: dict[str, Any]) -> None:
    """The model's example (:data:`RESPONSE_EXAMPLES`) on each success response of it."""
    for code, resp in responses.items():
        body = resp.get("content", {}).get("application/json") if code.startswith("2") else None
        if not body or "example" in body:
            continue
        name = str(body.get("schema", {}).get("$ref", "")).rsplit("/", 1)[-1]
        if (name, code) in STATUS_EXAMPLES:
            body["example"] = STATUS_EXAMPLES[(name, code)]
        elif name in RESPONSE_EXAMPLES:
            body["example"] = RESPONSE_EXAMPLES[name]


def _openapi(app: FastAPI) -> dict[str, Any]:
    if app.openapi_schema:
        return app.openapi_schema
    schema = get_openapi(
        title=app.title,
        version=app.version,
        description=app.description,
        routes=app.routes,
        tags=app.openapi_tags,
    )
    # the bodies the views parse themselves (sessions: JSON or CSV)
    schema.setdefault("components", {}).setdefault("schemas", {}).update(openapi_components())
    schema["components"]["securitySchemes"] = {
        "bearer": {"type": "http", "scheme": "bearer", "description": "parcal API token"}
    }
    schema["components"].setdefault("schemas", {})["Problem"] = {
        "type": "object",
        "description": "RFC 9457 problem details",
        "properties": {
            "type": {"type": "string"},
            "title": {"type": "string"},
            "status": {"type": "integer"},
            "detail": {"type": "string"},
            "instance": {"type": "string"},
            "request_id": {"type": "string"},
            "errors": {
                "type": "array",
                "items": {
                    "type": "object",
                    "properties": {"field": {"type": "string"}, "reason": {"type": "string"}},
                },
            },
        },
        "example": {
            "type": "https://parcal.dev/problems/invalid-input",
            "title": "Invalid robot",
            "status": 422,
            "detail": "robot.legs[0].dyads[1].T0: rotation is not orthonormal",
            "errors": [
                {"field": "robot.legs[0].dyads[1].T0", "reason": "rotation is not orthonormal"}
            ],
        },
    }
    problem_ref = {"application/problem+json": {"schema": {"$ref": "#/components/schemas/Problem"}}}
    retry_after = {
        "description": "seconds to wait before trying again",
        "schema": {"type": "integer", "minimum": 0},
    }
    roles = _route_roles(app)
    for path, ops in schema.get("paths", {}).items():
        for method, op in ops.items():
            if not isinstance(op, dict):
                continue
            responses = op.setdefault("responses", {})
            _add_examples(responses)
            for code, description in _problem_codes(path, method, op, roles):
                responses.setdefault(code, {"description": description})
            if path not in PUBLIC_PATHS:
                op["security"] = [{"bearer": []}]
            for code, resp in responses.items():
                if code[0] in "45" and isinstance(resp, dict):
                    resp.setdefault("description", "problem")
                    # a declared body (the readiness report's 503) stays beside the problem
                    declared = {
                        media: body
                        for media, body in resp.get("content", {}).items()
                        if body.get("schema") and "HTTPValidationError" not in str(body["schema"])
                    }
                    resp["content"] = {**problem_ref, **declared}
                    if code in ("429", "503"):
                        resp.setdefault("headers", {})["Retry-After"] = retry_after
    for name in ("HTTPValidationError", "ValidationError"):  # replaced by Problem
        schema["components"]["schemas"].pop(name, None)
    app.openapi_schema = schema
    return schema
