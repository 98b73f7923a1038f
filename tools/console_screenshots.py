"""Regenerate the console's screenshots in docs/img/console/ (``make screenshots``).

Runs the console's browser tests with ``PARCAL_SCREENSHOTS=1``: headless Chromium
walks every page (the whole operator flow with a real worker and the controller
simulator, the robot and session pages, the operations pages) and each test copies
the page it looked at to ``docs/img/console/<name>.png`` besides its tmp folder. The
pictures are therefore what the tests saw and checked, never staged by hand. Prints
the files written, and exits with pytest's status (a failing test writes no more
pictures than it got to).

Usage: ``python tools/console_screenshots.py [-k EXPR]`` (``-k`` passes a selection to
pytest, e.g. ``-k flow``).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHOTS = ROOT / "docs" / "img" / "console"
MODULES = [
    "tests/console/test_flow_browser.py",
    "tests/console/test_robot_pages.py",
    "tests/console/test_ops_pages.py",
]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-k", dest="select", help="pytest -k selection (default: every browser test)")
    a = ap.parse_args()
    started = time.time()
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:randomly", "-p", "no:cacheprovider"]
    cmd += ["-k", a.select or "browser or flow", *MODULES]
    env = {**os.environ, "PARCAL_SCREENSHOTS": "1", "PARCAL_REQUIRE_SERVICES": "1"}
    code = subprocess.call(cmd, cwd=ROOT, env=env)
    fresh = sorted(p for p in SHOTS.glob("*.png") if p.stat().st_mtime >= started)
    for p in fresh:
        print(f"wrote {p.relative_to(ROOT)} ({p.stat().st_size // 1024} kB)")
    stale = sorted(p.name for p in SHOTS.glob("*.png") if p not in fresh)
    if stale:
        print(f"not regenerated this run: {', '.join(stale)}")
    return code


if __name__ == "__main__":
    raise SystemExit(main())
