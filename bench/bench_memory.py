"""Benchmark: peak memory of every calibration method at 1,000 and 10,000 poses.

Run: ``.venv/bin/python bench/bench_memory.py [--poses 1000 10000]``. For each method
and pose count a fresh child process loads a simulated session (thesis robot, Table
6.1-6.2 errors, +-0.002 rad encoder noise; end-effector sessions also carry the CMM
tool poses) from a pickle, records its resident set, runs :func:`calibration.api.
calibrate` once and reports the peak resident set (``ru_maxrss``) and the growth over
the loaded baseline. A method whose memory grows with the square of the poses (a
full SVD of a (3 P) x n Jacobian builds a (3 P)^2 U) shows at once between the two
rows: 10x the poses must stay about 10x the growth, not 100x.

Issue 11's limit: the nonlinear model on 10,000 poses <= 300 MB peak.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

METHODS = ["nonlinear", "linear-distance", "linear-residue", "end-effector", "integrated"]


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _child(method: str, data: str) -> None:
    from threadpoolctl import threadpool_limits

    from calibration.api import calibrate

    with open(data, "rb") as f:
        robot, sessions = pickle.load(f)
    base = _rss_mb()
    t0 = time.perf_counter()
    with threadpool_limits(1):
        res = calibrate(robot, sessions, method)
    dt = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    d = res.diagnostics
    status = str(d.get("stop_reason", d.get("message", "ok")))[:40]
    print(json.dumps({"base_mb": base, "peak_mb": peak, "s": dt, "status": status}))


def _make(method: str, n: int, path: Path) -> None:
    from calibration.simulation import Noise, NoiseModel, simulate_session, thesis_case

    nominal, true = thesis_case()
    noise = NoiseModel(passive=Noise("uniform", 0.002))
    if method == "end-effector":
        sessions = [simulate_session(true, n, seed=3, kind="end-effector", noise=noise)]
    elif method == "integrated":
        sessions = [
            simulate_session(true, n, seed=3, noise=noise),
            simulate_session(true, n, seed=4, kind="end-effector", noise=noise),
        ]
    else:
        sessions = [simulate_session(true, n, seed=3, noise=noise)]
    with open(path, "wb") as f:
        pickle.dump((nominal, sessions), f)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--poses", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--methods", nargs="+", default=METHODS)
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        _child(a.child[0], a.child[1])
        return
    print(f"# {time.strftime('%Y-%m-%d')}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, Python {platform.python_version()}, BLAS 1 thread")
    print("| method | poses | baseline MB | peak RSS MB | growth MB | time s | status |")
    print("|---|---:|---:|---:|---:|---:|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for method in a.methods:
            for n in a.poses:
                path = Path(tmp) / f"{method}-{n}.pkl"
                _make(method, n, path)
                out = subprocess.run(
                    [sys.executable, __file__, "--child", method, str(path)],
                    capture_output=True, text=True, check=False,
                )
                if out.returncode != 0:
                    err = (out.stderr.strip().splitlines() or ["?"])[-1][:80]
                    print(f"| {method} | {n} | | | | | failed: {err} |")
                    continue
                r = json.loads(out.stdout.strip().splitlines()[-1])
                print(
                    f"| {method} | {n} | {r['base_mb']:.0f} | {r['peak_mb']:.0f} | "
                    f"{r['peak_mb'] - r['base_mb']:.0f} | {r['s']:.2f} | {r['status']} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
