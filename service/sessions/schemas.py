"""Request and response bodies of the measurement-session routes.

A session is uploaded as JSON in one of three shapes (or as CSV, which
:func:`service.sessions.service.csv_to_document` reads):

- a bare ``parcal.session/1`` document;
- ``{"session": <parcal.session/1>, "provenance": {device, operator, measured_at, notes}}``;
- ``{"sessions": [...]}``: 1 to :data:`MAX_BULK` of the two above, stored all or none.

The view parses the body itself (it takes CSV too), then validates it with
:data:`UPLOAD`; the session documents are checked by the kinematics validation
against the configuration's model, naming the field (``sessions[1].session.joint_values[1][1]``).
"""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Literal

from pydantic import Discriminator, Field, Tag, TypeAdapter

from calibration.session import SESSION_FORMAT
from service.common.schemas import DocumentBody, RequestBody, ResponseBody, SessionDocument

#: At most this many sessions in one bulk upload.
MAX_BULK = 100
#: The kinds of session.
Kind = Literal["self-calibration", "end-effector"]

_Short = Annotated[str, Field(max_length=200)]


class Provenance(RequestBody):
    """Where a session comes from (every field optional; null is the same as left out)."""

    device: _Short | None = Field(default=None, description="the measuring device")
    operator: _Short | None = Field(default=None, description="who measured")
    measured_at: _Short | None = Field(
        default=None,
        json_schema_extra={"format": "date-time"},
        description="when (ISO 8601)",
    )
    notes: Annotated[str, Field(max_length=10_000)] | None = None


class WrappedSession(RequestBody):
    """A session document with its provenance."""

    session: SessionDocument
    provenance: Provenance | None = None


class BareSession(DocumentBody):
    """A bare ``parcal.session/1`` document (no provenance)."""

    format: Literal["parcal.session/1"]


def _item_shape(value: Any) -> str:
    return (
        "document"
        if isinstance(value, dict) and value.get("format") == SESSION_FORMAT
        else "wrapped"
    )


SessionItem = Annotated[
    Annotated[WrappedSession, Tag("wrapped")] | Annotated[BareSession, Tag("document")],
    Discriminator(_item_shape),
]


class SessionBatch(RequestBody):
    """Several sessions, stored in one transaction (all or none)."""

    sessions: Annotated[list[SessionItem], Field(min_length=1, max_length=MAX_BULK)]


def _upload_shape(value: Any) -> str:
    if isinstance(value, dict) and "sessions" in value:
        return "batch"
    return _item_shape(value)


#: The JSON body of ``POST /configurations/{id}/sessions``.
SessionUpload = Annotated[
    Annotated[SessionBatch, Tag("batch")]
    | Annotated[WrappedSession, Tag("wrapped")]
    | Annotated[BareSession, Tag("document")],
    Discriminator(_upload_shape),
]
UPLOAD: TypeAdapter[SessionBatch | WrappedSession | BareSession] = TypeAdapter(SessionUpload)
#: The provenance of a CSV upload (from the query).
PROVENANCE: TypeAdapter[Provenance] = TypeAdapter(Provenance)


# ------------------------------------------------------------------ responses
class ProvenanceOut(ResponseBody):
    device: str
    operator: str
    measured_at: dt.datetime | None
    notes: str


class SessionOut(ResponseBody):
    id: int
    configuration_id: int
    robot_id: int | None
    kind: Kind
    n_poses: int
    provenance: ProvenanceOut
    content_hash: str = Field(description="SHA-256 of the canonical session document")
    created_at: dt.datetime


class SessionBatchOut(ResponseBody):
    """The sessions of a bulk upload, in the order given."""

    items: list[SessionOut]
