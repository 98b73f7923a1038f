"""OpenAPI declares the 429 of the failed-auth limiter and the 503s (schemathesis'
status_code_conformance: every status an operation can answer is declared)."""

from __future__ import annotations

from typing import Any

from tests.service.conftest import Backend

PUBLIC = ("/health", "/health/live", "/health/ready")


def test_every_authenticated_operation_declares_429_and_503(sqlite_backend: Backend) -> None:
    spec = sqlite_backend.client.get("/openapi.json").json()
    n = 0
    for path, ops in spec["paths"].items():
        if path in PUBLIC:
            continue
        for method, op in ops.items():
            n += 1
            for code in ("429", "503"):
                resp = op["responses"].get(code)
                assert resp is not None, (code, method, path)
                assert "Retry-After" in resp["headers"], (code, method, path)
                assert "application/problem+json" in resp["content"]
    assert n > 50


def test_compute_routes_keep_their_503_description(sqlite_backend: Backend) -> None:
    spec = sqlite_backend.client.get("/openapi.json").json()
    op = spec["paths"]["/configurations/{ident}/fk"]["post"]
    assert "compute process" in op["responses"]["503"]["description"]


def test_the_limiter_answers_429_with_retry_after(sqlite_backend: Backend) -> None:
    # a client address of its own: the limiter counts per address
    from fastapi.testclient import TestClient

    client = TestClient(sqlite_backend.app, client=("203.0.113.9", 50000))
    codes = [
        client.get("/robots", headers={"Authorization": "Bearer pcl_wrong-token-000"}).status_code
        for _ in range(sqlite_backend.settings.auth_failure_burst + 2)
    ]
    assert codes[-1] == 429
    r = client.get("/robots", headers={"Authorization": "Bearer pcl_wrong-token-000"})
    assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1


def test_which_database_errors_count_as_a_lost_connection() -> None:
    import sqlite3

    from sqlalchemy.exc import IntegrityError, InterfaceError, OperationalError

    from service.problems import db_connection_lost

    def wrap(cls: type, orig: Exception) -> Exception:
        return cls("SELECT 1", {}, orig)

    assert db_connection_lost(wrap(OperationalError, Exception("terminating connection")))
    assert db_connection_lost(wrap(InterfaceError, Exception("connection already closed")))
    assert db_connection_lost(
        wrap(OperationalError, sqlite3.OperationalError("database is locked"))
    )
    # SQLite reports a schema bug as OperationalError too: that stays a 500
    assert not db_connection_lost(
        wrap(OperationalError, sqlite3.OperationalError("no such table: x"))
    )
    assert not db_connection_lost(wrap(IntegrityError, Exception("duplicate key")))
    assert not db_connection_lost(ValueError("not a database error"))


# ------------------------------------------------------------------ typed bodies
_MARKERS = ("x-parcal-document", "x-parcal-free-form")


def _bare_parts(spec: dict[str, Any], schema: Any, where: str, seen: frozenset[str]) -> list[str]:
    """Where ``schema`` (or a schema inside it) is an object or value without listed fields.

    Exchange documents (``x-parcal-document``) and maps whose keys are data
    (``x-parcal-free-form``) are objects on purpose; every other object lists its
    ``properties`` (or types its ``additionalProperties``), every array its ``items``.
    """
    if not isinstance(schema, dict):
        return [f"{where}: not a schema"]
    ref = schema.get("$ref")
    if ref is not None:
        if ref in seen:
            return []
        target = spec["components"]["schemas"][ref.rsplit("/", 1)[1]]
        return _bare_parts(spec, target, where, seen | {ref})
    if any(schema.get(m) for m in _MARKERS):
        return []
    out: list[str] = []
    for key in ("oneOf", "anyOf", "allOf"):
        for k, sub in enumerate(schema.get(key, [])):
            out += _bare_parts(spec, sub, f"{where}.{key}[{k}]", seen)
    if any(key in schema for key in ("oneOf", "anyOf", "allOf")):
        return out
    kind = schema.get("type")
    if kind is None and "const" not in schema and "enum" not in schema:
        return [f"{where}: no type"]
    if kind == "array":
        items = schema.get("items")
        if not items:
            return [f"{where}: an array without items"]
        return _bare_parts(spec, items, f"{where}[]", seen)
    if kind == "object":
        props = schema.get("properties") or {}
        extra = schema.get("additionalProperties")
        if not props and not isinstance(extra, dict):
            return [f"{where}: an object without properties"]
        for name, sub in props.items():
            out += _bare_parts(spec, sub, f"{where}.{name}", seen)
        if isinstance(extra, dict) and extra:
            out += _bare_parts(spec, extra, f"{where}.*", seen)
    return out


def _untyped_bodies(spec: dict[str, Any]) -> dict[str, list[str]]:
    """Per operation: its JSON request and success bodies' untyped parts."""
    out: dict[str, list[str]] = {}
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            label = f"{method.upper()} {path}"
            bodies = [("request", op.get("requestBody", {}).get("content", {}))]
            bodies += [
                (code, r.get("content", {}))
                for code, r in op["responses"].items()
                if code.startswith("2")
            ]
            found: list[str] = []
            for name, content in bodies:
                for media, body in content.items():
                    if media == "application/json" or media.endswith("+json"):
                        found += _bare_parts(spec, body.get("schema", {}), name, frozenset())
            if found:
                out[label] = found
    return out


def test_every_body_lists_its_fields(sqlite_backend: Backend) -> None:
    """Every JSON request body and success response of every route has its fields in the
    OpenAPI document (no bare ``object``, no untyped value), exchange documents aside."""
    spec = sqlite_backend.client.get("/openapi.json").json()
    bad = _untyped_bodies(spec)
    assert not bad, "\n".join(f"{op}: {parts}" for op, parts in sorted(bad.items()))
    assert len(spec["paths"]) > 40


def test_the_body_check_finds_bare_objects() -> None:
    """The walk itself: a bare object, an untyped value and an item-less array are found,
    a document, a free-form map and a typed object are not."""
    spec = {
        "components": {
            "schemas": {
                "Out": {
                    "type": "object",
                    "properties": {
                        "ok": {"type": "integer"},
                        "doc": {"type": "object", "x-parcal-document": True},
                        "opts": {"type": "object", "x-parcal-free-form": True},
                        "bare": {"type": "object", "additionalProperties": True},
                        "any": {},
                        "list": {"type": "array"},
                        "map": {"type": "object", "additionalProperties": {"type": "number"}},
                        "me": {"anyOf": [{"$ref": "#/components/schemas/Out"}, {"type": "null"}]},
                    },
                }
            }
        }
    }
    parts = _bare_parts(spec, {"$ref": "#/components/schemas/Out"}, "200", frozenset())
    assert parts == [
        "200.bare: an object without properties",
        "200.any: no type",
        "200.list: an array without items",
    ]


def test_response_examples_conform_to_their_models(sqlite_backend: Backend) -> None:
    """Each model's example (service.common.examples.RESPONSE_EXAMPLES) is shown on its
    success responses and is valid against the model's schema (a changed model whose
    example was not changed fails here)."""
    from jsonschema import Draft202012Validator

    from service.common.examples import RESPONSE_EXAMPLES, STATUS_EXAMPLES

    spec = sqlite_backend.client.get("/openapi.json").json()
    shown = set()
    for ops in spec["paths"].values():
        for op in ops.values():
            for code, resp in op["responses"].items():
                body = resp.get("content", {}).get("application/json", {})
                if code.startswith("2") and "example" in body:
                    shown.add(body["schema"].get("$ref", "").rsplit("/", 1)[-1])
    assert shown >= set(RESPONSE_EXAMPLES) - {"RobotCreated"}, set(RESPONSE_EXAMPLES) - shown
    examples = [*RESPONSE_EXAMPLES.items(), *((n, ex) for (n, _), ex in STATUS_EXAMPLES.items())]
    for name, example in examples:
        schema = {"$ref": f"#/components/schemas/{name}", "components": spec["components"]}
        errors = [
            f"{'.'.join(map(str, e.absolute_path))}: {e.message}"
            for e in Draft202012Validator(schema).iter_errors(example)
        ]
        assert not errors, (name, errors)
