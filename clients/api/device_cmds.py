"""``parcal controller-sim``: the PowerCube controller simulator as its own process.

It starts a CAN hub (:mod:`devices.powercube.hub`) on a Unix socket or a
127.0.0.1 TCP port, connects the simulated controller and its modules to it
and serves until SIGINT/SIGTERM. Gateways in other processes connect with
``HubBus(address)``. On start it prints one line to stdout::

    parcal controller-sim: ready on /tmp/pc.sock (bitrate 1000000, 6 modules, 3 encoders)
"""

from __future__ import annotations

import signal
import sys
import threading
from pathlib import Path
from typing import Any

import typer

from clients.api.cli_util import command_group, fail, read_json


def _true_robot(nominal: Any, errors: str | None) -> Any:
    if errors is None:
        return nominal
    if errors != "thesis":
        fail(f"--errors: unknown error set {errors!r} (known: thesis)")
    from devices.powercube.sim import thesis_true_robot

    try:
        return thesis_true_robot(nominal)
    except (ValueError, IndexError, KeyError) as exc:
        fail(f"--errors thesis: does not fit this robot: {exc}")


def _link_faults(loss: float, corrupt: float, duplicate: float, delay_ms: float, seed: int) -> Any:
    """The hub's link faults from the command's options; ``None`` without any."""
    from devices.powercube.faults import FaultConfig

    if not (0.0 <= delay_ms <= 10_000.0):
        raise ValueError(f"--delay-ms: {delay_ms} is outside 0..10000")
    if not (loss or corrupt or duplicate or delay_ms):
        return None
    d = delay_ms / 1000.0
    return FaultConfig(
        drop=loss,
        corrupt=corrupt,
        duplicate=duplicate,
        delay=1.0 if d else 0.0,
        delay_range=(d, d),
        seed=seed,
    )


def _fault_note(faults: Any, delay_ms: float) -> str:
    """The link faults as the ready line shows them."""
    return (
        f"loss {faults.drop:g}, corrupt {faults.corrupt:g}, duplicate {faults.duplicate:g}, "
        f"delay {delay_ms:g} ms, seed {faults.seed}"
    )


def _nominal_robot(robot_path: Path | None) -> Any:
    """The robot of ``--robot`` (a parcal.robot/1 file), or the thesis robot."""
    from kinematics.examples import thesis_robot
    from kinematics.io import load_robot
    from kinematics.validation import ModelValidationError

    if robot_path is None:
        return thesis_robot()
    doc = read_json(robot_path)
    try:
        return load_robot(doc)
    except ModelValidationError as exc:
        fail(f"{robot_path}: {exc}")


def _wait_for_stop_signal() -> None:
    """Block until SIGTERM or SIGINT."""
    stop = threading.Event()

    def _on_signal(signum: int, frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    while not stop.wait(0.2):
        pass


def _activation_logger(path: Path) -> Any:
    """An ``on_activate`` listener appending JSON lines to ``path``."""
    import hashlib
    import json

    lock = threading.Lock()

    def on_activate(tid: int, model_hash: bytes, blob: bytes, version: str) -> None:
        line = {
            "transfer_id": tid,
            "hash": model_hash.hex(),
            "blob_sha256": hashlib.sha256(blob[:-32]).hexdigest(),
            "blob_trailer": blob[-32:].hex(),
            "blob_bytes": len(blob),
            "version": version,
        }
        with lock, path.open("a", encoding="utf-8") as f:
            f.write(json.dumps(line) + "\n")
            f.flush()

    return on_activate


def controller_sim(
    socket_path: str = typer.Option(None, "--socket", help="Unix socket path of the CAN hub."),
    port: int = typer.Option(None, "--port", help="TCP port on 127.0.0.1 (0 = any free port)."),
    bitrate: int = typer.Option(
        None, "--bitrate", help="Simulated bit rate (bit/s, 10k..1M); default: unlimited."
    ),
    robot_path: Path = typer.Option(
        None, "--robot", help="parcal.robot/1 JSON of the robot (default: the thesis robot)."
    ),
    errors: str = typer.Option(
        None, "--errors", help="Build the true robot with this error set ('thesis')."
    ),
    loss: float = typer.Option(
        0.0, "--loss", help="Link: probability that a frame is lost (per frame and receiver)."
    ),
    corrupt: float = typer.Option(
        0.0, "--corrupt", help="Link: probability that one data bit of a frame is flipped."
    ),
    duplicate: float = typer.Option(
        0.0, "--duplicate", help="Link: probability that a frame arrives twice."
    ),
    delay_ms: float = typer.Option(
        0.0, "--delay-ms", help="Link: extra latency of every frame, ms."
    ),
    fault_seed: int = typer.Option(0, "--fault-seed", help="Seed of the link faults."),
    activation_log: Path = typer.Option(
        None,
        "--activation-log",
        help="Append one JSON line per model activation (transfer id, hashes, version).",
    ),
) -> None:
    """Run the PowerCube controller simulator behind a CAN hub until interrupted.

    With --loss / --corrupt / --duplicate / --delay-ms the hub applies the faults to
    every frame it forwards, in both directions (see docs/powercube.md).
    """
    from devices.powercube.bitrate import check_bitrate
    from devices.powercube.hub import HubBus, HubServer, parse_address

    try:
        address = parse_address(socket_path, port)
        if bitrate is not None:
            check_bitrate(bitrate)
        faults = _link_faults(loss, corrupt, duplicate, delay_ms, fault_seed)
    except ValueError as exc:
        fail(str(exc).replace("faults.drop", "--loss").replace("faults.", "--"))
    nominal = _nominal_robot(robot_path)
    true = _true_robot(nominal, errors)
    try:
        hub = HubServer(address, bitrate, faults).start()
    except OSError as exc:
        fail(f"{address}: cannot listen: {exc.strerror or exc}")
    bus = HubBus(hub.address)
    try:
        from devices.powercube.sim import start_controller_at_home

        ctl = start_controller_at_home(
            bus,
            true,
            nominal,
            on_activate=None if activation_log is None else _activation_logger(activation_log),
        )
    except ValueError as exc:
        hub.stop()
        fail(f"robot: {exc}")
    where = hub.address if isinstance(hub.address, str) else f"127.0.0.1:{hub.address[1]}"
    n_act = len(ctl.module_ids)
    link = "" if faults is None else f"; link faults: {_fault_note(faults, delay_ms)}"
    print(
        f"parcal controller-sim: ready on {where} (bitrate {bitrate or 'unlimited'}, "
        f"{n_act} modules, {nominal.n_joints - n_act} encoders{link})",
        flush=True,
    )
    _wait_for_stop_signal()
    ctl.stop()
    bus.shutdown()
    hub.stop()
    print("parcal controller-sim: stopped", file=sys.stderr, flush=True)


powercube_app = command_group(
    "powercube", "Talk to a PowerCube controller over CAN (e.g. a running controller-sim)."
)

_BUS_HELP = "Bus: hub:///PATH, hub://127.0.0.1:PORT (see docs/powercube.md)."


def _load_model(path: Path) -> Any:
    """A robot from a parcal.robot/1 document or the calibrated robot of a parcal.result/1."""
    from kinematics.io import load_robot
    from kinematics.validation import ModelValidationError

    doc = read_json(path)
    if isinstance(doc, dict) and doc.get("format") == "parcal.result/1":
        doc = doc.get("calibrated_robot")
        if not isinstance(doc, dict):
            fail(f"{path}: calibrated_robot: missing or not an object")
    try:
        return load_robot(doc)
    except ModelValidationError as exc:
        fail(f"{path}: {exc}")


def _gateway(bus_spec: str, robot: Any = None) -> Any:
    import can

    from devices.powercube.gateway import Gateway
    from devices.powercube.transport import open_bus

    try:
        bus = open_bus(bus_spec)
    except ValueError as exc:
        fail(str(exc))
    except can.CanError as exc:
        fail(f"bus: {exc}")
    return Gateway(bus, robot), bus


@powercube_app.command("push")
def push(
    model_path: Path = typer.Argument(..., help="parcal.robot/1 or parcal.result/1 JSON."),
    bus_spec: str = typer.Option(..., "--bus", help=_BUS_HELP),
    version: str = typer.Option(..., "--version", help="Model version id."),
    transfer_id: int = typer.Option(..., "--transfer-id", help="u32; reuse it to retry."),
    timeout: float = typer.Option(10.0, "--timeout", help="Overall deadline, s."),
    retries: int = typer.Option(3, "--retries", help="Further attempts after the first."),
) -> None:
    """Push a model and wait for the verified ACK; print the outcome as JSON.

    Exit 0 when verified, 1 when rejected or failed (the reason is in the JSON).
    """
    import json

    from devices.powercube.codec import CodecError

    model = _load_model(model_path)
    gw, bus = _gateway(bus_spec)
    try:
        out = gw.push_model(model, version, transfer_id, timeout=timeout, retries=retries)
    except (ValueError, CodecError) as exc:
        fail(f"{model_path}: {exc}")
    finally:
        gw.close()
        bus.shutdown()
    print(json.dumps(out.to_dict(), indent=1))
    if not out.ok:
        raise typer.Exit(1)


@powercube_app.command("active")
def active(bus_spec: str = typer.Option(..., "--bus", help=_BUS_HELP)) -> None:
    """Print the controller's active model and its tool pose T_{B0,E} (mm) as JSON."""
    import json

    from devices.powercube.gateway import GatewayError

    gw, bus = _gateway(bus_spec)
    try:
        info = gw.query_active()
        tool = gw.query_tool()
    except GatewayError as exc:
        fail(str(exc))
    finally:
        gw.close()
        bus.shutdown()
    doc = {
        "transfer_id": info.transfer_id,
        "hash": info.hash,
        "version": info.version,
        "T_world_tool": tool.tolist(),
    }
    print(json.dumps(doc, indent=1))


def register(app: typer.Typer) -> None:
    """Add ``controller-sim`` and the ``powercube`` group to ``parcal``."""
    app.command("controller-sim")(controller_sim)
    app.add_typer(powercube_app, name="powercube")
