"""``parcal demo``: the whole reconfiguration workflow against the simulators, in one command.

It starts, in this process and on a fresh temporary data directory:

1. the PowerCube controller simulator behind a CAN hub on a Unix socket
   (the same :class:`~devices.powercube.controller_sim.ControllerSim` as
   ``parcal controller-sim --errors thesis``: the real robot is the thesis
   robot with the errors of Tables 6.1-6.2, its controller starts with the
   nominal model);
2. the API (``service.app.create_app``, uvicorn on a free 127.0.0.1 port);

then, as a client of that API (:class:`clients.api.client.Client`), creates
the robot, starts ``POST /workflows/reconfigure`` with the thesis module
assembly and follows its steps until the calibrated model is deployed. It
prints the accuracy on the held-out poses before (nominal model) and after
calibration, and the controller's active model hash read over the bus.
"""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

DEMO_TOKEN = "pcl_demo-admin-token-not-for-production-use"


@dataclass
class ControllerSimHandle:
    """A running in-process controller simulator: ``bus_spec`` is what gateways open."""

    address: str
    bus_spec: str
    controller: Any
    hub: Any
    bus: Any

    def active_hash(self) -> str:
        """The hash (hex) of the model the simulated controller runs now."""
        return str(self.controller.active.hash.hex())

    def stop(self) -> None:
        self.controller.stop()
        self.bus.shutdown()
        self.hub.stop()


@contextlib.contextmanager
def controller_sim(socket_path: str | Path) -> Iterator[ControllerSimHandle]:
    """Run the thesis controller simulator (true robot with the thesis errors) on a socket."""
    from devices.powercube.hub import HubBus, HubServer
    from devices.powercube.sim import start_controller_at_home, thesis_true_robot
    from kinematics.examples import thesis_robot

    nominal = thesis_robot()
    true = thesis_true_robot(nominal)
    hub = HubServer(str(socket_path), None).start()
    bus = HubBus(hub.address)
    ctl = start_controller_at_home(bus, true, nominal)
    h = ControllerSimHandle(str(socket_path), f"hub://{socket_path}", ctl, hub, bus)
    try:
        yield h
    finally:
        h.stop()


@dataclass
class ControllerSimProcess:
    """``parcal controller-sim --errors thesis`` as a child process (``parcal serve``)."""

    process: subprocess.Popen[str]
    socket_path: str
    bus_spec: str

    def stop(self, timeout: float = 10.0) -> None:
        stop_process(self.process, timeout)


def stop_process(proc: subprocess.Popen[Any], timeout: float = 10.0) -> None:
    """SIGTERM ``proc`` and wait up to ``timeout`` s, then SIGKILL it (a child left behind
    would hold its port, socket or database)."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout)


def spawn_controller_sim(socket_path: str | Path, timeout: float = 120.0) -> ControllerSimProcess:
    """Start the controller simulator (thesis robot with the Table 6.1-6.2 errors) as a
    child process on a Unix socket; returns once it reports ready.

    Raises
    ------
    RuntimeError
        If it exits or does not report ready within ``timeout`` seconds.
    """
    path = str(socket_path)
    cmd = [
        sys.executable,
        "-c",
        "from clients.api.cli import main; main()",
        "controller-sim",
        "--socket",
        path,
        "--errors",
        "thesis",
    ]
    # stderr merged into stdout, drained by a thread: the child never blocks on a full pipe
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)

    threading.Thread(target=read, name="controller-sim-stdout", daemon=True).start()
    t_end = time.monotonic() + timeout
    while not any("ready on" in x for x in lines):
        if proc.poll() is not None:
            time.sleep(0.1)  # let the reader thread take the last lines
            err = "".join(lines).strip()[-500:]
            raise RuntimeError(f"controller-sim exited ({proc.returncode}): {err}")
        if time.monotonic() > t_end:
            proc.kill()
            raise RuntimeError(f"controller-sim did not report ready within {timeout:.0f} s")
        time.sleep(0.05)
    return ControllerSimProcess(proc, path, f"hub://{path}")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@dataclass
class ServerHandle:
    url: str
    app: Any
    server: Any
    thread: threading.Thread

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(10)
        sup = getattr(self.app.state, "worker_supervisor", None)
        if sup is not None:  # the embedded worker of start_server(worker=True)
            sup.stop()
        self.app.state.db.dispose()


def start_server(
    data_dir: Path,
    token: str = DEMO_TOKEN,
    port: int | None = None,
    controllers: str | None = None,
    worker: bool = False,
) -> ServerHandle:
    """Upgrade the database in ``data_dir`` and serve the API in a thread (127.0.0.1).

    ``controllers``: the PARCAL_CONTROLLERS allow-list (default: the environment's).
    ``worker``: also start the embedded worker (a supervised child process, as
    ``parcal serve`` does), which runs the jobs and the workflow steps.
    """
    import uvicorn

    from service.app import create_app
    from service.db import upgrade
    from service.settings import Settings

    settings = Settings(
        data_dir=data_dir, bootstrap_token=token, log_level="WARNING", log_format="text"
    )
    if controllers is not None:
        settings = settings.model_copy(update={"controllers": controllers})
    upgrade(settings)
    app = create_app(settings)
    if worker:  # jobs and workflow steps run in a worker process, never in the API
        from workers.embedded import attach

        attach(app, settings)
    port = port or free_port()
    config = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", access_log=False)
    server = uvicorn.Server(config)
    # uvicorn installs signal handlers only in the main thread: none here
    thread = threading.Thread(target=server.run, name="parcal-demo-api", daemon=True)
    thread.start()
    t_end = time.monotonic() + 20
    while not server.started:
        if time.monotonic() > t_end or not thread.is_alive():
            raise RuntimeError(f"the API did not start on 127.0.0.1:{port}")
        time.sleep(0.02)
    return ServerHandle(f"http://127.0.0.1:{port}", app, server, thread)


def _fmt(acc: dict[str, Any], key: str) -> str:
    d = acc.get(key)
    if not d:
        return "n/a"
    return f"mean {d['mean']:.4g}  rms {d['rms']:.4g}  max {d['max']:.4g}"


#: The demo's tool-pose tracker: a simulated laser tracker with its data-sheet noise and
#: 2 % dropouts, seeded (docs/tracker-import.md), so the held-out accuracy after
#: calibration is at the tracker's noise level.
DEMO_TRACKER = "simulated:thesis:laser-tracker,seed=1"


def run_demo(
    data_dir: Path | None = None,
    *,
    plan: dict[str, int] | None = None,
    tracker: str = DEMO_TRACKER,
    echo: Any = print,
    timeout: float = 1800.0,
) -> dict[str, Any]:
    """Run the demo; returns a summary (accuracy, version, hashes, seconds).

    ``tracker`` measures the tool poses (:data:`DEMO_TRACKER`). ``timeout`` (s) bounds the
    wait for the workflow: a hang guard (a loaded host only makes the collect slower).
    """
    from clients.api.client import Client
    from kinematics.examples import thesis_robot_document
    from kinematics.modules import thesis_assembly

    t0 = time.perf_counter()
    with contextlib.ExitStack() as stack:
        if data_dir is None:
            data_dir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="parcal-demo-")))
        sock_dir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="pcd-")))
        sim = stack.enter_context(controller_sim(sock_dir / "controller.sock"))
        initial_hash = sim.active_hash()
        echo(f"controller simulator on {sim.bus_spec} (thesis robot with the Table 6.1-6.2 errors)")
        # the demo's one controller; a worker process runs the workflow
        srv = start_server(data_dir, controllers=sim.bus_spec, worker=True)
        stack.callback(srv.stop)
        echo(f"API on {srv.url} (data in {data_dir})")
        client = stack.enter_context(Client(srv.url, DEMO_TOKEN))
        name = f"demo-cell-{int(time.time())}"
        robot = client.create_robot(name, robot=thesis_robot_document(), label="as delivered")
        echo(f"robot {robot.name} (id {robot.id}); rebuilding it from its modules ...")
        wf = client.start_reconfigure(
            {
                "robot_id": robot.id,
                "assembly": thesis_assembly(),
                "label": "after reconfiguration",
                "controller": sim.bus_spec,
                "tracker": tracker,
                "plan": plan
                or {"calibration_poses": 30, "end_effector_poses": 15, "validation_poses": 10},
                "approval": "auto",
            }
        )
        seen: set[str] = set()

        def show(w: Any) -> None:
            for st in w.steps:
                if st.status in ("succeeded", "failed", "waiting") and st.name not in seen:
                    seen.add(st.name)
                    note = _step_note(st.name, st.output, st.error)
                    echo(f"  [{st.status:>9}] {st.name:<17} {note}")

        final = client.wait_workflow(wf.id, timeout=timeout, on_update=show)
        show(final)
        if final.status != "succeeded":
            raise RuntimeError(f"workflow {wf.id} {final.status}: {final.error}")
        acc = final.result["accuracy"]
        active = sim.active_hash()
        echo("")
        echo("accuracy on the held-out poses (tool position deviation, mm):")
        echo(f"  before (nominal model):    {_fmt(acc['before'], 'tool_position_deviation_mm')}")
        echo(f"  after  (calibrated model): {_fmt(acc['after'], 'tool_position_deviation_mm')}")
        echo(
            f"deployed {final.result['version']} to the simulated controller: active model "
            f"{active[:16]} (was {initial_hash[:16]}); "
            f"matches the workflow's record: {active == final.result['active_hash']}"
        )
        seconds = time.perf_counter() - t0
        echo(f"done in {seconds:.1f} s")
        return {
            "workflow_id": wf.id,
            "accuracy": acc,
            "version": final.result["version"],
            "active_hash": active,
            "initial_hash": initial_hash,
            "reported_hash": final.result["active_hash"],
            "seconds": seconds,
        }


def _step_note(name: str, out: dict[str, Any], error: str | None) -> str:
    if error:
        return error
    try:
        if name == "configure":
            return (
                f"configuration {out['configuration_id']} "
                f"({out['n_legs']} legs, {out['n_joints']} joints)"
            )
        if name == "check":
            vol = out["workspace_volume_mm3"] / 1e6
            return f"mobility {out['mobility']}, workspace {vol:.4g} dm^3 at home orientation"
        if name == "plan":
            return f"{out['n_poses']} poses inside the workspace"
        if name == "collect":
            n = out["n_poses"]
            lost = sum(len(v) for v in out.get("tracker_dropouts", {}).values())
            note = f"; the tracker lost {lost}" if lost else ""
            return (
                f"sessions {out['session_ids']} ({sum(n.values())} poses{note}, "
                f"{out['collect_s']:.1f} s)"
            )
        if name in ("self_calibration", "end_effector"):
            return f"job {out['job_id']} ({out['method']}) -> {out['version']}"
        if name == "validation":
            b = out["accuracy"]["before"]["tool_position_deviation_mm"]["rms"]
            a = out["accuracy"]["after"]["tool_position_deviation_mm"]["rms"]
            return f"tool position rms {b:.3g} mm -> {a:.3g} mm"
        if name == "approval":
            if not out.get("approved"):
                return f"{out['version']} is the candidate, waiting for approval"
            return f"{out['version']} approved by {out.get('approved_by', '-')}"
        if name == "deploy":
            return (
                f"deployment {out['deployment_id']}: {out['status']}, "
                f"controller's active model {out['active_hash'][:12]}"
            )
    except (KeyError, TypeError):
        pass
    return ""
