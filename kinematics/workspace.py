"""Positioning workspace of a parallel robot for a fixed platform orientation (section 4.4).

For a platform orientation ``R_B_A`` the platform origin ``p_B_A`` is
reachable when every leg i can put its sphere centre at
``p_i = R_B_A p''_i + p_B_A`` (eq. 4.57) within its joint limits: the
workspace is the intersection of the leg workspaces, each translated by
``-R_B_A p''_i`` (section 4.4.1). Instead of the thesis's parametric
surfaces (section 4.4.2, Maple), positions are sampled in a box (a regular
grid or seeded uniform random points) and tested with the vectorised leg
reachability of :func:`kinematics.ik.leg_reachable` (closed form for
R-R-R-S legs). This gives a point set like Fig. 4.6, its sections parallel
to the xy plane like Fig. 4.7, and a Monte-Carlo volume with its standard
error.

:func:`render_png` draws with matplotlib's Agg canvas (headless, no pyplot
state) and returns the PNG bytes; nothing here writes files.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics import ik
from kinematics.robot import Robot
from kinematics.se3 import Array

Sampling = Literal["random", "grid"]


@dataclass(frozen=True)
class Workspace:
    """Sampled positioning workspace.

    Attributes
    ----------
    R_base_platform : array, shape (3, 3)
        Fixed platform orientation R_B_A.
    lo, hi : array, shape (3,)
        Sampling box in frame B, mm.
    points : array, shape (M, 3)
        Sampled platform positions p_B_A, mm.
    inside : bool array, shape (M,)
        True where every leg reaches its sphere centre.
    leg_inside : bool array, shape (M, N)
        Per-leg reachability (a leg's translated workspace, Fig. 4.6(a)).
        Evaluated for every sample (not short-circuited).
    sampling : "random" or "grid"
    per_leg : bool
        True if ``leg_inside`` was evaluated for every leg at every sample.
    grid_shape : (nx, ny, nz) or None
        For grid sampling, ``points`` is the C-ordered grid of cell centres
        ``points.reshape(nx, ny, nz, 3)`` (so that fraction x box volume is
        the midpoint rule).
    """

    R_base_platform: Array
    lo: Array
    hi: Array
    points: Array
    inside: NDArray[np.bool_]
    leg_inside: NDArray[np.bool_]
    sampling: str
    per_leg: bool = False
    grid_shape: tuple[int, int, int] | None = None

    @property
    def box_volume(self) -> float:
        """Volume of the sampling box, mm^3."""
        return float(np.prod(self.hi - self.lo))

    @property
    def fraction(self) -> float:
        """Fraction of samples inside."""
        return float(self.inside.mean()) if self.inside.size else 0.0

    @property
    def volume(self) -> float:
        """Workspace volume estimate = fraction x box volume, mm^3."""
        return self.fraction * self.box_volume

    @property
    def volume_stderr(self) -> float | None:
        """Monte-Carlo standard error of :attr:`volume` (random sampling), mm^3.

        ``V_box sqrt(f (1 - f) / M)`` (binomial); None for grid sampling,
        whose error is a discretisation error, not a statistical one.
        """
        if self.sampling != "random":
            return None
        f = self.fraction
        return self.box_volume * float(np.sqrt(f * (1.0 - f) / max(self.inside.size, 1)))

    @property
    def inside_points(self) -> Array:
        """Positions inside the workspace, shape (K, 3), mm."""
        return self.points[self.inside]

    def _slab(self, z: float, half_thickness: float | None) -> NDArray[np.bool_]:
        if half_thickness is None:
            if self.grid_shape is not None:
                half_thickness = 0.5 * (self.hi[2] - self.lo[2]) / self.grid_shape[2]
            else:
                half_thickness = 0.01 * (self.hi[2] - self.lo[2])
        return np.asarray(np.abs(self.points[:, 2] - z) <= half_thickness)

    def leg_section(self, i: int, z: float, half_thickness: float | None = None) -> Array:
        """Points of leg i's translated workspace near height z, xy (K, 2), mm.

        Needs ``per_leg=True`` (Fig. 4.7, left column).
        """
        if not self.per_leg:
            raise ValueError("per_leg: the workspace was sampled without per_leg=True")
        sel = self.leg_inside[:, i] & self._slab(z, half_thickness)
        return self.points[sel, :2]

    def section(self, z: float, half_thickness: float | None = None) -> Array:
        """Inside points with ``|p_z - z| <= half_thickness``, as xy (K, 2), mm.

        Default thickness: half a grid cell for grid sampling (exactly one
        grid layer when ``z`` is a grid level), else 1 % of the box height.
        """
        return self.points[self.inside & self._slab(z, half_thickness), :2]


@dataclass(frozen=True)
class Section:
    """A workspace section at height z on a regular xy grid (Fig. 4.7).

    Attributes
    ----------
    z : float, mm
    x : array, shape (nx,), mm
        Cell centres in x (nx equal cells across the box).
    y : array, shape (ny,), mm
    inside : bool array, shape (nx, ny)
        ``inside[a, b]`` for the position ``(x[a], y[b], z)``.
    leg_inside : bool array, shape (nx, ny, N)
    cell : (dx, dy)
        Cell size, mm.
    """

    z: float
    x: Array
    y: Array
    inside: NDArray[np.bool_]
    leg_inside: NDArray[np.bool_]
    cell: tuple[float, float]

    @property
    def area(self) -> float:
        """Area estimate of the section, mm^2 (cells inside x cell area)."""
        return float(self.inside.sum()) * self.cell[0] * self.cell[1]


def _centres(lo: float, hi: float, n: int) -> Array:
    """Cell centres of n equal cells on [lo, hi] (midpoint rule: unbiased volume)."""
    return np.asarray(lo + (np.arange(n) + 0.5) * ((hi - lo) / n), dtype=float)


def _rotation(R_base_platform: ArrayLike | None) -> Array:
    if R_base_platform is None:
        return np.eye(3)
    try:
        R = np.asarray(R_base_platform, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"R_base_platform: not a numeric array ({exc})") from None
    if R.shape != (3, 3):
        raise ValueError(f"R_base_platform: shape must be (3, 3), got {R.shape}")
    if not np.all(np.isfinite(R)):
        raise ValueError("R_base_platform: contains NaN or inf")
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise ValueError("R_base_platform: not a rotation matrix (R^T R != I or det < 0)")
    return R


def _offsets(robot: Robot, R: Array) -> Array:
    """R_B_A p''_i, shape (N, 3): leg-end target = p_B_A + offset_i (eq. 4.57)."""
    return np.asarray(robot.platform_points @ R.T, dtype=float)


def default_bounds(robot: Robot, R_base_platform: ArrayLike | None = None) -> tuple[Array, Array]:
    """A box containing the whole positioning workspace (mm): (lo (3,), hi (3,)).

    Per leg, a ball that contains every reachable leg end -- for closed-form
    legs centred at the axes 1-2 intersection r with radius
    ``sqrt((|u'| + |v'|)^2 + h^2)`` (the largest ``|p - r|`` of eq. 4.36),
    otherwise centred at the first joint frame with radius the sum of the
    link offsets, the leg end, the prismatic strokes and the offsets of the
    revolute axes -- translated by ``-R p''_i``; the box is the intersection
    of the legs' boxes. A prismatic joint without limits makes this a guess
    (its stroke is taken as the rest of the radius): pass ``bounds`` then.
    """
    R = _rotation(R_base_platform)
    off = _offsets(robot, R)
    lo = np.full(3, -np.inf)
    hi = np.full(3, np.inf)
    for i, leg in enumerate(robot.legs):
        cl, _ = ik._closed(robot, i, ik._TOL_AXES)
        if cl is not None:
            centre = cl.r
            radius = float(np.sqrt((np.sqrt(cl.nu2) + np.sqrt(cl.nv2)) ** 2 + cl.h2))
        else:
            centre = robot.leg_chain(i, np.zeros(len(leg.dyads)))[0, :3, 3]
            radius = float(np.linalg.norm(leg.leg_end))
            for d in leg.dyads[1:]:
                radius += float(np.linalg.norm(d.T0[:3, 3]))
            for d in leg.dyads:
                v, w = d.twist[:3], d.twist[3:]
                if d.revolute:
                    # exp of a revolute twist whose axis misses the frame origin also
                    # translates: by (I - R) (w x v) / |w|^2, at most 2 |w x v| / |w|^2
                    radius += 2.0 * float(np.linalg.norm(np.cross(w, v)) / (w @ w))
                else:
                    # unlimited slider: the link lengths are only a guess, pass bounds
                    lim = d.limits if d.limits is not None else (-radius, radius)
                    radius += float(max(abs(lim[0]), abs(lim[1])) * np.linalg.norm(v))
        lo = np.maximum(lo, centre - radius - off[i])
        hi = np.minimum(hi, centre + radius - off[i])
    return lo, hi


def _bounds(robot: Robot, R: Array, bounds: ArrayLike | None) -> tuple[Array, Array]:
    if bounds is None:
        lo, hi = default_bounds(robot, R)
    else:
        try:
            b = np.asarray(bounds, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"bounds: not a numeric array ({exc})") from None
        if b.shape != (2, 3):
            raise ValueError(
                f"bounds: shape must be (2, 3) [[xmin, ymin, zmin], [xmax, ...]], got {b.shape}"
            )
        if not np.all(np.isfinite(b)):
            raise ValueError("bounds: contains NaN or inf")
        lo, hi = b[0], b[1]
    if np.any(hi <= lo):
        raise ValueError(f"bounds: empty box (lo {lo.tolist()}, hi {hi.tolist()})")
    return lo, hi


def inside_mask(
    robot: Robot,
    positions: ArrayLike,
    R_base_platform: ArrayLike | None = None,
    *,
    short_circuit: bool = True,
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Which platform positions are in the workspace (eq. 4.57 for every leg).

    Parameters
    ----------
    positions : array-like, shape (M, 3)
        Platform positions p_B_A, mm.
    R_base_platform : array-like, shape (3, 3), optional
        Platform orientation (identity by default).
    short_circuit : bool
        Evaluate leg k only where legs 0..k-1 succeeded (faster); the
        returned per-leg mask is then False where a leg was not evaluated.

    Returns
    -------
    inside : bool array (M,), leg_inside : bool array (M, N)
    """
    R = _rotation(R_base_platform)
    try:
        X = np.asarray(positions, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"positions: not a numeric array ({exc})") from None
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"positions: shape must be (M, 3), got {X.shape}")
    if not np.all(np.isfinite(X)):
        raise ValueError("positions: contains NaN or inf")
    off = _offsets(robot, R)
    M = X.shape[0]
    legs = np.zeros((M, robot.n_legs), dtype=bool)
    inside = np.ones(M, dtype=bool)
    for i in range(robot.n_legs):
        idx = np.flatnonzero(inside) if short_circuit else np.arange(M)
        if idx.size == 0:
            break
        ok = ik.leg_reachable(robot, i, X[idx] + off[i])
        legs[idx, i] = ok
        inside[idx] &= ok
    return inside, legs


def positioning_workspace(
    robot: Robot,
    R_base_platform: ArrayLike | None = None,
    *,
    n_samples: int = 200_000,
    sampling: Sampling = "random",
    grid_shape: tuple[int, int, int] | None = None,
    bounds: ArrayLike | None = None,
    seed: int = 0,
    per_leg: bool = False,
) -> Workspace:
    """Sample the positioning workspace for a fixed orientation (section 4.4, Fig. 4.6).

    Parameters
    ----------
    robot : Robot
    R_base_platform : array-like, shape (3, 3), optional
        Platform orientation R_B_A (identity, as in the thesis's example).
    n_samples : int
        Number of uniform random samples (``sampling="random"``).
    sampling : {"random", "grid"}
    grid_shape : (nx, ny, nz), optional
        Grid size for ``sampling="grid"`` (default: about ``n_samples``
        points, proportional to the box sides).
    bounds : array-like, shape (2, 3), optional
        ``[[xmin, ymin, zmin], [xmax, ymax, zmax]]`` in B, mm; default
        :func:`default_bounds`.
    seed : int
        Seed of the random samples.
    per_leg : bool
        Evaluate every leg on every sample (``leg_inside`` complete, for
        per-leg plots like Fig. 4.6(a)); otherwise legs are evaluated only
        where the previous ones succeeded (faster).

    Returns
    -------
    Workspace
    """
    if not isinstance(robot, Robot):
        raise ValueError(f"robot: expected a Robot, got {type(robot).__name__}")
    R = _rotation(R_base_platform)
    lo, hi = _bounds(robot, R, bounds)
    shape: tuple[int, int, int] | None = None
    if sampling == "random":
        if int(n_samples) < 1:
            raise ValueError(f"n_samples: must be >= 1, got {n_samples}")
        rng = np.random.default_rng(seed)
        X = lo + (hi - lo) * rng.random((int(n_samples), 3))
    elif sampling == "grid":
        if grid_shape is None:
            side = hi - lo
            h = (float(np.prod(side)) / max(int(n_samples), 1)) ** (1.0 / 3.0)
            n3 = [int(max(2, round(float(s) / h))) for s in side]
            shape = (n3[0], n3[1], n3[2])
        else:
            if len(grid_shape) != 3 or min(grid_shape) < 1:
                raise ValueError(f"grid_shape: must be 3 positive ints, got {grid_shape}")
            shape = (int(grid_shape[0]), int(grid_shape[1]), int(grid_shape[2]))
        assert shape is not None
        axes = [_centres(lo[k], hi[k], shape[k]) for k in range(3)]
        X = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    else:
        raise ValueError(f"sampling: must be 'random' or 'grid', got {sampling!r}")
    inside, legs = inside_mask(robot, X, R, short_circuit=not per_leg)
    return Workspace(R, lo, hi, X, inside, legs, sampling, per_leg, shape)


def section(
    robot: Robot,
    z: float,
    R_base_platform: ArrayLike | None = None,
    *,
    bounds: ArrayLike | None = None,
    n_xy: tuple[int, int] = (200, 200),
) -> Section:
    """The workspace section at height z on a regular xy grid (Fig. 4.7).

    ``bounds`` is the 3-D box (only its x and y ranges are used); default
    :func:`default_bounds`. Every leg is evaluated at every grid point.
    """
    R = _rotation(R_base_platform)
    lo, hi = _bounds(robot, R, bounds)
    if not np.isfinite(z):
        raise ValueError("z: must be finite")
    if len(n_xy) != 2 or min(n_xy) < 1:
        raise ValueError(f"n_xy: must be 2 positive ints, got {n_xy}")
    x = _centres(lo[0], hi[0], int(n_xy[0]))
    y = _centres(lo[1], hi[1], int(n_xy[1]))
    X = np.stack(np.meshgrid(x, y, [float(z)], indexing="ij"), axis=-1).reshape(-1, 3)
    inside, legs = inside_mask(robot, X, R, short_circuit=False)
    nx, ny = x.size, y.size
    cell = (float(hi[0] - lo[0]) / nx, float(hi[1] - lo[1]) / ny)
    return Section(float(z), x, y, inside.reshape(nx, ny), legs.reshape(nx, ny, robot.n_legs), cell)


def _section_heights(ws: Workspace, section_z: ArrayLike | None) -> Array:
    """The heights of ``render_png``'s sections: given, or four levels through the inside."""
    if section_z is not None:
        zs = np.atleast_1d(np.asarray(section_z, dtype=float))
        if zs.ndim != 1 or not np.all(np.isfinite(zs)):
            raise ValueError("section_z: must be a finite 1-D list of heights")
        return zs
    pts = ws.inside_points
    if pts.shape[0]:
        return np.linspace(pts[:, 2].min(), pts[:, 2].max(), 6)[1:-1]
    return np.linspace(ws.lo[2], ws.hi[2], 6)[1:-1]


def render_png(
    ws: Workspace,
    section_z: ArrayLike | None = None,
    *,
    max_points: int = 20_000,
    seed: int = 0,
    dpi: int = 100,
    title: str | None = None,
) -> bytes:
    """A PNG (bytes) with the 3-D point set (like Fig. 4.6) and xy sections (Fig. 4.7).

    When the workspace was sampled with ``per_leg=True`` the sections also
    show each leg's translated workspace in light colours (Fig. 4.7, left).

    Parameters
    ----------
    ws : Workspace
    section_z : array-like of float, optional
        Heights of the sections, mm; default four evenly spaced levels
        through the inside points.
    max_points : int
        At most this many points are drawn in the 3-D view (random subset).
    dpi : int
    title : str, optional

    Returns
    -------
    bytes
        The PNG file contents (starting with ``b"\\x89PNG\\r\\n\\x1a\\n"``).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    pts = ws.inside_points
    zs = _section_heights(ws, section_z)
    ns = len(zs)
    ncol = max(1, int(np.ceil(np.sqrt(ns))))
    nrow = max(1, int(np.ceil(ns / ncol)))
    fig = Figure(figsize=(5 + 3 * ncol, max(4.5, 3 * nrow)), dpi=dpi)
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(nrow, 1 + ncol, width_ratios=[1.6] + [1.0] * ncol)
    ax3 = fig.add_subplot(gs[:, 0], projection="3d")
    if pts.shape[0] > max_points:
        sel = np.random.default_rng(seed).choice(pts.shape[0], max_points, replace=False)
        show = pts[sel]
    else:
        show = pts
    ax3.scatter(show[:, 0], show[:, 1], show[:, 2], s=1, c=show[:, 2], cmap="viridis")
    ax3.set_xlabel("x (mm)")
    ax3.set_ylabel("y (mm)")
    ax3.set_zlabel("z (mm)")
    vol = ws.volume / 1e9
    err = ws.volume_stderr
    label = f"V = {vol:.4g} m^3" + (f" +- {err / 1e9:.2g}" if err is not None else "")
    ax3.set_title(title or f"Positioning workspace\n{label}", fontsize=10)
    for k, z in enumerate(zs):
        ax = fig.add_subplot(gs[k // ncol, 1 + k % ncol])
        if ws.per_leg:
            # each leg's translated workspace in light colours, the intersection on top
            for i in range(ws.leg_inside.shape[1]):
                lx = ws.leg_section(i, float(z))
                ax.scatter(lx[:, 0], lx[:, 1], s=0.5, alpha=0.15, c=f"C{1 + i}")
        xy = ws.section(float(z))
        ax.scatter(xy[:, 0], xy[:, 1], s=1, c="C0")
        ax.set_xlim(ws.lo[0], ws.hi[0])
        ax.set_ylim(ws.lo[1], ws.hi[1])
        ax.set_aspect("equal")
        ax.set_title(f"z = {z:.0f} mm", fontsize=9)
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()
