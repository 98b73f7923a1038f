"""Smoke test of the section 6.1 reproduction report (``bench/thesis``, run by
``bench/reproduce_thesis.py``).

Runs the report's computation on a tiny configuration (a few seconds) and checks
properties that the full report relies on: ideal data are recovered exactly,
noise leaves a floor that the true robot itself sets, the model's noise-free
error lies below the noisy one, more poses help, the method histories agree
with the independent metrics, and the report and its plots are written.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bench.thesis.plots import FIGURES, render_plots
from bench.thesis.report import render_markdown
from bench.thesis.study import LEG_H, RES_H, StudyConfig, run_study, stats


@pytest.fixture(scope="module")
def study() -> Any:
    return run_study(StudyConfig.tiny())


def test_ideal_data_are_recovered_exactly(study: Any) -> None:
    for method in study.config.methods:
        run = study.convergence[f"{method}/ideal"]
        assert run["cal_before"]["leg_mm"] > 10.0  # the preset errors are large
        assert run["cal_after"]["leg_mm"] < 1e-8
        # unseen poses, noise-free readings: the identified model equals the true one
        assert run["val_clean_after"]["leg_mm"] < 1e-8
        assert run["val_clean_after"]["residue_rms"] < 1e-8
        assert run["status"] == "converged"


def test_noise_floor_order(study: Any) -> None:
    for method in study.config.methods:
        run = study.convergence[f"{method}/noisy"]
        floor = run["val_true"]["leg_mm"]  # the true robot on the noisy held-out readings
        assert 0.05 < floor < 2.0
        assert run["cal_after"]["leg_mm"] < run["cal_before"]["leg_mm"] / 30
        # a calibrated model cannot beat the true robot by much on unseen noisy data ...
        assert run["val_after"]["leg_mm"] > 0.9 * floor
        # ... but it gets near it
        assert run["val_after"]["leg_mm"] < 2.0 * floor
        # and its actual (noise-free) error is below what the noisy readings show
        assert run["val_clean_after"]["leg_mm"] < run["val_after"]["leg_mm"]
        assert run["val_after"]["residue_rms"] > 0.5 * study.config.encoder_noise / np.sqrt(3)


def test_histories_agree_with_the_metrics(study: Any) -> None:
    # the methods' own first history value is the nominal model's metric (independent code)
    for key in ("nonlinear/ideal", "linear-distance/noisy"):
        run = study.convergence[key]
        h = run["history"][LEG_H]
        assert h[0] == pytest.approx(run["cal_before"]["leg_mm"], rel=1e-9)
        assert h[-1] == pytest.approx(run["cal_after"]["leg_mm"], rel=1e-6, abs=1e-12)
    run = study.convergence["linear-residue/ideal"]
    h = run["history"][RES_H]
    assert h[0] == pytest.approx(run["cal_before"]["residue_rms"], rel=1e-6)
    assert h[-1] < 1e-9


def test_more_poses_help(study: Any) -> None:
    counts = sorted(study.config.pose_counts)
    rows = study.pose_study["nonlinear"]
    few = stats(rows[counts[0]], "clean_leg_mm")
    many = stats(rows[counts[-1]], "clean_leg_mm")
    assert few["n"] > 0 and many["n"] == len(study.config.seeds)
    assert many["mean"] < few["mean"]
    for method in study.config.methods:  # every method runs on the largest count
        assert stats(study.pose_study[method][counts[-1]], "val_leg_mm")["refused"] == 0


def test_end_effector(study: Any) -> None:
    ideal, noisy = study.ee["ideal"], study.ee["noisy"]
    assert ideal["cal_before"]["pos_mm"] > 10.0
    assert ideal["cal_after"]["pos_mm"] < 1e-9
    # Table 6.2: the preset T_B0,B and T_A,E errors are recovered from 3 exact poses
    assert max(ideal["recovered"].values()) < 1e-9
    floor = study.ee_floor["pos_mm"]
    assert 0.5 * floor < noisy["val_after"]["pos_mm"] < 1.5 * floor
    for scores in (noisy["cal_before"], noisy["val_after"]):
        assert scores["rot_frob"] == pytest.approx(np.sqrt(2) * scores["rot_rad"], rel=1e-9)
    counts = sorted(study.ee_pose_study)
    first = stats(study.ee_pose_study[counts[0]], "pos_mm")["mean"]
    last = stats(study.ee_pose_study[counts[-1]], "pos_mm")["mean"]
    assert last < first


def test_report_and_plots(study: Any, tmp_path: Path) -> None:
    paths = render_plots(study, tmp_path / "img", dpi=30)
    assert sorted(p.name for p in paths) == sorted(FIGURES)
    for p in paths:
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 2_000
    md = render_markdown(
        study, {"date": "2026-12-14", "commit": "abc123", "dirty": "", "machine": "test"}
    )
    for n in range(3, 11):
        assert f"Fig. 6.{n}" in md
        assert f"img/repro-fig6-{n}.png" in md
    assert "abc123" in md and "2026-12-14" in md
    assert "0.469" in md and "29.538" in md and "24.275" in md  # the thesis's numbers
    assert "nan" not in md.lower().replace("nanometre", "")


def test_stats_counts_refusals() -> None:
    s = stats([{"x": 1.0}, "refused: too few poses", {"x": 3.0}], "x")
    assert (s["mean"], s["min"], s["max"], s["n"], s["refused"]) == (2.0, 1.0, 3.0, 2, 1)
    empty = stats(["refused: no"], "x")
    assert empty["n"] == 0 and empty["refused"] == 1 and np.isnan(empty["mean"])


def test_pose_distribution_sensitivity(study: Any) -> None:
    rows = [r for r in study.sensitivity if "before_leg_mm" in r]
    assert len(study.sensitivity) == len(study.config.range_scales) and rows
    for r in rows:
        assert r["before_leg_mm"] > 10.0
        assert 0.05 < r["floor_leg_mm"] < 2.0
        if "after_leg_mm" in r:  # calibrated on noisy data: near the floor, far below the start
            assert r["after_leg_mm"] < r["before_leg_mm"] / 30
    # a different sampling box gives different poses, hence a different initial error
    assert len({round(r["before_leg_mm"], 6) for r in rows}) == len(rows)


@pytest.mark.parametrize("how", [["bench/reproduce_thesis.py"], ["-m", "bench.reproduce_thesis"]])
def test_command_runs_as_a_file_and_as_a_module(how: list[str]) -> None:
    # the documented command runs the file directly, where bench/ is not on sys.path
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run(
        [sys.executable, *how, "--help"], cwd=root, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert "--quick" in out.stdout and "--out-dir" in out.stdout
