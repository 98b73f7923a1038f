"""The thesis's own numbers for section 6.1, the reference the reproduction is compared with."""

from __future__ import annotations

from typing import Any

# Quoted from section 6.1 of the seed text (figure labels and the running text).
THESIS: dict[str, Any] = {
    "fig6_3": {"poses": 60, "before_mm": "about 20", "after_mm": "less than 0.15"},
    "fig6_4": {"poses": 60, "before_mm": "about 25", "after_mm": "0.5"},
    # Fig. 6.5, linear model (i), 120 poses, average leg-end distance error per iteration
    "fig6_5a": [29.538, 2.416, 0.044, 9.82e-6, 7.03e-12],
    "fig6_5b": [29.480, 2.414, 0.471, 0.469, 0.469],
    # Fig. 6.7, linear model (ii), average passive-joint measurement residue (rad)
    "fig6_7a": [0.0606, 0.0101, 0.00265, 6.79e-5, 1.39e-7],
    "fig6_7b": [0.0620, 0.00596, 0.00249, 0.00142, 0.00142],
    # Fig. 6.9, end-effector calibration (quantified deviations, eqs. 5.61-5.62)
    "fig6_9a_rot": [0.0142, 0.00126, 2.40e-7, 5.74e-15],
    "fig6_9a_pos": [24.275, 0.872, 0.35e-10, 1.79e-11],
    "fig6_9b_rot": [0.1029, 0.000436, 0.000423, 0.000422],
    "fig6_9b_pos": [26.228, 1.0515, 1.0507, 1.0506],
    "timing_nonlinear": "about 17 hours (Mathematica 3.0, Pentium II 233 MHz, Complex method)",
    "timing_linear": "about 5 minutes (same computer)",
}
