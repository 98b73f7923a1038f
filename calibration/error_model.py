"""Kinematic error model of a dyad robot (section 5.2, eqs. 5.1-5.10).

Every error is a small correction of the nominal model, applied the way the
thesis writes it:

- per dyad ``ij`` a left-multiplied se(3) error ``dt_ij = (dx, dy, dz, da, db, dg)``
  (``(v, w)`` order) of the initial pose, expressed in the previous frame
  (frame B for the first dyad of a leg): ``T0 <- exp(hat(dt)) @ T0`` (eqs. 5.2,
  5.6, 5.10);
- per leg an error ``dp_i`` of the leg end p'_i (frame of the last dyad,
  eq. 5.9): ``p' <- p' + dp``;
- optionally the N leg-end distances ``a_i`` (linear model (i), section 5.4):
  ``a <- a + da``;
- optionally per leg an error of the platform point p''_i (frame A):
  ``p'' <- p'' + dp''``;
- optionally the fixed transforms T_{B0,B} and T_{A,E} (end-effector model,
  eq. 5.58): ``T <- exp(hat(dt)) @ T``.

Joint twists and joint offsets stay nominal: in the local POE model a joint
offset and a twist error are absorbed by the dyad frame errors (the thesis's
63 parameters of eq. 5.10 for the section 6.1 robot: 9 x 6 + 3 x 3).

The parameter vector is flat; :class:`ParameterLayout` names its entries
(``"legs[0].dyads[1].dt[3]"``, ``"legs[2].dp[0]"``, ``"leg_end_distances[1]"``,
``"platform_points[0].dp[2]"``, ``"T_world_base.dt[5]"``,
``"T_platform_tool.dt[0]"``), in that group order, and gives slices and an
``active`` mask (parameters a method may change; inactive ones are gauge or
fixed by the user and must stay 0).

:func:`leg_end_jacobian` is the analytic derivative of the leg ends p_i in B
with respect to the dyad errors and leg-end errors at ``dx = 0``, batched over
poses; every identification method builds on it. Written by hand because no
library models local-POE error parameters of parallel robots.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from functools import cached_property
from typing import Any, ClassVar, Self

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics import se3
from kinematics.robot import Robot
from kinematics.se3 import Array

__all__ = [
    "ModelErrors",
    "ParameterLayout",
    "apply",
    "identified_errors",
    "joint_jacobian",
    "leg_end_jacobian",
    "tool_poses",
]


@dataclass(frozen=True)
class ParameterLayout:
    """Names, slices and active mask of a flat error-parameter vector.

    Build with :meth:`for_robot`. Group order in the vector: dyad errors
    (leg by leg, dyad by dyad, 6 each), leg-end errors (3 per leg),
    leg-end distances (N), platform-point errors (3 per leg), T_{B0,B} (6),
    T_{A,E} (6); absent groups take no room.

    Attributes
    ----------
    leg_sizes : tuple of int
        Dyads per leg.
    dyads, leg_ends, distances, platform_points, world_base, platform_tool : bool
        Which groups are in the vector.
    fixed : frozenset of str
        Names of parameters held at 0 (inactive).
    """

    leg_sizes: tuple[int, ...]
    dyads: bool = True
    leg_ends: bool = True
    distances: bool = False
    platform_points: bool = False
    world_base: bool = False
    platform_tool: bool = False
    fixed: frozenset[str] = field(default_factory=frozenset)

    # ----------------------------------------------------------- construction
    @classmethod
    def for_robot(
        cls,
        robot: Robot,
        *,
        dyads: bool = True,
        leg_ends: bool = True,
        distances: bool = False,
        platform_points: bool = False,
        world_base: bool = False,
        platform_tool: bool = False,
        fixed: Sequence[str] = (),
    ) -> ParameterLayout:
        """Layout for ``robot``; defaults give the 63 parameters of eq. 5.10 (thesis robot).

        ``distances=True`` adds the N leg-end distances of linear model (i)
        (66 for the thesis robot); ``world_base`` / ``platform_tool`` add the
        6 + 6 end-effector parameters (section 5.6).
        """
        layout = cls(
            leg_sizes=tuple(robot.leg_sizes),
            dyads=dyads,
            leg_ends=leg_ends,
            distances=distances,
            platform_points=platform_points,
            world_base=world_base,
            platform_tool=platform_tool,
        )
        return layout.with_fixed(fixed)

    def with_fixed(self, names: Sequence[str]) -> ParameterLayout:
        """A copy with the parameters ``names`` (added to those already) held at 0."""
        known = set(self.names)
        bad = [n for n in names if n not in known]
        if bad:
            raise ValueError(f"fixed: unknown parameter name(s) {bad[:5]}")
        return replace(self, fixed=self.fixed | frozenset(names))

    # ----------------------------------------------------------------- layout
    @property
    def n_legs(self) -> int:
        return len(self.leg_sizes)

    @cached_property
    def _groups(self) -> dict[str, slice]:
        out: dict[str, slice] = {}
        k = 0
        sizes = [
            ("dyads", self.dyads, 6 * sum(self.leg_sizes)),
            ("leg_ends", self.leg_ends, 3 * self.n_legs),
            ("distances", self.distances, self.n_legs),
            ("platform_points", self.platform_points, 3 * self.n_legs),
            ("world_base", self.world_base, 6),
            ("platform_tool", self.platform_tool, 6),
        ]
        for name, on, n in sizes:
            if on:
                out[name] = slice(k, k + n)
                k += n
        return out

    @property
    def groups(self) -> dict[str, slice]:
        """Slices of the present groups, keyed ``dyads``, ``leg_ends``, ``distances``,
        ``platform_points``, ``world_base``, ``platform_tool``."""
        return dict(self._groups)

    @cached_property
    def n_params(self) -> int:
        """Length of the parameter vector."""
        return max((s.stop for s in self._groups.values()), default=0)

    def __len__(self) -> int:
        return self.n_params

    def _group(self, name: str) -> slice:
        s = self._groups.get(name)
        if s is None:
            raise KeyError(f"parameter group {name!r} is not in this layout")
        return s

    def _dyad_offset(self, i: int, j: int) -> int:
        if not 0 <= i < self.n_legs or not 0 <= j < self.leg_sizes[i]:
            raise IndexError(f"no dyad legs[{i}].dyads[{j}]")
        return self._group("dyads").start + 6 * (sum(self.leg_sizes[:i]) + j)

    def dyad_slice(self, i: int, j: int) -> slice:
        """Slice of dt_ij (6 entries, ``(v, w)``) of leg i, dyad j."""
        k = self._dyad_offset(i, j)
        return slice(k, k + 6)

    def leg_end_slice(self, i: int) -> slice:
        """Slice of dp'_i (3 entries, mm, frame of the last dyad of leg i)."""
        return self._leg_point("leg_ends", i)

    def _leg_point(self, group: str, i: int) -> slice:
        """The 3 entries of leg i's point in ``group`` (leg ends or platform points)."""
        if not 0 <= i < self.n_legs:
            raise IndexError(f"no leg legs[{i}]")
        k = self._group(group).start + 3 * i
        return slice(k, k + 3)

    def distances_slice(self) -> slice:
        """Slice of the N leg-end distance errors (1-2, 2-3, ..., N-1), mm."""
        return self._group("distances")

    def platform_point_slice(self, i: int) -> slice:
        """Slice of dp''_i (3 entries, mm, frame A)."""
        return self._leg_point("platform_points", i)

    def world_base_slice(self) -> slice:
        """Slice of the T_{B0,B} error (6 entries, ``(v, w)``, frame B0)."""
        return self._group("world_base")

    def platform_tool_slice(self) -> slice:
        """Slice of the T_{A,E} error (6 entries, ``(v, w)``, frame A)."""
        return self._group("platform_tool")

    @cached_property
    def names(self) -> tuple[str, ...]:
        """Name of every entry, e.g. ``"legs[0].dyads[1].dt[3]"``."""
        out: list[str] = []
        if self.dyads:
            for i, n in enumerate(self.leg_sizes):
                for j in range(n):
                    out += [f"legs[{i}].dyads[{j}].dt[{k}]" for k in range(6)]
        if self.leg_ends:
            for i in range(self.n_legs):
                out += [f"legs[{i}].dp[{k}]" for k in range(3)]
        if self.distances:
            out += [f"leg_end_distances[{i}]" for i in range(self.n_legs)]
        if self.platform_points:
            for i in range(self.n_legs):
                out += [f"platform_points[{i}].dp[{k}]" for k in range(3)]
        if self.world_base:
            out += [f"T_world_base.dt[{k}]" for k in range(6)]
        if self.platform_tool:
            out += [f"T_platform_tool.dt[{k}]" for k in range(6)]
        return tuple(out)

    def index(self, name: str) -> int:
        """Position of parameter ``name`` in the vector."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no parameter named {name!r} in this layout") from None

    @cached_property
    def active(self) -> Array:
        """Boolean mask (n_params,): True where a method may change the parameter."""
        return np.array([n not in self.fixed for n in self.names], dtype=bool)

    @property
    def n_active(self) -> int:
        return int(self.active.sum())

    @property
    def active_indices(self) -> NDArray[np.intp]:
        """Indices of the active parameters."""
        return np.flatnonzero(self.active)

    def zeros(self) -> Array:
        """A zero parameter vector, shape (n_params,)."""
        return np.zeros(self.n_params)

    # ------------------------------------------------------------ conversion
    def unpack(self, dx: ArrayLike) -> ModelErrors:
        """Split a parameter vector (n_params,) into :class:`ModelErrors` (absent groups 0)."""
        x = self._check(dx)
        dt = [np.zeros((n, 6)) for n in self.leg_sizes]
        dp = np.zeros((self.n_legs, 3))
        dd = np.zeros(self.n_legs)
        dpp = np.zeros((self.n_legs, 3))
        dwb = np.zeros(6)
        dpt = np.zeros(6)
        if self.dyads:
            for i, n in enumerate(self.leg_sizes):
                k = self._dyad_offset(i, 0)
                dt[i] = x[k : k + 6 * n].reshape(n, 6).copy()
        if self.leg_ends:
            dp = x[self._group("leg_ends")].reshape(self.n_legs, 3).copy()
        if self.distances:
            dd = x[self._group("distances")].copy()
        if self.platform_points:
            dpp = x[self._group("platform_points")].reshape(self.n_legs, 3).copy()
        if self.world_base:
            dwb = x[self._group("world_base")].copy()
        if self.platform_tool:
            dpt = x[self._group("platform_tool")].copy()
        return ModelErrors(
            dt=dt,
            dp=dp,
            d_distances=dd,
            dp_platform=dpp,
            dt_world_base=dwb,
            dt_platform_tool=dpt,
        )

    def pack(self, errors: ModelErrors) -> Array:
        """Inverse of :meth:`unpack` for the groups of this layout: -> (n_params,)."""
        x = self.zeros()
        if self.dyads:
            for i, n in enumerate(self.leg_sizes):
                k = self._dyad_offset(i, 0)
                x[k : k + 6 * n] = np.asarray(errors.dt[i], dtype=float).reshape(-1)
        if self.leg_ends:
            x[self._group("leg_ends")] = np.asarray(errors.dp, dtype=float).reshape(-1)
        if self.distances:
            x[self._group("distances")] = np.asarray(errors.d_distances, dtype=float)
        if self.platform_points:
            x[self._group("platform_points")] = np.asarray(errors.dp_platform, dtype=float).reshape(
                -1
            )
        if self.world_base:
            x[self._group("world_base")] = np.asarray(errors.dt_world_base, dtype=float)
        if self.platform_tool:
            x[self._group("platform_tool")] = np.asarray(errors.dt_platform_tool, dtype=float)
        return x

    def _check(self, dx: ArrayLike) -> Array:
        x = np.asarray(dx, dtype=float)
        if x.shape != (self.n_params,):
            raise ValueError(f"dx: shape {x.shape}, the layout has {self.n_params} parameters")
        if not np.all(np.isfinite(x)):
            raise ValueError("dx: contains NaN or inf")
        return x

    def check_robot(self, robot: Robot) -> None:
        """Raise ValueError if ``robot``'s legs do not match this layout."""
        if tuple(robot.leg_sizes) != self.leg_sizes:
            raise ValueError(
                f"robot: leg sizes {tuple(robot.leg_sizes)} do not match the layout's "
                f"{self.leg_sizes}"
            )


Shapes = Mapping[str, tuple[int, ...]]


def arrays_to_lists(errors: Any) -> dict[str, Any]:
    """A dataclass whose fields are arrays or lists of arrays (per leg) as JSON-ready nested
    lists of floats, keyed by field name (the ``to_dict`` of the error sets)."""
    out: dict[str, Any] = {}
    for f in fields(errors):
        v = getattr(errors, f.name)
        if isinstance(v, list | tuple):
            out[f.name] = [np.asarray(a, dtype=float).tolist() for a in v]
        else:
            out[f.name] = np.asarray(v, dtype=float).tolist()
    return out


def lists_to_arrays(cls: type, doc: dict[str, Any], shapes: Shapes) -> dict[str, Any]:
    """Inverse of :func:`arrays_to_lists`: the constructor arguments of dataclass ``cls``
    from ``doc``, each array reshaped to ``shapes[name]`` where given (a ``list[...]``
    field: each of its arrays)."""
    out: dict[str, Any] = {}
    for f in fields(cls):
        shape = shapes.get(f.name)
        if str(f.type).startswith("list"):
            out[f.name] = [_array(a, shape) for a in doc[f.name]]
        else:
            out[f.name] = _array(doc[f.name], shape)
    return out


def _array(value: Any, shape: tuple[int, ...] | None) -> Array:
    a = np.array(value, dtype=float)
    return a if shape is None else a.reshape(shape)


class ArrayRecord:
    """``to_dict`` / ``from_dict`` of a dataclass of float arrays and per-leg lists of them
    (the error sets): nested lists keyed by field name, reshaped by ``SHAPES`` on the way in."""

    SHAPES: ClassVar[Shapes] = {}

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready nested lists, keyed by field name."""
        return arrays_to_lists(self)

    @classmethod
    def from_dict(cls, doc: dict[str, Any]) -> Self:
        """Inverse of :meth:`to_dict`."""
        return cls(**lists_to_arrays(cls, doc, cls.SHAPES))


@dataclass(eq=False)
class ModelErrors(ArrayRecord):
    """Structured kinematic errors (all groups), mm and rad.

    Attributes
    ----------
    dt : list of arrays, shape (n_i, 6) per leg
        Dyad errors ``(v, w)``, left-multiplied, in the previous frame.
    dp : array, shape (N, 3)
        Leg-end errors dp'_i (frame of the last dyad).
    d_distances : array, shape (N,)
        Leg-end distance errors (1-2, ..., N-1).
    dp_platform : array, shape (N, 3)
        Platform-point errors dp''_i (frame A).
    dt_world_base, dt_platform_tool : array, shape (6,)
        Left-multiplied errors of T_{B0,B} and T_{A,E}.
    """

    dt: list[Array]
    dp: Array
    d_distances: Array
    dp_platform: Array
    dt_world_base: Array
    dt_platform_tool: Array

    #: The shapes ``from_dict`` gives the arrays (JSON keys as the attribute names).
    SHAPES: ClassVar[Shapes] = {"dt": (-1, 6), "dp": (-1, 3), "dp_platform": (-1, 3)}


def apply(robot: Robot, dx: ArrayLike, layout: ParameterLayout | None = None) -> Robot:
    """The robot with the errors ``dx`` applied (eqs. 5.6, 5.9, 5.10, 5.58).

    ``T0_ij <- exp(hat(dt_ij)) @ T0_ij``, ``p'_i <- p'_i + dp_i``,
    ``a <- robot.distances + da`` (only if the layout has distances),
    ``p''_i <- p''_i + dp''_i``, ``T_{B0,B} <- exp(hat(dt)) @ T_{B0,B}``,
    ``T_{A,E} <- exp(hat(dt)) @ T_{A,E}``. Twists, actuation and limits stay.

    Parameters
    ----------
    robot : Robot
    dx : array, shape (layout.n_params,)
    layout : ParameterLayout, default ``ParameterLayout.for_robot(robot)`` (dyads + leg ends)

    Returns
    -------
    Robot
        A new robot; ``robot`` is not changed.
    """
    layout = layout or ParameterLayout.for_robot(robot)
    layout.check_robot(robot)
    e = layout.unpack(dx)
    legs = []
    for i, leg in enumerate(robot.legs):
        dyads = leg.dyads
        if layout.dyads:
            E = se3.exp(e.dt[i])  # (n_i, 4, 4)
            dyads = tuple(replace(d, T0=E[j] @ d.T0) for j, d in enumerate(leg.dyads))
        leg_end = leg.leg_end + e.dp[i] if layout.leg_ends else leg.leg_end
        legs.append(replace(leg, dyads=dyads, leg_end=np.array(leg_end, dtype=float)))
    changes: dict[str, Any] = {"legs": tuple(legs)}
    if layout.distances:
        changes["leg_end_distances"] = np.asarray(robot.distances, dtype=float) + e.d_distances
    if layout.platform_points:
        changes["platform_points"] = np.asarray(robot.platform_points, dtype=float) + e.dp_platform
    if layout.world_base:
        changes["T_world_base"] = se3.exp(e.dt_world_base) @ robot.T_world_base
    if layout.platform_tool:
        changes["T_platform_tool"] = se3.exp(e.dt_platform_tool) @ robot.T_platform_tool
    return robot.replace(**changes)


def identified_errors(calibrated: Robot, nominal: Robot) -> ModelErrors:
    """Errors of ``calibrated`` against ``nominal`` (eq. 5.5 with the log, eq. 5.59).

    Per dyad ``dt_ij = log(T0_c @ T0_n^-1)`` as twist coordinates ``(v, w)``
    (frame i(j-1)), ``dp_i = p'_c - p'_n``, ``d_distances = a_c - a_n``,
    ``dp''_i = p''_c - p''_n``, and ``log(T_c T_n^-1)`` for T_{B0,B} and
    T_{A,E}. Exact inverse of :func:`apply` for rotations below pi.

    Raises
    ------
    ValueError
        If the robots' leg structures differ.
    """
    if tuple(calibrated.leg_sizes) != tuple(nominal.leg_sizes):
        raise ValueError(
            f"calibrated: leg sizes {tuple(calibrated.leg_sizes)} differ from the nominal "
            f"{tuple(nominal.leg_sizes)}"
        )
    # one batched log for every dyad and the two end transforms (eq. 5.59)
    Tc = [*(leg.T0s for leg in calibrated.legs), calibrated.T_world_base[None]]
    Tn = [*(leg.T0s for leg in nominal.legs), nominal.T_world_base[None]]
    Tc.append(calibrated.T_platform_tool[None])
    Tn.append(nominal.T_platform_tool[None])
    logs = se3.log(np.concatenate(Tc) @ se3.inv(np.concatenate(Tn)))
    ends = np.cumsum([0, *calibrated.leg_sizes])
    dt = [logs[ends[i] : ends[i + 1]] for i in range(calibrated.n_legs)]
    dp = np.stack(
        [lc.leg_end - ln.leg_end for lc, ln in zip(calibrated.legs, nominal.legs, strict=True)]
    )
    return ModelErrors(
        dt=dt,
        dp=dp,
        d_distances=np.asarray(calibrated.distances, dtype=float)
        - np.asarray(nominal.distances, dtype=float),
        dp_platform=np.asarray(calibrated.platform_points, dtype=float)
        - np.asarray(nominal.platform_points, dtype=float),
        dt_world_base=logs[-2],
        dt_platform_tool=logs[-1],
    )


def _as_poses(robot: Robot, q: ArrayLike) -> tuple[Array, tuple[int, ...]]:
    qa = np.asarray(q, dtype=float)
    if qa.ndim < 1 or qa.shape[-1] != robot.n_joints:
        raise ValueError(f"q: shape {qa.shape}, last axis must be n_joints = {robot.n_joints}")
    lead = qa.shape[:-1]
    return qa.reshape(-1, robot.n_joints), lead


def _point_map(T: Array, p: Array) -> Array:
    """d p / d xi for a spatial twist xi = Ad(T) dt: [R, hat(t - p) R], (P, 3, 6)."""
    R = T[..., :3, :3]
    out = np.empty((*T.shape[:-2], 3, 6))
    out[..., :3] = R
    out[..., 3:] = se3.hat3(T[..., :3, 3] - p) @ R
    return out


def leg_end_jacobian(
    robot: Robot, q: ArrayLike, layout: ParameterLayout | None = None
) -> tuple[Array, Array]:
    """Leg ends p_i in B and their derivative with respect to the error parameters.

    At ``dx = 0`` (i.e. about ``robot`` itself), with a left-multiplied dyad
    error in frame i(j-1) the leg end moves by ``d p_i = [I, -hat(p_i)]
    Ad(T_{B,i(j-1)}(q)) dt_ij`` (the spatial twist of the perturbed frame,
    T_{B,i0} = I) and ``d p_i = R_{B,in}(q) dp'_i`` for the leg-end error
    (linearisation of eq. 5.10). Leg ends do not depend on the distances,
    platform points, T_{B0,B} or T_{A,E}: those columns are 0.

    Parameters
    ----------
    robot : Robot
    q : array, shape (..., n_joints)
        Joint values (actuated and passive), rad / mm.
    layout : ParameterLayout, default dyads + leg ends

    Returns
    -------
    p : array, shape (..., N, 3)
        Leg ends in B, mm (eq. 4.8).
    J : array, shape (..., N, 3, n_params)
        ``J[..., i, :, k] = d p_i / d dx_k`` (mm per mm or per rad).
        Inactive columns are not zeroed; select ``layout.active`` yourself.
    """
    layout = layout or ParameterLayout.for_robot(robot)
    layout.check_robot(robot)
    qf, lead = _as_poses(robot, q)
    P, N = qf.shape[0], robot.n_legs
    p = np.empty((P, N, 3))
    J = np.zeros((P, N, 3, layout.n_params))
    eye = np.broadcast_to(np.eye(4), (P, 4, 4))
    for i, leg in enumerate(robot.legs):
        chain = robot.leg_chain(i, qf[:, robot.leg_slice(i)])  # (P, n_i, 4, 4)
        pi = se3.transform_points(chain[:, -1], leg.leg_end)
        p[:, i] = pi
        if layout.dyads:
            # frame before dyad j: B for j = 0, else dyad j-1's frame after its joint
            prev = np.concatenate([eye[:, None], chain[:, :-1]], axis=1)  # (P, n_i, 4, 4)
            G = _point_map(prev, pi[:, None, :])  # (P, n_i, 3, 6)
            s = layout.dyad_slice(i, 0).start
            n = len(leg.dyads)
            J[:, i, :, s : s + 6 * n] = np.moveaxis(G, 1, 2).reshape(P, 3, 6 * n)
        if layout.leg_ends:
            J[:, i, :, layout.leg_end_slice(i)] = chain[:, -1, :3, :3]
    return p.reshape(*lead, N, 3), J.reshape(*lead, N, 3, layout.n_params)


def joint_jacobian(robot: Robot, q: ArrayLike) -> tuple[Array, Array]:
    """Leg ends p_i in B and their derivative with respect to the joint values.

    ``d p_i / d q_ij = [I, -hat(p_i)] Ad(T_{B,ij}(q)) s_ij`` (product of
    exponentials, eqs. 4.7-4.8); block structure: leg i's ends depend on leg
    i's joints only.

    Parameters
    ----------
    q : array, shape (..., n_joints)

    Returns
    -------
    p : array, shape (..., N, 3), mm
    Jq : array, shape (..., N, 3, n_joints), mm per rad (or mm per mm)

    Notes
    -----
    The same quantity as :func:`kinematics.fk.leg_end_jacobian` (tested equal),
    kept here because the calibration loops call it on candidate sets whose
    failed poses are NaN (it propagates them; the kinematics function rejects
    non-finite input, as a public entry point should) and because it is
    about 20 % (1000 poses) to 35 % (50 poses) faster on the section 6.1 robot.
    """
    qf, lead = _as_poses(robot, q)
    P, N = qf.shape[0], robot.n_legs
    p = np.empty((P, N, 3))
    Jq = np.zeros((P, N, 3, robot.n_joints))
    for i, leg in enumerate(robot.legs):
        chain = robot.leg_chain(i, qf[:, robot.leg_slice(i)])
        pi = se3.transform_points(chain[:, -1], leg.leg_end)
        p[:, i] = pi
        G = _point_map(chain, pi[:, None, :])  # (P, n_i, 3, 6)
        Jq[:, i, :, robot.leg_slice(i)] = np.einsum("pjak,jk->paj", G, leg.twists)
    return p.reshape(*lead, N, 3), Jq.reshape(*lead, N, 3, robot.n_joints)


def tool_poses(robot: Robot, T_base_platform: ArrayLike) -> Array:
    """Tool poses T_{B0,E} = T_{B0,B} T_{B,A} T_{A,E} (eq. 5.60): (..., 4, 4) -> (..., 4, 4)."""
    T = np.asarray(T_base_platform, dtype=float)
    return robot.T_world_base @ T @ robot.T_platform_tool
