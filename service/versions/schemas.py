"""Request and response bodies of the model registry's routes (versions, aliases, tags).

The request models check the shape (types, unknown fields: 422 naming the field);
:mod:`service.versions.service` checks what needs the database (the version exists, it
belongs to the configuration, the structure matches). The response models document what
the views send (``version_json``, ``alias_view``, ``diff``) and are what the client's
models are derived from (``clients/api/models.py``).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import Field, PlainValidator, WithJsonSchema
from pydantic_core import PydanticCustomError

from service.common.schemas import Document, FreeForm, RequestBody, ResponseBody, RobotDocument
from service.common.types import MAX_ID, BodyId


def _version_ref(value: Any) -> int | str:
    """A version number (3), a label ('v3') or an alias name; never a boolean."""
    if isinstance(value, bool) or not isinstance(value, int | str):
        raise PydanticCustomError(
            "version_ref", "required: a version number (3), label ('v3') or alias"
        )
    return value


#: A reference to a version of a configuration: ``3``, ``"v3"`` or an alias name.
VersionRef = Annotated[
    int | str,
    PlainValidator(_version_ref),
    WithJsonSchema(
        {
            "oneOf": [
                {"type": "integer", "minimum": 1, "maximum": MAX_ID},
                {"type": "string", "minLength": 1, "description": "3, v3 or an alias"},
            ]
        }
    ),
]


# ------------------------------------------------------------------ requests
class VersionImport(RequestBody):
    """``POST /configurations/{id}/versions``: a calibrated model measured elsewhere."""

    robot: RobotDocument
    note: str = ""
    metrics: Document | None = None
    parent_version_id: BodyId | None = None
    method: str = Field("import", min_length=1)


class AliasMove(RequestBody):
    """``PUT /configurations/{id}/aliases/{name}``: where the alias points (one of
    ``version`` and ``version_id``) and why."""

    version: VersionRef | None = None
    version_id: BodyId | None = None
    reason: str | None = None


# ------------------------------------------------------------------ responses
class Lineage(ResponseBody):
    """Where a version came from."""

    parent_version_id: int | None
    job_id: int | None
    session_ids: list[int]
    validation_session_ids: list[int]
    method: str
    options: FreeForm
    parcal_version: str


class ParameterSigma(ResponseBody):
    """One identified parameter and its standard deviation."""

    name: str = Field(description="e.g. legs[0].dyads[1].dt[3], legs[2].dp[0]")
    value: float = Field(
        description="identified error against the starting model: mm, or rad for dt[3:6]"
    )
    std: float | None = Field(
        description="1-sigma standard deviation (same unit); null unless status is identified"
    )
    status: Literal["identified", "not identifiable", "fixed"] = Field(
        description="not identifiable: a gauge (unobservable) direction, its value is a "
        "convention of the solver; fixed: held by the method's options"
    )
    gauge_fraction: float = Field(
        description="component of the parameter along the null space (0 identifiable, 1 gauge)"
    )


class ParameterUncertainty(ResponseBody):
    """Per-parameter uncertainty of a calibrated version (see docs/console.md).

    The Gauss-Markov covariance ``sigma0^2 S (S J^T J S)^+ S`` of the linearised
    least-squares estimate at the calibrated model (rank-truncated pseudo-inverse, the
    method's scale convention held), from :func:`calibration.uncertainty.parameter_uncertainty`.
    ``available`` is false (with ``reason``) where the data do not determine the estimate.
    """

    available: bool
    reason: str | None = None
    model: str | None = None
    sigma0: float | None = Field(None, description="variance factor used")
    sigma0_source: str | None = Field(None, description="a-priori or a-posteriori")
    rank: int | None = None
    n_parameters: int | None = None
    n_identified: int | None = None
    n_not_identifiable: int | None = None
    dof: int | None = None
    length_scale_mm: float | None = None
    scale_convention: str | None = None
    gauge_tolerance: float | None = None
    combination_std: list[float] = Field(
        default_factory=list,
        description="sigma0 / s_k of the identifiable combinations, in the metric "
        "coordinates dx / scale (mm; rotations in rad / length_scale_mm)",
    )
    parameters: list[ParameterSigma] = Field(default_factory=list)
    poses_left_out: list[int] = Field(
        default_factory=list,
        description="the method's outliers (indices into the concatenated calibration poses), "
        "not used here either",
    )


class VersionOut(ResponseBody):
    """A model version. ``diagnostics``, ``uncertainty``, ``identified`` and ``robot`` are
    sent for one version (``GET /versions/{id}``, by reference, import), not in lists."""

    id: int
    configuration_id: int
    number: int
    label: str
    content_hash: str
    created_at: str
    created_by: int | None
    note: str
    aliases: list[str]
    tags: list[str]
    lineage: Lineage
    metrics: FreeForm
    diagnostics: FreeForm = Field(default_factory=dict)
    identified: FreeForm = Field(default_factory=dict)
    uncertainty: ParameterUncertainty | None = Field(
        None,
        description="standard deviation of every identified parameter, with the gauge "
        "(not identifiable) ones marked; null for a version without it (imported, older)",
    )
    robot: RobotDocument | None = None


class AliasOut(ResponseBody):
    """An alias and the version it points at (``etag`` for If-Match)."""

    configuration_id: int
    name: str
    version_id: int
    version: str
    number: int
    updated_at: str
    updated_by: int | None
    etag: str


class AliasList(ResponseBody):
    items: list[AliasOut]


class TagsOut(ResponseBody):
    """The tags of a version after adding one."""

    version_id: int
    tags: list[str]


class VersionRefOut(ResponseBody):
    id: int
    configuration_id: int
    version: str


class DyadChange(ResponseBody):
    dyad: int
    T0_change: list[float] = Field(description="twist coordinates (v, w) of T0_b T0_a^-1")
    translation_mm: float
    rotation_rad: float
    twist_change: list[float]


class LegChange(ResponseBody):
    leg: int
    name: str
    dyads: list[DyadChange]
    leg_end_change: list[float]
    leg_end_change_mm: float


class MetricChange(ResponseBody):
    a: float
    b: float
    delta: float


class VersionDiff(ResponseBody):
    """What changed from version ``a`` to version ``b`` (``GET /versions/{id}/diff``)."""

    a: VersionRefOut
    b: VersionRefOut
    identical: bool
    legs: list[LegChange]
    T_world_base_change: list[float]
    T_platform_tool_change: list[float]
    platform_points_change: list[list[float]]
    leg_end_distances_change: list[float]
    metrics: dict[str, MetricChange]
