"""Start-up time of the ``parcal`` command line (issue 13, item 6).

Runs ``parcal --help`` and ``parcal health`` (against a ``parcal serve`` it starts on a
scratch data folder, without its worker: the probe needs none) ``--runs`` times each,
interleaved, and prints the best and the median wall time. The peer is the interpreter
itself: ``python -c pass`` in the same loop, the floor any Python command line pays
before its first import (the machine's load moves every row together; the ratios to it
move less).

    python bench/cli_startup.py [--runs 15]
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BIN = Path(sys.executable).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wall(cmd: list[str], env: dict[str, str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=False)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=15)
    args = ap.parse_args()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PARCAL_")}
    data = Path(tempfile.mkdtemp(prefix="parcal-startup-"))
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    server = subprocess.Popen(
        [str(BIN / "parcal"), "serve", "--port", str(port), "--no-worker"],
        env={**env, "PARCAL_DATA_DIR": str(data)},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.2)
        time.sleep(2.0)  # let the server finish starting: it would share the cores
        cases = {
            "python -c pass (floor)": [sys.executable, "-c", "pass"],
            "parcal --help": [str(BIN / "parcal"), "--help"],
            "parcal health": [str(BIN / "parcal"), "health", "--url", url],
        }
        times: dict[str, list[float]] = {k: [] for k in cases}
        for _ in range(args.runs):
            for name, cmd in cases.items():
                times[name].append(_wall(cmd, env))
    finally:
        server.terminate()
        server.wait(10)
        shutil.rmtree(data, ignore_errors=True)
    floor = statistics.median(times["python -c pass (floor)"])
    print(f"load average {os.getloadavg()[0]:.2f}, {args.runs} runs each, interleaved")
    print("| command | best s | median s | median / floor |")
    print("|---|---:|---:|---:|")
    for name, ts in times.items():
        med = statistics.median(ts)
        print(f"| `{name}` | {min(ts):.3f} | {med:.3f} | {med / floor:.1f}x |")


if __name__ == "__main__":
    main()
