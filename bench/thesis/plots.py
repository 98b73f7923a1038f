"""The nine figures of the section 6.1 reproduction (Figs. 6.3-6.10), drawn from a :class:`Study`.

Each ``_fig_*`` function turns the study's plain numbers into one matplotlib
figure; :data:`FIGURES` names the files and :func:`render_plots` writes them.
The thesis's printed values are overlaid in one style (:data:`THESIS_STYLE`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

from bench.thesis.reference import THESIS
from bench.thesis.study import LEG_H, RES_H, Study, stats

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


def _convergence_axis(
    ax: Any, thesis: Sequence[float], ylabel: str, title: str, small: bool = False
) -> None:
    """A per-iteration panel: the thesis's printed values over parcal's, on a log axis."""
    ax.plot(range(len(thesis)), _positive(thesis), **THESIS_STYLE)
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel(ylabel)
    if small:
        ax.set_title(title, fontsize=9)
    else:
        ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7 if small else 8)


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


def _fig_convergence(
    st: Study,
    methods: Sequence[str],
    metric: str,
    thesis_keys: tuple[str, str],
    ylabel: str,
    label: str,
    title: str,
) -> plt.Figure:
    """Per-iteration history of ``metric`` (ideal | noisy panels) over the thesis's labels.

    ``label`` is formatted with ``method`` and ``n`` (calibration poses).
    """
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, cond, key, tag in (
        (axes[0], "ideal", thesis_keys[0], "(a) ideal"),
        (axes[1], "noisy", thesis_keys[1], "(b) encoder noise"),
    ):
        for method in methods:
            run = st.convergence.get(f"{method}/{cond}")
            if run is None:
                continue
            h = run["history"].get(metric, [])
            ax.plot(
                range(len(h)),
                _positive(h),
                "o-",
                ms=3,
                color=METHOD_COLORS[method],
                label=label.format(method=method, n=run["poses"]),
            )
        _convergence_axis(ax, THESIS[key], ylabel, tag)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def _fig_convergence_leg(st: Study) -> plt.Figure:
    return _fig_convergence(
        st,
        ("linear-distance", "nonlinear"),
        LEG_H,
        ("fig6_5a", "fig6_5b"),
        "mean leg-end distance error (mm), eq. 5.34",
        "parcal {method} ({n} poses)",
        "Fig. 6.5: linear model (i), convergence per iteration (nonlinear for reference)",
    )


def _fig_convergence_residue(st: Study) -> plt.Figure:
    return _fig_convergence(
        st,
        ("linear-residue",),
        RES_H,
        ("fig6_7a", "fig6_7b"),
        "passive-joint residue (rad), eq. 5.49",
        "parcal {method}, rms ({n} poses)",
        "Fig. 6.7: linear model (ii), convergence per iteration",
    )


def _spread(
    by_count: dict[int, list[dict[str, float] | str]], key: str
) -> tuple[list[int], list[float], list[float], list[float]]:
    """Pose counts with a success, and the mean, min and max of ``key`` over the seeds."""
    xs, mean, lo, hi = [], [], [], []
    for n, rows in by_count.items():
        s = stats(rows, key)
        if s["n"] == 0:
            continue
        xs.append(n)
        mean.append(s["mean"])
        lo.append(s["min"])
        hi.append(s["max"])
    return xs, mean, lo, hi


def _band(ax: Any, st: Study, method: str, key: str, label: str, style: str = "o-") -> None:
    xs, mean, lo, hi = _spread(st.pose_study[method], key)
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
            title = f"({'a' if cond == 'ideal' else 'b'}) {cond}"
            _convergence_axis(ax, THESIS[tk], f"quantified {ylab}", title, small=True)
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
        xs, mean, lo, hi = _spread(st.ee_pose_study, key)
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
