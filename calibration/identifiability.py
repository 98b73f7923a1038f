"""Identifiability: base parameters of a model, a robot configuration and a pose set.

Given the identification Jacobian ``J`` (m residuals x n parameters) of a
model at a pose set:

1. the columns are equilibrated (unit norm; parameters in mm and rad become
   comparable, as in :mod:`calibration.gauge`); columns below 1e-12 of the
   largest norm are first-order insensitive and count as zero (equilibrating
   them would turn rounding noise into a spurious direction);
2. the SVD gives the numerical rank (singular values above ``rtol * s_max``)
   and the null space: the parameter combinations that no data of this pose
   set can see;
3. QR with column pivoting (``scipy.linalg.qr(..., pivoting=True)``, LAPACK
   ``geqp3``) picks a set of *base parameters*: the first ``rank`` pivot
   columns are linearly independent and span the identifiable space; every
   other parameter is *regrouped* into them, ``J[:, k] = J_base @ beta_k``
   (so only ``x_base + beta x_rest`` is identified).

The expected gauge (:func:`calibration.integrated.expected_gauge_dim`,
:func:`calibration.nonlinear.expected_gauge_dim`) counts the structural
unobservable directions from the joint types; a pose set that reaches a lower
rank than ``n - gauge`` is too poor. Observability indices of the spectrum
(over the identifiable singular values ``s_1 >= ... >= s_r``): D-optimality
``sum log s_i^2`` (log det of the information matrix), O1 =
``(prod s_i)^(1/r) / sqrt(m)`` (Borm and Menq), the condition number, and the
smallest identifiable singular value (E-optimality).

Written here because the rank decision and the regrouping must use the
project's parameter names and gauges; the decompositions are LAPACK's.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import scipy.linalg

from calibration.api import CalibrationError
from calibration.gauge import RANK_RTOL
from calibration.session import Session
from kinematics.robot import Robot
from kinematics.se3 import Array

__all__ = ["Identifiability", "analyse", "for_sessions", "observability"]

Model = Literal["integrated", "nonlinear"]


@dataclass(eq=False)
class Identifiability:
    """What a model and a pose set can identify.

    Attributes
    ----------
    names : tuple of str
        Parameter names (layout order).
    rank : int
        Number of identifiable combinations (base parameters).
    expected_rank : int or None
        ``n - expected gauge dimension`` from the joint types.
    singular_values : array, shape (min(m, n),)
        Of the column-equilibrated Jacobian, descending, normalised by the largest.
    base : list of str
        Base parameters (QR column pivoting order).
    regrouped : dict
        For each non-base parameter, the base parameters it is absorbed into:
        ``{name: {base_name: beta}}`` (largest |beta| first, up to 6, |beta| > 1e-6).
    null_space : list of dict
        Unobservable combinations (unit vectors in parameter units), each as
        ``{name: coefficient}`` of its largest entries (up to 8).
    indices : dict
        Observability indices (``d_optimality``, ``o1``, ``condition``, ``e_optimality``).
    null_basis : array, shape (n, n - rank)
        The null space in full (unit columns, parameter units).
    gauge : str
        The gauge parcal fixes for this model.
    """

    names: tuple[str, ...]
    rank: int
    expected_rank: int | None
    singular_values: Array
    base: list[str]
    regrouped: dict[str, dict[str, float]]
    null_space: list[dict[str, float]]
    indices: dict[str, float]
    null_basis: Array
    gauge: str

    @property
    def n_parameters(self) -> int:
        return len(self.names)

    @property
    def consistent(self) -> bool:
        """The rank reaches the expected one (the pose set sees every identifiable combination)."""
        return self.expected_rank is None or self.rank == self.expected_rank

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready report."""
        return {
            "n_parameters": self.n_parameters,
            "rank": self.rank,
            "expected_rank": self.expected_rank,
            "gauge_dimension": self.n_parameters - self.rank,
            "consistent_with_gauge": self.consistent,
            "gauge": self.gauge,
            "singular_values": [float(s) for s in self.singular_values],
            "indices": self.indices,
            "base_parameters": list(self.base),
            "regrouped": self.regrouped,
            "null_space": self.null_space,
        }


def observability(singular_values: Array, rank: int, m: int) -> dict[str, float]:
    """D-optimality, O1, condition number and E-optimality of the first ``rank`` values."""
    s = np.asarray(singular_values, dtype=float)[:rank]
    if rank == 0 or s[-1] <= 0:
        return {"d_optimality": -np.inf, "o1": 0.0, "condition": np.inf, "e_optimality": 0.0}
    return {
        "d_optimality": float(np.sum(2.0 * np.log(s))),
        "o1": float(np.exp(np.mean(np.log(s))) / np.sqrt(m)),
        "condition": float(s[0] / s[-1]),
        "e_optimality": float(s[-1]),
    }


def analyse(
    J: Array,
    names: Sequence[str],
    *,
    expected_rank: int | None = None,
    rtol: float = RANK_RTOL,
    gauge: str = "",
) -> Identifiability:
    """Base parameters, null space and indices of an identification Jacobian.

    Parameters
    ----------
    J : array, shape (m, n)
        Identification Jacobian (rows residuals, columns parameters in ``names`` order).
        Columns that are all zero (fixed parameters) count as unidentifiable.
    names : sequence of str, length n
    expected_rank : int, optional
    rtol : float
        Relative rank threshold on the equilibrated singular values.

    Raises
    ------
    ValueError
        Shapes that do not match, non-finite entries.
    """
    A = np.asarray(J, dtype=float)
    if A.ndim != 2 or A.shape[1] != len(names):
        raise ValueError(f"J: shape {A.shape}, must be (m, {len(names)}) for the names given")
    if not np.all(np.isfinite(A)):
        raise ValueError("J: contains NaN or inf")
    m, n = A.shape
    c = np.linalg.norm(A, axis=0)
    # columns at rounding level (e.g. a platform point moved normal to the platform:
    # the distances change only to second order) are dead, not amplified to unit norm
    live = c > 1e-12 * (float(c.max()) if c.size else 0.0)
    c = np.where(live, c, 1.0)
    Ae = np.where(live[None, :], A / c[None, :], 0.0)
    # singular values and right vectors of Ae are those of its n x n triangular factor:
    # memory linear in the rows (a full SVD of Ae would build an m x m U)
    Rf = np.linalg.qr(Ae, mode="r") if m > n else Ae
    _, s, Vt = np.linalg.svd(Rf, full_matrices=True)
    smax = float(s[0]) if s.size and s[0] > 0 else 1.0
    rank = int(np.count_nonzero(s > rtol * smax)) if s.size else 0
    sv = s / smax
    # base parameters: QR with column pivoting (geqp3)
    _, piv = scipy.linalg.qr(Ae, mode="r", pivoting=True)
    base_idx = [int(k) for k in piv[:rank]]
    rest = [k for k in range(n) if k not in set(base_idx)]
    regrouped: dict[str, dict[str, float]] = {}
    if rest and rank:
        Jb = A[:, base_idx]
        beta, *_ = np.linalg.lstsq(Jb, A[:, rest], rcond=None)
        for col, k in enumerate(rest):
            b = beta[:, col]
            order = np.argsort(-np.abs(b))[:6]
            regrouped[names[k]] = {
                names[base_idx[i]]: float(b[i]) for i in order if abs(b[i]) > 1e-6
            }
    null: list[dict[str, float]] = []
    basis = np.zeros((n, n - rank))
    for col, v in enumerate(Vt[rank:]):
        x = np.where(live, v / c, v)  # back to parameter units
        x = x / np.linalg.norm(x)
        basis[:, col] = x
        order = np.argsort(-np.abs(x))[:8]
        null.append({names[i]: float(x[i]) for i in order if abs(x[i]) > 1e-6})
    return Identifiability(
        names=tuple(names),
        rank=rank,
        expected_rank=expected_rank,
        singular_values=sv,
        base=[names[k] for k in base_idx],
        regrouped=regrouped,
        null_space=null,
        indices=observability(s, rank, m),
        null_basis=basis,
        gauge=gauge,
    )


def for_sessions(
    robot: Robot,
    sessions: Sequence[Session],
    model: Model = "integrated",
    options: dict[str, Any] | None = None,
) -> Identifiability:
    """Identifiability of ``model`` about ``robot`` with the poses of ``sessions``.

    ``integrated``: the 84-parameter model of :mod:`calibration.integrated`
    (weighted by the option sigmas); ``nonlinear``: the 63-parameter leg-end
    distance model of :mod:`calibration.nonlinear` (section 5.3).
    """
    if model == "integrated":
        from calibration import integrated as ig

        opt = ig._options(dict(options or {}), robot)
        data = ig.collect(robot, sessions)
        layout = ig.layout_for(robot, opt["fixed"])
        lin = ig.linearise(robot, data, layout, ig._sigmas(opt))
        return analyse(
            lin.J,
            layout.names,
            expected_rank=layout.n_active - ig.expected_gauge_dim(robot),
            rtol=float(opt["rank_rtol"]),
            gauge=(
                "steps orthogonal to the null space (metric mm, rad x length): rigid "
                "motions of frames B and A, per dyad the motions commuting with its "
                "joint; scale fixed by the measured tool poses"
            ),
        )
    if model == "nonlinear":
        from calibration import nonlinear as nl

        if options:
            raise CalibrationError("the nonlinear analysis takes no options", field="options")
        q = nl.joint_values(robot, sessions)
        layout = nl.layout_for(robot)
        return analyse(
            nl.gauge_fixed_jacobian(robot, q),
            layout.names,
            expected_rank=layout.n_params - nl.expected_gauge_dim(robot),
            gauge=(
                "update orthogonal to the null space of the nominal distance Jacobian "
                "(base rigid motion; per dyad the motions commuting with its joint; "
                "platform rigid motion); leg-end distances identified, scale fixed by "
                "the nominal perimeter"
            ),
        )
    raise CalibrationError(f"{model!r}: must be integrated or nonlinear", field="model")
