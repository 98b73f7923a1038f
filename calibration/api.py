"""One interface for every identification method.

``calibrate(robot, sessions, method=..., options=..., progress=...)`` runs a
registered method and returns a :class:`CalibrationResult`. A method is a
callable ``(robot, sessions, options, progress) -> CalibrationResult``
registered with :func:`register`. ``progress`` is called once per iteration
with a :class:`ProgressEvent`; if it returns ``False`` the method stops at
that iteration and raises :class:`Cancelled` (the service uses this for
cancel and time limits).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from calibration.session import Session
from kinematics.robot import Robot

RESULT_FORMAT = "parcal.result/1"


class CalibrationError(ValueError):
    """Bad input or degenerate data for a calibration, in words a user understands.

    ``field`` names the offending input (e.g. ``sessions[0].joint_values``).
    """

    def __init__(self, message: str, field: str = "") -> None:
        super().__init__(f"{field}: {message}" if field else message)
        self.field = field
        self.reason = message


class Cancelled(RuntimeError):
    """Raised when the progress callback asked the method to stop."""


@dataclass(frozen=True)
class ProgressEvent:
    """One iteration of a method: ``metric`` is the name of the tracked quantity."""

    method: str
    iteration: int
    metric: str
    value: float


ProgressCallback = Callable[[ProgressEvent], "bool | None"]


@dataclass(eq=False)
class CalibrationResult:
    """What every method returns.

    Attributes
    ----------
    method : str
    robot : Robot
        The calibrated robot.
    nominal : Robot
        The robot the method started from.
    history : list of ProgressEvent
        Convergence history (one entry per iteration and metric).
    metrics : dict
        ``{"calibration": {...}, "validation": {...}}`` with the metrics of
        eqs. 5.34, 5.49, 5.61, 5.62 before and after.
    diagnostics : dict
        Rank, condition number, singular values, gauge, iterations, status.
    residuals : array, shape (P,)
        Per-pose residual of the method's objective on the calibration data.
    outliers : list of int
        Indices (into the concatenated calibration poses) flagged and left out.
    identified : dict
        Identified errors against the nominal model (log(T_c T_n^-1) per dyad...).
    timings : dict
        ``identification_s`` at least.
    """

    method: str
    robot: Robot
    nominal: Robot
    history: list[ProgressEvent] = field(default_factory=list)
    metrics: dict[str, Any] = field(default_factory=dict)
    diagnostics: dict[str, Any] = field(default_factory=dict)
    residuals: np.ndarray = field(default_factory=lambda: np.zeros(0))
    outliers: list[int] = field(default_factory=list)
    identified: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)


class Method(Protocol):
    def __call__(
        self,
        robot: Robot,
        sessions: Sequence[Session],
        options: dict[str, Any],
        progress: ProgressCallback | None,
    ) -> CalibrationResult: ...


_METHODS: dict[str, Method] = {}


def register(name: str) -> Callable[[Method], Method]:
    """Decorator: register a method under ``name``."""

    def deco(fn: Method) -> Method:
        _METHODS[name] = fn
        return fn

    return deco


def methods() -> list[str]:
    """Names of the registered methods."""
    load_builtin_methods()
    return sorted(_METHODS)


def load_builtin_methods() -> None:
    """Import the built-in method modules, which register themselves (idempotent).

    Workers call it once at start so the first job does not pay for the imports.
    """
    import importlib

    for mod in (
        "calibration.linear",
        "calibration.nonlinear",
        "calibration.end_effector",
        "calibration.integrated",
    ):
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as exc:  # a method module not written yet
            if exc.name != mod:
                raise


def calibrate(
    robot: Robot,
    sessions: Sequence[Session],
    method: str,
    options: dict[str, Any] | None = None,
    progress: ProgressCallback | None = None,
) -> CalibrationResult:
    """Run identification method ``method`` on ``sessions`` starting from ``robot``."""
    load_builtin_methods()
    if method not in _METHODS:
        raise CalibrationError(
            f"unknown method {method!r}; known: {', '.join(sorted(_METHODS))}", field="method"
        )
    if not sessions:
        raise CalibrationError("at least one session is needed", field="sessions")
    return _METHODS[method](robot, list(sessions), dict(options or {}), progress)


def report(
    progress: ProgressCallback | None, history: list[ProgressEvent], event: ProgressEvent
) -> None:
    """Record ``event`` and pass it to ``progress``; raise :class:`Cancelled` if it says stop."""
    history.append(event)
    if progress is not None and progress(event) is False:
        raise Cancelled(f"{event.method} cancelled at iteration {event.iteration}")
