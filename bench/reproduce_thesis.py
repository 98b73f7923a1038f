"""Reproduce the simulation study of section 6.1 (Figs. 6.3-6.10) and write the report.

Run: ``.venv/bin/python bench/reproduce_thesis.py`` (from the repository root).
Writes ``docs/thesis-reproduction.md`` and ``docs/img/repro-*.png`` and prints
how long it ran. Options: ``--quick`` (small configuration, for trying things
out), ``--out-dir DIR`` (default: the repository's ``docs``).

The study uses only the public interfaces: :func:`calibration.api.calibrate`
(methods ``nonlinear``, ``linear-distance``, ``linear-residue``,
``end-effector``), :mod:`calibration.simulation` (the true robot from the
Tables 6.1-6.2 preset errors, seeded in-workspace poses, encoder and CMM
noise) and :func:`calibration.metrics.evaluate` (eqs. 5.34, 5.49, 5.61,
5.62).

The computation (:func:`run_study`) is separate from the rendering
(:func:`render_plots`, :func:`render_markdown`) so that
``tests/calibration/test_reproduction.py`` can run it on a tiny configuration.
Every random draw is seeded (pose sampling and noise by
:func:`calibration.simulation.simulate_session`'s ``seed``).
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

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

REPO = Path(__file__).resolve().parents[1]
SELF_METHODS = ("nonlinear", "linear-distance", "linear-residue")
LEG = "leg_end_distance_error_mm"
RES = "passive_residue"

# ------------------------------------------------------------------ the thesis's numbers
# Quoted from section 6.1 of the seed text (figure labels and the running text).
THESIS: dict[str, Any] = {
    "fig6_3": {"poses": 60, "before_mm": "about 20", "after_mm": "less than 0.15"},
    "fig6_4": {"poses": 60, "before_mm": "about 25", "after_mm": "0.5"},
    # Fig. 6.5, linear model (i), 120 poses, average leg-end distance error per iteration
    "fig6_5a": [29.538, 2.416, 0.044, 9.82e-6, 7.03e-12],
    "fig6_5b": [29.480, 2.414, 0.471, 0.469, 0.469],
    # Fig. 6.7, linear model (ii), average passive-joint measurement residue (rad)
    "fig6_7a": [0.0606, 0.0101, 0.00265, 6.79e-5, 1.39e-7],
    "fig6_7b": [0.0620, 0.00596, 0.00249, 0.00142, 0.00142],
    # Fig. 6.9, end-effector calibration (quantified deviations, eqs. 5.61-5.62)
    "fig6_9a_rot": [0.0142, 0.00126, 2.40e-7, 5.74e-15],
    "fig6_9a_pos": [24.275, 0.872, 0.35e-10, 1.79e-11],
    "fig6_9b_rot": [0.1029, 0.000436, 0.000423, 0.000422],
    "fig6_9b_pos": [26.228, 1.0515, 1.0507, 1.0506],
    "timing_nonlinear": "about 17 hours (Mathematica 3.0, Pentium II 233 MHz, Complex method)",
    "timing_linear": "about 5 minutes (same computer)",
}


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
    """Run the section 6.1 simulation study with ``cfg`` (seeded) and return the numbers."""
    cfg = cfg or StudyConfig()
    t_start = time.perf_counter()
    st = Study(config=cfg)
    nominal = thesis_robot()
    true = make_true_robot(nominal, thesis_true_errors())

    def say(msg: str) -> None:
        if log:
            print(f"[{time.perf_counter() - t_start:6.1f} s] {msg}", flush=True)

    # --- Figs. 6.3-6.5, 6.7: convergence on one data set, ideal and noisy
    val = simulate_session(true, cfg.validation_poses, 1000 + cfg.seed, noise=_encoder_noise(cfg))
    for cond, noise in (("ideal", None), ("noisy", _encoder_noise(cfg))):
        for method in cfg.methods:
            n = cfg.nonlinear_poses if method == "nonlinear" else cfg.linear_poses
            cal = simulate_session(true, n, cfg.seed, noise=noise)
            key = f"{method}/{cond}"
            run = _self_run(nominal, true, method, cal, val)
            if method == "nonlinear":
                before = leg_end_distance_errors(nominal, cal.q)
                after = leg_end_distance_errors(run["robot"], cal.q)
                st.per_pose[cond] = {"before": before.tolist(), "after": after.tolist()}
            del run["robot"]
            run["poses"] = n
            st.convergence[key] = run
            say(f"{key}: {run['cal_before']['leg_mm']:.3f} -> {run['cal_after']['leg_mm']:.3g} mm")
    st.initial = {
        "leg_mm_60": st.convergence[f"{cfg.methods[0]}/ideal"]["cal_before"]["leg_mm"],
        "val_leg_mm": _summ(nominal, [val])["leg_mm"],
        "val_residue_rms": _summ(nominal, [val])["residue_rms"],
    }

    # --- Figs. 6.6, 6.8: held-out error against the number of calibration poses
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
        say(f"pose study {method} done")

    # --- Figs. 6.9, 6.10: end-effector calibration (platform poses known, section 6.1.4)
    ee_ideal = simulate_session(
        true, cfg.ee_ideal_poses, cfg.seed, kind="end-effector", known_platform_poses=True
    )
    st.ee["ideal"] = _ee_run(nominal, true, ee_ideal, None)
    ee_val = simulate_session(
        true,
        cfg.ee_validation_poses,
        2000 + cfg.seed,
        kind="end-effector",
        noise=_cmm_noise(cfg),
        known_platform_poses=True,
    )
    ee_cal = simulate_session(
        true,
        cfg.ee_poses,
        cfg.seed,
        kind="end-effector",
        noise=_cmm_noise(cfg),
        known_platform_poses=True,
    )
    st.ee["noisy"] = _ee_run(nominal, true, ee_cal, ee_val)
    ee_vals = {
        s: simulate_session(
            true,
            cfg.ee_validation_poses,
            2000 + s,
            kind="end-effector",
            noise=_cmm_noise(cfg),
            known_platform_poses=True,
        )
        for s in cfg.seeds
    }
    fl = [_ee_scores(true, ee_vals[s]) for s in cfg.seeds]
    st.ee_floor = {k: float(np.mean([f[k] for f in fl])) for k in fl[0]}
    for n in cfg.ee_pose_counts:
        rows = []
        for s in cfg.seeds:
            cal = simulate_session(
                true, n, s, kind="end-effector", noise=_cmm_noise(cfg), known_platform_poses=True
            )
            try:
                res = calibrate(nominal, [cal], "end-effector")
            except CalibrationError as exc:
                rows.append(f"refused: {exc.reason}")
                continue
            rows.append(_ee_scores(res.robot, ee_vals[s]))
        st.ee_pose_study[n] = rows
    say("end-effector done")

    # --- the unknown pose distribution: scale the sampling box around home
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
    say("pose-distribution sensitivity done")

    # --- beyond the thesis: the same data routes as bench/beyond_thesis.py goal 1
    st.beyond = _beyond_module().goal1(nominal, true, list(cfg.seeds))
    say("integrated calibration (beyond the thesis) done")
    st.seconds = time.perf_counter() - t_start
    return st


def _beyond_module() -> Any:
    """``bench/beyond_thesis.py`` as a module (bench/ is not a package)."""
    import importlib.util

    name = "beyond_thesis"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name(f"{name}.py"))
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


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


# --------------------------------------------------------------------------- plots
PAIRS = ("legs 1-2", "legs 2-3", "legs 3-1")
THESIS_STYLE: dict[str, Any] = {
    "color": "tab:red",
    "marker": "x",
    "linestyle": ":",
    "label": "thesis (figure labels)",
}
METHOD_COLORS = {
    "nonlinear": "tab:gray",
    "linear-distance": "tab:blue",
    "linear-residue": "tab:green",
}


def _positive(v: Sequence[float]) -> list[float]:
    """Values for a log axis: exact zeros shown at 1e-16."""
    return [max(float(x), 1e-16) for x in v]


def _fig_per_pose(st: Study, cond: str, title: str) -> plt.Figure:
    data = st.per_pose[cond]
    before = np.asarray(data["before"])
    after = np.asarray(data["after"])
    fig, axes = plt.subplots(4, 2, figsize=(9, 9), sharex=True)
    x = np.arange(1, before.shape[0] + 1)
    for col, (arr, lab) in enumerate(((before, "(a) before"), (after, "(b) after"))):
        for row in range(4):
            ax = axes[row, col]
            y = arr.sum(axis=1) if row == 3 else arr[:, row]
            ax.plot(x, y, ".-", lw=0.7, ms=3)
            ax.axhline(0, color="k", lw=0.5)
            name = "total (sum)" if row == 3 else PAIRS[row]
            ax.set_ylabel(f"{name}\nerror (mm)")
            if row == 0:
                ax.set_title(f"{lab} calibration")
        axes[3, col].set_xlabel("pose")
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def _fig_convergence_leg(st: Study) -> plt.Figure:
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, cond, key, tag in (
        (axes[0], "ideal", "fig6_5a", "(a) ideal"),
        (axes[1], "noisy", "fig6_5b", "(b) encoder noise"),
    ):
        for method in ("linear-distance", "nonlinear"):
            run = st.convergence.get(f"{method}/{cond}")
            if run is None:
                continue
            h = run["history"].get("mean_leg_end_distance_error_mm", [])
            n = run["poses"]
            ax.plot(
                range(len(h)),
                _positive(h),
                "o-",
                ms=3,
                color=METHOD_COLORS[method],
                label=f"parcal {method} ({n} poses)",
            )
        th = THESIS[key]
        ax.plot(range(len(th)), _positive(th), **THESIS_STYLE)
        ax.set_yscale("log")
        ax.set_xlabel("iteration")
        ax.set_ylabel("mean leg-end distance error (mm), eq. 5.34")
        ax.set_title(tag)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Fig. 6.5: linear model (i), convergence per iteration (nonlinear for reference)")
    fig.tight_layout()
    return fig


def _fig_convergence_residue(st: Study) -> plt.Figure:
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, cond, key, tag in (
        (axes[0], "ideal", "fig6_7a", "(a) ideal"),
        (axes[1], "noisy", "fig6_7b", "(b) encoder noise"),
    ):
        run = st.convergence.get(f"linear-residue/{cond}")
        if run is not None:
            h = run["history"].get("rms_passive_residue_rad", [])
            ax.plot(
                range(len(h)),
                _positive(h),
                "o-",
                ms=3,
                color=METHOD_COLORS["linear-residue"],
                label=f"parcal linear-residue, rms ({run['poses']} poses)",
            )
        th = THESIS[key]
        ax.plot(range(len(th)), _positive(th), **THESIS_STYLE)
        ax.set_yscale("log")
        ax.set_xlabel("iteration")
        ax.set_ylabel("passive-joint residue (rad), eq. 5.49")
        ax.set_title(tag)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Fig. 6.7: linear model (ii), convergence per iteration")
    fig.tight_layout()
    return fig


def _band(ax: Any, st: Study, method: str, key: str, label: str, style: str = "o-") -> None:
    xs, mean, lo, hi = [], [], [], []
    for n, rows in st.pose_study[method].items():
        s = stats(rows, key)
        if s["n"] == 0:
            continue
        xs.append(n)
        mean.append(s["mean"])
        lo.append(s["min"])
        hi.append(s["max"])
    color = METHOD_COLORS[method]
    ax.plot(xs, mean, style, ms=3, color=color, label=label)
    ax.fill_between(xs, lo, hi, color=color, alpha=0.15)


def _fig_pose_study_leg(st: Study) -> plt.Figure:
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for method in st.pose_study:
        _band(ax, st, method, "val_leg_mm", f"{method}: held-out, noisy readings")
    if "linear-distance" in st.pose_study:
        _band(
            ax,
            st,
            "linear-distance",
            "clean_leg_mm",
            "linear-distance: held-out, noise-free readings",
            style="s--",
        )
    ax.axhline(
        st.floors["leg_mm"], color="k", ls="--", lw=1, label="true robot on the noisy held-out data"
    )
    ax.set_xlabel("number of calibration poses")
    ax.set_ylabel("mean leg-end distance error (mm)")
    ax.set_ylim(bottom=0)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    n_val = st.config.validation_poses
    ax.set_title(
        f"Fig. 6.6: error vs poses (mean and min-max of {len(st.config.seeds)} seeds, "
        f"{n_val} held-out poses)",
        fontsize=9,
    )
    fig.tight_layout()
    return fig


def _fig_pose_study_residue(st: Study) -> plt.Figure:
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    m = "linear-residue" if "linear-residue" in st.pose_study else next(iter(st.pose_study))
    _band(axes[0], st, m, "val_residue_rms", f"{m}: held-out, noisy")
    _band(axes[0], st, m, "clean_residue_rms", f"{m}: held-out, noise-free", style="s--")
    axes[0].axhline(st.floors["residue_rms"], color="k", ls="--", lw=1, label="true robot, noisy")
    axes[0].set_ylabel("rms passive-joint residue (rad)")
    _band(axes[1], st, m, "val_leg_mm", f"{m}: held-out, noisy")
    _band(axes[1], st, m, "clean_leg_mm", f"{m}: held-out, noise-free", style="s--")
    axes[1].axhline(st.floors["leg_mm"], color="k", ls="--", lw=1, label="true robot, noisy")
    axes[1].set_ylabel("mean leg-end distance error (mm)")
    for ax in axes:
        ax.set_xlabel("number of calibration poses")
        ax.set_ylim(bottom=0)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("Fig. 6.8: linear model (ii), error vs number of poses")
    fig.tight_layout()
    return fig


def _fig_ee_convergence(st: Study) -> plt.Figure:
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    for row, cond in enumerate(("ideal", "noisy")):
        run = st.ee[cond]
        n = st.config.ee_ideal_poses if cond == "ideal" else st.config.ee_poses
        for col, (hk, tk, ylab) in enumerate(
            (
                (
                    "history_rot",
                    f"fig6_9{'a' if cond == 'ideal' else 'b'}_rot",
                    "orientation (rad)",
                ),
                ("history_pos", f"fig6_9{'a' if cond == 'ideal' else 'b'}_pos", "position (mm)"),
            )
        ):
            ax = axes[row, col]
            h = run[hk]
            ax.plot(range(len(h)), _positive(h), "o-", ms=3, label=f"parcal ({n} poses)")
            th = THESIS[tk]
            ax.plot(range(len(th)), _positive(th), **THESIS_STYLE)
            ax.set_yscale("log")
            ax.set_xlabel("iteration")
            ax.set_ylabel(f"quantified {ylab}")
            ax.set_title(f"({'a' if cond == 'ideal' else 'b'}) {cond}", fontsize=9)
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=7)
    fig.suptitle(
        "Fig. 6.9: end-effector calibration convergence "
        "(orientation = eq. 5.61 as printed, sqrt(2) x angle)"
    )
    fig.tight_layout()
    return fig


def _fig_ee_pose_study(st: Study) -> plt.Figure:
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key, floor_key, ylab in (
        (axes[0], "rot_frob", "rot_frob", "orientation deviation (eq. 5.61 as printed, rad)"),
        (axes[1], "pos_mm", "pos_mm", "position deviation (mm), eq. 5.62"),
    ):
        xs, mean, lo, hi = [], [], [], []
        for n, rows in st.ee_pose_study.items():
            s = stats(rows, key)
            if s["n"] == 0:
                continue
            xs.append(n)
            mean.append(s["mean"])
            lo.append(s["min"])
            hi.append(s["max"])
        ax.plot(xs, mean, "o-", ms=3, label="parcal, held-out")
        ax.fill_between(xs, lo, hi, alpha=0.15)
        ax.axhline(st.ee_floor[floor_key], color="k", ls="--", lw=1, label="true T's, held-out")
        ax.set_xlabel("number of calibration poses")
        ax.set_ylabel(ylab, fontsize=8)
        ax.set_ylim(bottom=0)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(
        f"Fig. 6.10: deviation vs poses (mean, min-max of {len(st.config.seeds)} seeds, "
        f"{st.config.ee_validation_poses} held-out poses)",
        fontsize=10,
    )
    fig.tight_layout()
    return fig


FIGURES = {
    "repro-fig6-3.png": lambda st: _fig_per_pose(
        st, "ideal", "Fig. 6.3: nonlinear model, leg-end distance errors per pose, ideal data"
    ),
    "repro-fig6-4.png": lambda st: _fig_per_pose(
        st, "noisy", "Fig. 6.4: nonlinear model, leg-end distance errors per pose, encoder noise"
    ),
    "repro-fig6-5.png": _fig_convergence_leg,
    "repro-fig6-6.png": _fig_pose_study_leg,
    "repro-fig6-7.png": _fig_convergence_residue,
    "repro-fig6-8.png": _fig_pose_study_residue,
    "repro-fig6-9.png": _fig_ee_convergence,
    "repro-fig6-10.png": _fig_ee_pose_study,
}


def render_plots(st: Study, img_dir: Path, dpi: int = 90) -> list[Path]:
    """Write every ``repro-*.png`` into ``img_dir`` (``dpi`` dots per inch); return the paths."""
    img_dir.mkdir(parents=True, exist_ok=True)
    out = []
    for name, make in FIGURES.items():
        fig = make(st)
        path = img_dir / name
        fig.savefig(path, dpi=dpi)
        plt.close(fig)
        out.append(path)
    return out


# ------------------------------------------------------------------------ markdown
def _g(x: float, digits: int = 3) -> str:
    if not np.isfinite(x):
        return "n/a"
    if x != 0 and (abs(x) < 1e-3 or abs(x) >= 1e5):
        return f"{x:.{digits - 1}e}"
    return f"{x:.{digits}g}"


def _seq(v: Sequence[float], digits: int = 3) -> str:
    return ", ".join(_g(float(x), digits) for x in v)


def _q(v: Sequence[float]) -> str:
    """The thesis's printed values, as printed."""
    return ", ".join(f"{float(x):g}" for x in v)


def _pct(ours: float, theirs: float) -> str:
    return f"{100.0 * (ours - theirs) / theirs:+.0f} %"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def _first_below(h: Sequence[float], level: float) -> str:
    for i, v in enumerate(h):
        if v < level:
            return str(i)
    return "never"


def git_state(repo: Path = REPO) -> dict[str, str]:
    """Commit of ``repo`` and its modified tracked files under calibration/ and kinematics/."""

    def run(*args: str) -> str:
        try:
            return subprocess.run(
                ["git", *args], cwd=repo, capture_output=True, text=True, check=True
            ).stdout.rstrip()
        except (OSError, subprocess.CalledProcessError):
            return ""

    dirty = run("status", "--porcelain", "--untracked-files=no", "--", "calibration", "kinematics")
    return {
        "commit": run("rev-parse", "--short=12", "HEAD").strip() or "unknown",
        "dirty": ", ".join(line[3:] for line in dirty.splitlines()),
    }


def render_markdown(st: Study, meta: dict[str, str]) -> str:
    """The report ``docs/thesis-reproduction.md`` (images referenced as ``img/repro-*.png``)."""
    cfg = st.config
    cv = st.convergence
    L: list[str] = []
    add = L.append
    add("# Reproducing the section 6.1 simulation study (Figs. 6.3-6.10)")
    add("")
    add(
        f"Generated by `bench/reproduce_thesis.py` on {meta['date']} at parcal commit "
        f"`{meta['commit']}`"
        + (f" (with uncommitted changes in {meta['dirty']})" if meta.get("dirty") else "")
        + f"; {meta['machine']}; the whole study ran in {st.seconds:.1f} s. "
        "Regenerate with `.venv/bin/python bench/reproduce_thesis.py`. Every number below "
        "is computed by that script with fixed seeds; the thesis's numbers are quoted from the "
        "seed text (section 6.1: running text and the value labels printed in the figures)."
    )
    add("")
    add("## Set-up, and where it cannot match the thesis")
    add("")
    add(
        "- Robot: the section 6.1 R-R-R-S robot with its signs restored "
        "(`kinematics.examples.thesis_robot()`, `shared/reference-robot/`); true robot = "
        "nominal + the preset errors of Tables 6.1-6.2 (`calibration.simulation`)."
    )
    add(
        "- Poses: platform poses drawn uniformly around the home pose (+-80, +-80, +-60 mm, "
        "+-0.25, +-0.25, +-0.4 rad), joints solved on the true robot, ill-conditioned poses "
        "dropped. **The thesis does not give its pose distribution** ('obtain 60 poses within "
        "the workspace randomly'), so its initial errors and its noise floors can differ from "
        "ours by tens of per cent (`shared/reference-robot/README.md`): the shape of the "
        "convergence, the number of iterations and the ratio to the noise floor are what "
        "can be compared."
    )
    add(
        f"- Noise: passive encoders uniform +-{_g(cfg.encoder_noise)} rad (section 6.1); CMM "
        f"tool poses by eq. 6.1, uniform +-{_g(cfg.cmm_position)} mm and "
        f"+-{_g(cfg.cmm_orientation)} rad per component (section 6.1.4)."
    )
    add(
        f"- Data sets: nonlinear model {cfg.nonlinear_poses} poses (thesis: 60), linear models "
        f"{cfg.linear_poses} poses (thesis: 120), held-out check {cfg.validation_poses} poses "
        f"with the same noise (thesis: '120 arbitrary points'); pose-count studies over seeds "
        f"{list(cfg.seeds)} (calibration session seed s, held-out session seed 1000 + s); "
        f"end-effector: {cfg.ee_ideal_poses} poses ideal, {cfg.ee_poses} + "
        f"{cfg.ee_validation_poses} with noise, platform poses known (section 6.1.4)."
    )
    add(
        "- Metrics (`calibration.metrics.evaluate`): mean leg-end distance error (eq. 5.34) "
        "from all readings; passive-joint residue (eq. 5.49; parcal tracks the rms, the thesis "
        "labels its axis 'average'); tool position deviation (eq. 5.62) and orientation "
        "deviation (eq. 5.61 as printed = Frobenius norm of the skew log = sqrt(2) x the "
        "rotation angle; both given)."
    )
    add(
        "- Methods: `calibration.api.calibrate` with default options. The thesis ran "
        "Mathematica 3.0; its nonlinear model used the (derivative-free) Complex method, "
        "parcal's uses a trust-region least-squares solver with an analytic Jacobian and "
        "the nominal leg-end distances as targets (section 5.3 uses the rms distance)."
    )
    add(
        "- 'Noise floor': the score of the *true* robot on the same noisy held-out data; "
        "no model can beat it on noisy readings. 'Noise-free held-out' scores the calibrated "
        "model on the same poses without encoder noise, i.e. its actual model error, which "
        "the thesis could not measure."
    )
    add("")

    # ---- summary
    add("## Key numbers side by side")
    add("")
    rows = []
    ld_i, ld_n = cv.get("linear-distance/ideal"), cv.get("linear-distance/noisy")
    lr_i, lr_n = cv.get("linear-residue/ideal"), cv.get("linear-residue/noisy")
    nl_i, nl_n = cv.get("nonlinear/ideal"), cv.get("nonlinear/noisy")
    if ld_i and ld_n:
        rows.append(
            [
                "initial mean leg-end distance error (linear (i) data set)",
                "29.538 mm (ideal), 29.480 mm (noisy), 120 poses",
                f"{_g(ld_i['cal_before']['leg_mm'], 4)} mm, {_g(ld_n['cal_before']['leg_mm'], 4)} "
                f"mm, {ld_i['poses']} poses ({_pct(ld_i['cal_before']['leg_mm'], 29.538)})",
            ]
        )
        rows.append(
            [
                "linear (i), ideal, final",
                "7.03e-12 mm after 4 iterations",
                f"{_g(ld_i['cal_after']['leg_mm'])} mm after {len(ld_i['history'][LEG_H]) - 1}",
            ]
        )
        rows.append(
            [
                "linear (i), +-0.002 rad encoder noise, final (calibration data)",
                "0.469 mm after 3 iterations",
                f"{_g(ld_n['cal_after']['leg_mm'])} mm ({_pct(ld_n['cal_after']['leg_mm'], 0.469)})"
                f"; held-out {_g(ld_n['val_after']['leg_mm'])} mm; floor "
                f"{_g(ld_n['val_true']['leg_mm'])} mm",
            ]
        )
    if lr_i and lr_n:
        rows.append(
            [
                "linear (ii), initial passive residue",
                "0.0606 rad (ideal), 0.0620 rad (noisy)",
                f"rms {_g(lr_i['cal_before']['residue_rms'])} / mean "
                f"{_g(lr_i['cal_before']['residue_mean'])} rad",
            ]
        )
        rows.append(
            [
                "linear (ii), noisy, final residue",
                "0.00142 rad",
                f"rms {_g(lr_n['cal_after']['residue_rms'])} / mean "
                f"{_g(lr_n['cal_after']['residue_mean'])} rad (noise itself: rms "
                f"{_g(cfg.encoder_noise / np.sqrt(3))}, mean {_g(cfg.encoder_noise / 2)})",
            ]
        )
    if nl_i and nl_n:
        rows.append(
            [
                "nonlinear, per leg pair, before -> after (ideal)",
                "about 20 mm -> less than 0.15 mm",
                f"{_g(_pair_mean(st, 'ideal', 'before'))} -> "
                f"{_g(_pair_max(st, 'ideal', 'after'))} mm (mean before, max after)",
            ]
        )
        rows.append(
            [
                "nonlinear, per leg pair, before -> after (noisy)",
                "about 25 mm -> 0.5 mm",
                f"{_g(_pair_mean(st, 'noisy', 'before'))} -> "
                f"{_g(_pair_mean(st, 'noisy', 'after'))} mm (means)",
            ]
        )
    e_i, e_n = st.ee["ideal"], st.ee["noisy"]
    rows.append(
        [
            "end-effector, ideal (3 poses): initial position / orientation",
            "24.275 mm / 0.0142 rad",
            f"{_g(e_i['cal_before']['pos_mm'], 4)} mm / {_g(e_i['cal_before']['rot_frob'])} "
            f"(eq. 5.61 as printed; angle {_g(e_i['cal_before']['rot_rad'])}) rad",
        ]
    )
    rows.append(
        [
            "end-effector, noisy: initial -> final position",
            "26.228 -> 1.0506 mm",
            f"{_g(e_n['cal_before']['pos_mm'], 4)} -> {_g(e_n['cal_after']['pos_mm'])} mm "
            f"(held-out {_g(e_n['val_after']['pos_mm'])}, floor {_g(e_n['val_true']['pos_mm'])})",
        ]
    )
    rows.append(
        [
            "end-effector, noisy: initial -> final orientation",
            "0.1029 -> 0.000422 rad",
            f"{_g(e_n['cal_before']['rot_frob'])} -> {_g(e_n['cal_after']['rot_frob'])} rad "
            f"(held-out {_g(e_n['val_after']['rot_frob'])}, floor "
            f"{_g(e_n['val_true']['rot_frob'])})",
        ]
    )
    rows.append(
        [
            "identification time",
            "nonlinear about 17 h, linear about 5 min (experiment, Pentium II 233 MHz)",
            ", ".join(
                f"{m} {_g(cv[f'{m}/noisy']['identification_s'])} s"
                for m in cfg.methods
                if f"{m}/noisy" in cv
            )
            + f", end-effector {_g(e_n['identification_s'])} s",
        ]
    )
    L += _table(["quantity", "thesis", "parcal"], rows)
    add("")

    L += _section_fig6_3_4(st)
    L += _section_fig6_5(st)
    L += _section_fig6_6(st)
    L += _section_fig6_7(st)
    L += _section_fig6_8(st)
    L += _section_fig6_9(st)
    L += _section_fig6_10(st)
    L += _section_validation(st)
    L += _section_sensitivity(st)
    L += _section_beyond(st)
    L += _section_timings(st)
    return "\n".join(L) + "\n"


LEG_H = "mean_leg_end_distance_error_mm"
RES_H = "rms_passive_residue_rad"


def _pair_mean(st: Study, cond: str, which: str) -> float:
    return float(np.abs(np.asarray(st.per_pose[cond][which])).mean())


def _neg_share(st: Study) -> str:
    e = np.asarray(st.per_pose["ideal"]["before"])
    return f"{100.0 * float((e < 0).mean()):.0f} %"


def _rot_angles() -> tuple[float, float]:
    """Rotation angles of the preset errors of T_{B0,B} and T_{A,E} (Table 6.2), rad."""
    e = thesis_true_errors()
    return (
        float(np.linalg.norm(np.asarray(e.dt_world_base)[3:])),
        float(np.linalg.norm(np.asarray(e.dt_platform_tool)[3:])),
    )


def _pair_max(st: Study, cond: str, which: str) -> float:
    return float(np.abs(np.asarray(st.per_pose[cond][which])).max())


def _section_fig6_3_4(st: Study) -> list[str]:
    L = ["## Figs. 6.3 and 6.4: nonlinear model, leg-end distance errors per pose", ""]
    L.append(
        "**Thesis** (section 6.1.1, 60 poses): ideal data, 'the kinematic errors are reduced "
        "by at least two orders of magnitude, i.e., from about 20mm to less than 0.15mm for "
        "each set of leg-end error'; with encoder noise 'from about 25mm to 0.5mm'. The plots' "
        "axes run to +-30 mm per leg pair and +-60 mm for the total."
    )
    L.append("")
    rows = []
    for cond in ("ideal", "noisy"):
        if cond not in st.per_pose:
            continue
        b = np.abs(np.asarray(st.per_pose[cond]["before"]))
        a = np.abs(np.asarray(st.per_pose[cond]["after"]))
        for k, name in enumerate(PAIRS):
            rows.append(
                [
                    cond,
                    name,
                    _g(b[:, k].mean()),
                    _g(b[:, k].max()),
                    _g(a[:, k].mean()),
                    _g(a[:, k].max()),
                ]
            )
    L += _table(
        ["data", "pair", "before: mean abs (mm)", "before: max", "after: mean abs", "after: max"],
        rows,
    )
    L += ["", "![Fig. 6.3](img/repro-fig6-3.png)", "", "![Fig. 6.4](img/repro-fig6-4.png)", ""]
    run_i = st.convergence.get("nonlinear/ideal")
    run_n = st.convergence.get("nonlinear/noisy")
    if run_i and run_n:
        L.append(
            f"**Comment.** Before calibration parcal's per-pair errors average "
            f"{_g(_pair_mean(st, 'ideal', 'before'))} mm, larger than the thesis's 'about 20 mm' "
            "(the pose distribution differs, see the set-up and the sensitivity section; the "
            "thesis's own Fig. 6.5 starts at 29.5 mm with the same preset errors, and its "
            "noisy Fig. 6.4 at 'about 25 mm', so 'about 20 mm' is a loose reading of a plot; "
            f"{_neg_share(st)} of the pose-pair "
            "errors are negative: fed with the true robot's readings, the nominal model puts "
            "the leg ends closer together than their true distance). On ideal data parcal "
            f"ends at {_g(_pair_max(st, 'ideal', 'after'))} mm (machine precision; status "
            f"'{run_i['status']}' after {run_i['iterations']} iterations) where the thesis stops "
            "below 0.15 mm: the Complex method is a derivative-free search that stops on a "
            "tolerance, parcal's nonlinear solver is a Gauss-Newton-type least-squares with an "
            "analytic Jacobian, so it reaches the exact solution that the thesis only "
            "approaches. With noise parcal reaches "
            f"{_g(_pair_mean(st, 'noisy', 'after'))} mm (mean) against the thesis's '0.5 mm'; "
            f"the true robot itself scores {_g(run_n['val_true']['leg_mm'])} mm on noisy "
            "held-out readings, so both are at the noise floor. The 'Total' panel is drawn as "
            "the sum of the three signed errors (the thesis does not define it; its +-60 mm axis "
            "fits a sum)."
        )
        L.append("")
    return L


def _section_fig6_5(st: Study) -> list[str]:
    L = ["## Fig. 6.5: linear model (i), convergence per iteration", ""]
    L.append(
        "**Thesis** (section 6.1.2, 120 poses): ideal 'reduced from about 29.538mm to nearly "
        "0mm within 4 iterations'; with noise 'reduced from 29.48mm to 0.469mm after 3 "
        "iterations and stabilized beyond that'. Value labels of Fig. 6.5: (a) "
        f"{_q(THESIS['fig6_5a'])} mm; (b) {_q(THESIS['fig6_5b'])} mm."
    )
    L.append("")
    rows = []
    for m in ("linear-distance", "nonlinear"):
        for cond, key in (("ideal", "fig6_5a"), ("noisy", "fig6_5b")):
            run = st.convergence.get(f"{m}/{cond}")
            if run is None:
                continue
            rows.append(
                [
                    f"{m}, {cond}",
                    str(run["poses"]),
                    _seq(run["history"].get(LEG_H, [])),
                    _q(THESIS[key]) if m == "linear-distance" else "not shown",
                ]
            )
    L += _table(["model, data", "poses", "parcal per iteration (mm)", "thesis (mm)"], rows)
    L += ["", "![Fig. 6.5](img/repro-fig6-5.png)", ""]
    ri, rn = (
        st.convergence.get("linear-distance/ideal"),
        st.convergence.get("linear-distance/noisy"),
    )
    if ri and rn:
        hi = ri["history"][LEG_H]
        hn = rn["history"][LEG_H]
        nl = st.convergence.get("nonlinear/ideal")
        nl_note = (
            f" The nonlinear model (grey) needs {len(nl['history'][LEG_H]) - 1} recorded "
            "iterations on ideal data; the thesis gives no per-iteration numbers for its "
            "nonlinear model to compare with."
            if nl
            else ""
        )
        th = THESIS["fig6_5a"]
        ratio1 = hi[1] / hi[0] if hi[0] else float("nan")
        L.append(
            f"**Comment.** Same shape: one step takes the error from {_g(hi[0], 4)} to "
            f"{_g(hi[1])} mm (factor {_g(1 / ratio1)}; thesis {_g(th[0] / th[1])}), then the "
            f"convergence is quadratic; parcal is below 1e-9 mm at iteration "
            f"{_first_below(hi, 1e-9)} (thesis: iteration {_first_below(th, 1e-9)}) and stops "
            f"at {_g(hi[-1])} mm. Its initial error is {_pct(hi[0], th[0])} off the thesis's "
            "(different poses). With noise parcal levels off after "
            f"{_first_below([abs(hn[i] - hn[-1]) / hn[-1] for i in range(len(hn))], 0.01)} "
            f"iterations at {_g(hn[-1])} mm on the calibration poses, "
            f"{_pct(hn[-1], 0.469)} against the thesis's 0.469 mm; on the held-out poses "
            f"it scores {_g(rn['val_after']['leg_mm'])} mm against a noise floor of "
            f"{_g(rn['val_true']['leg_mm'])} mm. The calibration-data value lies *below* the "
            "floor because 66 parameters also fit part of the noise; the thesis's 0.469 mm is "
            "above our floor, which with an unknown pose set (the noise's effect on a leg-end "
            "distance grows with the lever arms) is as close as can be judged." + nl_note
        )
        L.append("")
    return L


def _pose_rows(st: Study, method: str, keys: Sequence[tuple[str, str]]) -> list[list[str]]:
    rows = []
    for n, rs in st.pose_study.get(method, {}).items():
        cells = [str(n)]
        refused = [r for r in rs if isinstance(r, str)]
        for key, _ in keys:
            s = stats(rs, key)
            cells.append(
                "refused" if s["n"] == 0 else f"{_g(s['mean'])} ({_g(s['min'])}-{_g(s['max'])})"
            )
        cells.append(f"{len(refused)}/{len(rs)}" + (f": {refused[0][9:]}" if refused else ""))
        rows.append(cells)
    return rows


def _section_fig6_6(st: Study) -> list[str]:
    cfg = st.config
    L = ["## Fig. 6.6: linear model (i), error against the number of poses", ""]
    L.append(
        "**Thesis**: 'the magnitude of the average leg-end distance error decreases with the "
        "increase of the measurement poses ... about 50 measurement poses are required for the "
        "calibration results to be stabilized'. The curve's values are not printed; its axes "
        "run from 0.25 to 2 mm and from 20 to 120 poses; the check uses 120 arbitrary points."
    )
    L.append("")
    keys = [("val_leg_mm", "held-out, noisy (mm)"), ("clean_leg_mm", "held-out, noise-free (mm)")]
    for m in cfg.methods:
        L.append(f"parcal `{m}`, mean (min-max) over seeds {list(cfg.seeds)}:")
        L.append("")
        L += _table(["poses", *(k[1] for k in keys), "refused"], _pose_rows(st, m, keys))
        L.append("")
    L.append(f"Noise floor (true robot on the noisy held-out sets): {_g(st.floors['leg_mm'])} mm.")
    L += ["", "![Fig. 6.6](img/repro-fig6-6.png)", ""]
    ld = st.pose_study.get("linear-distance", {})
    ok = [n for n, rs in ld.items() if stats(rs, "val_leg_mm")["n"] > 0]
    if ok:
        n50 = min(ok, key=lambda n: abs(n - 50))
        s50 = stats(ld[n50], "val_leg_mm")["mean"]
        smax = stats(ld[max(ok)], "val_leg_mm")["mean"]
        c50 = stats(ld[n50], "clean_leg_mm")["mean"]
        cmax = stats(ld[max(ok)], "clean_leg_mm")["mean"]
        L.append(
            f"**Comment.** The trend is the thesis's: the held-out error falls quickly and "
            f"flattens; from {n50} to {max(ok)} poses it only goes from {_g(s50)} to "
            f"{_g(smax)} mm, approaching the floor of {_g(st.floors['leg_mm'])} mm set by the "
            "encoder noise of the held-out readings themselves, so 'about 50 poses' is a fair "
            "reading here too. What the thesis could not see: the model's actual error "
            f"(noise-free held-out) keeps falling, {_g(c50)} -> {_g(cmax)} mm (a factor "
            f"{_g(c50 / cmax)} for {_g(max(ok) / n50)} x the poses; 1/sqrt(poses) would give "
            f"{_g(np.sqrt(max(ok) / n50))}); the plateau is the measurement, not the model. "
            "The linear models "
            f"ran from {min(ok)} poses on; below that they refuse, saying why (3 equations "
            "per pose against 65 free parameters); the nonlinear model has only 39 observable "
            "parameters and runs on fewer poses, where some runs are refused by its divergence "
            "guard (table). The thesis's curve starts near 2 mm at its smallest pose count; its "
            "exact values are not printed and cannot be compared."
        )
        L.append("")
    return L


def _section_fig6_7(st: Study) -> list[str]:
    L = ["## Fig. 6.7: linear model (ii), convergence per iteration", ""]
    L.append(
        "**Thesis** (section 6.1.3): ideal 'full recovery of the passive joint angles' "
        "measurement residue'; noisy 'reduces by more than one order from 0.062rad to "
        f"0.00142rad'. Value labels: (a) {_q(THESIS['fig6_7a'])} rad; (b) "
        f"{_q(THESIS['fig6_7b'])} rad ('Average Measurement Residue')."
    )
    L.append("")
    rows = []
    for cond, key in (("ideal", "fig6_7a"), ("noisy", "fig6_7b")):
        run = st.convergence.get(f"linear-residue/{cond}")
        if run is None:
            continue
        rows.append([cond, str(run["poses"]), _seq(run["history"].get(RES_H, [])), _q(THESIS[key])])
    L += _table(["data", "poses", "parcal rms residue per iteration (rad)", "thesis (rad)"], rows)
    L += ["", "![Fig. 6.7](img/repro-fig6-7.png)", ""]
    ri, rn = st.convergence.get("linear-residue/ideal"), st.convergence.get("linear-residue/noisy")
    if ri and rn:
        hi, hn = ri["history"][RES_H], rn["history"][RES_H]
        noise = st.config.encoder_noise
        L.append(
            f"**Comment.** The ideal convergence has the thesis's shape "
            f"(iteration 1: {_g(hi[1])} vs 0.0101 rad; iteration 2: {_g(hi[2])} vs 0.00265 rad), "
            f"then parcal continues to {_g(hi[-1])} rad where the thesis's plot stops at "
            "iteration 4. The initial residue "
            f"({_g(hi[0])} rad rms, {_g(ri['cal_before']['residue_mean'])} mean) is "
            f"{_pct(hi[0], 0.0606)} (rms) and {_pct(ri['cal_before']['residue_mean'], 0.0606)} "
            "(mean) off the thesis's 0.0606. With noise parcal stops at "
            f"{_g(hn[-1])} rad rms on the calibration poses "
            f"({_g(rn['cal_after']['residue_mean'])} mean absolute), below the thesis's 0.00142 "
            f"rad: a uniform +-{_g(noise)} rad noise alone has rms {_g(noise / np.sqrt(3))} "
            f"and mean {_g(noise / 2)} rad, and the held-out residue is "
            f"{_g(rn['val_after']['residue_rms'])} rad rms (floor "
            f"{_g(rn['val_true']['residue_rms'])}). The thesis's 0.00142 is "
            f"{_g(0.00142 / (noise / np.sqrt(3)))} x the noise's rms and "
            f"{_g(0.00142 / (noise / 2))} x its mean, which would fit a held-out evaluation or "
            "a different average (the thesis does not define 'average residue' over the three "
            "passive joints); we cannot tell which. A further difference: parcal's model (ii) "
            "poses the least squares in rad, the thesis's eq. 5.44 is weighted by J_q (mm), so "
            "the two do not weight the poses alike."
        )
        L.append("")
    return L


def _section_fig6_8(st: Study) -> list[str]:
    cfg = st.config
    L = ["## Fig. 6.8: linear model (ii), error against the number of poses", ""]
    L.append(
        "**Thesis**: 'about 50 measurement poses are adequate for the calibration result to "
        "stabilize. This is in line with the lower bound found using the previous calibration "
        "model.' (The caption says leg-end distance errors, the text residue; the axes are "
        "those of Fig. 6.6, 0.25-2 over 20-120 poses; no values are printed.)"
    )
    L.append("")
    m = "linear-residue" if "linear-residue" in st.pose_study else next(iter(st.pose_study))
    keys = [
        ("val_residue_rms", "held-out rms residue, noisy (rad)"),
        ("clean_residue_rms", "noise-free (rad)"),
        ("val_leg_mm", "held-out leg-end error, noisy (mm)"),
    ]
    L += _table(["poses", *(k[1] for k in keys), "refused"], _pose_rows(st, m, keys))
    L += [
        "",
        f"Noise floor: {_g(st.floors['residue_rms'])} rad rms, {_g(st.floors['leg_mm'])} mm "
        f"(seeds {list(cfg.seeds)}).",
        "",
        "![Fig. 6.8](img/repro-fig6-8.png)",
        "",
    ]
    rows = st.pose_study.get(m, {})
    ok = [n for n, rs in rows.items() if stats(rs, "val_residue_rms")["n"] > 0]
    if ok:
        first, last = min(ok), max(ok)
        a = stats(rows[first], "val_residue_rms")["mean"]
        b = stats(rows[last], "val_residue_rms")["mean"]
        mid = [n for n in ok if n <= 50]
        c = stats(rows[max(mid)], "val_residue_rms")["mean"] if mid else float("nan")
        share = (a - c) / (a - b) if a != b and np.isfinite(c) else float("nan")
        gain = (
            f"{100 * share:.0f} % of that gain is made by {max(mid)} poses, in line with the "
            "thesis's 'about 50'"
            if np.isfinite(share)
            else "too few pose counts ran to say where it levels off"
        )
        L.append(
            f"**Comment.** Same picture as Fig. 6.6: the held-out residue goes from {_g(a)} rad "
            f"({first} poses) to {_g(b)} rad ({last} poses) towards the floor "
            f"{_g(st.floors['residue_rms'])} rad; {gain}. Model "
            "(ii) and model (i) give nearly the same held-out "
            "leg-end distance error at every pose count (compare the tables of Fig. 6.6)."
        )
        L.append("")
    return L


def _section_fig6_9(st: Study) -> list[str]:
    cfg = st.config
    e_i, e_n = st.ee["ideal"], st.ee["noisy"]
    L = ["## Fig. 6.9: end-effector calibration convergence", ""]
    L.append(
        "**Thesis** (section 6.1.4): ideal, 3 poses, 'all the preset kinematic errors are fully "
        "recovered' (Table 6.2) and the deviations 'decreased from the initial magnitude of "
        "24.275 mm and 0.0142 radians to approximately zero within three iterations'. Value "
        f"labels: (a) orientation {_q(THESIS['fig6_9a_rot'])} rad, position "
        f"{_q(THESIS['fig6_9a_pos'])} mm; (b) with eq. 6.1 noise, orientation "
        f"{_q(THESIS['fig6_9b_rot'])} rad, position {_q(THESIS['fig6_9b_pos'])} mm."
    )
    L.append("")
    rows = [
        [
            f"ideal, {cfg.ee_ideal_poses} poses",
            "orientation (eq. 5.61 as printed, rad)",
            _seq(e_i["history_rot"]),
            _q(THESIS["fig6_9a_rot"]),
        ],
        [
            f"ideal, {cfg.ee_ideal_poses} poses",
            "position (mm)",
            _seq(e_i["history_pos"]),
            _q(THESIS["fig6_9a_pos"]),
        ],
        [
            f"noisy, {cfg.ee_poses} poses",
            "orientation (rad)",
            _seq(e_n["history_rot"]),
            _q(THESIS["fig6_9b_rot"]),
        ],
        [
            f"noisy, {cfg.ee_poses} poses",
            "position (mm)",
            _seq(e_n["history_pos"]),
            _q(THESIS["fig6_9b_pos"]),
        ],
    ]
    L += _table(["data", "quantity", "parcal per iteration", "thesis"], rows)
    L += [
        "",
        f"Table 6.2 check (ideal data): largest difference between identified and preset "
        f"twist errors {_g(e_i['recovered']['T_world_base'])} (T_B0,B) and "
        f"{_g(e_i['recovered']['T_platform_tool'])} (T_A,E), mm / rad: fully recovered. With "
        f"noise ({cfg.ee_poses} poses): {_g(e_n['recovered']['T_world_base'])} and "
        f"{_g(e_n['recovered']['T_platform_tool'])} (noise-limited).",
        "",
        "![Fig. 6.9](img/repro-fig6-9.png)",
        "",
        f"**Comment.** Ideal data: the same collapse to machine precision within "
        f"{_first_below(e_i['history_pos'], 1e-9)} iterations (thesis: 2-3), and the "
        f"iteration-1 orientation is close ({_g(e_i['history_rot'][1])} vs 0.00126 rad); "
        f"at iteration 2 parcal's position is still {_g(e_i['history_pos'][2])} mm where the "
        "thesis prints 3.5e-11. "
        f"The initial position deviation is {_g(e_i['cal_before']['pos_mm'], 4)} mm "
        f"({_pct(e_i['cal_before']['pos_mm'], 24.275)} against 24.275; it depends on the 3 "
        f"poses). The initial orientation is {_g(e_i['cal_before']['rot_frob'])} rad "
        f"(angle {_g(e_i['cal_before']['rot_rad'])}), not 0.0142: the preset rotation errors "
        f"(rotation angles {_g(_rot_angles()[0])} rad in T_B0,B and {_g(_rot_angles()[1])} in "
        f"T_A,E) cannot combine to less than {_g(abs(_rot_angles()[1] - _rot_angles()[0]))} rad "
        f"(angle; {_g(np.sqrt(2) * abs(_rot_angles()[1] - _rot_angles()[0]))} as eq. 5.61 is "
        "printed) at any pose, and the thesis's own noisy run starts at 0.1029, "
        f"{_pct(0.1029, e_n['cal_before']['rot_frob'])} from parcal's "
        f"{_g(e_n['cal_before']['rot_frob'])} (eq. 5.61 as printed); "
        "we read the ideal-case 0.0142 as a mislabelled or differently defined value. With "
        f"noise the position floor is {_g(e_n['cal_after']['pos_mm'])} mm on the calibration "
        f"poses ({_pct(e_n['cal_after']['pos_mm'], 1.0506)} against 1.0506 mm) and the true "
        f"transforms score {_g(e_n['val_true']['pos_mm'])} mm on held-out poses (eq. 6.1 "
        "left-multiplies the noise in the world frame, so the 0.001 rad orientation noise "
        "adds a lever-arm term to the 1 mm position noise). The thesis's orientation floor "
        f"0.000422 rad is *below* what its own noise produces: the true transforms score "
        f"{_g(e_n['val_true']['rot_frob'])} (angle {_g(e_n['val_true']['rot_rad'])}) rad on "
        "noisy poses, and a least-squares fit of 12 parameters to "
        f"{cfg.ee_poses} x 6 noisy components absorbs only a small share of that noise on the "
        f"poses it is fitted to. parcal's {_g(e_n['cal_after']['rot_frob'])} rad "
        f"(held-out {_g(e_n['val_after']['rot_frob'])}) is close to that floor; we cannot "
        "reproduce 0.000422 with the noise as printed (+-0.001 rad per "
        "component).",
        "",
    ]
    return L


def _section_fig6_10(st: Study) -> list[str]:
    cfg = st.config
    L = ["## Fig. 6.10: end-effector deviation against the number of poses", ""]
    L.append(
        "**Thesis**: 'two groups of 50 simulated end-effector's poses are employed. One group is "
        "used to calibrate the robot, while the other group is used to verify the results ... "
        "the lower bound where the quantified orientation and position deviations becomes "
        "stable is when the number of poses used for the calibration is greater than 10 ... "
        "the stable quantified orientation and position deviations are in the same order of "
        "magnitude as that of the injected noise.' Axes: 0.001-0.005 rad and 1-6 mm over "
        "10-50 poses; no values are printed."
    )
    L.append("")
    rows = []
    for n, rs in st.ee_pose_study.items():
        ro, po, ra = stats(rs, "rot_frob"), stats(rs, "pos_mm"), stats(rs, "rot_rad")
        refused = sum(1 for r in rs if isinstance(r, str))
        rows.append(
            [
                str(n),
                f"{_g(ro['mean'])} ({_g(ro['min'])}-{_g(ro['max'])})",
                _g(ra["mean"]),
                f"{_g(po['mean'])} ({_g(po['min'])}-{_g(po['max'])})",
                f"{refused}/{len(rs)}",
            ]
        )
    L += _table(
        [
            "poses",
            "held-out orientation, eq. 5.61 as printed (rad)",
            "angle (rad)",
            "held-out position (mm)",
            "refused",
        ],
        rows,
    )
    fl = st.ee_floor
    L += [
        "",
        f"Floor (true transforms on the held-out sets): {_g(fl['rot_frob'])} rad "
        f"(angle {_g(fl['rot_rad'])}), {_g(fl['pos_mm'])} mm; seeds {list(cfg.seeds)}, "
        f"{cfg.ee_validation_poses} held-out poses each.",
        "",
        "![Fig. 6.10](img/repro-fig6-10.png)",
        "",
    ]
    ns = sorted(st.ee_pose_study)
    n10 = [n for n in ns if n >= 10]
    if n10:
        p10 = stats(st.ee_pose_study[n10[0]], "pos_mm")["mean"]
        p3 = stats(st.ee_pose_study[ns[0]], "pos_mm")["mean"]
        inside = all(
            0.001 <= stats(st.ee_pose_study[n], "rot_frob")["mean"] <= 0.005
            and 1.0 <= stats(st.ee_pose_study[n], "pos_mm")["mean"] <= 6.0
            for n in n10
        )
        L.append(
            f"**Comment.** As in the thesis the deviations settle from about 10 poses on "
            f"({_g(p3)} mm at {ns[0]} poses, {_g(p10)} mm at {n10[0]}, floor {_g(fl['pos_mm'])} "
            "mm) and stay at the order of the injected noise; from 10 poses on parcal's mean "
            f"values {'lie inside' if inside else 'leave'} the thesis's axis ranges "
            "(0.001-0.005 rad, 1-6 mm; the thesis plots 10-50 poses). Three poses, the "
            "thesis's lower bound for perfect data, give a large seed-to-seed spread with "
            "noise."
        )
        L.append("")
    return L


def _section_validation(st: Study) -> list[str]:
    L = ["## Held-out validation of the self-calibration models", ""]
    L.append(
        f"Each model calibrated on its data set (noisy: +-{_g(st.config.encoder_noise)} rad), "
        f"scored on the same {st.config.validation_poses} held-out poses (seed "
        f"{1000 + st.config.seed}). The thesis reports no held-out numbers for the simulation "
        "beyond 'a large number (120) of arbitrary points are used for checking the results'."
    )
    L.append("")
    rows = []
    for key, run in st.convergence.items():
        rows.append(
            [
                key,
                str(run["poses"]),
                f"{_g(run['cal_before']['leg_mm'], 4)} -> {_g(run['cal_after']['leg_mm'])}",
                f"{_g(run['val_before']['leg_mm'], 4)} -> {_g(run['val_after']['leg_mm'])}",
                _g(run["val_clean_after"]["leg_mm"]),
                f"{_g(run['val_before']['residue_rms'])} -> {_g(run['val_after']['residue_rms'])}",
                _g(run["val_true"]["leg_mm"]),
                run["status"],
            ]
        )
    L += _table(
        [
            "model/data",
            "poses",
            "calibration leg-end (mm)",
            "held-out leg-end, noisy (mm)",
            "held-out, noise-free (mm)",
            "held-out rms residue (rad)",
            "floor (mm)",
            "status",
        ],
        rows,
    )
    noisy_runs = [r for k, r in st.convergence.items() if k.endswith("/noisy")]
    noisy_val = [r["val_after"]["leg_mm"] for r in noisy_runs] or [float("nan")]
    noisy_floor = noisy_runs[0]["val_true"]["leg_mm"] if noisy_runs else float("nan")
    L += [
        "",
        "**Comment.** On ideal data every model is exact on unseen poses as well (noise-free "
        "column; the noisy column is then the floor itself): the "
        "identified parameters are equivalent to the preset ones up to the unobservable "
        "directions; the thesis: 'the identified errors will not be the same as the preset "
        "kinematic errors ... However, the overall leg-end distance errors are recovered'. "
        f"With noise the models' held-out errors span {_g(min(noisy_val))}-"
        f"{_g(max(noisy_val))} mm against a floor of {_g(noisy_floor)} mm: above it by the "
        "identification error that the noise-free column shows.",
        "",
    ]
    return L


def _section_sensitivity(st: Study) -> list[str]:
    cfg = st.config
    L = ["## Sensitivity to the unknown pose distribution", ""]
    L.append(
        "The thesis does not say how its poses were drawn. To show how much that matters, "
        f"the linear model (i) data set ({cfg.linear_poses} poses, seed {cfg.seed}, "
        f"+-{_g(cfg.encoder_noise)} rad encoder noise) is drawn again with the sampling box "
        "around home scaled (1 = the default box of the set-up)."
    )
    L.append("")
    rows = []
    for r in st.sensitivity:
        if "before_leg_mm" not in r:
            rows.append([_g(r["scale"]), r.get("error", ""), "", "", ""])
            continue
        rows.append(
            [
                _g(r["scale"]),
                _g(r["before_leg_mm"], 4),
                _g(r["before_residue_rms"]),
                _g(r["floor_leg_mm"]),
                _g(r["after_leg_mm"]) if "after_leg_mm" in r else r.get("error", ""),
            ]
        )
    L += _table(
        [
            "box scale",
            "initial leg-end error, noise-free (mm)",
            "initial rms residue (rad)",
            "true robot on the noisy readings (mm)",
            "linear (i) after, calibration data (mm)",
        ],
        rows,
    )
    ok = [r for r in st.sensitivity if "before_leg_mm" in r]
    if ok:

        def span(key: str) -> tuple[float, float]:
            v = [float(r[key]) for r in ok if key in r]
            return (min(v), max(v)) if v else (float("nan"), float("nan"))

        def where(x: float, lohi: tuple[float, float]) -> str:
            return "inside" if lohi[0] <= x <= lohi[1] else "outside"

        b, rr, fl, af = (
            span("before_leg_mm"),
            span("before_residue_rms"),
            span("floor_leg_mm"),
            span("after_leg_mm"),
        )
        best = min(ok, key=lambda r: abs(r["before_leg_mm"] - 29.538))
        refused = [r for r in st.sensitivity if "error" in r]
        by_scale = sorted(ok, key=lambda r: r["scale"])
        small_large = (by_scale[0]["floor_leg_mm"], by_scale[-1]["floor_leg_mm"])
        L += [
            "",
            f"**Comment.** Across these boxes the initial leg-end error spans {_g(b[0], 4)}-"
            f"{_g(b[1], 4)} mm (thesis 29.538: {where(29.538, b)}), the initial rms residue "
            f"{_g(rr[0])}-{_g(rr[1])} rad (thesis 0.0606: {where(0.0606, rr)}), the noise "
            f"floor {_g(fl[0])}-{_g(fl[1])} mm and the calibrated error {_g(af[0])}-"
            f"{_g(af[1])} mm (thesis 0.469: {where(0.469, af)}). The box closest to the "
            f"thesis's initial error (scale {_g(best['scale'])}, {_g(best['before_leg_mm'], 4)} "
            f"mm) gives an rms residue of {_g(best['before_residue_rms'])} rad against the "
            "thesis's 0.0606 (whose 'average' may be a mean, about 10 % below the rms): no "
            "single box matches all the thesis's numbers, so its poses were presumably drawn "
            "differently (e.g. not from a box centred at our home). The floor with the "
            f"largest box ({_g(small_large[1])} mm) is "
            f"{'lower' if small_large[1] < small_large[0] else 'higher'} than with the "
            f"smallest ({_g(small_large[0])} mm); the thesis's 0.469 mm "
            f"{'is' if where(0.469, fl) == 'inside' else 'is not'} within the floors seen "
            "here."
            + (
                f" With the box scaled by {_g(refused[0]['scale'])} linear model (i) refuses "
                f"({refused[0]['error'].removeprefix('refused: ')}): poses from a small box "
                "observe the robot's scale poorly."
                if refused
                else ""
            ),
            "",
        ]
    return L


def _section_beyond(st: Study) -> list[str]:
    """Two-stage (the thesis's route) against integrated calibration, held-out tool errors."""
    b = st.beyond
    if not b:
        return []
    seeds = list(st.config.seeds)
    thesis = {
        "nominal": "26.228 mm (initial deviation, noisy end-effector data)",
        "two-stage: linear-distance + end-effector": "self-calibration 0.469 mm (leg-end "
        "distances, linear (i)); its end-effector stage assumes exact platform poses",
        "two-stage: nonlinear + end-effector": "self-calibration about 0.5 mm (leg-end "
        "distances); its end-effector stage assumes exact platform poses",
        "end-effector with exact platform poses (true legs)": "1.0506 mm (section 6.1.4, "
        "calibration poses, against the noisy CMM)",
        "integrated": "- (not in the thesis)",
    }
    rows = []
    for label, v in b["rows"].items():
        means = [m for m, _ in v]
        rows.append(
            [
                label,
                thesis.get(label, "-"),
                f"{_g(float(np.mean(means)))} (per seed {_seq(means)})",
                _g(float(np.max([x for _, x in v]))),
                _g(float(np.mean(b["cmm"][label]))),
            ]
        )
    two = float(np.mean([m for m, _ in b["rows"]["two-stage: linear-distance + end-effector"]]))
    integ = float(np.mean([m for m, _ in b["rows"]["integrated"]]))
    known = float(
        np.mean([m for m, _ in b["rows"]["end-effector with exact platform poses (true legs)"]])
    )
    L = [
        "## Beyond the thesis: integrated calibration",
        "",
        "The thesis calibrates in two stages: self-calibration of the legs from the passive "
        "encoders (sections 5.2-5.3), then the end-effector transforms T_B0,B and T_A,E from "
        "CMM tool poses with the platform poses computed by the self-calibrated legs "
        "(section 5.4); its simulation of the second stage (section 6.1.4: 'once the "
        "parallel robot is self-calibrated', 50 platform poses T_B,A) uses the exact "
        "platform poses. parcal's `integrated` method "
        "(`calibration/integrated.py`) estimates all 84 parameters at once from both kinds "
        "of data. Same scenario as above (section 6.1 robot, preset errors, +-0.002 rad "
        "encoders, eq. 6.1 CMM noise +-1 mm / +-0.001 rad); per seed s in "
        f"{seeds}: 50 self-calibration poses (seed s), 50 end-effector poses (seed s + 100), "
        "50 held-out end-effector poses (seed s + 1000); tool positions predicted from the "
        "exact actuated commands by `kinematics.fk.forward`. Computed by `goal1` of "
        "`bench/beyond_thesis.py` (the same function that report uses, docs/beyond-thesis.md "
        "section 1).",
        "",
    ]
    L += _table(
        [
            "route",
            "thesis (section 6.1)",
            "held-out tool position vs true, mean (mm)",
            "max (mm)",
            "vs noisy CMM, mean (mm)",
        ],
        rows,
    )
    L += [
        "",
        f"**Comment.** On the thesis's own route parcal's held-out tool error is {_g(two)} mm: "
        "the self-calibration fixes the scale with the nominal leg-end distances and cannot "
        "see the leg errors that change no distance but move the platform, and the 12 "
        "end-effector parameters absorb only part of that. The thesis never measures this: "
        "its 1.0506 mm is the second stage alone, with exact platform poses, scored against "
        "the noisy CMM poses it was fitted to (parcal's counterpart: "
        f"{_g(known)} mm against the truth; against the noisy held-out CMM poses, the last "
        "column, every good model scores about the CMM noise itself: "
        f"{_g(float(np.mean(b['cmm']['integrated'])))} mm for the integrated one). "
        "The integrated "
        f"estimate reaches {_g(integ)} mm, {_g(two / integ)} x better than the two-stage "
        "route and as good as the second stage given the exact legs and platform poses. "
        "Pose planning, identifiability, uncertainty and singularities: "
        "docs/beyond-thesis.md.",
        "",
    ]
    return L


def _section_timings(st: Study) -> list[str]:
    L = ["## Identification timings", ""]
    L.append(
        f"**Thesis** (section 6.2, for the experiment, not the simulation): nonlinear "
        f"{THESIS['timing_nonlinear']}; linear {THESIS['timing_linear']}. No timing is given "
        "for the simulation study."
    )
    L.append("")
    rows = []
    for key, run in st.convergence.items():
        rows.append(
            [
                key,
                str(run["poses"]),
                str(run["iterations"]),
                f"{run['identification_s']:.3f}",
                f"{run['wall_s']:.3f}",
            ]
        )
    for cond in ("ideal", "noisy"):
        e = st.ee[cond]
        n = st.config.ee_ideal_poses if cond == "ideal" else st.config.ee_poses
        rows.append(
            [
                f"end-effector/{cond}",
                str(n),
                str(len(e["history_pos"]) - 1),
                f"{e['identification_s']:.4f}",
                "",
            ]
        )
    L += _table(["model/data", "poses", "iterations", "identification (s)", "call (s)"], rows)
    slowest = max(
        [r["identification_s"] for r in st.convergence.values()]
        + [e["identification_s"] for e in st.ee.values()]
    )
    L += [
        "",
        f"**Comment.** At most {_g(slowest)} s per identification instead of hours: besides "
        "25 years of hardware, parcal "
        "vectorises the model over the poses, uses analytic Jacobians and a gradient-based "
        "solver where the thesis ran an interpreted derivative-free Complex search. The "
        "comparison is only indicative (different data: the thesis's times are for its "
        "experiment).",
        "",
    ]
    return L


# ----------------------------------------------------------------------------- main
def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny configuration")
    ap.add_argument("--out-dir", type=Path, default=REPO / "docs")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    cfg = StudyConfig.tiny() if args.quick else StudyConfig()
    st = run_study(cfg, log=True)
    paths = render_plots(st, args.out_dir / "img")
    gs = git_state()
    meta = {
        "date": dt.datetime.now(dt.UTC).date().isoformat(),
        "commit": gs["commit"],
        "dirty": gs["dirty"],
        "machine": f"{os.cpu_count()} cores, Python {platform.python_version()}, "
        f"NumPy {np.__version__}",
    }
    md = render_markdown(st, meta)
    out = args.out_dir / "thesis-reproduction.md"
    out.write_text(md)
    for p in [out, *paths]:
        print(f"wrote {p}")
    print(f"reproduce_thesis: ran {time.perf_counter() - t0:.1f} s (study {st.seconds:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
