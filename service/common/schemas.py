"""Base classes of the typed HTTP boundary: every domain's ``schemas.py`` builds on these.

- :class:`RequestBody` (``extra="forbid"``, strict types): a request body. An unknown
  field is a 422 problem naming it (``service.problems`` turns pydantic's errors into
  RFC 9457 problem+json, with the field paths the hand-written checks used: ``name``,
  ``robot.legs[0].dyads``; no ``body.`` prefix). Strict: ``"1"`` is not the number 1 and
  ``1`` is not ``true``, as the hand-written checks had it (a field that takes a
  string form, such as a time, says ``Field(strict=False)``).
- :class:`ResponseBody`: a response body. The views keep building their dicts (and
  setting ``ETag``/``Location``); the model is the ``response_model`` of the route, so
  the OpenAPI document lists every field and schemathesis checks each response
  against it.
- :func:`field_error`: a validator's error naming its field (and its reason as written);
  :func:`exactly_one`: the validator of two fields of which a body gives one.

Exchange documents (``parcal.robot/1``, ``parcal.session/1`` ...) stay
:data:`Document` (a JSON object): their own validators (calibration/, kinematics/)
check them and name the field, and their schemas are in ../shared/formats. The
OpenAPI document marks them ``x-parcal-document`` (the format in ``x-parcal-format``),
the one kind of body field that is an object without listed properties.
"""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Generic, TypeVar

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator
from pydantic_core import PydanticCustomError

from service.problems import validation_problem

__all__ = [
    "AssemblyDocument",
    "Document",
    "DocumentBody",
    "FreeForm",
    "PageOut",
    "RequestBody",
    "ResponseBody",
    "RobotDocument",
    "SessionDocument",
    "exactly_one",
    "field_error",
    "openapi_components",
    "request_schema",
    "validated",
]


class RequestBody(BaseModel):
    """A request body: unknown fields are refused (422 naming the field)."""

    model_config = ConfigDict(extra="forbid", strict=True, str_strip_whitespace=False)


class DocumentBody(BaseModel):
    """A bare exchange document as a request body: its own validator checks every field.

    The model declares only the fields the route itself reads (``format``, ``label``,
    ``valid_from``); the document's fields pass through (``extra="allow"``).
    """

    model_config = ConfigDict(extra="allow", strict=True)


class ResponseBody(BaseModel):
    """A response body (documentation and schema checks; the views build plain dicts)."""

    model_config = ConfigDict(extra="forbid")


def _doc(fmt: str | None = None) -> dict[str, Any]:
    extra: dict[str, Any] = {"type": "object", "x-parcal-document": True}
    if fmt is not None:
        extra["x-parcal-format"] = fmt
    return extra


#: An exchange document (parcal.robot/1, parcal.session/1, ...): a JSON object its own
#: validator checks.
Document = Annotated[
    dict[str, Any],
    Field(json_schema_extra=_doc(), description="an exchange document (docs/formats.md)"),
]
#: A ``parcal.robot/1`` dyad model.
RobotDocument = Annotated[
    dict[str, Any],
    Field(
        json_schema_extra=_doc("parcal.robot/1"),
        description="a parcal.robot/1 dyad model (docs/formats.md)",
    ),
]
#: A ``parcal.assembly/1`` module assembly.
AssemblyDocument = Annotated[
    dict[str, Any],
    Field(
        json_schema_extra=_doc("parcal.assembly/1"),
        description="a parcal.assembly/1 module assembly (docs/formats.md)",
    ),
]
#: A ``parcal.session/1`` measurement session.
SessionDocument = Annotated[
    dict[str, Any],
    Field(
        json_schema_extra=_doc("parcal.session/1"),
        description="a parcal.session/1 measurement session (docs/formats.md)",
    ),
]
#: A JSON object whose keys are data, not fields (audit details, a method's options):
#: marked ``x-parcal-free-form`` in the OpenAPI document; describe it on the field.
FreeForm = Annotated[dict[str, Any], Field(json_schema_extra={"x-parcal-free-form": True})]


T = TypeVar("T")


class PageOut(ResponseBody, Generic[T]):
    """A page of a list: ``next`` is the URL of the next page (also in ``Link``), or null."""

    items: list[T]
    next: str | None


def field_error(field: str, reason: str) -> PydanticCustomError:
    """A validator's error for ``field`` (below the validated value) with ``reason`` as is.

    Raise it from a pydantic validator; :func:`service.problems.validation_problem`
    writes ``{"field": <location>.<field>, "reason": reason}``.
    """
    return PydanticCustomError("parcal", "{field}: {reason}", {"field": field, "reason": reason})


def exactly_one(first: str, second: str, reason: str) -> Any:
    """A model validator: exactly one of the fields ``first`` and ``second`` is not None.

    Assign it in the class body (``_one_plan = exactly_one("poses", "plan", "...")``);
    otherwise the body is refused with :func:`field_error` naming ``first``.
    """

    def check(self: BaseModel) -> BaseModel:
        if (getattr(self, first) is None) == (getattr(self, second) is None):
            raise field_error(first, reason)
        return self

    return model_validator(mode="after")(check)


# ------------------------------------------------------------------ raw-body routes
#: Schemas of bodies that a view parses itself (a route that takes JSON or CSV):
#: (TypeAdapter, name), registered by :func:`request_schema`, listed in the OpenAPI
#: document's components by :func:`openapi_components`.
_RAW_BODIES: dict[str, TypeAdapter[Any]] = {}
_REF = "#/components/schemas/{model}"


def request_schema(name: str, adapter: TypeAdapter[Any]) -> dict[str, Any]:
    """A ``$ref`` to ``adapter``'s schema as the component ``name`` (for ``openapi_extra``)."""
    _RAW_BODIES[name] = adapter
    return {"$ref": _REF.format(model=name)}


def openapi_components() -> dict[str, Any]:
    """The component schemas of the bodies registered by :func:`request_schema`."""
    out: dict[str, Any] = {}
    for name, adapter in _RAW_BODIES.items():
        schema = adapter.json_schema(ref_template=_REF, mode="validation")
        out.update(schema.pop("$defs", {}))
        out[name] = schema
    return out


def validated(adapter: TypeAdapter[T], value: Any, *loc: str) -> T:
    """``value`` validated by ``adapter`` (a body a view parsed itself); a 422 naming the
    fields (below ``loc``), as the handler of FastAPI's validation errors writes them."""
    try:
        return adapter.validate_python(value)
    except ValidationError as exc:
        raise validation_problem(list(exc.errors()), value, loc_prefix=loc) from None


def answer(model: type[BaseModel], row: Any, **computed: Any) -> dict[str, Any]:
    """The JSON answer of ORM ``row`` for response model ``model``.

    Each of the model's fields comes from ``computed`` when given there, else from the
    row's attribute of that name; datetimes become ISO 8601 text. The response model is
    the one list of a response's fields (the OpenAPI document shows it, the views
    serialise through it).
    """
    values = {k: computed[k] if k in computed else getattr(row, k) for k in model.model_fields}
    return {k: v.isoformat() if isinstance(v, dt.datetime) else v for k, v in values.items()}
