"""Input checks and result pieces shared by the calibration methods.

One place for what :mod:`calibration.linear`, :mod:`calibration.nonlinear` and
:mod:`calibration.end_effector` all check about their input (the sessions'
joint readings, the options dictionary) and for the parts of the result they
assemble alike (validation sessions, the before / after metrics layout, the
registered entry point). Every check raises
:class:`calibration.api.CalibrationError` naming the field; the messages are
the ones the methods gave before these checks were shared (the methods'
tests and the CLI's one-line errors rely on them), hence the two styles of
:func:`joint_values`.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from calibration.api import (
    CalibrationError,
    CalibrationResult,
    Method,
    ProgressCallback,
    ProgressEvent,
)
from calibration.gauge import single_threaded_blas
from calibration.session import Session
from kinematics.robot import Robot
from kinematics.se3 import Array

__all__ = [
    "before_after",
    "joint_matrix",
    "joint_values",
    "merge_options",
    "non_negative_number",
    "positive_int",
    "positive_number",
    "require_sessions",
    "single_threaded",
    "validation_sessions",
]

#: How a joint-reading error is reported: ``"pose-in-field"`` puts the bad pose
#: into the field path (``sessions[1].joint_values[3]: contains NaN or inf``),
#: ``"pose-in-message"`` into the reason (``sessions[1].joint_values: pose 3 ...``).
JointStyle = Literal["pose-in-field", "pose-in-message"]


# ------------------------------------------------------------------ sessions
def require_sessions(sessions: Sequence[Any], name: str = "sessions") -> None:
    """Raise if ``sessions`` is empty (field ``name``)."""
    if len(sessions) == 0:
        raise CalibrationError("at least one session is needed", field=name)


def joint_matrix(
    robot: Robot, q: Any, fld: str, style: JointStyle = "pose-in-message", detail: bool = False
) -> Array:
    """One session's joint readings as a finite (P, n_joints) array.

    Parameters
    ----------
    q : array-like
        Readings, rad / mm.
    fld : str
        Field path of ``q`` in the input (``sessions[0].joint_values``).
    style : {"pose-in-message", "pose-in-field"}
        Where the index of the first non-finite pose is reported (see :data:`JointStyle`).
    detail : bool
        With "pose-in-message": name the robot in the shape error and count the
        non-finite poses.

    Raises
    ------
    CalibrationError
        Wrong shape or joint count; NaN / inf (with the first such pose).
    """
    qa = np.asarray(q, dtype=float)
    n = robot.n_joints
    if style == "pose-in-field":
        if qa.ndim != 2:
            raise CalibrationError(f"must be (poses, joints), got shape {qa.shape}", field=fld)
        if qa.shape[1] != n:
            raise CalibrationError(
                f"{qa.shape[1]} joint values per pose, robot {robot.name!r} has {n}", field=fld
            )
    elif qa.ndim != 2 or qa.shape[1] != n:
        hint = f" for robot {robot.name or '?'} ({robot.n_legs} legs, {n} joints)" if detail else ""
        raise CalibrationError(f"shape {tuple(qa.shape)}, must be (poses, {n}){hint}", field=fld)
    bad = np.flatnonzero(~np.all(np.isfinite(qa), axis=1))
    if bad.size:
        if style == "pose-in-field":
            raise CalibrationError("contains NaN or inf", field=f"{fld}[{int(bad[0])}]")
        count = f" ({bad.size} such poses)" if detail else ""
        raise CalibrationError(f"pose {int(bad[0])} contains NaN or inf{count}", field=fld)
    return qa


def joint_values(
    robot: Robot,
    sessions: Sequence[Session],
    name: str = "sessions",
    style: JointStyle = "pose-in-message",
    detail: bool = False,
) -> Array:
    """Concatenated, checked joint readings of all sessions: (P, n_joints).

    Fields are ``{name}[s].joint_values``; see :func:`joint_matrix` for
    ``style`` and ``detail``.
    """
    require_sessions(sessions, name)
    blocks = [
        joint_matrix(robot, sess.q, f"{name}[{s}].joint_values", style, detail)
        for s, sess in enumerate(sessions)
    ]
    return np.concatenate(blocks, axis=0)


def validation_sessions(val: Session | Sequence[Session] | None) -> list[Session] | None:
    """The ``options.validation`` value as a list of sessions (None when not given)."""
    if val is None:
        return None
    return [val] if isinstance(val, Session) else list(val)


# ------------------------------------------------------------------- options
def merge_options(options: dict[str, Any], defaults: dict[str, Any]) -> dict[str, Any]:
    """``{**defaults, **options}``; an unknown key raises naming ``options.<key>``."""
    unknown = sorted(set(options) - set(defaults))
    if unknown:
        raise CalibrationError(
            f"unknown option {unknown[0]!r}; known: {', '.join(sorted(defaults))}",
            field=f"options.{unknown[0]}",
        )
    return {**defaults, **options}


def _finite_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and bool(np.isfinite(v))


def positive_number(opt: dict[str, Any], key: str) -> None:
    """``opt[key]`` must be a finite number > 0 (field ``options.<key>``)."""
    v = opt[key]
    if not _finite_number(v) or v <= 0:
        raise CalibrationError(f"must be a positive number, got {v!r}", field=f"options.{key}")


def non_negative_number(opt: dict[str, Any], key: str) -> None:
    """``opt[key]`` must be a finite number >= 0 (field ``options.<key>``)."""
    v = opt[key]
    if not _finite_number(v) or v < 0:
        raise CalibrationError(f"must be a non-negative number, got {v!r}", field=f"options.{key}")


def positive_int(opt: dict[str, Any], key: str) -> None:
    """``opt[key]`` must be an integer >= 1 (not a bool; field ``options.<key>``)."""
    v = opt[key]
    if not isinstance(v, int) or isinstance(v, bool) or v < 1:
        raise CalibrationError(f"must be a positive integer, got {v!r}", field=f"options.{key}")


# -------------------------------------------------------------------- result
def single_threaded(method: Method) -> Method:
    """Decorator: run a registered method with BLAS limited to one thread.

    See :func:`calibration.gauge.single_threaded_blas` (small problems on a
    shared 2-core machine: threads only contend).
    """

    @functools.wraps(method)
    def run(
        robot: Robot,
        sessions: Sequence[Session],
        options: dict[str, Any],
        progress: ProgressCallback | None,
    ) -> CalibrationResult:
        with single_threaded_blas():
            return method(robot, sessions, options, progress)

    return run


def before_after(
    calibration: tuple[dict[str, Any], dict[str, Any]],
    validation: tuple[dict[str, Any], dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """The ``metrics`` layout of every method.

    ``{"calibration": {"before": ..., "after": ...}, "validation": {...}}``,
    the validation part empty when there are no held-out sessions.
    """
    out: dict[str, Any] = {
        "calibration": {"before": calibration[0], "after": calibration[1]},
        "validation": {},
    }
    if validation is not None:
        out["validation"] = {"before": validation[0], "after": validation[1]}
    return out


@dataclass
class Run:
    """What every method keeps while it runs: its progress history and its clock.

    ``history`` collects the :class:`ProgressEvent` of every iteration (the method's
    ``progress`` callback sees them too); :meth:`identified` stops the identification
    clock; :meth:`result` builds the :class:`CalibrationResult` with both.
    """

    method: str
    nominal: Robot
    history: list[ProgressEvent] = field(default_factory=list)
    t0: float = field(default_factory=time.perf_counter)
    identification_s: float | None = None

    def identified(self) -> None:
        """Stop the identification clock (the metrics computed after it do not count)."""
        self.identification_s = time.perf_counter() - self.t0

    def result(
        self,
        robot: Robot,
        metrics: dict[str, Any],
        diagnostics: dict[str, Any],
        residuals: Array,
        outliers: Sequence[int] | NDArray[np.integer[Any]],
        identified: dict[str, Any],
    ) -> CalibrationResult:
        """The result of this run: calibrated ``robot`` (the nominal one is ``self.nominal``),
        ``metrics`` (:func:`before_after`), per-pose ``residuals``, the indices of the
        ``outliers`` and the ``identified`` parameters."""
        seconds = self.identification_s
        if seconds is None:
            seconds = time.perf_counter() - self.t0
        return CalibrationResult(
            method=self.method,
            robot=robot,
            nominal=self.nominal,
            history=self.history,
            metrics=metrics,
            diagnostics=diagnostics,
            residuals=residuals,
            outliers=[int(i) for i in outliers],
            identified=identified,
            timings={"identification_s": seconds},
        )
