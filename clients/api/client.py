"""Typed HTTP client of the parcal REST API: :class:`Client` (sync) and :class:`AsyncClient`.

Every endpoint is written once, in :class:`_Endpoints` (the endpoint table): a
method decorated with :func:`endpoint` whose signature is the client method's
signature and whose body builds the request, a :class:`Call` (method, path
template, query, body, headers, the parser of the answer into a response
model, the non-2xx statuses that are answers). The same row is read three
ways:

- ``Calls().get_robot(1)`` returns the :class:`Call` (nothing is sent);
- ``Client(...).get_robot(1)`` sends it with ``httpx.Client`` and returns the
  parsed answer (``models.Robot``);
- ``await AsyncClient(...).get_robot(1)`` sends it with ``httpx.AsyncClient``.

The retry loop and the ``wait_*`` helpers are also written once, as
generators of I/O steps (a :class:`Call` to send, or seconds to sleep); a
small driver per client runs them with blocking or awaited I/O. So the two
clients cannot disagree on what is sent, how errors are raised or when a call
is retried; mypy sees the precise signature and return type of every method
of both clients (``_Op.__get__``).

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
versions, deployments, workflows) unless the caller gives one, so those are
retried safely too. Other POSTs (create a robot, cancel a job, ...) are sent
once.

httpx has no retry policy for answers (its transport ``retries`` covers only
connection attempts), hence the few lines here.
"""

from __future__ import annotations

import asyncio
import email.utils
import inspect
import random
import time
import types
import uuid
from collections.abc import Callable, Coroutine, Generator
from dataclasses import dataclass, field
from typing import (
    Any,
    ClassVar,
    Concatenate,
    Generic,
    ParamSpec,
    Protocol,
    TypeVar,
    get_args,
    get_type_hints,
    overload,
)

import httpx
from pydantic import BaseModel

from clients.api import models as m

T = TypeVar("T")
M = TypeVar("M", bound=BaseModel)
P = ParamSpec("P")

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


def _list(
    path: str, cls: type[M], limit: int | None, after: int | None, **filters: Any
) -> Call[m.Page[M]]:
    """GET one page of a list: the list's filters, ``limit`` and ``after`` as the query."""
    return Call("GET", path, _page(cls), params={**filters, "limit": limit, "after": after})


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


# -------------------------------------------------------- one table, three readings
#: An operation as I/O steps: it yields a :class:`Call` to send (and is sent back the
#: ``httpx.Response``, or has the ``httpx.TransportError`` thrown in) or a float (seconds
#: to sleep), and returns its result. Written once, run by :meth:`Client._run` or
#: :meth:`AsyncClient._arun`.
Steps = Generator[Call[Any] | float, Any, T]


class _Op(Generic[P, T]):
    """One client operation, written once and read as a method of each client class.

    Read from a :class:`Calls` it is the endpoint's request builder (returns the
    :class:`Call`); from a :class:`Client`, a method that runs the operation with
    blocking I/O and returns ``T``; from an :class:`AsyncClient`, a coroutine method.
    Which one is chosen by the reading class's ``_mode``. The methods carry the
    builder's name, docstring and signature (with the return type ``T``), so
    ``help(Client.get_robot)`` and ``inspect.signature`` show the real method.
    """

    def __init__(
        self,
        steps: Callable[Concatenate[Any, P], Steps[T]],
        template: Callable[..., Any],
        build: Callable[Concatenate[Any, P], Call[T]] | None = None,
    ) -> None:
        hints = get_type_hints(template)
        result = get_args(hints["return"])[-1]  # T of Call[T] or of Generator[..., ..., T]

        def run(client: Any, *args: Any, **kwargs: Any) -> Any:
            return client._run(steps(client, *args, **kwargs))

        async def arun(client: Any, *args: Any, **kwargs: Any) -> Any:
            return await client._arun(steps(client, *args, **kwargs))

        self._by_mode: dict[str, Callable[..., Any]] = {
            "sync": _dressed(run, template, hints, result),
            "async": _dressed(arun, template, hints, result),
        }
        if build is not None:
            self._by_mode["build"] = build

    @overload
    def __get__(self, obj: None, owner: type[Any] | None = None) -> Callable[..., Any]: ...
    @overload
    def __get__(self, obj: Calls, owner: type[Any] | None = None) -> Callable[P, Call[T]]: ...
    @overload
    def __get__(self, obj: Client, owner: type[Any] | None = None) -> Callable[P, T]: ...
    @overload
    def __get__(
        self, obj: AsyncClient, owner: type[Any] | None = None
    ) -> Callable[P, Coroutine[Any, Any, T]]: ...
    def __get__(self, obj: Any, owner: type[Any] | None = None) -> Any:
        cls = type(obj) if obj is not None else owner
        fn = self._by_mode.get(getattr(cls, "_mode", ""))
        if fn is None:  # read from a base class: the descriptor itself
            return self
        return fn if obj is None else types.MethodType(fn, obj)


def _dressed(
    fn: Callable[..., Any], template: Callable[..., Any], hints: dict[str, Any], result: Any
) -> Callable[..., Any]:
    """``fn`` with the name, docstring and signature of ``template``, returning ``result``."""
    fn.__name__ = template.__name__
    fn.__qualname__ = template.__qualname__
    fn.__doc__ = template.__doc__
    fn.__module__ = template.__module__
    fn.__annotations__ = {**hints, "return": result}
    fn.__signature__ = inspect.signature(template).replace(  # type: ignore[attr-defined]
        return_annotation=result
    )
    return fn


def endpoint(build: Callable[Concatenate[Any, P], Call[T]]) -> _Op[P, T]:
    """Declare an endpoint by its request builder: one row of the endpoint table.

    The clients send the built :class:`Call` through their retry loop
    (:meth:`_Base._exchange`) and return its parsed answer.
    """

    def steps(client: Any, /, *args: Any, **kwargs: Any) -> Steps[T]:
        out: Steps[T] = client._exchange(build(client, *args, **kwargs))
        return out

    return _Op(steps, build, build)


def procedure(steps: Callable[Concatenate[Any, P], Steps[T]]) -> _Op[P, T]:
    """Declare a client operation made of several requests and pauses (the ``wait_*``)."""
    return _Op(steps, steps)


class _Endpoints:
    """The endpoint table: every endpoint once (see the module docstring).

    Adding an endpoint: write its builder here, under :func:`endpoint`, with the
    client method's signature, a one-line docstring naming the route, and a body
    that returns ``Call(method, path, parser, params=..., json=..., headers=...)``;
    add its response model to ``clients/api/models.py`` if it returns a record.
    ``Client`` and ``AsyncClient`` have the method from then on.
    """

    #: which reading of the table a class is: "build", "sync" or "async" (:class:`_Op`)
    _mode: ClassVar[str] = ""
    auto_idempotency: bool = True

    def _key(self, key: str | None) -> str | None:
        """The Idempotency-Key to send: the caller's, else a fresh one if automatic."""
        return _idem(key, self.auto_idempotency)

    # operations
    @endpoint
    def health_live(self) -> Call[m.Health]:
        """``GET /health/live``: the process answers."""
        return Call("GET", "/health/live", _model(m.Health))

    @endpoint
    def health_ready(self) -> Call[m.Health]:
        """``GET /health/ready``: the readiness checks (a 503 answer is returned, not raised)."""
        return Call("GET", "/health/ready", _model(m.Health), ok=(503,))

    @endpoint
    def metrics(self) -> Call[str]:
        """``GET /metrics``: Prometheus text."""
        return Call("GET", "/metrics", _text)

    # tokens
    @endpoint
    def me(self) -> Call[m.Me]:
        """``GET /tokens/me``: the caller's token name and role."""
        return Call("GET", "/tokens/me", _model(m.Me))

    @endpoint
    def list_tokens(
        self, limit: int | None = None, after: int | None = None
    ) -> Call[m.Page[m.Token]]:
        """``GET /tokens``: one page of tokens (admin)."""
        return _list("/tokens", m.Token, limit, after)

    @endpoint
    def create_token(self, name: str, role: str) -> Call[m.TokenCreated]:
        """``POST /tokens``: a new token; its secret is in this answer only (admin)."""
        return Call("POST", "/tokens", _model(m.TokenCreated), json={"name": name, "role": role})

    @endpoint
    def revoke_token(self, token_id: int) -> Call[None]:
        """``DELETE /tokens/{token_id}`` (admin)."""
        return Call("DELETE", f"/tokens/{token_id}", _none)

    # robots and configurations
    @endpoint
    def create_robot(
        self,
        name: str,
        robot: dict[str, Any] | None = None,
        assembly: dict[str, Any] | None = None,
        description: str | None = None,
        label: str | None = None,
    ) -> Call[m.Robot]:
        """``POST /robots``: a robot and its first configuration (a dyad model or a module
        assembly)."""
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

    @endpoint
    def list_robots(
        self, limit: int | None = None, after: int | None = None
    ) -> Call[m.Page[m.Robot]]:
        """``GET /robots``: one page of robots."""
        return _list("/robots", m.Robot, limit, after)

    @endpoint
    def get_robot(self, robot_id: int) -> Call[m.Robot]:
        """``GET /robots/{robot_id}``."""
        return Call("GET", f"/robots/{robot_id}", _model(m.Robot))

    @endpoint
    def update_robot(
        self,
        robot_id: int,
        name: str | None = None,
        description: str | None = None,
        if_match: str | None = None,
    ) -> Call[m.Robot]:
        """``PATCH /robots/{robot_id}``: rename or describe (``if_match``: the robot's ETag)."""
        body = _drop_none({"name": name, "description": description})
        return Call(
            "PATCH",
            f"/robots/{robot_id}",
            _model(m.Robot),
            json=body,
            headers=_headers(if_match=if_match),
        )

    @endpoint
    def create_configuration(
        self,
        robot_id: int,
        robot: dict[str, Any] | None = None,
        assembly: dict[str, Any] | None = None,
        label: str | None = None,
        valid_from: str | None = None,
    ) -> Call[m.Configuration]:
        """``POST /robots/{robot_id}/configurations``: a new configuration of the robot."""
        body = _drop_none(
            {"robot": robot, "assembly": assembly, "label": label, "valid_from": valid_from}
        )
        return Call(
            "POST", f"/robots/{robot_id}/configurations", _model(m.Configuration), json=body
        )

    @endpoint
    def list_configurations(
        self, robot_id: int, limit: int | None = None, after: int | None = None
    ) -> Call[m.Page[m.Configuration]]:
        """``GET /robots/{robot_id}/configurations``: one page of configurations."""
        return _list(f"/robots/{robot_id}/configurations", m.Configuration, limit, after)

    @endpoint
    def get_configuration(self, config_id: int) -> Call[m.Configuration]:
        """``GET /configurations/{config_id}``: with its model and assembly."""
        return Call("GET", f"/configurations/{config_id}", _model(m.Configuration))

    @endpoint
    def replace_configuration(
        self, config_id: int, body: dict[str, Any], if_match: str | None = None
    ) -> Call[m.Configuration]:
        """``PUT /configurations/{config_id}``: replace it (``if_match``: its ETag)."""
        return Call(
            "PUT",
            f"/configurations/{config_id}",
            _model(m.Configuration),
            json=body,
            headers=_headers(if_match=if_match),
        )

    @endpoint
    def configuration_robot(self, config_id: int) -> Call[dict[str, Any]]:
        """``GET /configurations/{config_id}/robot``: the ``parcal.robot/1`` document."""
        return Call("GET", f"/configurations/{config_id}/robot", _json)

    # sessions
    @endpoint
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
        """``POST /configurations/{config_id}/sessions``: a ``parcal.session/1`` document or a
        CSV (exactly one)."""
        if (document is None) == (csv is None):
            raise ValueError("upload_session: give exactly one of document or csv")
        key = self._key(idempotency_key)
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

    @endpoint
    def list_sessions(
        self, config_id: int, limit: int | None = None, after: int | None = None
    ) -> Call[m.Page[m.SessionInfo]]:
        """``GET /configurations/{config_id}/sessions``: one page of sessions."""
        return _list(f"/configurations/{config_id}/sessions", m.SessionInfo, limit, after)

    @endpoint
    def get_session(self, session_id: int) -> Call[m.SessionInfo]:
        """``GET /sessions/{session_id}``: the record, without the measurements."""
        return Call("GET", f"/sessions/{session_id}", _model(m.SessionInfo))

    @endpoint
    def session_document(self, session_id: int) -> Call[dict[str, Any]]:
        """``GET /sessions/{session_id}/document``: the ``parcal.session/1`` document."""
        return Call("GET", f"/sessions/{session_id}/document", _json)

    # jobs
    @endpoint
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
        """``POST /jobs``: queue a calibration job."""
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
        key = self._key(idempotency_key)
        return Call(
            "POST", "/jobs", _model(m.Job), json=body, headers=_headers(idempotency_key=key)
        )

    @endpoint
    def list_jobs(
        self,
        status: str | None = None,
        configuration_id: int | None = None,
        limit: int | None = None,
        after: int | None = None,
    ) -> Call[m.Page[m.Job]]:
        """``GET /jobs``: one page of jobs, filtered by status and configuration."""
        return _list("/jobs", m.Job, limit, after, status=status, configuration_id=configuration_id)

    @endpoint
    def get_job(self, job_id: int) -> Call[m.Job]:
        """``GET /jobs/{job_id}``."""
        return Call("GET", f"/jobs/{job_id}", _model(m.Job))

    @endpoint
    def job_progress(
        self, job_id: int, limit: int | None = None, after: int | None = None
    ) -> Call[m.Page[m.ProgressRow]]:
        """``GET /jobs/{job_id}/progress``: one page of per-iteration rows."""
        return _list(f"/jobs/{job_id}/progress", m.ProgressRow, limit, after)

    @endpoint
    def cancel_job(self, job_id: int) -> Call[m.Job]:
        """``POST /jobs/{job_id}/cancel`` (a 409 once the job has finished)."""
        return Call("POST", f"/jobs/{job_id}/cancel", _model(m.Job))

    # versions
    @endpoint
    def import_version(
        self, config_id: int, body: dict[str, Any], idempotency_key: str | None = None
    ) -> Call[m.Version]:
        """``POST /configurations/{config_id}/versions``: store a calibrated model as a version."""
        key = self._key(idempotency_key)
        return Call(
            "POST",
            f"/configurations/{config_id}/versions",
            _model(m.Version),
            json=body,
            headers=_headers(idempotency_key=key),
        )

    @endpoint
    def list_versions(
        self, config_id: int, limit: int | None = None, after: int | None = None
    ) -> Call[m.Page[m.Version]]:
        """``GET /configurations/{config_id}/versions``: one page of versions."""
        return _list(f"/configurations/{config_id}/versions", m.Version, limit, after)

    @endpoint
    def get_version(self, version_id: int) -> Call[m.Version]:
        """``GET /versions/{version_id}``."""
        return Call("GET", f"/versions/{version_id}", _model(m.Version))

    @endpoint
    def resolve_version(self, config_id: int, ref: str) -> Call[m.Version]:
        """``GET /configurations/{config_id}/versions/{ref}``: ``ref`` is ``3``, ``v3`` or an
        alias."""
        return Call("GET", f"/configurations/{config_id}/versions/{ref}", _model(m.Version))

    @endpoint
    def export_version(self, version_id: int) -> Call[dict[str, Any]]:
        """``GET /versions/{version_id}/export``: the version's ``parcal.robot/1`` document."""
        return Call("GET", f"/versions/{version_id}/export", _json)

    @endpoint
    def diff_versions(self, version_id: int, other: int) -> Call[dict[str, Any]]:
        """``GET /versions/{version_id}/diff?other=``: T0 changes, leg ends, metrics."""
        return Call("GET", f"/versions/{version_id}/diff", _json, params={"other": other})

    @endpoint
    def add_tag(self, version_id: int, tag: str) -> Call[dict[str, Any]]:
        """``PUT /versions/{version_id}/tags/{tag}``."""
        return Call("PUT", f"/versions/{version_id}/tags/{tag}", _json)

    @endpoint
    def remove_tag(self, version_id: int, tag: str) -> Call[None]:
        """``DELETE /versions/{version_id}/tags/{tag}``."""
        return Call("DELETE", f"/versions/{version_id}/tags/{tag}", _none)

    # aliases
    @endpoint
    def list_aliases(self, config_id: int) -> Call[m.AliasList]:
        """``GET /configurations/{config_id}/aliases``."""
        return Call("GET", f"/configurations/{config_id}/aliases", _model(m.AliasList))

    @endpoint
    def get_alias(self, config_id: int, name: str) -> Call[m.Alias]:
        """``GET /configurations/{config_id}/aliases/{name}``."""
        return Call("GET", f"/configurations/{config_id}/aliases/{name}", _model(m.Alias))

    @endpoint
    def set_alias(
        self,
        config_id: int,
        name: str,
        version: str,
        reason: str | None = None,
        if_match: str | None = None,
        if_none_match: str | None = None,
    ) -> Call[m.Alias]:
        """``PUT /configurations/{config_id}/aliases/{name}``: point an alias at a version
        (``if_none_match='*'``: only if new)."""
        body = _drop_none({"version": version, "reason": reason})
        return Call(
            "PUT",
            f"/configurations/{config_id}/aliases/{name}",
            _model(m.Alias),
            json=body,
            headers=_headers(if_match=if_match, if_none_match=if_none_match),
        )

    @endpoint
    def delete_alias(self, config_id: int, name: str, if_match: str | None = None) -> Call[None]:
        """``DELETE /configurations/{config_id}/aliases/{name}``."""
        return Call(
            "DELETE",
            f"/configurations/{config_id}/aliases/{name}",
            _none,
            headers=_headers(if_match=if_match),
        )

    @endpoint
    def rollback_alias(
        self, config_id: int, name: str, if_match: str | None = None
    ) -> Call[m.Alias]:
        """``POST /configurations/{config_id}/aliases/{name}/rollback``: back to its previous
        version."""
        return Call(
            "POST",
            f"/configurations/{config_id}/aliases/{name}/rollback",
            _model(m.Alias),
            headers=_headers(if_match=if_match),
        )

    # deployments
    @endpoint
    def deploy(
        self, version_id: int, controller: str, idempotency_key: str | None = None
    ) -> Call[m.Deployment]:
        """``POST /versions/{version_id}/deployments``: push a version to a controller."""
        key = self._key(idempotency_key)
        return Call(
            "POST",
            f"/versions/{version_id}/deployments",
            _model(m.Deployment),
            json={"controller": controller},
            headers=_headers(idempotency_key=key),
        )

    @endpoint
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
        key = self._key(idempotency_key)
        body = _drop_none({"version": version, "controller": controller, "move_alias": move_alias})
        return Call(
            "POST",
            f"/configurations/{config_id}/deployments",
            _model(m.Deployment),
            json=body,
            headers=_headers(idempotency_key=key),
        )

    @endpoint
    def list_deployments(
        self,
        version_id: int | None = None,
        configuration_id: int | None = None,
        status: str | None = None,
        limit: int | None = None,
        after: int | None = None,
    ) -> Call[m.Page[m.Deployment]]:
        """``GET /deployments``: one page, filtered by version, configuration, status."""
        return _list(
            "/deployments",
            m.Deployment,
            limit,
            after,
            version_id=version_id,
            configuration_id=configuration_id,
            status=status,
        )

    @endpoint
    def get_deployment(self, deployment_id: int) -> Call[m.Deployment]:
        """``GET /deployments/{deployment_id}``."""
        return Call("GET", f"/deployments/{deployment_id}", _model(m.Deployment))

    # kinematics (``on`` is "configurations" or "versions")
    @endpoint
    def fk(
        self, ident: int, body: dict[str, Any], on: str = "configurations"
    ) -> Call[dict[str, Any]]:
        """``POST /{on}/{ident}/fk``: forward kinematics on a configuration's or a version's
        model."""
        return Call("POST", f"/{_on(on)}/{ident}/fk", _json, json=body)

    @endpoint
    def ik(
        self, ident: int, body: dict[str, Any], on: str = "configurations"
    ) -> Call[dict[str, Any]]:
        """``POST /{on}/{ident}/ik``: inverse kinematics, every branch."""
        return Call("POST", f"/{_on(on)}/{ident}/ik", _json, json=body)

    @endpoint
    def workspace_png(
        self, ident: int, body: dict[str, Any], on: str = "configurations"
    ) -> Call[bytes]:
        """``POST /{on}/{ident}/workspace.png``: the positioning workspace as a PNG."""
        return Call("POST", f"/{_on(on)}/{ident}/workspace.png", _bytes, json=body)

    # audit
    @endpoint
    def audit(
        self,
        action: str | None = None,
        resource: str | None = None,
        limit: int | None = None,
        after: int | None = None,
    ) -> Call[m.Page[m.AuditRecord]]:
        """``GET /audit``: one page of audit records."""
        return _list("/audit", m.AuditRecord, limit, after, action=action, resource=resource)

    # schedules
    @endpoint
    def create_schedule(self, config_id: int, body: dict[str, Any]) -> Call[m.Schedule]:
        """``POST /configurations/{config_id}/schedules``: a recalibration schedule."""
        return Call("POST", f"/configurations/{config_id}/schedules", _model(m.Schedule), json=body)

    @endpoint
    def list_schedules(self, config_id: int) -> Call[m.ScheduleList]:
        """``GET /configurations/{config_id}/schedules``."""
        return Call("GET", f"/configurations/{config_id}/schedules", _model(m.ScheduleList))

    @endpoint
    def get_schedule(self, schedule_id: int) -> Call[m.Schedule]:
        """``GET /schedules/{schedule_id}``."""
        return Call("GET", f"/schedules/{schedule_id}", _model(m.Schedule))

    @endpoint
    def set_schedule_enabled(self, schedule_id: int, enabled: bool) -> Call[m.Schedule]:
        """``PATCH /schedules/{schedule_id}``: enable or disable."""
        return Call(
            "PATCH", f"/schedules/{schedule_id}", _model(m.Schedule), json={"enabled": enabled}
        )

    @endpoint
    def delete_schedule(self, schedule_id: int) -> Call[None]:
        """``DELETE /schedules/{schedule_id}``."""
        return Call("DELETE", f"/schedules/{schedule_id}", _none)

    # workflows
    @endpoint
    def start_reconfigure(
        self, body: dict[str, Any], idempotency_key: str | None = None
    ) -> Call[m.Workflow]:
        """``POST /workflows/reconfigure``: start the factory reconfiguration workflow."""
        key = self._key(idempotency_key)
        return Call(
            "POST",
            "/workflows/reconfigure",
            _model(m.Workflow),
            json=body,
            headers=_headers(idempotency_key=key),
        )

    @endpoint
    def list_workflows(
        self, limit: int | None = None, after: int | None = None
    ) -> Call[m.Page[m.Workflow]]:
        """``GET /workflows``: one page of workflows."""
        return _list("/workflows", m.Workflow, limit, after)

    @endpoint
    def get_workflow(self, workflow_id: int) -> Call[m.Workflow]:
        """``GET /workflows/{workflow_id}``: every step's state."""
        return Call("GET", f"/workflows/{workflow_id}", _model(m.Workflow))

    @endpoint
    def resume_workflow(self, workflow_id: int) -> Call[m.Workflow]:
        """``POST /workflows/{workflow_id}/resume``: resume a failed or abandoned workflow."""
        return Call("POST", f"/workflows/{workflow_id}/resume", _model(m.Workflow))

    @endpoint
    def approve_workflow(self, workflow_id: int, reason: str | None = None) -> Call[m.Workflow]:
        """``POST /workflows/{workflow_id}/approve``: approve the validated model."""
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


class Calls(_Endpoints):
    """The endpoint table read as request builders: ``Calls().get_robot(1)`` is the
    :class:`Call` a client would send (nothing is sent)."""

    _mode = "build"

    def __init__(self, auto_idempotency: bool = True) -> None:
        self.auto_idempotency = auto_idempotency


class _Stateful(Protocol):
    status: str


S = TypeVar("S", bound=_Stateful)


class _Base(_Endpoints):
    """What both clients share: settings, the retry loop and the waits, as I/O steps."""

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
        self.auto_idempotency = auto_idempotency

    @property
    def calls(self) -> Calls:
        """The endpoint table as request builders, with this client's idempotency setting."""
        return Calls(self.auto_idempotency)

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

    def _exchange(self, call: Call[T]) -> Steps[T]:
        """Send ``call`` (again, after a pause, while it is idempotent and retryable)."""
        attempt = 0
        while True:
            r: httpx.Response | None = None
            try:
                r = yield call
            except httpx.TransportError as exc:
                if not self._should_retry(call, attempt, None):
                    raise self._connection_failed(call, exc) from exc
            if r is not None and not self._should_retry(call, attempt, r):
                return self._finish(call, r)
            yield self.retry.delay(attempt, r)
            attempt += 1

    async def _drive(self, steps: Steps[T]) -> T:
        """Run an operation's steps: send each :class:`Call` (:meth:`_request`), sleep each
        pause (:meth:`_pause`), hand back the answer or the transport error. The one loop of
        both clients: :class:`AsyncClient` awaits it, :class:`Client` drives it by hand (its
        ``_request`` and ``_pause`` block and never suspend)."""
        reply: httpx.Response | None = None
        error: httpx.TransportError | None = None
        while True:
            try:
                step = steps.send(reply) if error is None else steps.throw(error)
            except StopIteration as stop:
                result: T = stop.value
                return result
            reply, error = None, None
            if isinstance(step, Call):
                try:
                    reply = await self._request(step)
                except httpx.TransportError as exc:
                    error = exc
            else:
                await self._pause(step)

    async def _request(self, call: Call[Any]) -> httpx.Response:
        raise NotImplementedError

    async def _pause(self, seconds: float) -> None:
        raise NotImplementedError

    def _poll(
        self,
        call: Call[S],
        done: Callable[[S], bool],
        what: str,
        poll: float,
        timeout: float | None,
        on_update: Callable[[S], None] | None = None,
    ) -> Steps[S]:
        """GET ``call`` every ``poll`` s until ``done``; TimeoutError after ``timeout`` s."""
        t_end = None if timeout is None else time.monotonic() + timeout
        while True:
            x = yield from self._exchange(call)
            if on_update is not None:
                on_update(x)
            if done(x):
                return x
            if t_end is not None and time.monotonic() > t_end:
                raise TimeoutError(f"{what}: still {x.status} after {timeout} s")
            yield poll

    # ---- waiting helpers
    @procedure
    def wait_job(
        self,
        job_id: int,
        *,
        poll: float = 0.2,
        timeout: float | None = None,
        on_update: Callable[[m.Job], None] | None = None,
    ) -> Steps[m.Job]:
        """Poll job ``job_id`` until it has finished; ``on_update`` sees every state."""
        return self._poll(
            self.calls.get_job(job_id),
            lambda j: j.finished,
            f"job {job_id}",
            poll,
            timeout,
            on_update,
        )

    @procedure
    def wait_deployment(
        self, deployment_id: int, *, poll: float = 0.2, timeout: float | None = None
    ) -> Steps[m.Deployment]:
        """Poll a deployment until it is neither pending nor pushing."""
        return self._poll(
            self.calls.get_deployment(deployment_id),
            lambda d: d.status not in ("pending", "pushing"),
            f"deployment {deployment_id}",
            poll,
            timeout,
        )

    @procedure
    def wait_workflow(
        self,
        workflow_id: int,
        *,
        poll: float = 0.2,
        timeout: float | None = None,
        on_update: Callable[[m.Workflow], None] | None = None,
        until_approval: bool = True,
    ) -> Steps[m.Workflow]:
        """Poll a workflow until it has finished (or waits for approval, if ``until_approval``)."""
        return self._poll(
            self.calls.get_workflow(workflow_id),
            lambda w: w.finished or (until_approval and w.status == "awaiting-approval"),
            f"workflow {workflow_id}",
            poll,
            timeout,
            on_update,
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
    sleep : callable
        The pause between attempts and polls (tests record it instead of sleeping).
    """

    _mode = "sync"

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
        return self._run(self._exchange(call))

    def _run(self, steps: Steps[T]) -> T:
        """Run an operation's steps with blocking I/O: :meth:`_Base._drive`, whose awaits
        never suspend here (``httpx.Client``, ``sleep``), so no event loop is needed."""
        coro = self._drive(steps)
        try:
            coro.send(None)
        except StopIteration as stop:
            result: T = stop.value
            return result
        coro.close()
        raise RuntimeError("the blocking client's I/O suspended")  # pragma: no cover

    async def _request(self, call: Call[Any]) -> httpx.Response:
        return self.http.request(call.method, call.path, **call.request_kwargs())

    async def _pause(self, seconds: float) -> None:
        self._sleep(seconds)


class AsyncClient(_Base):
    """Asynchronous client with the same methods as :class:`Client` (``await ac.get_robot(1)``)."""

    _mode = "async"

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
        return await self._arun(self._exchange(call))

    async def _arun(self, steps: Steps[T]) -> T:
        """Run an operation's steps with awaited I/O (``httpx.AsyncClient``, ``asyncio.sleep``)."""
        return await self._drive(steps)

    async def _request(self, call: Call[Any]) -> httpx.Response:
        return await self.http.request(call.method, call.path, **call.request_kwargs())

    async def _pause(self, seconds: float) -> None:
        await asyncio.sleep(seconds)
