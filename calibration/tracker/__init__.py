"""Measured tool poses from laser trackers, CMMs and optical trackers (docs/tracker-import.md).

Pure, no I/O: tracker export text in, arrays and sessions out.

- :mod:`calibration.tracker.formats`: the file layouts (:class:`TrackerFormat`,
  :func:`parse_tracker`; quaternions, Euler angles, matrices, point triples; mm/m/in,
  deg/rad; every error a :class:`TrackerError` with line and column);
- :mod:`calibration.tracker.importer`: rows to session poses (index, time, order),
  merged into an end-effector session (:func:`import_tool_poses`);
- :mod:`calibration.tracker.registration`: the tracker frame in the world frame,
  T_{B0,K}, given or estimated (:func:`estimate_registration`);
- :mod:`calibration.tracker.noise`: a simulated tracker's realistic noise and
  dropouts (:class:`TrackerNoise`), used by :mod:`calibration.simulation`.
"""

from calibration.tracker.formats import (
    ANGLE_UNITS,
    LENGTH_UNITS,
    MATCHES,
    ORIENTATIONS,
    TrackerData,
    TrackerError,
    TrackerFormat,
    parse_time,
    parse_tracker,
)
from calibration.tracker.importer import (
    TIME_TOLERANCE_S,
    PoseMatch,
    TrackerImport,
    import_tool_poses,
    match_poses,
    parse_pose_times,
    parse_pose_times_text,
)
from calibration.tracker.noise import PRESETS, TrackerNoise
from calibration.tracker.registration import (
    Registration,
    estimate_registration,
    given_registration,
    predicted_tool_poses,
)

__all__ = [
    "ANGLE_UNITS",
    "LENGTH_UNITS",
    "MATCHES",
    "ORIENTATIONS",
    "PRESETS",
    "TIME_TOLERANCE_S",
    "PoseMatch",
    "Registration",
    "TrackerData",
    "TrackerError",
    "TrackerFormat",
    "TrackerImport",
    "TrackerNoise",
    "estimate_registration",
    "given_registration",
    "import_tool_poses",
    "match_poses",
    "parse_pose_times",
    "parse_pose_times_text",
    "parse_time",
    "parse_tracker",
    "predicted_tool_poses",
]
