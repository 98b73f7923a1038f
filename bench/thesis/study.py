"""The section 6.1 simulation study (Figs. 6.3-6.10): the computation, as plain data.

:func:`run_study` draws the seeded data sets, calibrates with the public
interface (:func:`calibration.api.calibrate`, methods ``nonlinear``,
``linear-distance``, ``linear-residue``, ``end-effector``) and scores with
:func:`calibration.metrics.evaluate` (eqs. 5.34, 5.49, 5.61, 5.62). It returns
a :class:`Study` of numbers, lists and dicts only, so that the figures
(:mod:`bench.thesis.plots`) and the report (:mod:`bench.thesis.report`) are
pure functions of it and ``tests/calibration/test_reproduction.py`` can run it
on a tiny configuration. Every random draw is seeded (pose sampling and noise
by :func:`calibration.simulation.simulate_session`'s ``seed``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from bench import beyond_thesis
from calibration.api import CalibrationError, CalibrationResult, calibrate
from calibration.metrics import evaluate, leg_end_distance_errors
from calibration.session import Session
from calibration.simulation import (
    Noise,
    NoiseModel,
    PoseRanges,
    make_true_robot,
    simulate_session,
    thesis_true_errors,
)
from kinematics import se3
from kinematics.examples import thesis_robot
from kinematics.robot import Robot

SELF_METHODS = ("nonlinear", "linear-distance", "linear-residue")
LEG = "leg_end_distance_error_mm"
RES = "passive_residue"
# the methods' history metrics (CalibrationResult.history), per iteration
LEG_H = "mean_leg_end_distance_error_mm"
RES_H = "rms_passive_residue_rad"


# ------------------------------------------------------------------------ configuration
# ------------------------------------------------------------------------ configuration
@dataclass(frozen=True)
class StudyConfig:
    """Sizes and seeds of the study (defaults: the thesis's settings where it gives them).

    Attributes
    ----------
    nonlinear_poses : int
        Calibration poses of the nonlinear model (section 6.1.1: 60).
    linear_poses : int
        Calibration poses of the linear models (section 6.1.2: 120).
    validation_poses : int
        Held-out poses for checking (section 6.1.2: "120 arbitrary points").
    pose_counts : tuple of int
        Calibration pose counts of Figs. 6.6 / 6.8.
    seeds : tuple of int
        Seeds of the pose-count studies (mean and spread over them).
    encoder_noise : float
        Half-width of the uniform passive-encoder noise, rad (section 6.1: 0.002).
    ee_ideal_poses : int
        Poses of the noise-free end-effector calibration (section 6.1.4: 3).
    ee_poses, ee_validation_poses : int
        Calibration and verification groups with CMM noise (section 6.1.4: 50 + 50).
    ee_pose_counts : tuple of int
        Calibration pose counts of Fig. 6.10.
    cmm_position, cmm_orientation : float
        Half-widths of eq. 6.1's uniform noise, mm and rad (section 6.1.4: 1, 0.001).
    seed : int
        Seed of the single-run figures (6.3-6.5, 6.7, 6.9).
    """

    nonlinear_poses: int = 60
    linear_poses: int = 120
    validation_poses: int = 120
    pose_counts: tuple[int, ...] = (10, 15, 20, 25, 30, 40, 50, 80, 120)
    seeds: tuple[int, ...] = (1, 2, 3, 4, 5)
    encoder_noise: float = 0.002
    ee_ideal_poses: int = 3
    ee_poses: int = 50
    ee_validation_poses: int = 50
    ee_pose_counts: tuple[int, ...] = (3, 4, 5, 7, 10, 15, 20, 30, 40, 50)
    cmm_position: float = 1.0
    cmm_orientation: float = 0.001
    seed: int = 1
    methods: tuple[str, ...] = SELF_METHODS
    range_scales: tuple[float, ...] = (0.5, 0.75, 1.0, 1.25, 1.5, 2.0)

    @classmethod
    def tiny(cls) -> StudyConfig:
        """A few-second configuration (smoke test, ``--quick``)."""
        return cls(
            nonlinear_poses=30,
            linear_poses=30,
            validation_poses=30,
            pose_counts=(20, 60),
            seeds=(1, 2),
            ee_poses=12,
            ee_validation_poses=20,
            ee_pose_counts=(3, 20),
            range_scales=(0.5, 1.0),
        )


@dataclass
class Study:
    """Everything the report shows (plain numbers, lists and dicts)."""

    config: StudyConfig
    initial: dict[str, float] = field(default_factory=dict)
    convergence: dict[str, dict[str, Any]] = field(default_factory=dict)
    per_pose: dict[str, dict[str, list[list[float]]]] = field(default_factory=dict)
    pose_study: dict[str, dict[int, list[dict[str, float] | str]]] = field(default_factory=dict)
    floors: dict[str, float] = field(default_factory=dict)
    ee: dict[str, dict[str, Any]] = field(default_factory=dict)
    ee_pose_study: dict[int, list[dict[str, float] | str]] = field(default_factory=dict)
    ee_floor: dict[str, float] = field(default_factory=dict)
    sensitivity: list[dict[str, Any]] = field(default_factory=list)
    beyond: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0


# ---------------------------------------------------------------------------- helpers
def _encoder_noise(cfg: StudyConfig) -> NoiseModel:
    return NoiseModel(passive=Noise("uniform", cfg.encoder_noise))


def _cmm_noise(cfg: StudyConfig) -> NoiseModel:
    return NoiseModel(
        cmm_position=Noise("uniform", cfg.cmm_position),
        cmm_orientation=Noise("uniform", cfg.cmm_orientation),
    )


def _noise_free(s: Session) -> Session:
    """The same poses with the noise-free readings (``meta['q_true']``)."""
    return replace(s, q=np.asarray(s.meta["q_true"], dtype=float))


def _summ(robot: Robot, sessions: Sequence[Session]) -> dict[str, float]:
    """Mean leg-end distance error (eq. 5.34, mm), rms and mean passive residue (eq. 5.49)."""
    ev = evaluate(robot, sessions)
    return {
        "leg_mm": float(ev[LEG]["mean"]),
        "residue_rms": float(ev[RES]["rms"]),
        "residue_mean": float(ev[RES]["mean"]),
        "fk_failures": float(ev["passive_fk_failures"]),
    }


def _history(res: CalibrationResult) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {}
    for e in res.history:
        out.setdefault(e.metric, []).append(float(e.value))
    return out


def _self_run(
    nominal: Robot, true: Robot, method: str, cal: Session, val: Session
) -> dict[str, Any]:
    """Calibrate with ``method`` on ``cal`` and score on ``cal``, ``val`` and noise-free ``val``."""
    t0 = time.perf_counter()
    res = calibrate(nominal, [cal], method)
    wall = time.perf_counter() - t0
    return {
        "history": _history(res),
        "status": str(res.diagnostics.get("status", "")),
        "iterations": int(res.diagnostics.get("iterations", len(res.history))),
        "rank": res.diagnostics.get("rank"),
        "identification_s": float(res.timings.get("identification_s", wall)),
        "wall_s": wall,
        "cal_before": _summ(nominal, [cal]),
        "cal_after": _summ(res.robot, [cal]),
        "val_before": _summ(nominal, [val]),
        "val_after": _summ(res.robot, [val]),
        "val_clean_after": _summ(res.robot, [_noise_free(val)]),
        "val_true": _summ(true, [val]),
        "robot": res.robot,
    }


def _ee_scores(robot: Robot, s: Session) -> dict[str, float]:
    ev = evaluate(robot, [s])
    return {
        "pos_mm": float(ev["tool_position_deviation_mm"]["mean"]),
        "rot_rad": float(ev["tool_orientation_deviation_rad"]["mean"]),
        "rot_frob": float(ev["tool_orientation_deviation_frobenius"]["mean"]),
    }


def _ee_run(nominal: Robot, true: Robot, cal: Session, val: Session | None) -> dict[str, Any]:
    t0 = time.perf_counter()
    res = calibrate(nominal, [cal], "end-effector")
    wall = time.perf_counter() - t0
    hist = _history(res)
    out: dict[str, Any] = {
        "history_pos": hist.get("position_deviation_mm", []),
        "history_rot": hist.get("orientation_deviation", []),
        "status": str(res.diagnostics.get("status", "")),
        "identification_s": float(res.timings.get("identification_s", wall)),
        "cal_before": _ee_scores(nominal, cal),
        "cal_after": _ee_scores(res.robot, cal),
        "recovered": _ee_recovery(nominal, res.robot, true),
    }
    if val is not None:
        out["val_before"] = _ee_scores(nominal, val)
        out["val_after"] = _ee_scores(res.robot, val)
        out["val_true"] = _ee_scores(true, val)
    return out


def _ee_recovery(nominal: Robot, calibrated: Robot, true: Robot) -> dict[str, float]:
    """Largest difference between identified and true T_{B0,B}, T_{A,E} (Table 6.2 check)."""
    out: dict[str, float] = {}
    for name in ("T_world_base", "T_platform_tool"):
        Tc = np.asarray(getattr(calibrated, name), dtype=float)
        Tt = np.asarray(getattr(true, name), dtype=float)
        Tn = np.asarray(getattr(nominal, name), dtype=float)
        ident = se3.log(Tc @ np.linalg.inv(Tn))
        preset = se3.log(Tt @ np.linalg.inv(Tn))
        out[name] = float(np.abs(ident - preset).max())
    return out


# ------------------------------------------------------------------------ the study
def run_study(cfg: StudyConfig | None = None, log: bool = False) -> Study:
    """Run the section 6.1 simulation study with ``cfg`` (seeded) and return the numbers.

    The steps fill disjoint fields of the :class:`Study`; ``log`` prints a line
    with the elapsed time after each.
    """
    cfg = cfg or StudyConfig()
    t_start = time.perf_counter()
    st = Study(config=cfg)
    nominal = thesis_robot()
    true = make_true_robot(nominal, thesis_true_errors())
    steps: tuple[tuple[str, Callable[[Study, Robot, Robot], None]], ...] = (
        ("convergence (Figs. 6.3-6.5, 6.7)", _convergence),
        ("pose study (Figs. 6.6, 6.8)", _pose_study),
        ("end-effector (Figs. 6.9, 6.10)", _end_effector),
        ("pose-distribution sensitivity", _sensitivity),
        ("integrated calibration (beyond the thesis)", _beyond),
    )
    for name, step in steps:
        step(st, nominal, true)
        if log:
            print(f"[{time.perf_counter() - t_start:6.1f} s] {name} done", flush=True)
    st.seconds = time.perf_counter() - t_start
    return st


def _convergence(st: Study, nominal: Robot, true: Robot) -> None:
    """Figs. 6.3-6.5, 6.7: every method on one data set, ideal and noisy."""
    cfg = st.config
    val = simulate_session(true, cfg.validation_poses, 1000 + cfg.seed, noise=_encoder_noise(cfg))
    for cond, noise in (("ideal", None), ("noisy", _encoder_noise(cfg))):
        for method in cfg.methods:
            n = cfg.nonlinear_poses if method == "nonlinear" else cfg.linear_poses
            cal = simulate_session(true, n, cfg.seed, noise=noise)
            run = _self_run(nominal, true, method, cal, val)
            if method == "nonlinear":
                before = leg_end_distance_errors(nominal, cal.q)
                after = leg_end_distance_errors(run["robot"], cal.q)
                st.per_pose[cond] = {"before": before.tolist(), "after": after.tolist()}
            del run["robot"]
            run["poses"] = n
            st.convergence[f"{method}/{cond}"] = run
    st.initial = {
        "leg_mm_60": st.convergence[f"{cfg.methods[0]}/ideal"]["cal_before"]["leg_mm"],
        "val_leg_mm": _summ(nominal, [val])["leg_mm"],
        "val_residue_rms": _summ(nominal, [val])["residue_rms"],
    }


def _pose_study(st: Study, nominal: Robot, true: Robot) -> None:
    """Figs. 6.6, 6.8: held-out error against the number of calibration poses, per seed."""
    cfg = st.config
    vals = {
        s: simulate_session(true, cfg.validation_poses, 1000 + s, noise=_encoder_noise(cfg))
        for s in cfg.seeds
    }
    floor_leg, floor_res = [], []
    for s in cfg.seeds:
        f = _summ(true, [vals[s]])
        floor_leg.append(f["leg_mm"])
        floor_res.append(f["residue_rms"])
    st.floors = {"leg_mm": float(np.mean(floor_leg)), "residue_rms": float(np.mean(floor_res))}
    for method in cfg.methods:
        st.pose_study[method] = {}
        for n in cfg.pose_counts:
            rows: list[dict[str, float] | str] = []
            for s in cfg.seeds:
                cal = simulate_session(true, n, s, noise=_encoder_noise(cfg))
                try:
                    t0 = time.perf_counter()
                    res = calibrate(nominal, [cal], method)
                    wall = time.perf_counter() - t0
                except CalibrationError as exc:
                    rows.append(f"refused: {exc.reason}")
                    continue
                row = {f"val_{k}": v for k, v in _summ(res.robot, [vals[s]]).items()}
                row.update(
                    {f"clean_{k}": v for k, v in _summ(res.robot, [_noise_free(vals[s])]).items()}
                )
                row["cal_leg_mm"] = _summ(res.robot, [cal])["leg_mm"]
                row["identification_s"] = float(res.timings.get("identification_s", wall))
                rows.append(row)
            st.pose_study[method][n] = rows


def _ee_session(true: Robot, cfg: StudyConfig, n: int, seed: int, noisy: bool = True) -> Session:
    """``n`` end-effector poses with the platform poses known (section 6.1.4)."""
    return simulate_session(
        true,
        n,
        seed,
        kind="end-effector",
        noise=_cmm_noise(cfg) if noisy else None,
        known_platform_poses=True,
    )


def _end_effector(st: Study, nominal: Robot, true: Robot) -> None:
    """Figs. 6.9, 6.10: end-effector calibration, ideal, noisy and against the pose count."""
    cfg = st.config
    ee_ideal = _ee_session(true, cfg, cfg.ee_ideal_poses, cfg.seed, noisy=False)
    st.ee["ideal"] = _ee_run(nominal, true, ee_ideal, None)
    ee_val = _ee_session(true, cfg, cfg.ee_validation_poses, 2000 + cfg.seed)
    ee_cal = _ee_session(true, cfg, cfg.ee_poses, cfg.seed)
    st.ee["noisy"] = _ee_run(nominal, true, ee_cal, ee_val)
    ee_vals = {s: _ee_session(true, cfg, cfg.ee_validation_poses, 2000 + s) for s in cfg.seeds}
    fl = [_ee_scores(true, ee_vals[s]) for s in cfg.seeds]
    st.ee_floor = {k: float(np.mean([f[k] for f in fl])) for k in fl[0]}
    for n in cfg.ee_pose_counts:
        rows: list[dict[str, float] | str] = []
        for s in cfg.seeds:
            cal = _ee_session(true, cfg, n, s)
            try:
                res = calibrate(nominal, [cal], "end-effector")
            except CalibrationError as exc:
                rows.append(f"refused: {exc.reason}")
                continue
            rows.append(_ee_scores(res.robot, ee_vals[s]))
        st.ee_pose_study[n] = rows


def _sensitivity(st: Study, nominal: Robot, true: Robot) -> None:
    """The unknown pose distribution: scale the sampling box around home."""
    cfg = st.config
    base = PoseRanges()
    for scale in cfg.range_scales:
        ranges = PoseRanges(
            position=tuple(scale * x for x in base.position),  # type: ignore[arg-type]
            rotation=tuple(scale * x for x in base.rotation),  # type: ignore[arg-type]
        )
        srow: dict[str, Any] = {"scale": float(scale)}
        try:
            cal = simulate_session(
                true, cfg.linear_poses, cfg.seed, noise=_encoder_noise(cfg), ranges=ranges
            )
        except ValueError as exc:
            srow["error"] = str(exc)
            st.sensitivity.append(srow)
            continue
        srow["before_leg_mm"] = _summ(nominal, [_noise_free(cal)])["leg_mm"]
        srow["before_residue_rms"] = _summ(nominal, [_noise_free(cal)])["residue_rms"]
        srow["floor_leg_mm"] = _summ(true, [cal])["leg_mm"]
        try:
            res = calibrate(nominal, [cal], "linear-distance")
            srow["after_leg_mm"] = _summ(res.robot, [cal])["leg_mm"]
        except CalibrationError as exc:
            srow["error"] = f"refused: {exc.reason}"
        st.sensitivity.append(srow)


def _beyond(st: Study, nominal: Robot, true: Robot) -> None:
    """Beyond the thesis: the same data routes as bench/beyond_thesis.py goal 1."""
    st.beyond = beyond_thesis.goal1(nominal, true, list(st.config.seeds))


def stats(rows: Sequence[dict[str, float] | str], key: str) -> dict[str, float]:
    """Mean, min, max of ``key`` over the successful rows; ``n`` successes, ``refused`` count."""
    vals = np.array([r[key] for r in rows if isinstance(r, dict)], dtype=float)
    refused = sum(1 for r in rows if isinstance(r, str))
    if vals.size == 0:
        nan = float("nan")
        return {"mean": nan, "min": nan, "max": nan, "n": 0, "refused": refused}
    return {
        "mean": float(vals.mean()),
        "min": float(vals.min()),
        "max": float(vals.max()),
        "n": int(vals.size),
        "refused": refused,
    }
