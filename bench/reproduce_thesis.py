"""Reproduce the simulation study of section 6.1 (Figs. 6.3-6.10) and write the report.

Run: ``.venv/bin/python bench/reproduce_thesis.py`` (from the repository root;
``python -m bench.reproduce_thesis`` works too). Writes
``docs/thesis-reproduction.md`` and ``docs/img/repro-*.png`` and prints how
long it ran. Options: ``--quick`` (small configuration, for trying things
out), ``--out-dir DIR`` (default: the repository's ``docs``).

The study uses only the public interfaces: :func:`calibration.api.calibrate`
(methods ``nonlinear``, ``linear-distance``, ``linear-residue``,
``end-effector``), :mod:`calibration.simulation` (the true robot from the
Tables 6.1-6.2 preset errors, seeded in-workspace poses, encoder and CMM
noise) and :func:`calibration.metrics.evaluate` (eqs. 5.34, 5.49, 5.61,
5.62). The pieces live in :mod:`bench.thesis`: the computation
(:mod:`~bench.thesis.study`), the figures (:mod:`~bench.thesis.plots`) and the
report (:mod:`~bench.thesis.report`).
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import sys
import time
from collections.abc import Sequence
from pathlib import Path

if __package__ in (None, ""):  # run as a file: bench/ is a namespace package of the repository
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from bench.thesis.plots import render_plots
from bench.thesis.report import REPO, git_state, render_markdown
from bench.thesis.study import StudyConfig, run_study


def main(argv: Sequence[str] | None = None) -> int:
    """Run the study, write the figures and the report; print what was written."""
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny configuration")
    ap.add_argument("--out-dir", type=Path, default=REPO / "docs")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    cfg = StudyConfig.tiny() if args.quick else StudyConfig()
    st = run_study(cfg, log=True)
    paths = render_plots(st, args.out_dir / "img")
    gs = git_state()
    meta = {
        "date": dt.datetime.now(dt.UTC).date().isoformat(),
        "commit": gs["commit"],
        "dirty": gs["dirty"],
        "machine": f"{os.cpu_count()} cores, Python {platform.python_version()}, "
        f"NumPy {np.__version__}",
    }
    md = render_markdown(st, meta)
    out = args.out_dir / "thesis-reproduction.md"
    out.write_text(md)
    for p in [out, *paths]:
        print(f"wrote {p}")
    print(f"reproduce_thesis: ran {time.perf_counter() - t0:.1f} s (study {st.seconds:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
