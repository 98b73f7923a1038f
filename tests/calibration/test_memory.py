"""Memory of the identification kernels stays linear in the poses (issue 11).

A full SVD of a (rows x n) Jacobian builds a (rows x rows) U: at 6,000 rows that is
288 MB for a 3 MB Jacobian. The basis must come from the n x n triangular factor.
"""

from __future__ import annotations

import tracemalloc

import numpy as np

from calibration.identifiability import analyse
from calibration.nonlinear import observable_basis


def _rank_deficient(rows: int, n: int, rank: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.standard_normal((rows, rank)) @ rng.standard_normal((rank, n))


def test_observable_basis_memory_is_linear_in_rows() -> None:
    J = _rank_deficient(6000, 63, 40, seed=1)  # 3 MB
    tracemalloc.start()
    try:
        observable_basis(J, 40, 1e-10)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # J's copy in the QR plus n x n factors: a few times 3 MB; a (6000)^2 U is 288 MB
    assert peak < 5 * J.nbytes


def test_observable_basis_spans_the_row_space_of_the_full_svd() -> None:
    """Oracle: the projector onto the basis equals the one from numpy's full SVD."""
    J = _rank_deficient(300, 20, 12, seed=2)
    B, s, rank = observable_basis(J, 12, 1e-10)
    _, s_ref, Vt = np.linalg.svd(J, full_matrices=True)
    assert rank == 12
    np.testing.assert_allclose(s[:12], s_ref[:12], rtol=1e-12)
    P = B @ B.T
    P_ref = Vt[:12].T @ Vt[:12]
    np.testing.assert_allclose(P, P_ref, atol=1e-10)
    # fewer rows than parameters: no QR, the same answer as the SVD of J itself
    Jw = _rank_deficient(10, 20, 8, seed=3)
    Bw, _, rw = observable_basis(Jw, 8, 1e-10)
    assert rw == 8 and Bw.shape == (20, 8)
    np.testing.assert_allclose(Jw @ (np.eye(20) - Bw @ Bw.T), 0.0, atol=1e-9)


def test_identifiability_memory_is_linear_in_rows() -> None:
    J = _rank_deficient(6000, 30, 20, seed=4)
    names = [f"p{k}" for k in range(30)]
    tracemalloc.start()
    try:
        out = analyse(J, names)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert out.rank == 20
    assert peak < 8 * J.nbytes  # a full SVD's (6000)^2 U would be 288 MB (200 x J)
