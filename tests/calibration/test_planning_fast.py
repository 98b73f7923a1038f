"""Fast tests of the pose planning (calibration/planning.py, issue 14 item 3).

The relaxation bound printed beside a plan bounds every design of the
candidates; plans are deterministic for a seed; the work the candidate search
spends is counted (leg solves, margin-robot closure checks), so its cost is
checked without a clock. bench/planning.py measures time and worth.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from calibration import integrated as ig
from calibration import planning as pl
from calibration import simulation as sim
from kinematics.examples import thesis_robot
from kinematics.robot import Robot

N = 60
MARGIN = 4


@cache
def _cands(seed: int = 3) -> tuple[Robot, pl.Candidates]:
    nom = thesis_robot()
    return nom, pl.candidates(nom, N, seed, n_reference=30, margin_models=MARGIN)


@cache
def _plan(criterion: str, k: int = 8) -> pl.Plan:
    nom, c = _cands()
    return pl.plan(nom, c, k, criterion=criterion)  # type: ignore[arg-type]


@pytest.mark.parametrize("criterion", ["I", "D", "A"])
def test_bound_is_above_the_achieved_criterion(criterion: str) -> None:
    nom, c = _cands()
    p = _plan(criterion)
    assert p.value <= p.bound + 1e-9 * abs(p.bound)
    # in mm: no design of the candidates predicts better than the bound
    assert 0 < p.bound_rms_mm <= p.predicted_rms_mm
    assert 0 < p.efficiency <= 1
    _, info, W, _, _ = pl.design_matrices(nom, c)
    rng = np.random.default_rng(4)
    for _ in range(30):  # random designs cannot beat the certificate either
        idx = rng.choice(N, 8, replace=False)
        assert pl.predicted_rms(info, W, idx) >= p.bound_rms_mm
    doc = p.to_document(nom)["plan"]
    assert doc["bound_rms_mm"] == p.bound_rms_mm and doc["efficiency"] == p.efficiency


def test_i_plan_close_to_its_bound() -> None:
    """With 20 poses, greedy + exchange on the I criterion end within 10 % of the bound (RMS).

    (With 8 poses, 72 rows for 54 parameters, the relaxation is loose: 40 % here.)
    """
    p = _plan("I", 20)
    assert p.predicted_rms_mm <= 1.1 * p.bound_rms_mm


def test_deterministic_for_a_seed() -> None:
    nom, c = _cands()
    c2 = pl.candidates(nom, N, 3, n_reference=30, margin_models=MARGIN)
    np.testing.assert_array_equal(c.q, c2.q)
    np.testing.assert_array_equal(c.reference_q, c2.reference_q)
    assert c.work == c2.work and c.dropped == c2.dropped
    p2 = pl.plan(nom, c2, 8)
    np.testing.assert_array_equal(p2.indices, _plan("I").indices)
    assert p2.value == _plan("I").value and p2.bound == _plan("I").bound
    c3 = pl.candidates(nom, N, 4, n_reference=30, margin_models=MARGIN)
    assert not np.allclose(c3.q, c.q)  # another seed, other candidates


def test_candidates_valid_and_reached_by_every_margin_robot() -> None:
    nom, c = _cands()
    assert c.n == N and np.all(c.condition < 100)
    assert ig.closure(nom, c.q).ok.all()
    others = [
        sim.make_true_robot(nom, sim.random_true_errors(nom, seed=10_000 * 4 + m, scale=1.5))
        for m in range(MARGIN)
    ]
    for other in others:
        assert ig.closure(other, c.q, max_iter=pl.MARGIN_ITERATIONS).ok.all()


def test_work_is_counted_and_bounded() -> None:
    """The search's work, independent of the machine's speed.

    Every pose drawn is solved once; a kept candidate costs one closure check per
    margin robot, a rejected one stops at its first failing robot (robots tried
    most-rejecting first), so the checks stay well below margin robots x poses
    tested. 60 candidates need one batch.
    """
    _, c = _cands()
    w = c.work
    assert w["rounds"] == 1 and w["leg_solves"] == pl.BATCH
    kept = w["leg_solves"] - c.dropped  # candidates found (>= N, the last batch's extra)
    assert kept >= N
    rejected = w["margin_tested"] - kept
    assert w["closure_checks"] >= MARGIN * kept + rejected  # a rejection costs >= 1 check
    # ... and, tried most-rejecting robot first, well under MARGIN on average
    assert w["closure_checks"] <= MARGIN * kept + 2 * rejected


@cache
def _default() -> tuple[Robot, pl.Candidates]:
    nom = thesis_robot()
    return nom, pl.candidates(nom, 400, 0)


def test_planned_20_predict_better_than_random_40() -> None:
    """The covariance proxy of bench/planning.py's goal on the thesis robot (default search).

    Predicted held-out RMS tool error (section 4's linearised covariance, validated
    by its Monte-Carlo test) of the 20-pose plan against the mean over 20 draws of
    40 random scenario poses, in one reduced basis.
    """
    nom, c = _default()
    p = pl.plan(nom, c, 20)
    T_box, q_box = sim.sample_poses(nom, 200, 11)
    both = pl.Candidates(
        np.concatenate([c.T_base_platform, T_box]),
        np.concatenate([c.q, q_box]),
        np.zeros(c.n + 200),
        0,
        c.reference_q,
    )
    _, info, W, _, _ = pl.design_matrices(nom, both)
    planned = pl.predicted_rms(info, W, p.indices)
    assert planned == pytest.approx(p.predicted_rms_mm, rel=1e-6)
    rng = np.random.default_rng(0)
    r40 = [pl.predicted_rms(info, W, c.n + rng.choice(200, 40, replace=False)) for _ in range(20)]
    assert planned < float(np.mean(r40))
    assert p.bound_rms_mm < planned < 1.05 * p.bound_rms_mm


def test_thesis_default_search_work() -> None:
    """``parcal plan``'s default search (400 candidates, 16 margin robots) on the thesis robot.

    The previous search drew 12,800 poses in 50 rounds of 256 and ran a closure of
    each of the 16 margin robots (3 x the table errors) on every pose that passed
    the flags; this one draws at most 4,096 in at most 3 rounds.
    """
    _, c = _default()
    assert c.n == 400
    assert c.work["rounds"] <= 3 and c.work["leg_solves"] <= 4 * pl.BATCH
    w = c.work
    kept = w["leg_solves"] - c.dropped
    rejected = w["margin_tested"] - kept
    # a pose the margin robots reject costs under 5 of its 16 possible checks on average
    # (3.8 measured)
    assert w["closure_checks"] <= 16 * kept + 5 * rejected


def test_bad_home_and_counts() -> None:
    nom, _ = _cands()
    with pytest.raises(ValueError, match="candidates"):
        pl.candidates(nom, 0, 1)
    with pytest.raises(ValueError, match="poses"):
        pl.plan(nom, _cands()[1], N + 1)


def test_refinement_never_worse_and_bounded() -> None:
    """``refine``: poses drawn around the chosen ones; the choice among all is at least as good."""
    nom, c = _cands()
    seen: list[tuple[str, int, int]] = []
    p = pl.plan(nom, c, 20, refine=True, progress=lambda s, d, t: seen.append((s, d, t)))
    base = _plan("I", 20)
    assert p.candidates is not None and p.candidates.n > c.n
    np.testing.assert_array_equal(p.candidates.q[: c.n], c.q)  # the given ones kept, first
    assert p.predicted_rms_mm <= base.predicted_rms_mm * (1 + 1e-9)
    assert p.value <= p.bound + 1e-9 * abs(p.bound) and p.bound_rms_mm <= p.predicted_rms_mm
    assert p.candidates.work["leg_solves"] == c.work["leg_solves"] + 20 * pl.REFINE_PROPOSALS
    assert [x for x in seen if x[0] == "refine"] == [("refine", 0, 1), ("refine", 1, 1)]
    # every added pose passes the candidates' checks
    added = p.candidates.q[c.n :]
    assert ig.closure(nom, added).ok.all() and np.all(p.candidates.condition < 100)
    again = pl.plan(nom, c, 20, refine=True)
    np.testing.assert_array_equal(again.indices, p.indices)  # deterministic


def _exchange_full_passes(
    chosen: list[int], Mx: np.ndarray, info: np.ndarray, Jr: np.ndarray, criterion: str, W: object
) -> tuple[list[int], np.ndarray, int]:
    """Textbook Fedorov exchange (Atkinson-Donev-Tobias 2007 ch. 12), written independently:
    whole passes over the positions until a pass swaps nothing; per position every other
    candidate's criterion is computed directly (no Woodbury), the best one taken if it
    improves."""
    chosen = list(chosen)
    swaps = 0
    for _ in range(10):
        improved = False
        for pos in range(len(chosen)):
            base = Mx - info[chosen[pos]]
            cur = pl._score(Mx, criterion, W)  # type: ignore[arg-type]
            scores = np.array(
                [pl._score(base + info[j], criterion, W) for j in range(info.shape[0])]  # type: ignore[arg-type]
            )
            scores[chosen] = -np.inf
            j = int(np.argmax(scores))
            if scores[j] > cur + 1e-9 * abs(cur):
                chosen[pos], Mx = j, base + info[j]
                swaps += 1
                improved = True
        if not improved:
            break
    return chosen, Mx, swaps


@pytest.mark.parametrize("criterion", ["I", "D", "A"])
def test_exchange_matches_the_textbook_passes(criterion: str) -> None:
    """:func:`calibration.planning._exchange` (batched gains, stops after k positions in a row
    without a swap) gives the same design as full passes of direct criterion evaluations."""
    nom, c = _cands()
    Jr, info, W, _, _ = pl.design_matrices(nom, c)
    Wc = W if criterion == "I" else None
    rng = np.random.default_rng(11)
    for k in (10, 14):
        start = [int(i) for i in rng.choice(N, k, replace=False)]  # a poor start: many swaps
        M0 = info[start].sum(axis=0)
        ch, Mx, sw = pl._exchange(start, M0, info, Jr, criterion, Wc, 10)  # type: ignore[arg-type]
        ref_ch, ref_Mx, ref_sw = _exchange_full_passes(start, M0, info, Jr, criterion, Wc)
        assert sw > 0 and ch == ref_ch and sw == ref_sw
        np.testing.assert_allclose(Mx, ref_Mx, rtol=1e-12, atol=0.0)


def test_candidates_do_not_depend_on_the_batches(monkeypatch: pytest.MonkeyPatch) -> None:
    """The candidates are the first n valid poses of the seeded stream: batch sizes (the first
    batch, the overshoot of the later ones) change only the work, never the poses."""
    nom = thesis_robot()
    monkeypatch.setattr(pl, "BATCH", 4096)  # one batch: the plain first-n-valid reference
    one = pl.candidates(nom, N, 5, n_reference=10, margin_models=MARGIN)
    assert one.work["rounds"] == 1
    rounds = []
    for batch, overshoot in ((128, 0.5), (128, 3.0), (256, 1.05)):
        monkeypatch.setattr(pl, "BATCH", batch)
        monkeypatch.setattr(pl, "OVERSHOOT", overshoot)
        c = pl.candidates(nom, N, 5, n_reference=10, margin_models=MARGIN)
        np.testing.assert_array_equal(c.q, one.q)
        np.testing.assert_array_equal(c.T_base_platform, one.T_base_platform)
        assert c.work["leg_solves"] < one.work["leg_solves"]
        rounds.append(c.work["rounds"])
    assert rounds[0] >= 2  # the small batches did split the stream
