"""Deployments over a lossy link between processes: how many end verified within the deadline.

The controller simulator runs in its own process (``parcal controller-sim``) on a
Unix-socket CAN hub at 1 Mbit/s; the hub loses and corrupts frames on the link
(``--loss``, ``--corrupt``: drawn per frame and receiver, so both directions are
lossy, module traffic included). This process is the worker: a SQLite service
database with one robot and one version per deployment (each a different
calibrated model), and for each deployment the service's own
:func:`service.deployments.service.run_deployment` (``final=True``: one run, one
deadline, no task-level retry), which opens its gateway on ``hub://SOCKET``,
queries the active model and the tool, pushes, and checks the tool.

Every activation the controller makes is appended to ``--activation-log``; an
activation is *wrong* unless its transfer id is one of ours, its hash is the
hash of the model we pushed under that id, and the blob it activated hashes to
it (it was received whole). A deployment is *clearly failed* when its record is
``failed`` and its ``detail`` gives the reason.

Run: ``.venv/bin/python bench/bench_deploy_lossy.py`` (the issue's goal: 50 at
10 % loss + 2 % bit flips and 50 at 5 % + 1 %; ``--quick`` runs 10 of each).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PARCAL = str(Path(sys.executable).with_name("parcal"))
TOKEN = "pcl_bench-deploy-lossy-token-0123456789abcdef"


@dataclass
class LossyResult:
    loss: float
    corrupt: float
    deadline_s: float
    statuses: list[str] = field(default_factory=list)
    elapsed: list[float] = field(default_factory=list)
    details: list[str] = field(default_factory=list)
    attempts: list[int] = field(default_factory=list)
    tool_check_errors: int = 0
    activations: int = 0
    wrong_activations: int = 0
    unreported_activations: int = 0  # activated, but the record does not say deployed

    @property
    def n(self) -> int:
        return len(self.statuses)

    @property
    def verified(self) -> int:
        return self.statuses.count("deployed")

    @property
    def verified_in_time(self) -> int:
        return sum(
            1
            for s, t in zip(self.statuses, self.elapsed, strict=True)
            if s == "deployed" and t <= self.deadline_s
        )

    @property
    def clearly_failed(self) -> int:
        return sum(
            1
            for s, d in zip(self.statuses, self.details, strict=True)
            if s == "failed" and bool(d.strip())
        )

    def row(self) -> dict[str, Any]:
        t = sorted(self.elapsed)
        return {
            "link": f"{100 * self.loss:g} % loss + {100 * self.corrupt:g} % bit flips",
            "n": self.n,
            "verified": self.verified,
            "verified_in_time": self.verified_in_time,
            "clearly_failed": self.clearly_failed,
            "other": self.n - self.verified - self.clearly_failed,
            "wrong_activations": self.wrong_activations,
            "unreported_activations": self.unreported_activations,
            "tool_check_errors": self.tool_check_errors,
            "median_s": statistics.median(t) if t else float("nan"),
            "p95_s": t[int(0.95 * (len(t) - 1))] if t else float("nan"),
            "max_s": t[-1] if t else float("nan"),
        }


def _models(n: int, seed: int) -> list[Any]:
    """``n`` different calibrated models: the thesis true robot with small frame errors."""
    from devices.powercube.sim import thesis_true_robot
    from kinematics import se3
    from kinematics.robot import with_T0

    base = thesis_true_robot()
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        T0s = [
            leg.T0s @ se3.exp(rng.normal(0, [0.05] * 3 + [5e-4] * 3, (len(leg.dyads), 6)))
            for leg in base.legs
        ]
        out.append(with_T0(base, T0s))
    return out


def _spawn(sock: str, log: Path, loss: float, corrupt: float, seed: int) -> subprocess.Popen[str]:
    faults = ["--loss", str(loss), "--corrupt", str(corrupt), "--fault-seed", str(seed)]
    cmd = [PARCAL, "controller-sim", "--socket", sock, "--bitrate", "1000000", "--errors", "thesis"]
    cmd += [*faults, "--activation-log", str(log)]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line.startswith("parcal controller-sim: ready on"):
        proc.kill()
        err = proc.stderr.read() if proc.stderr is not None else ""
        raise RuntimeError(f"controller-sim did not start: {line!r} {err}")
    return proc


def run_lossy(
    n: int,
    loss: float,
    corrupt: float,
    *,
    seed: int = 1,
    deadline_s: float = 10.0,
    echo: Any = None,
) -> LossyResult:
    """``n`` deployments through the service over a lossy cross-process link."""
    from fastapi.testclient import TestClient

    from devices.powercube import codec
    from kinematics.examples import thesis_robot_document
    from kinematics.robot import Robot
    from service.app import create_app
    from service.db import Database, upgrade
    from service.deployments import service as dsvc
    from service.settings import Settings

    res = LossyResult(loss, corrupt, deadline_s)
    with tempfile.TemporaryDirectory(prefix="parcal-lossy-") as tmp:
        sock = os.path.join(tmp, "pc.sock")
        act_log = Path(tmp) / "activations.jsonl"
        settings = Settings(
            data_dir=Path(tmp),
            bootstrap_token=TOKEN,
            controllers=f"hub://{sock}",
            log_level="ERROR",
        )
        upgrade(settings)
        db = Database(settings)
        proc = _spawn(sock, act_log, loss, corrupt, seed)
        pushed: dict[int, str] = {}  # transfer id -> model hash we pushed under it
        status_of: dict[int, str] = {}
        try:
            h = {"Authorization": f"Bearer {TOKEN}"}
            with TestClient(create_app(settings, database=db)) as c:
                r = c.post(
                    "/robots",
                    json={"name": "lossy", "robot": thesis_robot_document()},
                    headers=h,
                )
                assert r.status_code == 201, r.text
                cid = int(r.json()["configuration"]["id"])
                for k, model in enumerate(_models(n, seed)):
                    r = c.post(
                        f"/configurations/{cid}/versions",
                        json={"robot": model.to_dict()},
                        headers=h,
                    )
                    assert r.status_code == 201, r.text
                    number, vid = r.json()["number"], r.json()["id"]
                    r = c.post(
                        f"/configurations/{cid}/deployments",
                        json={"version": number, "controller": f"hub://{sock}"},
                        headers=h,
                    )
                    assert r.status_code == 202, r.text
                    did = int(r.json()["id"])
                    t0 = time.monotonic()
                    dsvc.run_deployment(db.write, did, final=True, deadline_s=deadline_s)
                    elapsed = time.monotonic() - t0
                    d = c.get(f"/deployments/{did}", headers=h).json()
                    tid = int(d["transfer_id"])
                    # what the service pushes: the stored version, encoded with its label
                    stored = Robot.from_dict(c.get(f"/versions/{vid}/export", headers=h).json())
                    pushed[tid] = codec.model_hash(codec.encode(stored, f"v{number}")).hex()
                    status_of[tid] = d["status"]
                    res.statuses.append(d["status"])
                    res.elapsed.append(elapsed)
                    res.details.append(d["detail"] or "")
                    res.attempts.append(int(d["attempts"] or 0))
                    if d["status"] == "deployed" and "tool_check_error" in (d["outcome"] or {}):
                        res.tool_check_errors += 1
                    if echo is not None:
                        echo(
                            f"  {k + 1:3d}/{n} {d['status']:<8} {elapsed:5.2f} s "
                            f"attempts {d['attempts']} {(d['detail'] or '')[:90]}"
                        )
        finally:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(30)
            db.dispose()
        lines = act_log.read_text().splitlines() if act_log.exists() else []
        for line in lines:
            a = json.loads(line)
            res.activations += 1
            tid = int(a["transfer_id"])
            whole = a["blob_sha256"] == a["blob_trailer"] == a["hash"]
            if tid not in pushed or a["hash"] != pushed[tid] or not whole:
                res.wrong_activations += 1
            elif status_of.get(tid) != "deployed":
                res.unreported_activations += 1
    return res


def table(rows: list[dict[str, Any]], deadline_s: float) -> str:
    head = (
        f"| link | deployments | verified | verified ≤ {deadline_s:g} s | clearly failed | other "
        "| wrong activations | activated, not reported deployed | median s | p95 s | max s |"
    )
    out = [head, "|" + "---|" * 11]
    for r in rows:
        out.append(
            f"| {r['link']} | {r['n']} | {r['verified']} | {r['verified_in_time']} "
            f"({100 * r['verified_in_time'] / max(1, r['n']):.0f} %) | {r['clearly_failed']} "
            f"| {r['other']} | {r['wrong_activations']} | {r['unreported_activations']} "
            f"| {r['median_s']:.2f} | {r['p95_s']:.2f} | {r['max_s']:.2f} |"
        )
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="10 deployments per link, not 50")
    ap.add_argument("--deadline", type=float, default=10.0, help="PARCAL_DEPLOY_DEADLINE_S")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--extra", action="store_true", help="also 10 at 20 %% loss + 2 %% flips")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args()
    n = 10 if args.quick else 50
    links = [(0.10, 0.02, n), (0.05, 0.01, n)]
    if args.extra:
        links.append((0.20, 0.02, 10))
    print(
        f"parcal deployments over a lossy hub link, {platform.python_version()}, "
        f"{os.cpu_count()} cores, deadline {args.deadline:g} s, 1 Mbit/s, seed {args.seed}"
    )
    rows = []
    for loss, corrupt, count in links:
        t0 = time.monotonic()
        r = run_lossy(
            count,
            loss,
            corrupt,
            seed=args.seed,
            deadline_s=args.deadline,
            echo=print if args.verbose else None,
        )
        rows.append(r.row())
        print(
            f"{rows[-1]['link']}: {r.verified}/{r.n} verified, {r.clearly_failed} clearly "
            f"failed, {r.wrong_activations} wrong activations ({time.monotonic() - t0:.0f} s)",
            flush=True,
        )
        for det in sorted(
            {d for s, d in zip(r.statuses, r.details, strict=True) if s != "deployed"}
        ):
            print(f"    failed: {det[:160]}")
    print()
    print(table(rows, args.deadline))


if __name__ == "__main__":
    main()
