"""Request and response bodies of the tracker upload (``POST /sessions/{id}/tracker``).

The request carries the tracker export's text and how it is written (the
options of :class:`calibration.tracker.TrackerFormat`, docs/tracker-import.md),
how the tracker frame is registered and, for time matching, the time stamp of
every pose of the session. The response names the new end-effector session and
what the import did (poses measured and missing, the registration and its fit).
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from service.common.schemas import RequestBody, ResponseBody
from service.sessions.schemas import Provenance, SessionOut

_Name = Annotated[str, Field(min_length=1, max_length=200)]
_Row = Annotated[list[float], Field(min_length=4, max_length=4)]
_Point = Annotated[list[float], Field(min_length=3, max_length=3)]


class TrackerColumns(RequestBody):
    """Column names other than the defaults (docs/tracker-import.md), per role."""

    index: Annotated[list[_Name], Field(min_length=1, max_length=1)] | None = None
    time: Annotated[list[_Name], Field(min_length=1, max_length=1)] | None = None
    position: Annotated[list[_Name], Field(min_length=3, max_length=3)] | None = None
    quaternion: Annotated[list[_Name], Field(min_length=4, max_length=4)] | None = Field(
        default=None, description="in the order the format names (wxyz or xyzw)"
    )
    euler: Annotated[list[_Name], Field(min_length=3, max_length=3)] | None = Field(
        default=None, description="in the order of the Euler sequence"
    )
    matrix: Annotated[list[_Name], Field(min_length=9, max_length=9)] | None = Field(
        default=None, description="r11 r12 r13 r21 ... r33 (row major)"
    )
    points: Annotated[list[_Name], Field(min_length=9, max_length=9)] | None = Field(
        default=None, description="p1 x y z, p2 x y z, p3 x y z"
    )


class TrackerFormatIn(RequestBody):
    """How the tracker file is written (:class:`calibration.tracker.TrackerFormat`)."""

    orientation: Literal["quat-wxyz", "quat-xyzw", "euler", "matrix", "points"] = "quat-wxyz"
    units: Literal["mm", "m", "in"] = "mm"
    angles: Literal["deg", "rad"] = "deg"
    euler: Annotated[str, Field(pattern=r"^([xyz]{3}|[XYZ]{3})$")] | None = Field(
        default=None,
        description="scipy Euler sequence: upper case intrinsic ('ZYX'), lower case "
        "extrinsic ('xyz'); required with orientation 'euler'",
    )
    match: Literal["index", "time", "order"] = "index"
    index_base: Literal[0, 1] = 0
    columns: TrackerColumns | None = None
    delimiter: Literal["\t", ";", ","] | None = Field(
        default=None, description="null: detected from the header row"
    )
    decimal: Literal[".", ","] = "."
    markers: Annotated[list[_Point], Field(min_length=3, max_length=3)] | None = Field(
        default=None,
        description="orientation 'points': the three points in the tool frame (mm); "
        "null: the frame of eq. 4.25 (p1 origin, x to p2, p3 in the xy-plane)",
    )
    max_marker_residual_mm: Annotated[float, Field(gt=0, le=1000)] = 0.5


class RegistrationIn(RequestBody):
    """The tracker frame K in the world frame B0."""

    mode: Literal["identity", "estimate", "given"] = Field(
        default="identity",
        description="identity: the tracker measures in B0; estimate: fit to the nominal "
        "model's tool poses; given: T_world_tracker",
    )
    method: Literal["poses", "positions"] = Field(
        default="poses", description="estimate: rotation from orientations, or positions only"
    )
    T_world_tracker: Annotated[list[_Row], Field(min_length=4, max_length=4)] | None = Field(
        default=None, description="given: T_{B0,K}, 4x4 row major, mm"
    )


class TrackerUpload(RequestBody):
    """A tracker export to merge into a stored session's poses."""

    tracker: Annotated[str, Field(min_length=1, max_length=20_000_000)] = Field(
        description="the tracker file's text (CSV/TSV, docs/tracker-import.md)"
    )
    format: TrackerFormatIn = Field(default_factory=TrackerFormatIn)
    registration: RegistrationIn = Field(default_factory=RegistrationIn)
    pose_times: Annotated[list[float | str], Field(max_length=1_000_000)] | None = Field(
        default=None,
        description="match 'time': the time of every pose of the session "
        "(seconds or ISO 8601), in pose order",
    )
    time_tolerance: Annotated[float, Field(gt=0, le=3600)] = Field(
        default=0.05, description="match 'time': largest time difference (s)"
    )
    provenance: Provenance | None = None


# ------------------------------------------------------------------ responses
class RegistrationOut(ResponseBody):
    """The registration used (``parcal.registration/1``)."""

    format: Literal["parcal.registration/1"]
    T_world_tracker: list[list[float]]
    source: Literal["given", "estimated"]
    rms_mm: float
    max_mm: float
    rotation_rms_rad: float
    scale: float
    n_poses: int
    warnings: list[str]


class TrackerImportOut(ResponseBody):
    """What the import did."""

    source_session_id: int
    n_rows: int = Field(description="data rows of the file (measured and dropouts)")
    n_measured: int
    missing_poses: list[int] = Field(description="poses of the source session not measured")
    unused_lines: list[int] = Field(description="rows that match no pose (time matching)")
    registration: RegistrationOut
    warnings: list[str]


class TrackerUploadOut(ResponseBody):
    """The new end-effector session and the import's summary."""

    session: SessionOut
    tracker_import: TrackerImportOut
