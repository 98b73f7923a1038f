"""The route class of every parcal router: request JSON through :func:`parse_json`.

FastAPI parses a JSON request body with ``json.loads`` (NaN and Infinity accepted,
RecursionError on deep nesting, NUL and lone surrogates passed on to the database).
:class:`StrictRoute` hands the endpoint a request whose ``json()`` is the strict parser,
so every body -- the ``dict[str, Any]`` bodies FastAPI parses and the raw bodies the
views parse themselves -- is checked the same way, with a problem naming the field.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

from fastapi import APIRouter, HTTPException, Request
from fastapi.routing import APIRoute
from starlette.responses import Response

from service.common.jsonutil import parse_json
from service.problems import Problem, db_connection_lost

log = logging.getLogger("parcal.service")
_RETRY_METHODS = frozenset({"GET", "HEAD"})


class BodyProblem(HTTPException):
    """A :class:`Problem` raised while FastAPI reads the body (FastAPI re-raises HTTPException
    from there, anything else becomes a bare 400); the handler renders ``problem``."""

    def __init__(self, problem: Problem) -> None:
        super().__init__(problem.status, problem.detail, headers=problem.headers or None)
        self.problem = problem


class StrictRequest(Request):
    async def json(self) -> Any:
        if not hasattr(self, "_json"):
            body = await self.body()
            try:
                self._json = parse_json(body)
            except Problem as problem:
                raise BodyProblem(problem) from None
        return self._json


class StrictRoute(APIRoute):
    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def strict_handler(request: Request) -> Response:
            try:
                return await handler(StrictRequest(request.scope, request.receive))
            except Exception as exc:
                # a read that lost its database connection (pg_terminate_backend, a
                # failover) is repeated once on a fresh one; a write is not (it may
                # have committed): the handlers answer 503 with Retry-After
                if request.method not in _RETRY_METHODS or not db_connection_lost(exc):
                    raise
                log.warning("database connection lost; repeating %s once", request.url.path)
            return await handler(StrictRequest(request.scope, request.receive))

        return strict_handler


E = TypeVar("E", bound=Callable[..., Any])


def refuse_changes(router: APIRouter, path: str, what: str, summary: str) -> Callable[[E], E]:
    """Route PUT, PATCH and DELETE of ``path`` (an immutable resource) to the endpoint.

    The endpoint always raises the 409 problem, so the OpenAPI document gives 409 as the
    operations' only outcome (no success body); their operation ids are
    ``put_<what>``, ``patch_<what>`` and ``delete_<what>``.
    """

    def register(endpoint: E) -> E:
        for method in ("PUT", "PATCH", "DELETE"):
            router.add_api_route(
                path,
                endpoint,
                methods=[method],
                summary=summary,
                status_code=409,
                response_description=f"{what}s are immutable (problem+json)",
                response_model=None,
                response_class=Response,
                operation_id=f"{method.lower()}_{what}",
            )
        return endpoint

    return register


def _answer(value: str | tuple[str, Any] | dict[str, Any]) -> dict[str, Any]:
    if isinstance(value, str):
        return {"description": value}
    if isinstance(value, tuple):
        return {"description": value[0], "model": value[1]}
    return value


class Routes:
    """The route decorators of a domain router, with the response model and summary first.

    ``@api.get(path, Model, "summary", **kw)`` registers the same route as
    ``@router.get(path, response_model=Model, summary="summary", **kw)``. Every API route
    declares both (the OpenAPI document lists every body's fields and says what each
    operation does: tests/service/test_openapi_codes.py), so they are not optional.
    ``responses`` maps a status code to its description, to ``(description, model)``, or
    to FastAPI's own response dict.
    """

    def __init__(self, router: APIRouter) -> None:
        self.router = router

    def _route(self, verb: str, path: str, model: Any, summary: str, **kw: Any) -> Callable[[E], E]:
        if "responses" in kw:
            kw["responses"] = {k: _answer(v) for k, v in kw["responses"].items()}
        decorator: Callable[[E], E] = getattr(self.router, verb)(
            path, response_model=model, summary=summary, **kw
        )
        return decorator

    def get(self, path: str, model: Any, summary: str, **kw: Any) -> Callable[[E], E]:
        """``router.get`` (see the class docstring)."""
        return self._route("get", path, model, summary, **kw)

    def post(self, path: str, model: Any, summary: str, **kw: Any) -> Callable[[E], E]:
        """``router.post`` (see the class docstring)."""
        return self._route("post", path, model, summary, **kw)

    def accepted(self, path: str, model: Any, summary: str, **kw: Any) -> Callable[[E], E]:
        """A POST that records work for the workers and answers 202 Accepted."""
        return self._route("post", path, model, summary, status_code=202, **kw)

    def created(self, path: str, model: Any, summary: str, **kw: Any) -> Callable[[E], E]:
        """A POST that creates a resource and answers 201 Created."""
        return self._route("post", path, model, summary, status_code=201, **kw)

    def put(self, path: str, model: Any, summary: str, **kw: Any) -> Callable[[E], E]:
        """``router.put`` (see the class docstring)."""
        return self._route("put", path, model, summary, **kw)

    def patch(self, path: str, model: Any, summary: str, **kw: Any) -> Callable[[E], E]:
        """``router.patch`` (see the class docstring)."""
        return self._route("patch", path, model, summary, **kw)

    def delete(self, path: str, model: Any, summary: str, **kw: Any) -> Callable[[E], E]:
        """``router.delete`` (see the class docstring)."""
        return self._route("delete", path, model, summary, **kw)
