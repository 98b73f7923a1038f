"""Deployments through the service over a lossy link between processes (bounded runs).

The controller simulator is a ``parcal controller-sim`` process whose hub loses and
corrupts frames in both directions (``--loss``, ``--corrupt``); each deployment is
the service's :func:`run_deployment` with its own gateway on ``hub://SOCKET``
(``bench/bench_deploy_lossy.py`` runs the same with 50 per link and prints the table).
The deadlines here are generous where the assertion is "verified", so a loaded
host cannot fail the test; where failures are allowed the issue's 10 s is used.
"""

from __future__ import annotations

import pytest

from bench.bench_deploy_lossy import run_lossy


def test_ten_deployments_at_5_percent_loss_all_verified() -> None:
    r = run_lossy(10, 0.05, 0.01, seed=3, deadline_s=60.0)
    assert r.verified == r.n == 10, list(zip(r.statuses, r.details, strict=True))
    assert r.wrong_activations == 0
    assert r.activations == 10 and r.unreported_activations == 0


@pytest.mark.extended  # bench_deploy_lossy runs 50 of these
def test_ten_deployments_at_10_percent_loss_verified_or_clearly_failed() -> None:
    r = run_lossy(10, 0.10, 0.02, seed=4, deadline_s=10.0)
    assert r.verified + r.clearly_failed == r.n == 10, r.statuses
    for status, detail in zip(r.statuses, r.details, strict=True):
        if status == "failed":  # the reason, not just a word
            assert "not verified" in detail or "no reply" in detail, detail
    assert r.wrong_activations == 0  # never a model that was not received whole
    assert r.activations >= r.verified
