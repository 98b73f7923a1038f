"""``parcal serve --with-controller-sim`` stops cleanly on SIGTERM (a container's stop).

python-can's ``BusABC.__del__`` logs ``HubBus was not properly shut down`` for every bus
object that is garbage-collected without ``shutdown()``; a clean stop prints none, and
exits with 128 + SIGTERM (what ``docker stop`` sees). Real processes: ``parcal serve`` on a
temporary data directory and a free port, its controller-simulator child and the embedded
worker child.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

import kinematics
from tests.conftest import wait_ready

PARCAL = Path(sys.executable).with_name("parcal")
TOKEN = "pcl_serve-shutdown-test-token-0123456789abcdef"
LEAK = "not properly shut down"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _env(data: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PARCAL_")}
    env.update(PARCAL_DATA_DIR=str(data), PARCAL_BOOTSTRAP_TOKEN=TOKEN, PARCAL_LOG_LEVEL="WARNING")
    return env


def _start(data: Path, port: int) -> subprocess.Popen[str]:
    cmd = [str(PARCAL), "serve", "--with-controller-sim", "--data-dir", str(data)]
    return subprocess.Popen(
        [*cmd, "--port", str(port)],
        env=_env(data),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def _stop(proc: subprocess.Popen[str]) -> tuple[int, str]:
    """SIGTERM to serve alone (as ``docker stop`` sends it to PID 1); its output."""
    proc.send_signal(signal.SIGTERM)
    try:
        out, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail(f"serve did not stop within 60 s of SIGTERM:\n{out}\n{err}")
    return proc.returncode, out + err


def _kill_group(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()


def _cli(base: str, *args: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PARCAL_")}
    env.update(PARCAL_URL=base, PARCAL_TOKEN=TOKEN)
    return subprocess.run(
        [str(PARCAL), *args], env=env, capture_output=True, text=True, timeout=240
    )


@pytest.mark.slow
def test_sigterm_after_start_exits_cleanly(tmp_path: Path) -> None:
    port = _free_port()
    proc = _start(tmp_path / "data", port)
    try:
        wait_ready(proc, f"http://127.0.0.1:{port}", 90)
        code, out = _stop(proc)
    finally:
        _kill_group(proc)
    assert code == 128 + signal.SIGTERM, out
    assert LEAK not in out
    assert "parcal controller-sim: stopped" in out
    assert not (tmp_path / "data" / "can.sock").exists()


@pytest.mark.slow
def test_sigterm_after_a_workflow_leaves_no_bus_open(tmp_path: Path) -> None:
    """A reconfiguration workflow opens gateways on the controller's CAN hub (collect, push,
    active-model check); every bus it opened is shut down, so stopping prints no warning.

    Whether the workflow then succeeds does not matter here (a loaded host may time out a
    step): the collect step opens a bus either way.
    """
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    proc = _start(tmp_path / "data", port)
    try:
        wait_ready(proc, base, 90)
        robot = Path(kinematics.__file__).parent / "data" / "thesis_robot.json"
        made = _cli(base, "robots", "create", "cell-3", "--robot", str(robot))
        assert made.returncode == 0, made.stderr
        asm = tmp_path / "asm.json"
        ex = _cli(base, "workflow", "example-assembly", "--out", str(asm))
        assert ex.returncode == 0, ex.stderr
        wf = _cli(
            base,
            "workflow",
            "reconfigure",
            "1",
            "--assembly",
            str(asm),
            "--calibration-poses",
            "14",  # the fewest the nonlinear model of this assembly accepts (41 parameters)
            "--end-effector-poses",
            "6",
            "--validation-poses",
            "4",
        )
        assert "collect" in wf.stdout + wf.stderr, wf.stdout + wf.stderr
        code, out = _stop(proc)
    finally:
        _kill_group(proc)
    assert code == 128 + signal.SIGTERM, out
    assert LEAK not in out, out[-3000:]
