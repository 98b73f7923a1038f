"""``parcal serve --with-controller-sim``: the README's main command, as a real process."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import httpx

from tests.conftest import wait_ready

PARCAL = Path(sys.executable).with_name("parcal")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_serve_with_controller_sim_first_start(tmp_path: Path) -> None:
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PARCAL_")}
    env["PARCAL_DATA_DIR"] = str(tmp_path / "data")
    proc = subprocess.Popen(
        [str(PARCAL), "serve", "--with-controller-sim", "--port", str(port)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        wait_ready(proc, base, 180)
        # the first start made an admin token, readable only by its owner
        token_file = tmp_path / "data" / "admin-token"
        assert oct(token_file.stat().st_mode & 0o777) == "0o600"
        token = token_file.read_text().strip()
        me = httpx.get(
            f"{base}/tokens/me", headers={"Authorization": f"Bearer {token}"}, timeout=30.0
        )
        assert me.status_code == 200 and me.json()["role"] == "admin"
        assert httpx.get(f"{base}/robots", timeout=30.0).status_code == 401
        # the controller simulator answers on the socket in the data dir
        sock = tmp_path / "data" / "can.sock"
        assert sock.exists()
        active = subprocess.run(
            [str(PARCAL), "powercube", "active", "--bus", f"hub://{sock}"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert active.returncode == 0, active.stderr
        assert isinstance(json.loads(active.stdout), dict)
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(30)
