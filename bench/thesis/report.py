"""The Markdown report of the section 6.1 reproduction (``docs/thesis-reproduction.md``).

:func:`render_markdown` fills the fixed introduction and set-up
(``report_intro.md``, a :class:`string.Template`) and appends one section per
figure, each a table of a :class:`Study`'s numbers beside the thesis's and a
comment whose wording follows the numbers.
"""

from __future__ import annotations

import subprocess
from collections.abc import Sequence
from pathlib import Path
from string import Template

import numpy as np

from bench.thesis.plots import PAIRS
from bench.thesis.reference import THESIS
from bench.thesis.study import LEG_H, RES_H, Study, stats
from calibration.simulation import thesis_true_errors

REPO = Path(__file__).resolve().parents[2]
INTRO = Template((Path(__file__).with_name("report_intro.md")).read_text())


def _g(x: float, digits: int = 3) -> str:
    if not np.isfinite(x):
        return "n/a"
    if x != 0 and (abs(x) < 1e-3 or abs(x) >= 1e5):
        return f"{x:.{digits - 1}e}"
    return f"{x:.{digits}g}"


def _seq(v: Sequence[float], digits: int = 3) -> str:
    return ", ".join(_g(float(x), digits) for x in v)


def _q(v: Sequence[float]) -> str:
    """The thesis's printed values, as printed."""
    return ", ".join(f"{float(x):g}" for x in v)


def _pct(ours: float, theirs: float) -> str:
    return f"{100.0 * (ours - theirs) / theirs:+.0f} %"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def _first_below(h: Sequence[float], level: float) -> str:
    for i, v in enumerate(h):
        if v < level:
            return str(i)
    return "never"


def git_state(repo: Path = REPO) -> dict[str, str]:
    """Commit of ``repo`` and its modified tracked files under calibration/ and kinematics/."""

    def run(*args: str) -> str:
        try:
            return subprocess.run(
                ["git", *args], cwd=repo, capture_output=True, text=True, check=True
            ).stdout.rstrip()
        except (OSError, subprocess.CalledProcessError):
            return ""

    dirty = run("status", "--porcelain", "--untracked-files=no", "--", "calibration", "kinematics")
    return {
        "commit": run("rev-parse", "--short=12", "HEAD").strip() or "unknown",
        "dirty": ", ".join(line[3:] for line in dirty.splitlines()),
    }


def render_markdown(st: Study, meta: dict[str, str]) -> str:
    """The report ``docs/thesis-reproduction.md`` (images referenced as ``img/repro-*.png``).

    ``meta`` gives ``date``, ``commit``, ``dirty`` (modified files, or empty)
    and ``machine`` for the first paragraph.
    """
    cfg = st.config
    dirty = f" (with uncommitted changes in {meta['dirty']})" if meta.get("dirty") else ""
    intro = INTRO.substitute(
        date=meta["date"],
        commit=meta["commit"],
        dirty_note=dirty,
        machine=meta["machine"],
        seconds=f"{st.seconds:.1f}",
        encoder_noise=_g(cfg.encoder_noise),
        cmm_position=_g(cfg.cmm_position),
        cmm_orientation=_g(cfg.cmm_orientation),
        nonlinear_poses=cfg.nonlinear_poses,
        linear_poses=cfg.linear_poses,
        validation_poses=cfg.validation_poses,
        seeds=list(cfg.seeds),
        ee_ideal_poses=cfg.ee_ideal_poses,
        ee_poses=cfg.ee_poses,
        ee_validation_poses=cfg.ee_validation_poses,
    )
    L = intro.splitlines()
    L += ["## Key numbers side by side", ""]
    L += _table(["quantity", "thesis", "parcal"], _summary_self_rows(st) + _summary_ee_rows(st))
    L.append("")
    for section in (
        _section_fig6_3_4,
        _section_fig6_5,
        _section_fig6_6,
        _section_fig6_7,
        _section_fig6_8,
        _section_fig6_9,
        _section_fig6_10,
        _section_validation,
        _section_sensitivity,
        _section_beyond,
        _section_timings,
    ):
        L += section(st)
    return "\n".join(L) + "\n"


def _summary_self_rows(st: Study) -> list[list[str]]:
    """Key numbers of the self-calibration models: thesis against parcal."""
    cfg = st.config
    cv = st.convergence
    rows: list[list[str]] = []
    ld_i, ld_n = cv.get("linear-distance/ideal"), cv.get("linear-distance/noisy")
    lr_i, lr_n = cv.get("linear-residue/ideal"), cv.get("linear-residue/noisy")
    nl_i, nl_n = cv.get("nonlinear/ideal"), cv.get("nonlinear/noisy")
    if ld_i and ld_n:
        rows.append(
            [
                "initial mean leg-end distance error (linear (i) data set)",
                "29.538 mm (ideal), 29.480 mm (noisy), 120 poses",
                f"{_g(ld_i['cal_before']['leg_mm'], 4)} mm, {_g(ld_n['cal_before']['leg_mm'], 4)} "
                f"mm, {ld_i['poses']} poses ({_pct(ld_i['cal_before']['leg_mm'], 29.538)})",
            ]
        )
        rows.append(
            [
                "linear (i), ideal, final",
                "7.03e-12 mm after 4 iterations",
                f"{_g(ld_i['cal_after']['leg_mm'])} mm after {len(ld_i['history'][LEG_H]) - 1}",
            ]
        )
        rows.append(
            [
                "linear (i), +-0.002 rad encoder noise, final (calibration data)",
                "0.469 mm after 3 iterations",
                f"{_g(ld_n['cal_after']['leg_mm'])} mm ({_pct(ld_n['cal_after']['leg_mm'], 0.469)})"
                f"; held-out {_g(ld_n['val_after']['leg_mm'])} mm; floor "
                f"{_g(ld_n['val_true']['leg_mm'])} mm",
            ]
        )
    if lr_i and lr_n:
        rows.append(
            [
                "linear (ii), initial passive residue",
                "0.0606 rad (ideal), 0.0620 rad (noisy)",
                f"rms {_g(lr_i['cal_before']['residue_rms'])} / mean "
                f"{_g(lr_i['cal_before']['residue_mean'])} rad",
            ]
        )
        rows.append(
            [
                "linear (ii), noisy, final residue",
                "0.00142 rad",
                f"rms {_g(lr_n['cal_after']['residue_rms'])} / mean "
                f"{_g(lr_n['cal_after']['residue_mean'])} rad (noise itself: rms "
                f"{_g(cfg.encoder_noise / np.sqrt(3))}, mean {_g(cfg.encoder_noise / 2)})",
            ]
        )
    if nl_i and nl_n:
        rows.append(
            [
                "nonlinear, per leg pair, before -> after (ideal)",
                "about 20 mm -> less than 0.15 mm",
                f"{_g(_pair_mean(st, 'ideal', 'before'))} -> "
                f"{_g(_pair_max(st, 'ideal', 'after'))} mm (mean before, max after)",
            ]
        )
        rows.append(
            [
                "nonlinear, per leg pair, before -> after (noisy)",
                "about 25 mm -> 0.5 mm",
                f"{_g(_pair_mean(st, 'noisy', 'before'))} -> "
                f"{_g(_pair_mean(st, 'noisy', 'after'))} mm (means)",
            ]
        )
    return rows


def _summary_ee_rows(st: Study) -> list[list[str]]:
    """Key numbers of the end-effector calibration and the identification times."""
    cfg = st.config
    cv = st.convergence
    rows: list[list[str]] = []
    e_i, e_n = st.ee["ideal"], st.ee["noisy"]
    rows.append(
        [
            "end-effector, ideal (3 poses): initial position / orientation",
            "24.275 mm / 0.0142 rad",
            f"{_g(e_i['cal_before']['pos_mm'], 4)} mm / {_g(e_i['cal_before']['rot_frob'])} "
            f"(eq. 5.61 as printed; angle {_g(e_i['cal_before']['rot_rad'])}) rad",
        ]
    )
    rows.append(
        [
            "end-effector, noisy: initial -> final position",
            "26.228 -> 1.0506 mm",
            f"{_g(e_n['cal_before']['pos_mm'], 4)} -> {_g(e_n['cal_after']['pos_mm'])} mm "
            f"(held-out {_g(e_n['val_after']['pos_mm'])}, floor {_g(e_n['val_true']['pos_mm'])})",
        ]
    )
    rows.append(
        [
            "end-effector, noisy: initial -> final orientation",
            "0.1029 -> 0.000422 rad",
            f"{_g(e_n['cal_before']['rot_frob'])} -> {_g(e_n['cal_after']['rot_frob'])} rad "
            f"(held-out {_g(e_n['val_after']['rot_frob'])}, floor "
            f"{_g(e_n['val_true']['rot_frob'])})",
        ]
    )
    rows.append(
        [
            "identification time",
            "nonlinear about 17 h, linear about 5 min (experiment, Pentium II 233 MHz)",
            ", ".join(
                f"{m} {_g(cv[f'{m}/noisy']['identification_s'])} s"
                for m in cfg.methods
                if f"{m}/noisy" in cv
            )
            + f", end-effector {_g(e_n['identification_s'])} s",
        ]
    )
    return rows


def _pair_mean(st: Study, cond: str, which: str) -> float:
    return float(np.abs(np.asarray(st.per_pose[cond][which])).mean())


def _neg_share(st: Study) -> str:
    e = np.asarray(st.per_pose["ideal"]["before"])
    return f"{100.0 * float((e < 0).mean()):.0f} %"


def _rot_angles() -> tuple[float, float]:
    """Rotation angles of the preset errors of T_{B0,B} and T_{A,E} (Table 6.2), rad."""
    e = thesis_true_errors()
    return (
        float(np.linalg.norm(np.asarray(e.dt_world_base)[3:])),
        float(np.linalg.norm(np.asarray(e.dt_platform_tool)[3:])),
    )


def _pair_max(st: Study, cond: str, which: str) -> float:
    return float(np.abs(np.asarray(st.per_pose[cond][which])).max())


def _head(title: str, text: str) -> list[str]:
    """A section's first lines: its heading and the paragraph that opens it."""
    return [title, "", text, ""]


def _section_fig6_3_4(st: Study) -> list[str]:
    L = _head(
        "## Figs. 6.3 and 6.4: nonlinear model, leg-end distance errors per pose",
        "**Thesis** (section 6.1.1, 60 poses): ideal data, 'the kinematic errors are reduced "
        "by at least two orders of magnitude, i.e., from about 20mm to less than 0.15mm for "
        "each set of leg-end error'; with encoder noise 'from about 25mm to 0.5mm'. The plots' "
        "axes run to +-30 mm per leg pair and +-60 mm for the total.",
    )
    rows = []
    for cond in ("ideal", "noisy"):
        if cond not in st.per_pose:
            continue
        b = np.abs(np.asarray(st.per_pose[cond]["before"]))
        a = np.abs(np.asarray(st.per_pose[cond]["after"]))
        for k, name in enumerate(PAIRS):
            rows.append(
                [
                    cond,
                    name,
                    _g(b[:, k].mean()),
                    _g(b[:, k].max()),
                    _g(a[:, k].mean()),
                    _g(a[:, k].max()),
                ]
            )
    L += _table(
        ["data", "pair", "before: mean abs (mm)", "before: max", "after: mean abs", "after: max"],
        rows,
    )
    L += ["", "![Fig. 6.3](img/repro-fig6-3.png)", "", "![Fig. 6.4](img/repro-fig6-4.png)", ""]
    run_i = st.convergence.get("nonlinear/ideal")
    run_n = st.convergence.get("nonlinear/noisy")
    if run_i and run_n:
        L.append(
            f"**Comment.** Before calibration parcal's per-pair errors average "
            f"{_g(_pair_mean(st, 'ideal', 'before'))} mm, larger than the thesis's 'about 20 mm' "
            "(the pose distribution differs, see the set-up and the sensitivity section; the "
            "thesis's own Fig. 6.5 starts at 29.5 mm with the same preset errors, and its "
            "noisy Fig. 6.4 at 'about 25 mm', so 'about 20 mm' is a loose reading of a plot; "
            f"{_neg_share(st)} of the pose-pair "
            "errors are negative: fed with the true robot's readings, the nominal model puts "
            "the leg ends closer together than their true distance). On ideal data parcal "
            f"ends at {_g(_pair_max(st, 'ideal', 'after'))} mm (machine precision; status "
            f"'{run_i['status']}' after {run_i['iterations']} iterations) where the thesis stops "
            "below 0.15 mm: the Complex method is a derivative-free search that stops on a "
            "tolerance, parcal's nonlinear solver is a Gauss-Newton-type least-squares with an "
            "analytic Jacobian, so it reaches the exact solution that the thesis only "
            "approaches. With noise parcal reaches "
            f"{_g(_pair_mean(st, 'noisy', 'after'))} mm (mean) against the thesis's '0.5 mm'; "
            f"the true robot itself scores {_g(run_n['val_true']['leg_mm'])} mm on noisy "
            "held-out readings, so both are at the noise floor. The 'Total' panel is drawn as "
            "the sum of the three signed errors (the thesis does not define it; its +-60 mm axis "
            "fits a sum)."
        )
        L.append("")
    return L


def _section_fig6_5(st: Study) -> list[str]:
    L = _head(
        "## Fig. 6.5: linear model (i), convergence per iteration",
        "**Thesis** (section 6.1.2, 120 poses): ideal 'reduced from about 29.538mm to nearly "
        "0mm within 4 iterations'; with noise 'reduced from 29.48mm to 0.469mm after 3 "
        "iterations and stabilized beyond that'. Value labels of Fig. 6.5: (a) "
        f"{_q(THESIS['fig6_5a'])} mm; (b) {_q(THESIS['fig6_5b'])} mm.",
    )
    rows = []
    for m in ("linear-distance", "nonlinear"):
        for cond, key in (("ideal", "fig6_5a"), ("noisy", "fig6_5b")):
            run = st.convergence.get(f"{m}/{cond}")
            if run is None:
                continue
            rows.append(
                [
                    f"{m}, {cond}",
                    str(run["poses"]),
                    _seq(run["history"].get(LEG_H, [])),
                    _q(THESIS[key]) if m == "linear-distance" else "not shown",
                ]
            )
    L += _table(["model, data", "poses", "parcal per iteration (mm)", "thesis (mm)"], rows)
    L += ["", "![Fig. 6.5](img/repro-fig6-5.png)", ""]
    ri, rn = (
        st.convergence.get("linear-distance/ideal"),
        st.convergence.get("linear-distance/noisy"),
    )
    if ri and rn:
        hi = ri["history"][LEG_H]
        hn = rn["history"][LEG_H]
        nl = st.convergence.get("nonlinear/ideal")
        nl_note = (
            f" The nonlinear model (grey) needs {len(nl['history'][LEG_H]) - 1} recorded "
            "iterations on ideal data; the thesis gives no per-iteration numbers for its "
            "nonlinear model to compare with."
            if nl
            else ""
        )
        th = THESIS["fig6_5a"]
        ratio1 = hi[1] / hi[0] if hi[0] else float("nan")
        L.append(
            f"**Comment.** Same shape: one step takes the error from {_g(hi[0], 4)} to "
            f"{_g(hi[1])} mm (factor {_g(1 / ratio1)}; thesis {_g(th[0] / th[1])}), then the "
            f"convergence is quadratic; parcal is below 1e-9 mm at iteration "
            f"{_first_below(hi, 1e-9)} (thesis: iteration {_first_below(th, 1e-9)}) and stops "
            f"at {_g(hi[-1])} mm. Its initial error is {_pct(hi[0], th[0])} off the thesis's "
            "(different poses). With noise parcal levels off after "
            f"{_first_below([abs(hn[i] - hn[-1]) / hn[-1] for i in range(len(hn))], 0.01)} "
            f"iterations at {_g(hn[-1])} mm on the calibration poses, "
            f"{_pct(hn[-1], 0.469)} against the thesis's 0.469 mm; on the held-out poses "
            f"it scores {_g(rn['val_after']['leg_mm'])} mm against a noise floor of "
            f"{_g(rn['val_true']['leg_mm'])} mm. The calibration-data value lies *below* the "
            "floor because 66 parameters also fit part of the noise; the thesis's 0.469 mm is "
            "above our floor, which with an unknown pose set (the noise's effect on a leg-end "
            "distance grows with the lever arms) is as close as can be judged." + nl_note
        )
        L.append("")
    return L


def _pose_rows(st: Study, method: str, keys: Sequence[tuple[str, str]]) -> list[list[str]]:
    rows = []
    for n, rs in st.pose_study.get(method, {}).items():
        cells = [str(n)]
        refused = [r for r in rs if isinstance(r, str)]
        for key, _ in keys:
            s = stats(rs, key)
            cells.append(
                "refused" if s["n"] == 0 else f"{_g(s['mean'])} ({_g(s['min'])}-{_g(s['max'])})"
            )
        cells.append(f"{len(refused)}/{len(rs)}" + (f": {refused[0][9:]}" if refused else ""))
        rows.append(cells)
    return rows


def _section_fig6_6(st: Study) -> list[str]:
    cfg = st.config
    L = _head(
        "## Fig. 6.6: linear model (i), error against the number of poses",
        "**Thesis**: 'the magnitude of the average leg-end distance error decreases with the "
        "increase of the measurement poses ... about 50 measurement poses are required for the "
        "calibration results to be stabilized'. The curve's values are not printed; its axes "
        "run from 0.25 to 2 mm and from 20 to 120 poses; the check uses 120 arbitrary points.",
    )
    keys = [("val_leg_mm", "held-out, noisy (mm)"), ("clean_leg_mm", "held-out, noise-free (mm)")]
    for m in cfg.methods:
        L.append(f"parcal `{m}`, mean (min-max) over seeds {list(cfg.seeds)}:")
        L.append("")
        L += _table(["poses", *(k[1] for k in keys), "refused"], _pose_rows(st, m, keys))
        L.append("")
    L.append(f"Noise floor (true robot on the noisy held-out sets): {_g(st.floors['leg_mm'])} mm.")
    L += ["", "![Fig. 6.6](img/repro-fig6-6.png)", ""]
    ld = st.pose_study.get("linear-distance", {})
    ok = [n for n, rs in ld.items() if stats(rs, "val_leg_mm")["n"] > 0]
    if ok:
        n50 = min(ok, key=lambda n: abs(n - 50))
        s50 = stats(ld[n50], "val_leg_mm")["mean"]
        smax = stats(ld[max(ok)], "val_leg_mm")["mean"]
        c50 = stats(ld[n50], "clean_leg_mm")["mean"]
        cmax = stats(ld[max(ok)], "clean_leg_mm")["mean"]
        L.append(
            f"**Comment.** The trend is the thesis's: the held-out error falls quickly and "
            f"flattens; from {n50} to {max(ok)} poses it only goes from {_g(s50)} to "
            f"{_g(smax)} mm, approaching the floor of {_g(st.floors['leg_mm'])} mm set by the "
            "encoder noise of the held-out readings themselves, so 'about 50 poses' is a fair "
            "reading here too. What the thesis could not see: the model's actual error "
            f"(noise-free held-out) keeps falling, {_g(c50)} -> {_g(cmax)} mm (a factor "
            f"{_g(c50 / cmax)} for {_g(max(ok) / n50)} x the poses; 1/sqrt(poses) would give "
            f"{_g(np.sqrt(max(ok) / n50))}); the plateau is the measurement, not the model. "
            "The linear models "
            f"ran from {min(ok)} poses on; below that they refuse, saying why (3 equations "
            "per pose against 65 free parameters); the nonlinear model has only 39 observable "
            "parameters and runs on fewer poses, where some runs are refused by its divergence "
            "guard (table). The thesis's curve starts near 2 mm at its smallest pose count; its "
            "exact values are not printed and cannot be compared."
        )
        L.append("")
    return L


def _section_fig6_7(st: Study) -> list[str]:
    L = _head(
        "## Fig. 6.7: linear model (ii), convergence per iteration",
        "**Thesis** (section 6.1.3): ideal 'full recovery of the passive joint angles' "
        "measurement residue'; noisy 'reduces by more than one order from 0.062rad to "
        f"0.00142rad'. Value labels: (a) {_q(THESIS['fig6_7a'])} rad; (b) "
        f"{_q(THESIS['fig6_7b'])} rad ('Average Measurement Residue').",
    )
    rows = []
    for cond, key in (("ideal", "fig6_7a"), ("noisy", "fig6_7b")):
        run = st.convergence.get(f"linear-residue/{cond}")
        if run is None:
            continue
        rows.append([cond, str(run["poses"]), _seq(run["history"].get(RES_H, [])), _q(THESIS[key])])
    L += _table(["data", "poses", "parcal rms residue per iteration (rad)", "thesis (rad)"], rows)
    L += ["", "![Fig. 6.7](img/repro-fig6-7.png)", ""]
    ri, rn = st.convergence.get("linear-residue/ideal"), st.convergence.get("linear-residue/noisy")
    if ri and rn:
        hi, hn = ri["history"][RES_H], rn["history"][RES_H]
        noise = st.config.encoder_noise
        L.append(
            f"**Comment.** The ideal convergence has the thesis's shape "
            f"(iteration 1: {_g(hi[1])} vs 0.0101 rad; iteration 2: {_g(hi[2])} vs 0.00265 rad), "
            f"then parcal continues to {_g(hi[-1])} rad where the thesis's plot stops at "
            "iteration 4. The initial residue "
            f"({_g(hi[0])} rad rms, {_g(ri['cal_before']['residue_mean'])} mean) is "
            f"{_pct(hi[0], 0.0606)} (rms) and {_pct(ri['cal_before']['residue_mean'], 0.0606)} "
            "(mean) off the thesis's 0.0606. With noise parcal stops at "
            f"{_g(hn[-1])} rad rms on the calibration poses "
            f"({_g(rn['cal_after']['residue_mean'])} mean absolute), below the thesis's 0.00142 "
            f"rad: a uniform +-{_g(noise)} rad noise alone has rms {_g(noise / np.sqrt(3))} "
            f"and mean {_g(noise / 2)} rad, and the held-out residue is "
            f"{_g(rn['val_after']['residue_rms'])} rad rms (floor "
            f"{_g(rn['val_true']['residue_rms'])}). The thesis's 0.00142 is "
            f"{_g(0.00142 / (noise / np.sqrt(3)))} x the noise's rms and "
            f"{_g(0.00142 / (noise / 2))} x its mean, which would fit a held-out evaluation or "
            "a different average (the thesis does not define 'average residue' over the three "
            "passive joints); we cannot tell which. A further difference: parcal's model (ii) "
            "poses the least squares in rad, the thesis's eq. 5.44 is weighted by J_q (mm), so "
            "the two do not weight the poses alike."
        )
        L.append("")
    return L


def _section_fig6_8(st: Study) -> list[str]:
    cfg = st.config
    L = _head(
        "## Fig. 6.8: linear model (ii), error against the number of poses",
        "**Thesis**: 'about 50 measurement poses are adequate for the calibration result to "
        "stabilize. This is in line with the lower bound found using the previous calibration "
        "model.' (The caption says leg-end distance errors, the text residue; the axes are "
        "those of Fig. 6.6, 0.25-2 over 20-120 poses; no values are printed.)",
    )
    m = "linear-residue" if "linear-residue" in st.pose_study else next(iter(st.pose_study))
    keys = [
        ("val_residue_rms", "held-out rms residue, noisy (rad)"),
        ("clean_residue_rms", "noise-free (rad)"),
        ("val_leg_mm", "held-out leg-end error, noisy (mm)"),
    ]
    L += _table(["poses", *(k[1] for k in keys), "refused"], _pose_rows(st, m, keys))
    L += [
        "",
        f"Noise floor: {_g(st.floors['residue_rms'])} rad rms, {_g(st.floors['leg_mm'])} mm "
        f"(seeds {list(cfg.seeds)}).",
        "",
        "![Fig. 6.8](img/repro-fig6-8.png)",
        "",
    ]
    rows = st.pose_study.get(m, {})
    ok = [n for n, rs in rows.items() if stats(rs, "val_residue_rms")["n"] > 0]
    if ok:
        first, last = min(ok), max(ok)
        a = stats(rows[first], "val_residue_rms")["mean"]
        b = stats(rows[last], "val_residue_rms")["mean"]
        mid = [n for n in ok if n <= 50]
        c = stats(rows[max(mid)], "val_residue_rms")["mean"] if mid else float("nan")
        share = (a - c) / (a - b) if a != b and np.isfinite(c) else float("nan")
        gain = (
            f"{100 * share:.0f} % of that gain is made by {max(mid)} poses, in line with the "
            "thesis's 'about 50'"
            if np.isfinite(share)
            else "too few pose counts ran to say where it levels off"
        )
        L.append(
            f"**Comment.** Same picture as Fig. 6.6: the held-out residue goes from {_g(a)} rad "
            f"({first} poses) to {_g(b)} rad ({last} poses) towards the floor "
            f"{_g(st.floors['residue_rms'])} rad; {gain}. Model "
            "(ii) and model (i) give nearly the same held-out "
            "leg-end distance error at every pose count (compare the tables of Fig. 6.6)."
        )
        L.append("")
    return L


def _section_fig6_9(st: Study) -> list[str]:
    cfg = st.config
    e_i, e_n = st.ee["ideal"], st.ee["noisy"]
    L = _head(
        "## Fig. 6.9: end-effector calibration convergence",
        "**Thesis** (section 6.1.4): ideal, 3 poses, 'all the preset kinematic errors are fully "
        "recovered' (Table 6.2) and the deviations 'decreased from the initial magnitude of "
        "24.275 mm and 0.0142 radians to approximately zero within three iterations'. Value "
        f"labels: (a) orientation {_q(THESIS['fig6_9a_rot'])} rad, position "
        f"{_q(THESIS['fig6_9a_pos'])} mm; (b) with eq. 6.1 noise, orientation "
        f"{_q(THESIS['fig6_9b_rot'])} rad, position {_q(THESIS['fig6_9b_pos'])} mm.",
    )
    rows = [
        [
            f"ideal, {cfg.ee_ideal_poses} poses",
            "orientation (eq. 5.61 as printed, rad)",
            _seq(e_i["history_rot"]),
            _q(THESIS["fig6_9a_rot"]),
        ],
        [
            f"ideal, {cfg.ee_ideal_poses} poses",
            "position (mm)",
            _seq(e_i["history_pos"]),
            _q(THESIS["fig6_9a_pos"]),
        ],
        [
            f"noisy, {cfg.ee_poses} poses",
            "orientation (rad)",
            _seq(e_n["history_rot"]),
            _q(THESIS["fig6_9b_rot"]),
        ],
        [
            f"noisy, {cfg.ee_poses} poses",
            "position (mm)",
            _seq(e_n["history_pos"]),
            _q(THESIS["fig6_9b_pos"]),
        ],
    ]
    L += _table(["data", "quantity", "parcal per iteration", "thesis"], rows)
    L += [
        "",
        f"Table 6.2 check (ideal data): largest difference between identified and preset "
        f"twist errors {_g(e_i['recovered']['T_world_base'])} (T_B0,B) and "
        f"{_g(e_i['recovered']['T_platform_tool'])} (T_A,E), mm / rad: fully recovered. With "
        f"noise ({cfg.ee_poses} poses): {_g(e_n['recovered']['T_world_base'])} and "
        f"{_g(e_n['recovered']['T_platform_tool'])} (noise-limited).",
        "",
        "![Fig. 6.9](img/repro-fig6-9.png)",
        "",
        f"**Comment.** Ideal data: the same collapse to machine precision within "
        f"{_first_below(e_i['history_pos'], 1e-9)} iterations (thesis: 2-3), and the "
        f"iteration-1 orientation is close ({_g(e_i['history_rot'][1])} vs 0.00126 rad); "
        f"at iteration 2 parcal's position is still {_g(e_i['history_pos'][2])} mm where the "
        "thesis prints 3.5e-11. "
        f"The initial position deviation is {_g(e_i['cal_before']['pos_mm'], 4)} mm "
        f"({_pct(e_i['cal_before']['pos_mm'], 24.275)} against 24.275; it depends on the 3 "
        f"poses). The initial orientation is {_g(e_i['cal_before']['rot_frob'])} rad "
        f"(angle {_g(e_i['cal_before']['rot_rad'])}), not 0.0142: the preset rotation errors "
        f"(rotation angles {_g(_rot_angles()[0])} rad in T_B0,B and {_g(_rot_angles()[1])} in "
        f"T_A,E) cannot combine to less than {_g(abs(_rot_angles()[1] - _rot_angles()[0]))} rad "
        f"(angle; {_g(np.sqrt(2) * abs(_rot_angles()[1] - _rot_angles()[0]))} as eq. 5.61 is "
        "printed) at any pose, and the thesis's own noisy run starts at 0.1029, "
        f"{_pct(0.1029, e_n['cal_before']['rot_frob'])} from parcal's "
        f"{_g(e_n['cal_before']['rot_frob'])} (eq. 5.61 as printed); "
        "we read the ideal-case 0.0142 as a mislabelled or differently defined value. With "
        f"noise the position floor is {_g(e_n['cal_after']['pos_mm'])} mm on the calibration "
        f"poses ({_pct(e_n['cal_after']['pos_mm'], 1.0506)} against 1.0506 mm) and the true "
        f"transforms score {_g(e_n['val_true']['pos_mm'])} mm on held-out poses (eq. 6.1 "
        "left-multiplies the noise in the world frame, so the 0.001 rad orientation noise "
        "adds a lever-arm term to the 1 mm position noise). The thesis's orientation floor "
        f"0.000422 rad is *below* what its own noise produces: the true transforms score "
        f"{_g(e_n['val_true']['rot_frob'])} (angle {_g(e_n['val_true']['rot_rad'])}) rad on "
        "noisy poses, and a least-squares fit of 12 parameters to "
        f"{cfg.ee_poses} x 6 noisy components absorbs only a small share of that noise on the "
        f"poses it is fitted to. parcal's {_g(e_n['cal_after']['rot_frob'])} rad "
        f"(held-out {_g(e_n['val_after']['rot_frob'])}) is close to that floor; we cannot "
        "reproduce 0.000422 with the noise as printed (+-0.001 rad per "
        "component).",
        "",
    ]
    return L


def _section_fig6_10(st: Study) -> list[str]:
    cfg = st.config
    L = _head(
        "## Fig. 6.10: end-effector deviation against the number of poses",
        "**Thesis**: 'two groups of 50 simulated end-effector's poses are employed. One group is "
        "used to calibrate the robot, while the other group is used to verify the results ... "
        "the lower bound where the quantified orientation and position deviations becomes "
        "stable is when the number of poses used for the calibration is greater than 10 ... "
        "the stable quantified orientation and position deviations are in the same order of "
        "magnitude as that of the injected noise.' Axes: 0.001-0.005 rad and 1-6 mm over "
        "10-50 poses; no values are printed.",
    )
    rows = []
    for n, rs in st.ee_pose_study.items():
        ro, po, ra = stats(rs, "rot_frob"), stats(rs, "pos_mm"), stats(rs, "rot_rad")
        refused = sum(1 for r in rs if isinstance(r, str))
        rows.append(
            [
                str(n),
                f"{_g(ro['mean'])} ({_g(ro['min'])}-{_g(ro['max'])})",
                _g(ra["mean"]),
                f"{_g(po['mean'])} ({_g(po['min'])}-{_g(po['max'])})",
                f"{refused}/{len(rs)}",
            ]
        )
    L += _table(
        [
            "poses",
            "held-out orientation, eq. 5.61 as printed (rad)",
            "angle (rad)",
            "held-out position (mm)",
            "refused",
        ],
        rows,
    )
    fl = st.ee_floor
    L += [
        "",
        f"Floor (true transforms on the held-out sets): {_g(fl['rot_frob'])} rad "
        f"(angle {_g(fl['rot_rad'])}), {_g(fl['pos_mm'])} mm; seeds {list(cfg.seeds)}, "
        f"{cfg.ee_validation_poses} held-out poses each.",
        "",
        "![Fig. 6.10](img/repro-fig6-10.png)",
        "",
    ]
    ns = sorted(st.ee_pose_study)
    n10 = [n for n in ns if n >= 10]
    if n10:
        p10 = stats(st.ee_pose_study[n10[0]], "pos_mm")["mean"]
        p3 = stats(st.ee_pose_study[ns[0]], "pos_mm")["mean"]
        inside = all(
            0.001 <= stats(st.ee_pose_study[n], "rot_frob")["mean"] <= 0.005
            and 1.0 <= stats(st.ee_pose_study[n], "pos_mm")["mean"] <= 6.0
            for n in n10
        )
        L.append(
            f"**Comment.** As in the thesis the deviations settle from about 10 poses on "
            f"({_g(p3)} mm at {ns[0]} poses, {_g(p10)} mm at {n10[0]}, floor {_g(fl['pos_mm'])} "
            "mm) and stay at the order of the injected noise; from 10 poses on parcal's mean "
            f"values {'lie inside' if inside else 'leave'} the thesis's axis ranges "
            "(0.001-0.005 rad, 1-6 mm; the thesis plots 10-50 poses). Three poses, the "
            "thesis's lower bound for perfect data, give a large seed-to-seed spread with "
            "noise."
        )
        L.append("")
    return L


def _section_validation(st: Study) -> list[str]:
    L = _head(
        "## Held-out validation of the self-calibration models",
        f"Each model calibrated on its data set (noisy: +-{_g(st.config.encoder_noise)} rad), "
        f"scored on the same {st.config.validation_poses} held-out poses (seed "
        f"{1000 + st.config.seed}). The thesis reports no held-out numbers for the simulation "
        "beyond 'a large number (120) of arbitrary points are used for checking the results'.",
    )
    rows = []
    for key, run in st.convergence.items():
        rows.append(
            [
                key,
                str(run["poses"]),
                f"{_g(run['cal_before']['leg_mm'], 4)} -> {_g(run['cal_after']['leg_mm'])}",
                f"{_g(run['val_before']['leg_mm'], 4)} -> {_g(run['val_after']['leg_mm'])}",
                _g(run["val_clean_after"]["leg_mm"]),
                f"{_g(run['val_before']['residue_rms'])} -> {_g(run['val_after']['residue_rms'])}",
                _g(run["val_true"]["leg_mm"]),
                run["status"],
            ]
        )
    L += _table(
        [
            "model/data",
            "poses",
            "calibration leg-end (mm)",
            "held-out leg-end, noisy (mm)",
            "held-out, noise-free (mm)",
            "held-out rms residue (rad)",
            "floor (mm)",
            "status",
        ],
        rows,
    )
    noisy_runs = [r for k, r in st.convergence.items() if k.endswith("/noisy")]
    noisy_val = [r["val_after"]["leg_mm"] for r in noisy_runs] or [float("nan")]
    noisy_floor = noisy_runs[0]["val_true"]["leg_mm"] if noisy_runs else float("nan")
    L += [
        "",
        "**Comment.** On ideal data every model is exact on unseen poses as well (noise-free "
        "column; the noisy column is then the floor itself): the "
        "identified parameters are equivalent to the preset ones up to the unobservable "
        "directions; the thesis: 'the identified errors will not be the same as the preset "
        "kinematic errors ... However, the overall leg-end distance errors are recovered'. "
        f"With noise the models' held-out errors span {_g(min(noisy_val))}-"
        f"{_g(max(noisy_val))} mm against a floor of {_g(noisy_floor)} mm: above it by the "
        "identification error that the noise-free column shows.",
        "",
    ]
    return L


def _section_sensitivity(st: Study) -> list[str]:
    cfg = st.config
    L = _head(
        "## Sensitivity to the unknown pose distribution",
        "The thesis does not say how its poses were drawn. To show how much that matters, "
        f"the linear model (i) data set ({cfg.linear_poses} poses, seed {cfg.seed}, "
        f"+-{_g(cfg.encoder_noise)} rad encoder noise) is drawn again with the sampling box "
        "around home scaled (1 = the default box of the set-up).",
    )
    rows = []
    for r in st.sensitivity:
        if "before_leg_mm" not in r:
            rows.append([_g(r["scale"]), r.get("error", ""), "", "", ""])
            continue
        rows.append(
            [
                _g(r["scale"]),
                _g(r["before_leg_mm"], 4),
                _g(r["before_residue_rms"]),
                _g(r["floor_leg_mm"]),
                _g(r["after_leg_mm"]) if "after_leg_mm" in r else r.get("error", ""),
            ]
        )
    L += _table(
        [
            "box scale",
            "initial leg-end error, noise-free (mm)",
            "initial rms residue (rad)",
            "true robot on the noisy readings (mm)",
            "linear (i) after, calibration data (mm)",
        ],
        rows,
    )
    ok = [r for r in st.sensitivity if "before_leg_mm" in r]
    if ok:

        def span(key: str) -> tuple[float, float]:
            v = [float(r[key]) for r in ok if key in r]
            return (min(v), max(v)) if v else (float("nan"), float("nan"))

        def where(x: float, lohi: tuple[float, float]) -> str:
            return "inside" if lohi[0] <= x <= lohi[1] else "outside"

        b, rr, fl, af = (
            span("before_leg_mm"),
            span("before_residue_rms"),
            span("floor_leg_mm"),
            span("after_leg_mm"),
        )
        best = min(ok, key=lambda r: abs(r["before_leg_mm"] - 29.538))
        refused = [r for r in st.sensitivity if "error" in r]
        by_scale = sorted(ok, key=lambda r: r["scale"])
        small_large = (by_scale[0]["floor_leg_mm"], by_scale[-1]["floor_leg_mm"])
        L += [
            "",
            f"**Comment.** Across these boxes the initial leg-end error spans {_g(b[0], 4)}-"
            f"{_g(b[1], 4)} mm (thesis 29.538: {where(29.538, b)}), the initial rms residue "
            f"{_g(rr[0])}-{_g(rr[1])} rad (thesis 0.0606: {where(0.0606, rr)}), the noise "
            f"floor {_g(fl[0])}-{_g(fl[1])} mm and the calibrated error {_g(af[0])}-"
            f"{_g(af[1])} mm (thesis 0.469: {where(0.469, af)}). The box closest to the "
            f"thesis's initial error (scale {_g(best['scale'])}, {_g(best['before_leg_mm'], 4)} "
            f"mm) gives an rms residue of {_g(best['before_residue_rms'])} rad against the "
            "thesis's 0.0606 (whose 'average' may be a mean, about 10 % below the rms): no "
            "single box matches all the thesis's numbers, so its poses were presumably drawn "
            "differently (e.g. not from a box centred at our home). The floor with the "
            f"largest box ({_g(small_large[1])} mm) is "
            f"{'lower' if small_large[1] < small_large[0] else 'higher'} than with the "
            f"smallest ({_g(small_large[0])} mm); the thesis's 0.469 mm "
            f"{'is' if where(0.469, fl) == 'inside' else 'is not'} within the floors seen "
            "here."
            + (
                f" With the box scaled by {_g(refused[0]['scale'])} linear model (i) refuses "
                f"({refused[0]['error'].removeprefix('refused: ')}): poses from a small box "
                "observe the robot's scale poorly."
                if refused
                else ""
            ),
            "",
        ]
    return L


def _section_beyond(st: Study) -> list[str]:
    """Two-stage (the thesis's route) against integrated calibration, held-out tool errors."""
    b = st.beyond
    if not b:
        return []
    seeds = list(st.config.seeds)
    thesis = {
        "nominal": "26.228 mm (initial deviation, noisy end-effector data)",
        "two-stage: linear-distance + end-effector": "self-calibration 0.469 mm (leg-end "
        "distances, linear (i)); its end-effector stage assumes exact platform poses",
        "two-stage: nonlinear + end-effector": "self-calibration about 0.5 mm (leg-end "
        "distances); its end-effector stage assumes exact platform poses",
        "end-effector with exact platform poses (true legs)": "1.0506 mm (section 6.1.4, "
        "calibration poses, against the noisy CMM)",
        "integrated": "- (not in the thesis)",
    }
    rows = []
    for label, v in b["rows"].items():
        means = [m for m, _ in v]
        rows.append(
            [
                label,
                thesis.get(label, "-"),
                f"{_g(float(np.mean(means)))} (per seed {_seq(means)})",
                _g(float(np.max([x for _, x in v]))),
                _g(float(np.mean(b["cmm"][label]))),
            ]
        )
    two = float(np.mean([m for m, _ in b["rows"]["two-stage: linear-distance + end-effector"]]))
    integ = float(np.mean([m for m, _ in b["rows"]["integrated"]]))
    known = float(
        np.mean([m for m, _ in b["rows"]["end-effector with exact platform poses (true legs)"]])
    )
    L = [
        "## Beyond the thesis: integrated calibration",
        "",
        "The thesis calibrates in two stages: self-calibration of the legs from the passive "
        "encoders (sections 5.2-5.3), then the end-effector transforms T_B0,B and T_A,E from "
        "CMM tool poses with the platform poses computed by the self-calibrated legs "
        "(section 5.4); its simulation of the second stage (section 6.1.4: 'once the "
        "parallel robot is self-calibrated', 50 platform poses T_B,A) uses the exact "
        "platform poses. parcal's `integrated` method "
        "(`calibration/integrated.py`) estimates all 84 parameters at once from both kinds "
        "of data. Same scenario as above (section 6.1 robot, preset errors, +-0.002 rad "
        "encoders, eq. 6.1 CMM noise +-1 mm / +-0.001 rad); per seed s in "
        f"{seeds}: 50 self-calibration poses (seed s), 50 end-effector poses (seed s + 100), "
        "50 held-out end-effector poses (seed s + 1000); tool positions predicted from the "
        "exact actuated commands by `kinematics.fk.forward`. Computed by `goal1` of "
        "`bench/beyond_thesis.py` (the same function that report uses, docs/beyond-thesis.md "
        "section 1).",
        "",
    ]
    L += _table(
        [
            "route",
            "thesis (section 6.1)",
            "held-out tool position vs true, mean (mm)",
            "max (mm)",
            "vs noisy CMM, mean (mm)",
        ],
        rows,
    )
    L += [
        "",
        f"**Comment.** On the thesis's own route parcal's held-out tool error is {_g(two)} mm: "
        "the self-calibration fixes the scale with the nominal leg-end distances and cannot "
        "see the leg errors that change no distance but move the platform, and the 12 "
        "end-effector parameters absorb only part of that. The thesis never measures this: "
        "its 1.0506 mm is the second stage alone, with exact platform poses, scored against "
        "the noisy CMM poses it was fitted to (parcal's counterpart: "
        f"{_g(known)} mm against the truth; against the noisy held-out CMM poses, the last "
        "column, every good model scores about the CMM noise itself: "
        f"{_g(float(np.mean(b['cmm']['integrated'])))} mm for the integrated one). "
        "The integrated "
        f"estimate reaches {_g(integ)} mm, {_g(two / integ)} x better than the two-stage "
        "route and as good as the second stage given the exact legs and platform poses. "
        "Pose planning, identifiability, uncertainty and singularities: "
        "docs/beyond-thesis.md.",
        "",
    ]
    return L


def _section_timings(st: Study) -> list[str]:
    L = _head(
        "## Identification timings",
        f"**Thesis** (section 6.2, for the experiment, not the simulation): nonlinear "
        f"{THESIS['timing_nonlinear']}; linear {THESIS['timing_linear']}. No timing is given "
        "for the simulation study.",
    )
    rows = []
    for key, run in st.convergence.items():
        rows.append(
            [
                key,
                str(run["poses"]),
                str(run["iterations"]),
                f"{run['identification_s']:.3f}",
                f"{run['wall_s']:.3f}",
            ]
        )
    for cond in ("ideal", "noisy"):
        e = st.ee[cond]
        n = st.config.ee_ideal_poses if cond == "ideal" else st.config.ee_poses
        rows.append(
            [
                f"end-effector/{cond}",
                str(n),
                str(len(e["history_pos"]) - 1),
                f"{e['identification_s']:.4f}",
                "",
            ]
        )
    L += _table(["model/data", "poses", "iterations", "identification (s)", "call (s)"], rows)
    slowest = max(
        [r["identification_s"] for r in st.convergence.values()]
        + [e["identification_s"] for e in st.ee.values()]
    )
    L += [
        "",
        f"**Comment.** At most {_g(slowest)} s per identification instead of hours: besides "
        "25 years of hardware, parcal "
        "vectorises the model over the poses, uses analytic Jacobians and a gradient-based "
        "solver where the thesis ran an interpreted derivative-free Complex search. The "
        "comparison is only indicative (different data: the thesis's times are for its "
        "experiment).",
        "",
    ]
    return L
