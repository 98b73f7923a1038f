"""Tests of the identifiability analysis (calibration/identifiability.py, issue 8 goal 2)."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
import scipy.linalg

from calibration import identifiability as idf
from calibration import integrated as ig
from calibration.api import CalibrationError
from calibration.session import Session
from calibration.simulation import make_true_robot, simulate_session, thesis_true_errors
from kinematics.examples import thesis_robot
from kinematics.robot import Robot


@cache
def _setup() -> tuple[Robot, Session, Session]:
    nom = thesis_robot()
    true = make_true_robot(nom, thesis_true_errors())
    sc = simulate_session(true, 30, 11)
    ee = simulate_session(true, 30, 12, kind="end-effector")
    return nom, sc, ee


def test_nonlinear_layout_has_41_of_72() -> None:
    """Leg-end distances identified (9 platform-point errors): 6 base + 18 dyad + 6
    platform rigid-motion directions and the scale (fixed by the perimeter) unseen."""
    nom, sc, _ = _setup()
    rep = idf.for_sessions(nom, [sc], "nonlinear")
    assert (rep.n_parameters, rep.rank, rep.expected_rank) == (72, 41, 41)
    assert rep.consistent
    assert len(rep.base) == 41 and len(rep.null_space) == 31 and len(rep.regrouped) == 31
    # a clear gap: structural zeros at rounding level, genuine directions far above
    assert rep.singular_values[40] > 1e-6 and rep.singular_values[41] < 1e-12


def test_integrated_layout_has_54_of_84_and_the_scale_needs_the_cmm() -> None:
    nom, sc, ee = _setup()
    rep = idf.for_sessions(nom, [sc, ee])
    assert (rep.n_parameters, rep.rank, rep.expected_rank) == (84, 54, 54)
    assert rep.consistent
    # encoders only: T_{B0,B} and T_{A,E} (12), base and platform rigid motions (12),
    # per revolute dyad 2 (18) and the global scale (1) are unobservable: 84 - 43 = 41
    alone = idf.for_sessions(nom, [sc])
    assert alone.rank == 41 and not alone.consistent
    assert all(not n.startswith("T_") for n in alone.base)


def test_base_columns_independent_and_regrouping_reproduces_the_rest() -> None:
    nom, sc, ee = _setup()
    data = ig.collect(nom, [sc, ee])
    lay = ig.layout_for(nom)
    J = ig.linearise(nom, data, lay, (0.001, 0.5, 0.0005)).J
    rep = idf.analyse(J, lay.names, expected_rank=54)
    idx = [lay.index(n) for n in rep.base]
    Jb = J[:, idx]
    c = np.linalg.norm(Jb, axis=0)
    assert np.linalg.matrix_rank(Jb / c) == 54
    # independent oracle: scipy's null space of the equilibrated matrix has dimension 30
    ce = np.linalg.norm(J, axis=0)
    assert scipy.linalg.null_space(J / ce, rcond=1e-9).shape[1] == 30
    # every null-space direction is unseen by the data
    assert rep.null_basis.shape == (84, 30)
    assert np.linalg.norm(J @ rep.null_basis, axis=0).max() < 1e-8 * np.linalg.norm(J)
    # and the reported combinations are its largest entries
    top = max(rep.null_space[0].items(), key=lambda kv: abs(kv[1]))
    assert abs(rep.null_basis[lay.index(top[0]), 0]) == pytest.approx(abs(top[1]))
    # regrouping: a dependent column equals its base combination (where fully listed)
    for name, combo in rep.regrouped.items():
        if len(combo) < 6:
            recon = sum(b * J[:, lay.index(bn)] for bn, b in combo.items())
            np.testing.assert_allclose(recon, J[:, lay.index(name)], atol=1e-8 * np.abs(J).max())


def test_rank_deficient_pose_set_is_reported() -> None:
    nom, _sc, ee = _setup()
    few = idf.for_sessions(nom, [ee.subset(slice(0, 4))])
    assert few.rank < 54 and not few.consistent


def test_observability_indices() -> None:
    s = np.array([4.0, 2.0, 1.0, 1e-20])
    out = idf.observability(s, 3, 16)
    assert out["d_optimality"] == pytest.approx(2 * np.log(8.0))
    assert out["o1"] == pytest.approx(2.0 / 4.0)
    assert out["condition"] == pytest.approx(4.0)
    assert out["e_optimality"] == pytest.approx(1.0)


def test_report_is_json_ready() -> None:
    nom, sc, ee = _setup()
    doc = idf.for_sessions(nom, [sc, ee]).to_dict()
    assert doc["gauge_dimension"] == 30 and doc["consistent_with_gauge"]
    assert "scale fixed by the measured tool poses" in doc["gauge"]


def test_bad_input() -> None:
    nom, sc, _ = _setup()
    with pytest.raises(ValueError, match="J: shape"):
        idf.analyse(np.zeros((5, 3)), ["a", "b"])
    with pytest.raises(ValueError, match="NaN"):
        idf.analyse(np.full((5, 2), np.nan), ["a", "b"])
    with pytest.raises(CalibrationError) as exc:
        idf.for_sessions(nom, [sc], "bogus")  # type: ignore[arg-type]
    assert exc.value.field == "model"
