"""Base classes of the typed HTTP boundary: every domain's ``schemas.py`` builds on these.

- :class:`RequestBody` (``extra="forbid"``): a request body. An unknown field is a
  422 problem naming it (``service.problems`` turns pydantic's errors into RFC 9457
  problem+json, with the field paths the hand-written checks used: ``name``,
  ``robot.legs.0.dyads``; no ``body.`` prefix).
- :class:`ResponseBody`: a response body. The views keep building their dicts (and
  setting ``ETag``/``Location``); the model is the ``response_model`` of the route, so
  the OpenAPI document lists every field and schemathesis checks each response
  against it.

Exchange documents (``parcal.robot/1``, ``parcal.session/1`` ...) stay
:data:`Document` (a JSON object): their own validators (calibration/, kinematics/)
check them and name the field, and their schemas are in ../shared/formats.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field


class RequestBody(BaseModel):
    """A request body: unknown fields are refused (422 naming the field)."""

    model_config = ConfigDict(extra="forbid", str_strip_whitespace=False)


class ResponseBody(BaseModel):
    """A response body (documentation and schema checks; the views build plain dicts)."""

    model_config = ConfigDict(extra="forbid")


#: An exchange document (parcal.robot/1, parcal.session/1, ...): a JSON object its own
#: validator checks.
Document = Annotated[dict[str, Any], Field(json_schema_extra={"type": "object"})]
