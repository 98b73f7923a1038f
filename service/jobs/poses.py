"""How many poses a calibration method needs on a robot, known before it runs.

The calibration code refuses data with fewer equations than parameters only when it
runs (a job that fails after it was accepted, a workflow that collects and then
fails: docs/chaos.md finding 4). :func:`pose_shortfall` makes the same count the same
way, from the model alone, so ``POST /jobs`` and ``POST /workflows/reconfigure``
refuse such a request at once, with the calibration code's own words:

* ``nonlinear`` (:func:`calibration.nonlinear.observable_count`): ``P`` poses give ``P`` x
  (leg pairs) distance equations for ``n_params - expected_gauge_dim`` observable
  parameters (fewer with ``options.distances = "nominal"``);
* ``linear-distance`` / ``linear-residue`` (:func:`calibration.linear._setup`): ``P`` x
  rows equations (legs, or passive joints) for the free parameters of the gauge;
* ``end-effector``: ``options.min_poses`` (default 3);
* ``integrated``: at least one end-effector session (:func:`kind_shortfall`; how many
  poses it needs depends on the poses themselves, so that is checked when it runs).

Other methods (plug-ins) are checked when they run. The count is an
upper bound on what the data can give: degenerate poses still fail at run time.
"""

from __future__ import annotations

import math
from typing import Any

from kinematics.robot import Robot


def minimum_poses(robot: Robot, method: str, options: dict[str, Any] | None = None) -> int | None:
    """The fewest poses ``method`` accepts on ``robot`` (None: not known in advance)."""
    options = options or {}
    if method == "nonlinear":
        expected, per_pose = _nonlinear_counts(robot, options)
        return max(1, math.ceil(expected / per_pose))
    if method in ("linear-distance", "linear-residue"):
        rows, n_free = _linear_counts(robot, method, options)
        return None if rows <= 0 else max(1, math.ceil(n_free / rows))
    if method == "end-effector":
        v = options.get("min_poses", 3)
        return v if isinstance(v, int) and not isinstance(v, bool) and v > 0 else None
    return None


def _nonlinear_counts(robot: Robot, options: dict[str, Any]) -> tuple[int, int]:
    """(observable parameters, distance equations per pose) as the nonlinear model counts
    them: with the leg-end distances identified unless ``options.distances`` is nominal."""
    from calibration.nonlinear import observable_count

    return observable_count(robot, options.get("distances") != "nominal")


def _linear_counts(robot: Robot, method: str, options: dict[str, Any]) -> tuple[int, int]:
    """(equations per pose, free parameters) as the linear methods' set-up counts them."""
    import numpy as np

    from calibration import gauge as gg
    from calibration import linear
    from calibration.error_model import ParameterLayout

    opts = linear.checked_options({k: v for k, v in options.items() if k != "validation"})
    start = robot.replace(leg_end_distances=np.asarray(robot.distances, dtype=float).copy())
    layout = ParameterLayout.for_robot(start, distances=True)
    L = float(opts["length_scale"] or linear.length_scale(start))
    scale = linear.metric_scale(layout, L)
    C = None
    if opts["gauge"] == "scale" and bool(np.all(start.revolute_mask)):
        ds = layout.distances_slice()
        C = gg.scale_constraint(layout.n_params, np.arange(ds.start, ds.stop))
    n_free = int(gg.Gauge.make(scale, C).Z.shape[1])
    rows = start.n_legs if method == "linear-distance" else int(start.passive_mask.sum())
    return rows, n_free


def pose_shortfall(
    robot: Robot, method: str, n_poses: int, options: dict[str, Any] | None = None
) -> str | None:
    """The calibration code's refusal for ``n_poses`` poses, or None when they are enough."""
    try:
        need = minimum_poses(robot, method, options)
    except Exception:  # bad options etc.: the method reports them itself when it runs
        return None
    if need is None or n_poses >= need:
        return None
    if method == "nonlinear":
        expected, per_pose = _nonlinear_counts(robot, options or {})
        return (
            f"{n_poses} poses give {n_poses * per_pose} distance equations for {expected} "
            f"observable parameters; at least {need} poses are needed (30 or more recommended)"
        )
    if method in ("linear-distance", "linear-residue"):
        rows, n_free = _linear_counts(robot, method, options or {})
        return (
            f"{n_poses} poses give {n_poses * rows} equations for {n_free} free "
            f"parameters; at least {need} poses are needed"
        )
    return (
        f"{n_poses} poses; end-effector calibration needs at least {need} "
        "(more than 10 with measurement noise, section 6.1.4)"
    )


#: :func:`calibration.integrated`'s refusal of sessions without measured tool poses.
NO_TOOL_POSES = (
    "integrated calibration needs at least one end-effector session with measured "
    "tool poses T_{B0,E} (they fix the scale, T_{B0,B} and T_{A,E})"
)


def kind_shortfall(method: str, kinds: list[str]) -> str | None:
    """The calibration code's refusal of sessions of these ``kinds`` for ``method``, or None:
    ``integrated`` needs an end-effector session (its tool poses fix the scale)."""
    if method == "integrated" and "end-effector" not in kinds:
        return NO_TOOL_POSES
    return None
