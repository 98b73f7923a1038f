"""Push latency of the thesis robot's model over a simulated CAN link.

For each bit rate: the acknowledged push (:meth:`Gateway.push_model`: BEGIN,
CHUNKs, COMMIT, ACK, hash verified) against

- the bus-time limit of that push: the frames it actually put on the wire
  (both directions) x their exact bits (stuffing included) / bit rate, and the
  issue's target ``2 x limit + 10 ms``;
- the plain implementation: the encoded model as one raw ISO-TP message between
  two can-isotp stacks on the same simulated wire (no acknowledgement, no
  verification), measured until the receiver has it.

Run: ``.venv/bin/python bench/bench_powercube.py``.
"""

from __future__ import annotations

import platform
import statistics
import time
import uuid

import can

from devices.powercube import codec
from devices.powercube.bitrate import frame_bits_worst
from devices.powercube.controller_sim import isotp_params, make_stack
from devices.powercube.faults import FaultConfig
from devices.powercube.sim import simulated_link, thesis_true_robot
from devices.powercube.transport import medium_for, open_virtual_bus


def bench_push(bitrate: int, n: int, faults: FaultConfig | None = None) -> dict[str, float]:
    model = thesis_true_robot()
    lat, limits, frames = [], [], []
    statuses = []
    with simulated_link(
        bitrate=bitrate,
        controller_faults=faults,
        gateway_faults=None if faults is None else FaultConfig(**{**faults.__dict__, "seed": 99}),
    ) as link:
        medium = medium_for(link.channel, bitrate)
        link.gateway.push_model(model, "warm-up", transfer_id=1)
        for k in range(n):
            medium.reset_counters()
            t0 = time.perf_counter()
            out = link.gateway.push_model(model, f"v{k}", transfer_id=100 + k, timeout=10.0)
            lat.append(time.perf_counter() - t0)
            statuses.append(out.status)
            limits.append(medium.bits / bitrate)
            frames.append(medium.frames)
    return {
        "median_ms": 1e3 * statistics.median(lat),
        "p95_ms": 1e3 * sorted(lat)[int(0.95 * (len(lat) - 1))],
        "limit_ms": 1e3 * statistics.median(limits),
        "frames": statistics.median(frames),
        "verified": statuses.count("verified") / len(statuses),
    }


def bench_plain(bitrate: int, n: int) -> dict[str, float]:
    blob = codec.encode(thesis_true_robot(), "v")
    ch = f"plain-{uuid.uuid4().hex}"
    a, b = open_virtual_bus(ch, bitrate), open_virtual_bus(ch, bitrate)
    na, nb = can.Notifier(a, [], timeout=0.01), can.Notifier(b, [], timeout=0.01)
    p = isotp_params()
    sa, sb = make_stack(a, na, 0x610, 0x611, p), make_stack(b, nb, 0x611, 0x610, p)
    sa.start()
    sb.start()
    medium = medium_for(ch, bitrate)
    lat, limits, frames = [], [], []
    try:
        for _ in range(n + 1):
            medium.reset_counters()
            t0 = time.perf_counter()
            sa.send(blob)
            got = sb.recv(block=True, timeout=5.0)
            lat.append(time.perf_counter() - t0)
            assert got == blob
            limits.append(medium.bits / bitrate)
            frames.append(medium.frames)
    finally:
        sa.stop()
        sb.stop()
        na.stop()
        nb.stop()
        a.shutdown()
        b.shutdown()
    lat, limits, frames = lat[1:], limits[1:], frames[1:]
    return {
        "median_ms": 1e3 * statistics.median(lat),
        "limit_ms": 1e3 * statistics.median(limits),
        "frames": statistics.median(frames),
    }


def main() -> None:
    blob = codec.encode(thesis_true_robot(), "v0")
    print(f"# PowerCube push benchmark, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    print(f"# {platform.processor() or platform.machine()}, python {platform.python_version()}")
    print(
        f"# thesis model: {len(blob)} bytes PCRM; worst-case 8-byte frame: "
        f"{frame_bits_worst(8)} bits"
    )
    print()
    header = (
        "| link | push median (ms) | p95 (ms) | frames | bus-time limit (ms) | target 2x+10 (ms) "
        "| ratio push/limit | plain ISO-TP (ms) | plain limit (ms) | push/plain | verified |"
    )
    print(header)
    print("|" + "---|" * 11)
    for bitrate, n in ((1_000_000, 20), (250_000, 10)):
        r = bench_push(bitrate, n)
        pl = bench_plain(bitrate, n)
        target = 2 * r["limit_ms"] + 10
        ok = "ok" if r["median_ms"] <= target else "MISSED"
        print(
            f"| {bitrate // 1000} kbit/s | {r['median_ms']:.1f} | {r['p95_ms']:.1f} | "
            f"{r['frames']:.0f} | {r['limit_ms']:.1f} | {target:.1f} ({ok}) | "
            f"{r['median_ms'] / r['limit_ms']:.2f} | {pl['median_ms']:.1f} | "
            f"{pl['limit_ms']:.1f} | "
            f"{r['median_ms'] / pl['median_ms']:.2f} | {100 * r['verified']:.0f}% |"
        )
    lossy = FaultConfig(drop=0.05, corrupt=0.01, seed=7)
    r = bench_push(1_000_000, 10, lossy)
    print(
        f"| 1000 kbit/s, 5% loss + 1% corruption | {r['median_ms']:.1f} | {r['p95_ms']:.1f} | "
        f"{r['frames']:.0f} | {r['limit_ms']:.1f} | - | {r['median_ms'] / r['limit_ms']:.2f} "
        f"| - | - | - | {100 * r['verified']:.0f}% |"
    )


if __name__ == "__main__":
    main()
