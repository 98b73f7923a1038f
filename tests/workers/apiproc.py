"""The API in a fresh interpreter: what it imported and started is then its own alone."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from typing import Any

from tests.workers.conftest import ROOT


def run_api_script(
    script: str, args: list[str], env: dict[str, str], timeout: float = 400.0
) -> dict[str, Any]:
    """Run ``python -c script *args`` from the repository root, with this process's
    environment minus its ``PARCAL_*`` variables plus ``env``; the JSON object the
    script printed last."""
    full = {k: v for k, v in os.environ.items() if not k.startswith("PARCAL_")}
    full["PYTHONPATH"] = str(ROOT)
    full.update(env)
    out = subprocess.run(
        [sys.executable, "-c", script, *args],
        cwd=ROOT,
        env=full,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert out.returncode == 0, out.stderr[-4000:]
    got: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    return got
