"""Typed HTTP client of the parcal REST API: :class:`Client` (sync) and :class:`AsyncClient`.

Both are thin layers over httpx. Every endpoint is described once, as a
:class:`Call` built by :class:`Calls` (method, path, query, body, headers and
the parser of the answer); :class:`Client` sends it with ``httpx.Client`` and
:class:`AsyncClient` with ``httpx.AsyncClient``, so the two cannot disagree on
what is sent (``tests/clients/test_client.py`` checks that they offer the same
methods with the same signatures).

Errors: a non-2xx answer raises a :class:`ParcalError` subclass chosen by the
status (:class:`NotFound`, :class:`Conflict`, :class:`InvalidInput`, ...),
built from the RFC 9457 ``application/problem+json`` body: ``title``,
``detail``, ``errors`` (``[{"field", "reason"}]``), ``request_id``, and the
whole document in ``problem``. A connection that fails after the retries
raises :class:`ConnectionFailed`.

Retries: a call is retried (exponential backoff with jitter, ``Retry-After``
honoured up to ``max_backoff``) after a transport error or a 502/503/504/429
only if it is idempotent: GET, HEAD, PUT, DELETE, and POST requests that
carry an ``Idempotency-Key`` (the server replays the first answer). The
client puts a fresh key on the POSTs that accept one (sessions, jobs,
versions, deployments) unless the caller gives one, so those are retried
safely too. Other POSTs (create a robot, cancel a job, ...) are sent once.

httpx has no retry policy for answers (its transport ``retries`` covers only
connection attempts), hence the few lines here.
"""

from __future__ import annotations

import asyncio
import email.utils
import random
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import httpx
from pydantic import BaseModel

from clients.api import models as m

T = TypeVar("T")
M = TypeVar("M", bound=BaseModel)

DEFAULT_URL = "http://127.0.0.1:8000"
RETRY_STATUSES = frozenset({429, 502, 503, 504})
IDEMPOTENT_METHODS = frozenset({"GET", "HEAD", "PUT", "DELETE", "OPTIONS"})


# ----------------------------------------------------------------- errors
class ParcalError(Exception):
    """An answer with an error status, from its problem+json document.

    Attributes
    ----------
    status : int
        HTTP status (0 for a connection failure).
    title, detail, type, instance, request_id : str
        The problem fields (empty when the server sent none).
    errors : list of dict
        ``[{"field": ..., "reason": ...}]``.
    problem : dict
        The full problem document (extra members such as ``current_etag``).
    """

    status_code: int = 0

    def __init__(
        self,
        status: int,
        title: str,
        detail: str = "",
        *,
        problem: dict[str, Any] | None = None,
        method: str = "",
        url: str = "",
    ) -> None:
        self.status = status
        self.title = title
        self.detail = detail or title
        self.problem = dict(problem or {})
        self.type = str(self.problem.get("type", ""))
        self.instance = str(self.problem.get("instance", ""))
        self.request_id = str(self.problem.get("request_id", ""))
        raw = self.problem.get("errors") or []
        self.errors: list[dict[str, str]] = [
            {"field": str(e.get("field", "")), "reason": str(e.get("reason", ""))}
            for e in raw
            if isinstance(e, dict)
        ]
        self.method = method
        self.url = url
        super().__init__(self.one_line())

    @property
    def field(self) -> str:
        """The first offending field ('' if the problem names none)."""
        return self.errors[0]["field"] if self.errors else ""

    def one_line(self) -> str:
        """``<status> <title>: <detail>`` on one line."""
        head = f"{self.status} {self.title}" if self.status else self.title
        return head if self.detail == self.title else f"{head}: {self.detail}"


class BadRequest(ParcalError):
    status_code = 400


class Unauthorized(ParcalError):
    status_code = 401


class Forbidden(ParcalError):
    status_code = 403


class NotFound(ParcalError):
    status_code = 404


class Conflict(ParcalError):
    status_code = 409


class PreconditionFailed(ParcalError):
    status_code = 412

    @property
    def current_etag(self) -> str | None:
        """The resource's ETag at the time of the refusal (when the server names it)."""
        v = self.problem.get("current_etag")
        return str(v) if v is not None else None


class PayloadTooLarge(ParcalError):
    status_code = 413


class UnsupportedMediaType(ParcalError):
    status_code = 415


class InvalidInput(ParcalError):
    status_code = 422


class ServerError(ParcalError):
    status_code = 500


class NotImplementedOnServer(ServerError):
    status_code = 501


class ServiceUnavailable(ServerError):
    status_code = 503


class ConnectionFailed(ParcalError):
    """No answer: the server could not be reached (after the retries)."""


_BY_STATUS: dict[int, type[ParcalError]] = {
    c.status_code: c
    for c in (
        BadRequest,
        Unauthorized,
        Forbidden,
        NotFound,
        Conflict,
        PreconditionFailed,
        PayloadTooLarge,
        UnsupportedMediaType,
        InvalidInput,
        ServerError,
        NotImplementedOnServer,
        ServiceUnavailable,
    )
}


def error_from_response(r: httpx.Response) -> ParcalError:
    """The typed error for an error answer (problem+json, else JSON, else text)."""
    problem: dict[str, Any] = {}
    try:
        body = r.json()
        if isinstance(body, dict):
            problem = body
    except ValueError:
        pass
    title = str(problem.get("title") or r.reason_phrase or "HTTP error")
    detail = problem.get("detail")
    if detail is None:
        detail = r.text.strip().splitlines()[0][:300] if r.text.strip() else title
    cls = _BY_STATUS.get(r.status_code)
    if cls is None:
        cls = ServerError if r.status_code >= 500 else ParcalError
    return cls(
        r.status_code,
        title,
        str(detail),
        problem=problem,
        method=r.request.method,
        url=str(r.request.url),
    )


# ------------------------------------------------------------------ calls
@dataclass
class Call(Generic[T]):
    """One request and how to read its answer."""

    method: str
    path: str
    parse: Callable[[httpx.Response], T]
    params: dict[str, Any] = field(default_factory=dict)
    json: Any = None
    content: bytes | None = None
    headers: dict[str, str] = field(default_factory=dict)
    ok: tuple[int, ...] = ()  # extra non-2xx statuses that are not errors (304)

    @property
    def idempotent(self) -> bool:
        """Safe to send again: idempotent method, or a POST with an Idempotency-Key."""
        if self.method in IDEMPOTENT_METHODS:
            return True
        return self.method == "POST" and "Idempotency-Key" in self.headers

    def request_kwargs(self) -> dict[str, Any]:
        kw: dict[str, Any] = {"headers": self.headers}
        params = {k: v for k, v in self.params.items() if v is not None}
        if params:
            kw["params"] = params
        if self.content is not None:
            kw["content"] = self.content
        elif self.json is not None:
            kw["json"] = self.json
        return kw


def _model(cls: type[M]) -> Callable[[httpx.Response], M]:
    return lambda r: cls.model_validate(r.json())


def _page(cls: type[M]) -> Callable[[httpx.Response], m.Page[M]]:
    return lambda r: m.Page[cls].model_validate(r.json())  # type: ignore[valid-type]


def _json(r: httpx.Response) -> dict[str, Any]:
    out = r.json()
    if not isinstance(out, dict):
        raise ValueError(f"{r.request.url}: expected a JSON object")
    return out


def _bytes(r: httpx.Response) -> bytes:
    return r.content


def _text(r: httpx.Response) -> str:
    return r.text


def _none(r: httpx.Response) -> None:
    return None


def _headers(**kv: str | None) -> dict[str, str]:
    names = {
        "if_match": "If-Match",
        "if_none_match": "If-None-Match",
        "idempotency_key": "Idempotency-Key",
    }
    return {names[k]: v for k, v in kv.items() if v is not None}


def _idem(key: str | None, auto: bool) -> str | None:
    if key is not None:
        return key
    return f"parcal-client-{uuid.uuid4().hex}" if auto else None


def _drop_none(d: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in d.items() if v is not None}


class Calls:
    """The requests of every endpoint (shared by :class:`Client` and :class:`AsyncClient`)."""

    def __init__(self, auto_idempotency: bool = True) -> None:
        self.auto_idempotency = auto_idempotency

    # operations
    def health_live(self) -> Call[m.Health]:
        return Call("GET", "/health/live", _model(m.Health))

    def health_ready(self) -> Call[m.Health]:
        return Call("GET", "/health/ready", _model(m.Health), ok=(503,))

    def metrics(self) -> Call[str]:
        return Call("GET", "/metrics", _text)

    # tokens
    def me(self) -> Call[m.Me]:
        return Call("GET", "/tokens/me", _model(m.Me))

    def list_tokens(
        self, limit: int | None = None, after: int | None = None
    ) -> Call[m.Page[m.Token]]:
        return Call("GET", "/tokens", _page(m.Token), params={"limit": limit, "after": after})

    def create_token(self, name: str, role: str) -> Call[m.TokenCreated]:
        return Call("POST", "/tokens", _model(m.TokenCreated), json={"name": name, "role": role})

    def revoke_token(self, token_id: int) -> Call[None]:
        return Call("DELETE", f"/tokens/{token_id}", _none)

    # robots and configurations
    def create_robot(
        self,
        name: str,
        robot: dict[str, Any] | None = None,
        assembly: dict[str, Any] | None = None,
        description: str | None = None,
        label: str | None = None,
    ) -> Call[m.Robot]:
        body = _drop_none(
            {
                "name": name,
                "description": description,
                "robot": robot,
                "assembly": assembly,
                "label": label,
            }
        )
        return Call("POST", "/robots", _model(m.Robot), json=body)

    def list_robots(
        self, limit: int | None = None, after: int | None = None
    ) -> Call[m.Page[m.Robot]]:
        return Call("GET", "/robots", _page(m.Robot), params={"limit": limit, "after": after})

    def get_robot(self, robot_id: int) -> Call[m.Robot]:
        return Call("GET", f"/robots/{robot_id}", _model(m.Robot))

    def update_robot(
        self,
        robot_id: int,
        name: str | None = None,
        description: str | None = None,
        if_match: str | None = None,
    ) -> Call[m.Robot]:
        body = _drop_none({"name": name, "description": description})
        return Call(
            "PATCH",
            f"/robots/{robot_id}",
            _model(m.Robot),
            json=body,
            headers=_headers(if_match=if_match),
        )

    def create_configuration(
        self,
        robot_id: int,
        robot: dict[str, Any] | None = None,
        assembly: dict[str, Any] | None = None,
        label: str | None = None,
        valid_from: str | None = None,
    ) -> Call[m.Configuration]:
        body = _drop_none(
            {"robot": robot, "assembly": assembly, "label": label, "valid_from": valid_from}
        )
        return Call(
            "POST", f"/robots/{robot_id}/configurations", _model(m.Configuration), json=body
        )

    def list_configurations(
        self, robot_id: int, limit: int | None = None, after: int | None = None
    ) -> Call[m.Page[m.Configuration]]:
        return Call(
            "GET",
            f"/robots/{robot_id}/configurations",
            _page(m.Configuration),
            params={"limit": limit, "after": after},
        )

    def get_configuration(self, config_id: int) -> Call[m.Configuration]:
        return Call("GET", f"/configurations/{config_id}", _model(m.Configuration))

    def replace_configuration(
        self, config_id: int, body: dict[str, Any], if_match: str | None = None
    ) -> Call[m.Configuration]:
        return Call(
            "PUT",
            f"/configurations/{config_id}",
            _model(m.Configuration),
            json=body,
            headers=_headers(if_match=if_match),
        )

    def configuration_robot(self, config_id: int) -> Call[dict[str, Any]]:
        return Call("GET", f"/configurations/{config_id}/robot", _json)

    # sessions
    def upload_session(
        self,
        config_id: int,
        document: dict[str, Any] | None = None,
        csv: str | None = None,
        kind: str | None = None,
        device: str | None = None,
        operator: str | None = None,
        measured_at: str | None = None,
        notes: str | None = None,
        idempotency_key: str | None = None,
    ) -> Call[m.SessionInfo]:
        if (document is None) == (csv is None):
            raise ValueError("upload_session: give exactly one of document or csv")
        key = _idem(idempotency_key, self.auto_idempotency)
        headers = _headers(idempotency_key=key)
        params = {
            "kind": kind,
            "device": device,
            "operator": operator,
            "measured_at": measured_at,
            "notes": notes,
        }
        if csv is not None:
            headers["Content-Type"] = "text/csv"
            return Call(
                "POST",
                f"/configurations/{config_id}/sessions",
                _model(m.SessionInfo),
                params=params,
                content=csv.encode(),
                headers=headers,
            )
        # JSON: provenance travels in the body ({"session", "provenance"}), not the query
        prov = _drop_none({k: v for k, v in params.items() if k != "kind"})
        body = {"session": document, "provenance": prov} if prov else document
        return Call(
            "POST",
            f"/configurations/{config_id}/sessions",
            _model(m.SessionInfo),
            params={"kind": kind},
            json=body,
            headers=headers,
        )

    def list_sessions(
        self, config_id: int, limit: int | None = None, after: int | None = None
    ) -> Call[m.Page[m.SessionInfo]]:
        return Call(
            "GET",
            f"/configurations/{config_id}/sessions",
            _page(m.SessionInfo),
            params={"limit": limit, "after": after},
        )

    def get_session(self, session_id: int) -> Call[m.SessionInfo]:
        return Call("GET", f"/sessions/{session_id}", _model(m.SessionInfo))

    def session_document(self, session_id: int) -> Call[dict[str, Any]]:
        return Call("GET", f"/sessions/{session_id}/document", _json)

    # jobs
    def submit_job(
        self,
        configuration_id: int,
        session_ids: list[int],
        method: str,
        validation_session_ids: list[int] | None = None,
        options: dict[str, Any] | None = None,
        base_version_id: int | None = None,
        idempotency_key: str | None = None,
    ) -> Call[m.Job]:
        body = _drop_none(
            {
                "configuration_id": configuration_id,
                "session_ids": list(session_ids),
                "validation_session_ids": validation_session_ids,
                "method": method,
                "options": options,
                "base_version_id": base_version_id,
            }
        )
        key = _idem(idempotency_key, self.auto_idempotency)
        return Call(
            "POST", "/jobs", _model(m.Job), json=body, headers=_headers(idempotency_key=key)
        )

    def list_jobs(
        self,
        status: str | None = None,
        configuration_id: int | None = None,
        limit: int | None = None,
        after: int | None = None,
    ) -> Call[m.Page[m.Job]]:
        params = {
            "status": status,
            "configuration_id": configuration_id,
            "limit": limit,
            "after": after,
        }
        return Call("GET", "/jobs", _page(m.Job), params=params)

    def get_job(self, job_id: int) -> Call[m.Job]:
        return Call("GET", f"/jobs/{job_id}", _model(m.Job))

    def job_progress(
        self, job_id: int, limit: int | None = None, after: int | None = None
    ) -> Call[m.Page[m.ProgressRow]]:
        return Call(
            "GET",
            f"/jobs/{job_id}/progress",
            _page(m.ProgressRow),
            params={"limit": limit, "after": after},
        )

    def cancel_job(self, job_id: int) -> Call[m.Job]:
        return Call("POST", f"/jobs/{job_id}/cancel", _model(m.Job))

    # versions
    def import_version(
        self, config_id: int, body: dict[str, Any], idempotency_key: str | None = None
    ) -> Call[m.Version]:
        key = _idem(idempotency_key, self.auto_idempotency)
        return Call(
            "POST",
            f"/configurations/{config_id}/versions",
            _model(m.Version),
            json=body,
            headers=_headers(idempotency_key=key),
        )

    def list_versions(
        self, config_id: int, limit: int | None = None, after: int | None = None
    ) -> Call[m.Page[m.Version]]:
        return Call(
            "GET",
            f"/configurations/{config_id}/versions",
            _page(m.Version),
            params={"limit": limit, "after": after},
        )

    def get_version(self, version_id: int) -> Call[m.Version]:
        return Call("GET", f"/versions/{version_id}", _model(m.Version))

    def resolve_version(self, config_id: int, ref: str) -> Call[m.Version]:
        return Call("GET", f"/configurations/{config_id}/versions/{ref}", _model(m.Version))

    def export_version(self, version_id: int) -> Call[dict[str, Any]]:
        return Call("GET", f"/versions/{version_id}/export", _json)

    def diff_versions(self, version_id: int, other: int) -> Call[dict[str, Any]]:
        return Call("GET", f"/versions/{version_id}/diff", _json, params={"other": other})

    def add_tag(self, version_id: int, tag: str) -> Call[dict[str, Any]]:
        return Call("PUT", f"/versions/{version_id}/tags/{tag}", _json)

    def remove_tag(self, version_id: int, tag: str) -> Call[None]:
        return Call("DELETE", f"/versions/{version_id}/tags/{tag}", _none)

    # aliases
    def list_aliases(self, config_id: int) -> Call[m.AliasList]:
        return Call("GET", f"/configurations/{config_id}/aliases", _model(m.AliasList))

    def get_alias(self, config_id: int, name: str) -> Call[m.Alias]:
        return Call("GET", f"/configurations/{config_id}/aliases/{name}", _model(m.Alias))

    def set_alias(
        self,
        config_id: int,
        name: str,
        version: str,
        reason: str | None = None,
        if_match: str | None = None,
        if_none_match: str | None = None,
    ) -> Call[m.Alias]:
        body = _drop_none({"version": version, "reason": reason})
        return Call(
            "PUT",
            f"/configurations/{config_id}/aliases/{name}",
            _model(m.Alias),
            json=body,
            headers=_headers(if_match=if_match, if_none_match=if_none_match),
        )

    def delete_alias(self, config_id: int, name: str, if_match: str | None = None) -> Call[None]:
        return Call(
            "DELETE",
            f"/configurations/{config_id}/aliases/{name}",
            _none,
            headers=_headers(if_match=if_match),
        )

    def rollback_alias(
        self, config_id: int, name: str, if_match: str | None = None
    ) -> Call[m.Alias]:
        return Call(
            "POST",
            f"/configurations/{config_id}/aliases/{name}/rollback",
            _model(m.Alias),
            headers=_headers(if_match=if_match),
        )

    # deployments
    def deploy(
        self, version_id: int, controller: str, idempotency_key: str | None = None
    ) -> Call[m.Deployment]:
        key = _idem(idempotency_key, self.auto_idempotency)
        return Call(
            "POST",
            f"/versions/{version_id}/deployments",
            _model(m.Deployment),
            json={"controller": controller},
            headers=_headers(idempotency_key=key),
        )

    def deploy_ref(
        self,
        config_id: int,
        version: str,
        controller: str | None = None,
        move_alias: bool | None = None,
        idempotency_key: str | None = None,
    ) -> Call[m.Deployment]:
        """Deploy a configuration's version by reference (``3``, ``v3``, ``approved``);
        without ``controller`` the server's PARCAL_CONTROLLER_URL."""
        key = _idem(idempotency_key, self.auto_idempotency)
        body = _drop_none({"version": version, "controller": controller, "move_alias": move_alias})
        return Call(
            "POST",
            f"/configurations/{config_id}/deployments",
            _model(m.Deployment),
            json=body,
            headers=_headers(idempotency_key=key),
        )

    def list_deployments(
        self,
        version_id: int | None = None,
        configuration_id: int | None = None,
        status: str | None = None,
        limit: int | None = None,
        after: int | None = None,
    ) -> Call[m.Page[m.Deployment]]:
        params = {
            "version_id": version_id,
            "configuration_id": configuration_id,
            "status": status,
            "limit": limit,
            "after": after,
        }
        return Call("GET", "/deployments", _page(m.Deployment), params=params)

    def get_deployment(self, deployment_id: int) -> Call[m.Deployment]:
        return Call("GET", f"/deployments/{deployment_id}", _model(m.Deployment))

    # kinematics (``on`` is "configurations" or "versions")
    def fk(
        self, ident: int, body: dict[str, Any], on: str = "configurations"
    ) -> Call[dict[str, Any]]:
        return Call("POST", f"/{_on(on)}/{ident}/fk", _json, json=body)

    def ik(
        self, ident: int, body: dict[str, Any], on: str = "configurations"
    ) -> Call[dict[str, Any]]:
        return Call("POST", f"/{_on(on)}/{ident}/ik", _json, json=body)

    def workspace_png(
        self, ident: int, body: dict[str, Any], on: str = "configurations"
    ) -> Call[bytes]:
        return Call("POST", f"/{_on(on)}/{ident}/workspace.png", _bytes, json=body)

    # audit
    def audit(
        self,
        action: str | None = None,
        resource: str | None = None,
        limit: int | None = None,
        after: int | None = None,
    ) -> Call[m.Page[m.AuditRecord]]:
        params = {"action": action, "resource": resource, "limit": limit, "after": after}
        return Call("GET", "/audit", _page(m.AuditRecord), params=params)

    # schedules
    def create_schedule(self, config_id: int, body: dict[str, Any]) -> Call[m.Schedule]:
        return Call("POST", f"/configurations/{config_id}/schedules", _model(m.Schedule), json=body)

    def list_schedules(self, config_id: int) -> Call[m.ScheduleList]:
        return Call("GET", f"/configurations/{config_id}/schedules", _model(m.ScheduleList))

    def get_schedule(self, schedule_id: int) -> Call[m.Schedule]:
        return Call("GET", f"/schedules/{schedule_id}", _model(m.Schedule))

    def set_schedule_enabled(self, schedule_id: int, enabled: bool) -> Call[m.Schedule]:
        return Call(
            "PATCH", f"/schedules/{schedule_id}", _model(m.Schedule), json={"enabled": enabled}
        )

    def delete_schedule(self, schedule_id: int) -> Call[None]:
        return Call("DELETE", f"/schedules/{schedule_id}", _none)

    # workflows
    def start_reconfigure(
        self, body: dict[str, Any], idempotency_key: str | None = None
    ) -> Call[m.Workflow]:
        key = _idem(idempotency_key, self.auto_idempotency)
        return Call(
            "POST",
            "/workflows/reconfigure",
            _model(m.Workflow),
            json=body,
            headers=_headers(idempotency_key=key),
        )

    def list_workflows(
        self, limit: int | None = None, after: int | None = None
    ) -> Call[m.Page[m.Workflow]]:
        return Call("GET", "/workflows", _page(m.Workflow), params={"limit": limit, "after": after})

    def get_workflow(self, workflow_id: int) -> Call[m.Workflow]:
        return Call("GET", f"/workflows/{workflow_id}", _model(m.Workflow))

    def resume_workflow(self, workflow_id: int) -> Call[m.Workflow]:
        return Call("POST", f"/workflows/{workflow_id}/resume", _model(m.Workflow))

    def approve_workflow(self, workflow_id: int, reason: str | None = None) -> Call[m.Workflow]:
        return Call(
            "POST",
            f"/workflows/{workflow_id}/approve",
            _model(m.Workflow),
            json=_drop_none({"reason": reason}),
        )


def _on(on: str) -> str:
    if on not in ("configurations", "versions"):
        raise ValueError(f"on: {on!r} must be 'configurations' or 'versions'")
    return on


# ---------------------------------------------------------------- clients
@dataclass
class RetryPolicy:
    """Retries of idempotent calls: ``retries`` further attempts, backoff in seconds."""

    retries: int = 3
    backoff: float = 0.2
    max_backoff: float = 5.0

    def delay(self, attempt: int, r: httpx.Response | None) -> float:
        """Seconds before attempt ``attempt + 1``: Retry-After if given, else jittered backoff."""
        if r is not None and (ra := r.headers.get("retry-after")):
            try:
                return min(max(float(ra), 0.0), self.max_backoff)
            except ValueError:
                try:
                    when = email.utils.parsedate_to_datetime(ra).timestamp()
                    return min(max(when - time.time(), 0.0), self.max_backoff)
                except (TypeError, ValueError):
                    pass
        base = min(self.backoff * (2**attempt), self.max_backoff)
        return base * (0.5 + random.random() / 2)  # jitter, not crypto


class _Base:
    def __init__(
        self,
        base_url: str | None,
        token: str | None,
        retry: RetryPolicy | None,
        auto_idempotency: bool,
    ) -> None:
        self.base_url = (base_url or DEFAULT_URL).rstrip("/")
        self.token = token
        self.retry = retry or RetryPolicy()
        self.calls = Calls(auto_idempotency)

    def _auth_headers(self) -> dict[str, str]:
        h = {"Accept": "application/json, application/problem+json"}
        if self.token:
            h["Authorization"] = f"Bearer {self.token}"
        return h

    def _finish(self, call: Call[T], r: httpx.Response) -> T:
        if r.is_success or r.status_code in call.ok:
            return call.parse(r)
        raise error_from_response(r)

    def _should_retry(self, call: Call[Any], attempt: int, r: httpx.Response | None) -> bool:
        if attempt >= self.retry.retries or not call.idempotent:
            return False
        return r is None or r.status_code in RETRY_STATUSES

    def _connection_failed(self, call: Call[Any], exc: Exception) -> ConnectionFailed:
        return ConnectionFailed(
            0,
            "Connection failed",
            f"{call.method} {self.base_url}{call.path}: {type(exc).__name__}: {exc}",
            method=call.method,
            url=f"{self.base_url}{call.path}",
        )


class Client(_Base):
    """Synchronous client: ``Client(url, token).get_robot(1) -> models.Robot``.

    Parameters
    ----------
    base_url : str
        Server URL (default ``http://127.0.0.1:8000``).
    token : str, optional
        API token (``Authorization: Bearer``).
    timeout : float
        Seconds per request.
    retry : RetryPolicy, optional
    transport : httpx.BaseTransport, optional
        E.g. ``httpx.MockTransport`` or an ASGI app's transport in tests.
    auto_idempotency : bool
        Put a fresh Idempotency-Key on the POSTs that accept one (makes them retryable).
    """

    def __init__(
        self,
        base_url: str | None = None,
        token: str | None = None,
        *,
        timeout: float = 30.0,
        retry: RetryPolicy | None = None,
        transport: httpx.BaseTransport | None = None,
        auto_idempotency: bool = True,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        super().__init__(base_url, token, retry, auto_idempotency)
        self._sleep = sleep
        self.http = httpx.Client(
            base_url=self.base_url,
            headers=self._auth_headers(),
            timeout=timeout,
            transport=transport,
        )

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def send(self, call: Call[T]) -> T:
        """Send ``call`` (with retries when it is idempotent) and parse the answer."""
        attempt = 0
        while True:
            r: httpx.Response | None = None
            try:
                r = self.http.request(call.method, call.path, **call.request_kwargs())
            except httpx.TransportError as exc:
                if not self._should_retry(call, attempt, None):
                    raise self._connection_failed(call, exc) from exc
            if r is not None and not self._should_retry(call, attempt, r):
                return self._finish(call, r)
            self._sleep(self.retry.delay(attempt, r))
            attempt += 1

    # ---- waiting helpers
    def wait_job(
        self,
        job_id: int,
        *,
        poll: float = 0.2,
        timeout: float | None = None,
        on_update: Callable[[m.Job], None] | None = None,
    ) -> m.Job:
        """Poll job ``job_id`` until it has finished; ``on_update`` sees every state."""
        t_end = None if timeout is None else time.monotonic() + timeout
        while True:
            job = self.get_job(job_id)
            if on_update is not None:
                on_update(job)
            if job.finished:
                return job
            if t_end is not None and time.monotonic() > t_end:
                raise TimeoutError(f"job {job_id}: still {job.status} after {timeout} s")
            self._sleep(poll)

    def wait_deployment(
        self, deployment_id: int, *, poll: float = 0.2, timeout: float | None = None
    ) -> m.Deployment:
        """Poll a deployment until it is neither pending nor pushing."""
        t_end = None if timeout is None else time.monotonic() + timeout
        while True:
            d = self.get_deployment(deployment_id)
            if d.status not in ("pending", "pushing"):
                return d
            if t_end is not None and time.monotonic() > t_end:
                raise TimeoutError(
                    f"deployment {deployment_id}: still {d.status} after {timeout} s"
                )
            self._sleep(poll)

    def wait_workflow(
        self,
        workflow_id: int,
        *,
        poll: float = 0.2,
        timeout: float | None = None,
        on_update: Callable[[m.Workflow], None] | None = None,
        until_approval: bool = True,
    ) -> m.Workflow:
        """Poll a workflow until it has finished (or waits for approval, if ``until_approval``)."""
        t_end = None if timeout is None else time.monotonic() + timeout
        while True:
            w = self.get_workflow(workflow_id)
            if on_update is not None:
                on_update(w)
            if w.finished or (until_approval and w.status == "awaiting-approval"):
                return w
            if t_end is not None and time.monotonic() > t_end:
                raise TimeoutError(f"workflow {workflow_id}: still {w.status} after {timeout} s")
            self._sleep(poll)

    # ---- endpoints (generated from Calls; keep in step with AsyncClient)
    # BEGIN SYNC
    def health_live(self) -> m.Health:
        """See :meth:`Calls.health_live`."""
        return self.send(self.calls.health_live())

    def health_ready(self) -> m.Health:
        """See :meth:`Calls.health_ready`."""
        return self.send(self.calls.health_ready())

    def metrics(self) -> str:
        """See :meth:`Calls.metrics`."""
        return self.send(self.calls.metrics())

    def me(self) -> m.Me:
        """See :meth:`Calls.me`."""
        return self.send(self.calls.me())

    def list_tokens(self, limit: int | None = None, after: int | None = None) -> m.Page[m.Token]:
        """See :meth:`Calls.list_tokens`."""
        return self.send(self.calls.list_tokens(limit, after))

    def create_token(self, name: str, role: str) -> m.TokenCreated:
        """See :meth:`Calls.create_token`."""
        return self.send(self.calls.create_token(name, role))

    def revoke_token(self, token_id: int) -> None:
        """See :meth:`Calls.revoke_token`."""
        return self.send(self.calls.revoke_token(token_id))

    def create_robot(
        self,
        name: str,
        robot: dict[str, Any] | None = None,
        assembly: dict[str, Any] | None = None,
        description: str | None = None,
        label: str | None = None,
    ) -> m.Robot:
        """See :meth:`Calls.create_robot`."""
        return self.send(self.calls.create_robot(name, robot, assembly, description, label))

    def list_robots(self, limit: int | None = None, after: int | None = None) -> m.Page[m.Robot]:
        """See :meth:`Calls.list_robots`."""
        return self.send(self.calls.list_robots(limit, after))

    def get_robot(self, robot_id: int) -> m.Robot:
        """See :meth:`Calls.get_robot`."""
        return self.send(self.calls.get_robot(robot_id))

    def update_robot(
        self,
        robot_id: int,
        name: str | None = None,
        description: str | None = None,
        if_match: str | None = None,
    ) -> m.Robot:
        """See :meth:`Calls.update_robot`."""
        return self.send(self.calls.update_robot(robot_id, name, description, if_match))

    def create_configuration(
        self,
        robot_id: int,
        robot: dict[str, Any] | None = None,
        assembly: dict[str, Any] | None = None,
        label: str | None = None,
        valid_from: str | None = None,
    ) -> m.Configuration:
        """See :meth:`Calls.create_configuration`."""
        return self.send(
            self.calls.create_configuration(robot_id, robot, assembly, label, valid_from)
        )

    def list_configurations(
        self, robot_id: int, limit: int | None = None, after: int | None = None
    ) -> m.Page[m.Configuration]:
        """See :meth:`Calls.list_configurations`."""
        return self.send(self.calls.list_configurations(robot_id, limit, after))

    def get_configuration(self, config_id: int) -> m.Configuration:
        """See :meth:`Calls.get_configuration`."""
        return self.send(self.calls.get_configuration(config_id))

    def replace_configuration(
        self, config_id: int, body: dict[str, Any], if_match: str | None = None
    ) -> m.Configuration:
        """See :meth:`Calls.replace_configuration`."""
        return self.send(self.calls.replace_configuration(config_id, body, if_match))

    def configuration_robot(self, config_id: int) -> dict[str, Any]:
        """See :meth:`Calls.configuration_robot`."""
        return self.send(self.calls.configuration_robot(config_id))

    def upload_session(
        self,
        config_id: int,
        document: dict[str, Any] | None = None,
        csv: str | None = None,
        kind: str | None = None,
        device: str | None = None,
        operator: str | None = None,
        measured_at: str | None = None,
        notes: str | None = None,
        idempotency_key: str | None = None,
    ) -> m.SessionInfo:
        """See :meth:`Calls.upload_session`."""
        return self.send(
            self.calls.upload_session(
                config_id,
                document,
                csv,
                kind,
                device,
                operator,
                measured_at,
                notes,
                idempotency_key,
            )
        )

    def list_sessions(
        self, config_id: int, limit: int | None = None, after: int | None = None
    ) -> m.Page[m.SessionInfo]:
        """See :meth:`Calls.list_sessions`."""
        return self.send(self.calls.list_sessions(config_id, limit, after))

    def get_session(self, session_id: int) -> m.SessionInfo:
        """See :meth:`Calls.get_session`."""
        return self.send(self.calls.get_session(session_id))

    def session_document(self, session_id: int) -> dict[str, Any]:
        """See :meth:`Calls.session_document`."""
        return self.send(self.calls.session_document(session_id))

    def submit_job(
        self,
        configuration_id: int,
        session_ids: list[int],
        method: str,
        validation_session_ids: list[int] | None = None,
        options: dict[str, Any] | None = None,
        base_version_id: int | None = None,
        idempotency_key: str | None = None,
    ) -> m.Job:
        """See :meth:`Calls.submit_job`."""
        return self.send(
            self.calls.submit_job(
                configuration_id,
                session_ids,
                method,
                validation_session_ids,
                options,
                base_version_id,
                idempotency_key,
            )
        )

    def list_jobs(
        self,
        status: str | None = None,
        configuration_id: int | None = None,
        limit: int | None = None,
        after: int | None = None,
    ) -> m.Page[m.Job]:
        """See :meth:`Calls.list_jobs`."""
        return self.send(self.calls.list_jobs(status, configuration_id, limit, after))

    def get_job(self, job_id: int) -> m.Job:
        """See :meth:`Calls.get_job`."""
        return self.send(self.calls.get_job(job_id))

    def job_progress(
        self, job_id: int, limit: int | None = None, after: int | None = None
    ) -> m.Page[m.ProgressRow]:
        """See :meth:`Calls.job_progress`."""
        return self.send(self.calls.job_progress(job_id, limit, after))

    def cancel_job(self, job_id: int) -> m.Job:
        """See :meth:`Calls.cancel_job`."""
        return self.send(self.calls.cancel_job(job_id))

    def import_version(
        self, config_id: int, body: dict[str, Any], idempotency_key: str | None = None
    ) -> m.Version:
        """See :meth:`Calls.import_version`."""
        return self.send(self.calls.import_version(config_id, body, idempotency_key))

    def list_versions(
        self, config_id: int, limit: int | None = None, after: int | None = None
    ) -> m.Page[m.Version]:
        """See :meth:`Calls.list_versions`."""
        return self.send(self.calls.list_versions(config_id, limit, after))

    def get_version(self, version_id: int) -> m.Version:
        """See :meth:`Calls.get_version`."""
        return self.send(self.calls.get_version(version_id))

    def resolve_version(self, config_id: int, ref: str) -> m.Version:
        """See :meth:`Calls.resolve_version`."""
        return self.send(self.calls.resolve_version(config_id, ref))

    def export_version(self, version_id: int) -> dict[str, Any]:
        """See :meth:`Calls.export_version`."""
        return self.send(self.calls.export_version(version_id))

    def diff_versions(self, version_id: int, other: int) -> dict[str, Any]:
        """See :meth:`Calls.diff_versions`."""
        return self.send(self.calls.diff_versions(version_id, other))

    def add_tag(self, version_id: int, tag: str) -> dict[str, Any]:
        """See :meth:`Calls.add_tag`."""
        return self.send(self.calls.add_tag(version_id, tag))

    def remove_tag(self, version_id: int, tag: str) -> None:
        """See :meth:`Calls.remove_tag`."""
        return self.send(self.calls.remove_tag(version_id, tag))

    def list_aliases(self, config_id: int) -> m.AliasList:
        """See :meth:`Calls.list_aliases`."""
        return self.send(self.calls.list_aliases(config_id))

    def get_alias(self, config_id: int, name: str) -> m.Alias:
        """See :meth:`Calls.get_alias`."""
        return self.send(self.calls.get_alias(config_id, name))

    def set_alias(
        self,
        config_id: int,
        name: str,
        version: str,
        reason: str | None = None,
        if_match: str | None = None,
        if_none_match: str | None = None,
    ) -> m.Alias:
        """See :meth:`Calls.set_alias`."""
        return self.send(
            self.calls.set_alias(config_id, name, version, reason, if_match, if_none_match)
        )

    def delete_alias(self, config_id: int, name: str, if_match: str | None = None) -> None:
        """See :meth:`Calls.delete_alias`."""
        return self.send(self.calls.delete_alias(config_id, name, if_match))

    def rollback_alias(self, config_id: int, name: str, if_match: str | None = None) -> m.Alias:
        """See :meth:`Calls.rollback_alias`."""
        return self.send(self.calls.rollback_alias(config_id, name, if_match))

    def deploy(
        self, version_id: int, controller: str, idempotency_key: str | None = None
    ) -> m.Deployment:
        """See :meth:`Calls.deploy`."""
        return self.send(self.calls.deploy(version_id, controller, idempotency_key))

    def deploy_ref(
        self,
        config_id: int,
        version: str,
        controller: str | None = None,
        move_alias: bool | None = None,
        idempotency_key: str | None = None,
    ) -> m.Deployment:
        """See :meth:`Calls.deploy_ref`."""
        return self.send(
            self.calls.deploy_ref(config_id, version, controller, move_alias, idempotency_key)
        )

    def list_deployments(
        self,
        version_id: int | None = None,
        configuration_id: int | None = None,
        status: str | None = None,
        limit: int | None = None,
        after: int | None = None,
    ) -> m.Page[m.Deployment]:
        """See :meth:`Calls.list_deployments`."""
        return self.send(
            self.calls.list_deployments(version_id, configuration_id, status, limit, after)
        )

    def get_deployment(self, deployment_id: int) -> m.Deployment:
        """See :meth:`Calls.get_deployment`."""
        return self.send(self.calls.get_deployment(deployment_id))

    def fk(self, ident: int, body: dict[str, Any], on: str = "configurations") -> dict[str, Any]:
        """See :meth:`Calls.fk`."""
        return self.send(self.calls.fk(ident, body, on))

    def ik(self, ident: int, body: dict[str, Any], on: str = "configurations") -> dict[str, Any]:
        """See :meth:`Calls.ik`."""
        return self.send(self.calls.ik(ident, body, on))

    def workspace_png(self, ident: int, body: dict[str, Any], on: str = "configurations") -> bytes:
        """See :meth:`Calls.workspace_png`."""
        return self.send(self.calls.workspace_png(ident, body, on))

    def audit(
        self,
        action: str | None = None,
        resource: str | None = None,
        limit: int | None = None,
        after: int | None = None,
    ) -> m.Page[m.AuditRecord]:
        """See :meth:`Calls.audit`."""
        return self.send(self.calls.audit(action, resource, limit, after))

    def create_schedule(self, config_id: int, body: dict[str, Any]) -> m.Schedule:
        """See :meth:`Calls.create_schedule`."""
        return self.send(self.calls.create_schedule(config_id, body))

    def list_schedules(self, config_id: int) -> m.ScheduleList:
        """See :meth:`Calls.list_schedules`."""
        return self.send(self.calls.list_schedules(config_id))

    def get_schedule(self, schedule_id: int) -> m.Schedule:
        """See :meth:`Calls.get_schedule`."""
        return self.send(self.calls.get_schedule(schedule_id))

    def set_schedule_enabled(self, schedule_id: int, enabled: bool) -> m.Schedule:
        """See :meth:`Calls.set_schedule_enabled`."""
        return self.send(self.calls.set_schedule_enabled(schedule_id, enabled))

    def delete_schedule(self, schedule_id: int) -> None:
        """See :meth:`Calls.delete_schedule`."""
        return self.send(self.calls.delete_schedule(schedule_id))

    def start_reconfigure(
        self, body: dict[str, Any], idempotency_key: str | None = None
    ) -> m.Workflow:
        """See :meth:`Calls.start_reconfigure`."""
        return self.send(self.calls.start_reconfigure(body, idempotency_key))

    def list_workflows(
        self, limit: int | None = None, after: int | None = None
    ) -> m.Page[m.Workflow]:
        """See :meth:`Calls.list_workflows`."""
        return self.send(self.calls.list_workflows(limit, after))

    def get_workflow(self, workflow_id: int) -> m.Workflow:
        """See :meth:`Calls.get_workflow`."""
        return self.send(self.calls.get_workflow(workflow_id))

    def resume_workflow(self, workflow_id: int) -> m.Workflow:
        """See :meth:`Calls.resume_workflow`."""
        return self.send(self.calls.resume_workflow(workflow_id))

    def approve_workflow(self, workflow_id: int, reason: str | None = None) -> m.Workflow:
        """See :meth:`Calls.approve_workflow`."""
        return self.send(self.calls.approve_workflow(workflow_id, reason))

    # END SYNC


class AsyncClient(_Base):
    """Asynchronous client with the same methods as :class:`Client` (``await ac.get_robot(1)``)."""

    def __init__(
        self,
        base_url: str | None = None,
        token: str | None = None,
        *,
        timeout: float = 30.0,
        retry: RetryPolicy | None = None,
        transport: httpx.AsyncBaseTransport | None = None,
        auto_idempotency: bool = True,
    ) -> None:
        super().__init__(base_url, token, retry, auto_idempotency)
        self.http = httpx.AsyncClient(
            base_url=self.base_url,
            headers=self._auth_headers(),
            timeout=timeout,
            transport=transport,
        )

    async def aclose(self) -> None:
        await self.http.aclose()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def send(self, call: Call[T]) -> T:
        """Send ``call`` (with retries when it is idempotent) and parse the answer."""
        attempt = 0
        while True:
            r: httpx.Response | None = None
            try:
                r = await self.http.request(call.method, call.path, **call.request_kwargs())
            except httpx.TransportError as exc:
                if not self._should_retry(call, attempt, None):
                    raise self._connection_failed(call, exc) from exc
            if r is not None and not self._should_retry(call, attempt, r):
                return self._finish(call, r)
            await asyncio.sleep(self.retry.delay(attempt, r))
            attempt += 1

    async def wait_job(
        self,
        job_id: int,
        *,
        poll: float = 0.2,
        timeout: float | None = None,
        on_update: Callable[[m.Job], None] | None = None,
    ) -> m.Job:
        """Poll job ``job_id`` until it has finished; ``on_update`` sees every state."""
        t_end = None if timeout is None else time.monotonic() + timeout
        while True:
            job = await self.get_job(job_id)
            if on_update is not None:
                on_update(job)
            if job.finished:
                return job
            if t_end is not None and time.monotonic() > t_end:
                raise TimeoutError(f"job {job_id}: still {job.status} after {timeout} s")
            await asyncio.sleep(poll)

    async def wait_deployment(
        self, deployment_id: int, *, poll: float = 0.2, timeout: float | None = None
    ) -> m.Deployment:
        """Poll a deployment until it is neither pending nor pushing."""
        t_end = None if timeout is None else time.monotonic() + timeout
        while True:
            d = await self.get_deployment(deployment_id)
            if d.status not in ("pending", "pushing"):
                return d
            if t_end is not None and time.monotonic() > t_end:
                raise TimeoutError(
                    f"deployment {deployment_id}: still {d.status} after {timeout} s"
                )
            await asyncio.sleep(poll)

    async def wait_workflow(
        self,
        workflow_id: int,
        *,
        poll: float = 0.2,
        timeout: float | None = None,
        on_update: Callable[[m.Workflow], None] | None = None,
        until_approval: bool = True,
    ) -> m.Workflow:
        """Poll a workflow until it has finished (or waits for approval, if ``until_approval``)."""
        t_end = None if timeout is None else time.monotonic() + timeout
        while True:
            w = await self.get_workflow(workflow_id)
            if on_update is not None:
                on_update(w)
            if w.finished or (until_approval and w.status == "awaiting-approval"):
                return w
            if t_end is not None and time.monotonic() > t_end:
                raise TimeoutError(f"workflow {workflow_id}: still {w.status} after {timeout} s")
            await asyncio.sleep(poll)

    # BEGIN ASYNC
    async def health_live(self) -> m.Health:
        """See :meth:`Calls.health_live`."""
        return await self.send(self.calls.health_live())

    async def health_ready(self) -> m.Health:
        """See :meth:`Calls.health_ready`."""
        return await self.send(self.calls.health_ready())

    async def metrics(self) -> str:
        """See :meth:`Calls.metrics`."""
        return await self.send(self.calls.metrics())

    async def me(self) -> m.Me:
        """See :meth:`Calls.me`."""
        return await self.send(self.calls.me())

    async def list_tokens(
        self, limit: int | None = None, after: int | None = None
    ) -> m.Page[m.Token]:
        """See :meth:`Calls.list_tokens`."""
        return await self.send(self.calls.list_tokens(limit, after))

    async def create_token(self, name: str, role: str) -> m.TokenCreated:
        """See :meth:`Calls.create_token`."""
        return await self.send(self.calls.create_token(name, role))

    async def revoke_token(self, token_id: int) -> None:
        """See :meth:`Calls.revoke_token`."""
        return await self.send(self.calls.revoke_token(token_id))

    async def create_robot(
        self,
        name: str,
        robot: dict[str, Any] | None = None,
        assembly: dict[str, Any] | None = None,
        description: str | None = None,
        label: str | None = None,
    ) -> m.Robot:
        """See :meth:`Calls.create_robot`."""
        return await self.send(self.calls.create_robot(name, robot, assembly, description, label))

    async def list_robots(
        self, limit: int | None = None, after: int | None = None
    ) -> m.Page[m.Robot]:
        """See :meth:`Calls.list_robots`."""
        return await self.send(self.calls.list_robots(limit, after))

    async def get_robot(self, robot_id: int) -> m.Robot:
        """See :meth:`Calls.get_robot`."""
        return await self.send(self.calls.get_robot(robot_id))

    async def update_robot(
        self,
        robot_id: int,
        name: str | None = None,
        description: str | None = None,
        if_match: str | None = None,
    ) -> m.Robot:
        """See :meth:`Calls.update_robot`."""
        return await self.send(self.calls.update_robot(robot_id, name, description, if_match))

    async def create_configuration(
        self,
        robot_id: int,
        robot: dict[str, Any] | None = None,
        assembly: dict[str, Any] | None = None,
        label: str | None = None,
        valid_from: str | None = None,
    ) -> m.Configuration:
        """See :meth:`Calls.create_configuration`."""
        return await self.send(
            self.calls.create_configuration(robot_id, robot, assembly, label, valid_from)
        )

    async def list_configurations(
        self, robot_id: int, limit: int | None = None, after: int | None = None
    ) -> m.Page[m.Configuration]:
        """See :meth:`Calls.list_configurations`."""
        return await self.send(self.calls.list_configurations(robot_id, limit, after))

    async def get_configuration(self, config_id: int) -> m.Configuration:
        """See :meth:`Calls.get_configuration`."""
        return await self.send(self.calls.get_configuration(config_id))

    async def replace_configuration(
        self, config_id: int, body: dict[str, Any], if_match: str | None = None
    ) -> m.Configuration:
        """See :meth:`Calls.replace_configuration`."""
        return await self.send(self.calls.replace_configuration(config_id, body, if_match))

    async def configuration_robot(self, config_id: int) -> dict[str, Any]:
        """See :meth:`Calls.configuration_robot`."""
        return await self.send(self.calls.configuration_robot(config_id))

    async def upload_session(
        self,
        config_id: int,
        document: dict[str, Any] | None = None,
        csv: str | None = None,
        kind: str | None = None,
        device: str | None = None,
        operator: str | None = None,
        measured_at: str | None = None,
        notes: str | None = None,
        idempotency_key: str | None = None,
    ) -> m.SessionInfo:
        """See :meth:`Calls.upload_session`."""
        return await self.send(
            self.calls.upload_session(
                config_id,
                document,
                csv,
                kind,
                device,
                operator,
                measured_at,
                notes,
                idempotency_key,
            )
        )

    async def list_sessions(
        self, config_id: int, limit: int | None = None, after: int | None = None
    ) -> m.Page[m.SessionInfo]:
        """See :meth:`Calls.list_sessions`."""
        return await self.send(self.calls.list_sessions(config_id, limit, after))

    async def get_session(self, session_id: int) -> m.SessionInfo:
        """See :meth:`Calls.get_session`."""
        return await self.send(self.calls.get_session(session_id))

    async def session_document(self, session_id: int) -> dict[str, Any]:
        """See :meth:`Calls.session_document`."""
        return await self.send(self.calls.session_document(session_id))

    async def submit_job(
        self,
        configuration_id: int,
        session_ids: list[int],
        method: str,
        validation_session_ids: list[int] | None = None,
        options: dict[str, Any] | None = None,
        base_version_id: int | None = None,
        idempotency_key: str | None = None,
    ) -> m.Job:
        """See :meth:`Calls.submit_job`."""
        return await self.send(
            self.calls.submit_job(
                configuration_id,
                session_ids,
                method,
                validation_session_ids,
                options,
                base_version_id,
                idempotency_key,
            )
        )

    async def list_jobs(
        self,
        status: str | None = None,
        configuration_id: int | None = None,
        limit: int | None = None,
        after: int | None = None,
    ) -> m.Page[m.Job]:
        """See :meth:`Calls.list_jobs`."""
        return await self.send(self.calls.list_jobs(status, configuration_id, limit, after))

    async def get_job(self, job_id: int) -> m.Job:
        """See :meth:`Calls.get_job`."""
        return await self.send(self.calls.get_job(job_id))

    async def job_progress(
        self, job_id: int, limit: int | None = None, after: int | None = None
    ) -> m.Page[m.ProgressRow]:
        """See :meth:`Calls.job_progress`."""
        return await self.send(self.calls.job_progress(job_id, limit, after))

    async def cancel_job(self, job_id: int) -> m.Job:
        """See :meth:`Calls.cancel_job`."""
        return await self.send(self.calls.cancel_job(job_id))

    async def import_version(
        self, config_id: int, body: dict[str, Any], idempotency_key: str | None = None
    ) -> m.Version:
        """See :meth:`Calls.import_version`."""
        return await self.send(self.calls.import_version(config_id, body, idempotency_key))

    async def list_versions(
        self, config_id: int, limit: int | None = None, after: int | None = None
    ) -> m.Page[m.Version]:
        """See :meth:`Calls.list_versions`."""
        return await self.send(self.calls.list_versions(config_id, limit, after))

    async def get_version(self, version_id: int) -> m.Version:
        """See :meth:`Calls.get_version`."""
        return await self.send(self.calls.get_version(version_id))

    async def resolve_version(self, config_id: int, ref: str) -> m.Version:
        """See :meth:`Calls.resolve_version`."""
        return await self.send(self.calls.resolve_version(config_id, ref))

    async def export_version(self, version_id: int) -> dict[str, Any]:
        """See :meth:`Calls.export_version`."""
        return await self.send(self.calls.export_version(version_id))

    async def diff_versions(self, version_id: int, other: int) -> dict[str, Any]:
        """See :meth:`Calls.diff_versions`."""
        return await self.send(self.calls.diff_versions(version_id, other))

    async def add_tag(self, version_id: int, tag: str) -> dict[str, Any]:
        """See :meth:`Calls.add_tag`."""
        return await self.send(self.calls.add_tag(version_id, tag))

    async def remove_tag(self, version_id: int, tag: str) -> None:
        """See :meth:`Calls.remove_tag`."""
        return await self.send(self.calls.remove_tag(version_id, tag))

    async def list_aliases(self, config_id: int) -> m.AliasList:
        """See :meth:`Calls.list_aliases`."""
        return await self.send(self.calls.list_aliases(config_id))

    async def get_alias(self, config_id: int, name: str) -> m.Alias:
        """See :meth:`Calls.get_alias`."""
        return await self.send(self.calls.get_alias(config_id, name))

    async def set_alias(
        self,
        config_id: int,
        name: str,
        version: str,
        reason: str | None = None,
        if_match: str | None = None,
        if_none_match: str | None = None,
    ) -> m.Alias:
        """See :meth:`Calls.set_alias`."""
        return await self.send(
            self.calls.set_alias(config_id, name, version, reason, if_match, if_none_match)
        )

    async def delete_alias(self, config_id: int, name: str, if_match: str | None = None) -> None:
        """See :meth:`Calls.delete_alias`."""
        return await self.send(self.calls.delete_alias(config_id, name, if_match))

    async def rollback_alias(
        self, config_id: int, name: str, if_match: str | None = None
    ) -> m.Alias:
        """See :meth:`Calls.rollback_alias`."""
        return await self.send(self.calls.rollback_alias(config_id, name, if_match))

    async def deploy(
        self, version_id: int, controller: str, idempotency_key: str | None = None
    ) -> m.Deployment:
        """See :meth:`Calls.deploy`."""
        return await self.send(self.calls.deploy(version_id, controller, idempotency_key))

    async def deploy_ref(
        self,
        config_id: int,
        version: str,
        controller: str | None = None,
        move_alias: bool | None = None,
        idempotency_key: str | None = None,
    ) -> m.Deployment:
        """See :meth:`Calls.deploy_ref`."""
        return await self.send(
            self.calls.deploy_ref(config_id, version, controller, move_alias, idempotency_key)
        )

    async def list_deployments(
        self,
        version_id: int | None = None,
        configuration_id: int | None = None,
        status: str | None = None,
        limit: int | None = None,
        after: int | None = None,
    ) -> m.Page[m.Deployment]:
        """See :meth:`Calls.list_deployments`."""
        return await self.send(
            self.calls.list_deployments(version_id, configuration_id, status, limit, after)
        )

    async def get_deployment(self, deployment_id: int) -> m.Deployment:
        """See :meth:`Calls.get_deployment`."""
        return await self.send(self.calls.get_deployment(deployment_id))

    async def fk(
        self, ident: int, body: dict[str, Any], on: str = "configurations"
    ) -> dict[str, Any]:
        """See :meth:`Calls.fk`."""
        return await self.send(self.calls.fk(ident, body, on))

    async def ik(
        self, ident: int, body: dict[str, Any], on: str = "configurations"
    ) -> dict[str, Any]:
        """See :meth:`Calls.ik`."""
        return await self.send(self.calls.ik(ident, body, on))

    async def workspace_png(
        self, ident: int, body: dict[str, Any], on: str = "configurations"
    ) -> bytes:
        """See :meth:`Calls.workspace_png`."""
        return await self.send(self.calls.workspace_png(ident, body, on))

    async def audit(
        self,
        action: str | None = None,
        resource: str | None = None,
        limit: int | None = None,
        after: int | None = None,
    ) -> m.Page[m.AuditRecord]:
        """See :meth:`Calls.audit`."""
        return await self.send(self.calls.audit(action, resource, limit, after))

    async def create_schedule(self, config_id: int, body: dict[str, Any]) -> m.Schedule:
        """See :meth:`Calls.create_schedule`."""
        return await self.send(self.calls.create_schedule(config_id, body))

    async def list_schedules(self, config_id: int) -> m.ScheduleList:
        """See :meth:`Calls.list_schedules`."""
        return await self.send(self.calls.list_schedules(config_id))

    async def get_schedule(self, schedule_id: int) -> m.Schedule:
        """See :meth:`Calls.get_schedule`."""
        return await self.send(self.calls.get_schedule(schedule_id))

    async def set_schedule_enabled(self, schedule_id: int, enabled: bool) -> m.Schedule:
        """See :meth:`Calls.set_schedule_enabled`."""
        return await self.send(self.calls.set_schedule_enabled(schedule_id, enabled))

    async def delete_schedule(self, schedule_id: int) -> None:
        """See :meth:`Calls.delete_schedule`."""
        return await self.send(self.calls.delete_schedule(schedule_id))

    async def start_reconfigure(
        self, body: dict[str, Any], idempotency_key: str | None = None
    ) -> m.Workflow:
        """See :meth:`Calls.start_reconfigure`."""
        return await self.send(self.calls.start_reconfigure(body, idempotency_key))

    async def list_workflows(
        self, limit: int | None = None, after: int | None = None
    ) -> m.Page[m.Workflow]:
        """See :meth:`Calls.list_workflows`."""
        return await self.send(self.calls.list_workflows(limit, after))

    async def get_workflow(self, workflow_id: int) -> m.Workflow:
        """See :meth:`Calls.get_workflow`."""
        return await self.send(self.calls.get_workflow(workflow_id))

    async def resume_workflow(self, workflow_id: int) -> m.Workflow:
        """See :meth:`Calls.resume_workflow`."""
        return await self.send(self.calls.resume_workflow(workflow_id))

    async def approve_workflow(self, workflow_id: int, reason: str | None = None) -> m.Workflow:
        """See :meth:`Calls.approve_workflow`."""
        return await self.send(self.calls.approve_workflow(workflow_id, reason))

    # END ASYNC
