"""A realistic simulated tracker: distance-dependent noise per axis, and dropouts.

Instrument specifications state an error ``±(a + b·d)``: a constant part and a
part growing with the distance ``d`` from the instrument (a laser tracker's
angular encoders: ±(15 µm + 6 µm/m); its interferometer or absolute distance
meter along the beam: far smaller). The model here, per pose:

- the line of sight ``u = (p - c) / |p - c|`` from the tracker's head ``c``
  (in the world frame B0, mm) to the tool position ``p``, ``d = |p - c|``;
- position noise ``n_r u + n_1 e_1 + n_2 e_2`` with ``e_1, e_2`` perpendicular
  to ``u``; ``n_r ~ N(0, (a_r + b_r d)^2)`` along the beam, ``n_1, n_2 ~ N(0,
  (a_t + b_t d)^2)`` across it (``a`` in mm, ``b`` in mm per m);
- orientation noise ``R <- R exp(hat(n_o))`` with ``n_o`` Gaussian per axis
  of the tool frame (rad): the 6-DOF probe's error;
- dropouts: each pose is lost with probability ``dropout`` (line of sight
  broken), and every pose farther than ``max_range_mm``.

The constants are standard deviations, so a specification's maximum
permissible error (MPE, commonly 2 sigma) is halved: :data:`PRESETS` holds
the data-sheet values of a laser tracker with a 6-DOF probe, an optical
(camera) tracker and a CMM, as sigmas. A lost pose is NaN in the output of
:meth:`TrackerNoise.measure`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from kinematics import se3
from kinematics.se3 import Array

__all__ = ["PRESETS", "TrackerNoise"]


@dataclass(frozen=True)
class TrackerNoise:
    """Noise of a simulated tracker (module docstring); all zero: an exact tracker.

    Attributes
    ----------
    radial : (a mm, b mm/m)
        1-sigma position noise along the line of sight: ``a + b d``.
    transverse : (a mm, b mm/m)
        1-sigma position noise across it, on each of the two axes.
    orientation : (sx, sy, sz) rad
        1-sigma orientation noise about the tool axes.
    dropout : float
        Probability that a pose is not measured.
    max_range_mm : float
        Poses farther from the tracker are not measured.
    position : (x, y, z) mm
        The tracker head in the world frame B0.
    """

    radial: tuple[float, float] = (0.0, 0.0)
    transverse: tuple[float, float] = (0.0, 0.0)
    orientation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    dropout: float = 0.0
    max_range_mm: float = math.inf
    position: tuple[float, float, float] = (2500.0, 0.0, 600.0)

    def __post_init__(self) -> None:
        for name in ("radial", "transverse", "orientation", "position"):
            v = getattr(self, name)
            want = 3 if name in ("orientation", "position") else 2
            if len(v) != want or not all(math.isfinite(float(x)) for x in v):
                raise ValueError(f"tracker noise {name}: {v!r}, must be {want} finite numbers")
            if name != "position" and any(float(x) < 0 for x in v):
                raise ValueError(f"tracker noise {name}: {v!r}, must be >= 0")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"tracker noise dropout: {self.dropout}, must be in [0, 1)")
        if not self.max_range_mm > 0:
            raise ValueError(f"tracker noise range: {self.max_range_mm}, must be > 0 mm")

    @property
    def exact(self) -> bool:
        """No noise and no dropouts (the output equals the input)."""
        return (
            not any(self.radial)
            and not any(self.transverse)
            and not any(self.orientation)
            and self.dropout == 0.0
            and math.isinf(self.max_range_mm)
        )

    def measure(self, T_world_tool: Array, rng: np.random.Generator) -> Array:
        """Measured tool poses (P, 4, 4) of the exact ones (P, 4, 4); NaN where lost.

        An exact model returns a copy without drawing from ``rng``.
        """
        T = np.array(T_world_tool, dtype=float)
        if self.exact:
            return T
        P = T.shape[0]
        c = np.asarray(self.position, dtype=float)
        v = T[:, :3, 3] - c
        d = np.linalg.norm(v, axis=1)
        u = v / np.maximum(d, 1e-12)[:, None]
        # two unit axes across the line of sight
        ref = np.where(np.abs(u[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
        e1 = np.cross(u, ref)
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        e2 = np.cross(u, e1)
        dm = d / 1000.0
        s_r = self.radial[0] + self.radial[1] * dm
        s_t = self.transverse[0] + self.transverse[1] * dm
        n = rng.normal(size=(P, 3))
        T[:, :3, 3] += (n[:, 0] * s_r)[:, None] * u + (n[:, 1] * s_t)[:, None] * e1
        T[:, :3, 3] += (n[:, 2] * s_t)[:, None] * e2
        w = rng.normal(size=(P, 3)) * np.asarray(self.orientation, dtype=float)
        T[:, :3, :3] = T[:, :3, :3] @ se3.exp_so3(w)
        lost = (rng.uniform(size=P) < self.dropout) | (d > self.max_range_mm)
        T[lost] = np.nan
        return T

    # ----------------------------------------------------------------- text
    @classmethod
    def parse(cls, text: str) -> TrackerNoise:
        """``none``, a preset name, and/or ``key=value`` items, comma-separated.

        Keys: ``radial=A+B`` and ``transverse=A+B`` (mm + mm/m; ``A`` alone: b = 0),
        ``orientation=S`` or ``SX:SY:SZ`` (rad), ``dropout=P``, ``range=MM``,
        ``at=X:Y:Z`` (mm). Examples: ``laser-tracker``,
        ``laser-tracker,dropout=0.05``, ``radial=0.005+0.0003,orientation=1e-4``.
        """
        items = [t.strip() for t in text.strip().split(",") if t.strip()]
        out = cls()
        if not items or items == ["none"]:
            return out
        if "=" not in items[0]:
            name = items.pop(0).lower()
            if name not in PRESETS:
                raise ValueError(
                    f"tracker noise {name!r}: unknown preset; known: none, {', '.join(PRESETS)}"
                )
            out = PRESETS[name]
        for item in items:
            out = _apply(out, item)
        return out

    def __str__(self) -> str:
        if self.exact and self.position == TrackerNoise().position:
            return "none"
        o = self.orientation
        parts = [
            f"radial={self.radial[0]:g}+{self.radial[1]:g}",
            f"transverse={self.transverse[0]:g}+{self.transverse[1]:g}",
            f"orientation={o[0]:g}:{o[1]:g}:{o[2]:g}",
            f"dropout={self.dropout:g}",
        ]
        if math.isfinite(self.max_range_mm):
            parts.append(f"range={self.max_range_mm:g}")
        parts.append("at=" + ":".join(f"{x:g}" for x in self.position))
        return ",".join(parts)


def _floats(text: str, sep: str, n: tuple[int, ...], key: str) -> list[float]:
    parts = text.split(sep)
    if len(parts) not in n:
        raise ValueError(f"tracker noise {key}={text!r}: expected {sep.join('N' * max(n))}")
    try:
        return [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"tracker noise {key}={text!r}: not a number") from None


def _apply(base: TrackerNoise, item: str) -> TrackerNoise:
    key, sep, value = item.partition("=")
    key = key.strip().lower()
    if not sep:
        raise ValueError(f"tracker noise {item!r}: expected KEY=VALUE (a preset comes first)")
    if key in ("radial", "transverse"):
        ab = _floats(value, "+", (1, 2), key)
        pair = (ab[0], ab[1] if len(ab) == 2 else 0.0)
        return replace(base, radial=pair) if key == "radial" else replace(base, transverse=pair)
    if key == "orientation":
        s = _floats(value, ":", (1, 3), key)
        return replace(base, orientation=(s[0], s[0], s[0]) if len(s) == 1 else (s[0], s[1], s[2]))
    if key == "dropout":
        return replace(base, dropout=_floats(value, ":", (1,), key)[0])
    if key == "range":
        return replace(base, max_range_mm=_floats(value, ":", (1,), key)[0])
    if key == "at":
        x = _floats(value, ":", (3,), key)
        return replace(base, position=(x[0], x[1], x[2]))
    raise ValueError(
        f"tracker noise {key!r}: unknown key; known: radial, transverse, orientation, "
        "dropout, range, at"
    )


#: Data-sheet instruments as 1-sigma models (MPE / 2), distances from the head in mm,
#: written in the syntax of :meth:`TrackerNoise.parse` (what a user types).
PRESETS: dict[str, TrackerNoise] = {
    # laser tracker with a 6-DOF probe (Leica AT960 + T-Mac class): angular ±(15 µm +
    # 6 µm/m) across the beam, ADM ±10 µm along it, probe orientation ±0.01 degrees,
    # 2 % of the poses lost (beam broken), 20 m range
    "laser-tracker": TrackerNoise.parse(
        "radial=0.005,transverse=0.0075+0.003,orientation=8.7e-5,dropout=0.02,range=20000"
    ),
    # optical (camera) tracker, active markers (NDI Optotrak class): 0.1 mm RMS across,
    # 0.15 mm along the viewing axis at 2.25 m, growing with the distance; 5 % lost
    "optical-tracker": TrackerNoise.parse(
        "radial=0.05+0.045,transverse=0.03+0.03,orientation=5e-4,dropout=0.05,range=6000"
    ),
    # CMM probing three points of the tool: MPE_E = ±(1.5 µm + L/333), no dropouts
    "cmm": TrackerNoise.parse(
        "radial=0.00075+0.0015,transverse=0.00075+0.0015,orientation=1e-5,at=0:0:0"
    ),
}
