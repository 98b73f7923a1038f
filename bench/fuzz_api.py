"""A bounded schemathesis run against the API (``make fuzz`` runs ``python -m bench.fuzz_api``).

Starts ``parcal serve --no-worker`` on a fresh SQLite data directory with an admin
bootstrap token, seeds one robot (configuration, session, version) so that some
generated ids exist, and warms the compute pool (one process more than schemathesis's
workers, so that FK/IK/workspace do not answer 503 "busy" to our own load). Then it
runs schemathesis 4's CLI (``st run``) on the served ``/openapi.json`` with the checks
not_a_server_error, response_schema_conformance (every response against the
``response_model`` of its route), status_code_conformance and
content_type_conformance, at most ``--max-examples`` cases per operation (phases
examples, coverage and fuzzing; the whole run is cut at ``--timeout`` seconds). It
prints the operations, cases, failures and the violations of each check from
schemathesis's JSON report and exits non-zero on any failure, error or timeout.

``DELETE /tokens/{token_id}`` is left out: it would revoke the run's own token.

Run: ``.venv/bin/python -m bench.fuzz_api [--max-examples 6] [--seed 1] [--workers 1]``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

from bench.common import free_port, start_serve
from clients.api.demo import stop_process

TOKEN = "pcl_fuzz-bootstrap-admin-token-0123456789abcdef"
CHECKS = (
    "not_a_server_error",
    "response_schema_conformance",
    "status_code_conformance",
    "content_type_conformance",
)
EXCLUDED = ("DELETE /tokens/{token_id}",)
#: The check behind each failure code of schemathesis 4's report (``failures[].code``).
CHECK_OF_CODE = {
    "ST101": "not_a_server_error",  # 5xx
    "ST102": "not_a_server_error",  # 5xx with a malformed content type
    "ST103": "status_code_conformance",  # a status the operation does not declare
    "ST104": "content_type_conformance",  # no Content-Type
    "ST105": "content_type_conformance",  # a media type the operation does not declare
    "ST106": "content_type_conformance",  # a malformed media type
    "ST108": "response_schema_conformance",  # a body that breaks the response schema
    "ST109": "response_schema_conformance",  # a JSON response that is not JSON
    "ST110": "response_schema_conformance",  # a body that cannot be deserialised
    "ST111": "response_schema_conformance",  # a body that matches no member of a oneOf
}


def start_server(data_dir: Path, port: int, workers: int) -> subprocess.Popen[bytes]:
    env = dict(os.environ)
    env.update(
        PARCAL_DATA_DIR=str(data_dir),
        PARCAL_BOOTSTRAP_TOKEN=TOKEN,
        PARCAL_LOG_LEVEL="ERROR",
    )
    env.pop("PARCAL_DATABASE_URL", None)
    # one compute process more than concurrent requests: a 503 "busy" is not what we test
    env["PARCAL_COMPUTE_WORKERS"] = str(workers + 1)
    log = open(data_dir / "server.log", "wb")  # noqa: SIM115 (kept open for the child)
    return start_serve(
        port, env, log=log, what=f"server did not start; see {data_dir / 'server.log'}"
    )


def seed(base: str) -> None:
    """One robot with a configuration, a session and a version (ids 1 exist)."""
    from kinematics.examples import thesis_robot_document

    h = {"Authorization": f"Bearer {TOKEN}"}
    doc = thesis_robot_document()
    r = httpx.post(f"{base}/robots", json={"name": "fuzz", "robot": doc}, headers=h)
    r.raise_for_status()
    cid = r.json()["configuration"]["id"]
    jv = [[[0.1, 0.2, -0.3], [0.0, 0.1, 0.2], [-0.1, 0.3, 0.1]]] * 3
    session = {
        "format": "parcal.session/1",
        "kind": "self-calibration",
        "robot": doc["name"],
        "units": {"length": "mm", "angle": "rad"},
        "joint_values": jv,
    }
    httpx.post(f"{base}/configurations/{cid}/sessions", json=session, headers=h)
    httpx.post(f"{base}/configurations/{cid}/versions", json={"robot": doc}, headers=h)
    # start the compute processes (their first import takes seconds on a loaded machine)
    fk = {"joint_values": [[[0.0, 0.0, 0.5], [0.0, 0.0, 0.5], [0.0, 0.0, 0.5]]]}
    httpx.post(f"{base}/configurations/{cid}/fk", json=fk, headers=h, timeout=120)


def summarize(report: dict[str, Any]) -> dict[str, Any]:
    """Operations, cases and failures (per kind, with the operations) from the JSON report."""
    ops = report.get("operations", {})
    cases = report.get("test_cases", {})
    return {
        "operations": {k: ops.get(k) for k in ("total", "selected", "tested", "errored")},
        "cases": {k: cases.get(k) for k in ("generated", "with_failures", "unique_failures")},
        "failures": [
            {
                "code": f.get("code"),
                "title": f.get("title"),
                "count": f.get("count"),
                "operations": f.get("operations", []),
            }
            for f in report.get("failures", [])
        ],
        "violations": violations(report),
        "errors": report.get("errors", []),
        "running_time_s": round(float(report.get("running_time", 0.0)), 1),
    }


def violations(report: dict[str, Any]) -> dict[str, int]:
    """Failures per check of :data:`CHECKS` (0 for a check without any; others by code)."""
    out = dict.fromkeys(CHECKS, 0)
    for f in report.get("failures", []):
        check = CHECK_OF_CODE.get(str(f.get("code")), str(f.get("code")))
        out[check] = out.get(check, 0) + int(f.get("count") or 0)
    return out


def run(args: argparse.Namespace) -> int:
    st = shutil.which("st", path=str(Path(sys.executable).parent)) or shutil.which("st")
    if st is None:
        print("fuzz_api: schemathesis is not installed (uv sync --extra dev)", file=sys.stderr)
        return 2
    data_dir = Path(tempfile.mkdtemp(prefix="parcal-fuzz-"))
    port = free_port()
    proc = start_server(data_dir, port, args.workers)
    report_path = data_dir / "report.json"
    try:
        base = f"http://127.0.0.1:{port}"
        seed(base)
        cmd = [
            st,
            "run",
            f"{base}/openapi.json",
            "--header",
            f"Authorization: Bearer {TOKEN}",
            "--checks",
            ",".join(CHECKS),
            "--max-examples",
            str(args.max_examples),
            "--seed",
            str(args.seed),
            "--workers",
            str(args.workers),
            "--phases",
            "examples,coverage,fuzzing",
            "--request-timeout",
            "30",
            "--suppress-health-check",
            "all",
            "--continue-on-failure",
            "--report",
            "json",
            "--report-json-path",
            str(report_path),
            "--output-truncate",
            "true",
        ]
        spec = httpx.get(f"{base}/openapi.json").json()
        for label in EXCLUDED:
            method, path = label.split(" ", 1)
            cmd += ["--exclude-operation-id", spec["paths"][path][method.lower()]["operationId"]]
        if args.include_path_regex:
            cmd += ["--include-path-regex", args.include_path_regex]
        log_path = data_dir / "schemathesis.log"
        t0 = time.monotonic()
        try:
            with open(log_path, "w") as log:
                done = subprocess.run(
                    cmd,
                    cwd=data_dir,
                    timeout=args.timeout,
                    stdout=None if args.verbose else log,
                    stderr=subprocess.STDOUT,
                    text=True,
                )
        except subprocess.TimeoutExpired:
            print(f"fuzz_api: schemathesis did not finish in {args.timeout} s", file=sys.stderr)
            return 3
        elapsed = time.monotonic() - t0
        if not args.verbose and done.returncode != 0:
            print(log_path.read_text()[-args.tail :])
        if not report_path.exists():
            print("fuzz_api: schemathesis wrote no report", file=sys.stderr)
            return 1
        figures = summarize(json.loads(report_path.read_text()))
        print(json.dumps({"elapsed_s": round(elapsed, 1), **figures}, indent=2))
        failed = done.returncode != 0 or figures["failures"] or figures["errors"]
        ops, cases = figures["operations"], figures["cases"]
        print(
            f"fuzz_api: {ops['tested']} operations, {cases['generated']} cases, "
            f"{cases['unique_failures']} unique failures in {cases['with_failures']} cases, "
            f"{len(figures['errors'])} errors, {elapsed:.0f} s"
        )
        for check, n in figures["violations"].items():
            print(f"fuzz_api: {check}: {n} violations")
        return 1 if failed else 0
    finally:
        stop_process(proc)
        if not args.keep:
            shutil.rmtree(data_dir, ignore_errors=True)
        else:
            print(f"fuzz_api: kept {data_dir}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-examples", type=int, default=6, help="cases per operation and phase")
    ap.add_argument("--seed", type=int, default=1)
    # one worker: with two, hypothesis's ast.parse in two threads trips CPython 3.11's
    # "AST constructor recursion depth mismatch" (SystemError) - an error of the fuzzer
    ap.add_argument("--workers", type=int, default=1)
    # ~3 min on 2 idle cores; the bound leaves room for a loaded host
    ap.add_argument("--timeout", type=float, default=600.0, help="cut the run after this, s")
    ap.add_argument("--tail", type=int, default=6000, help="characters of output on failure")
    ap.add_argument("--include-path-regex", default=None, help="only these operations")
    ap.add_argument("--keep", action="store_true", help="keep the data directory (report, logs)")
    ap.add_argument("--verbose", action="store_true", help="stream schemathesis's output")
    args = ap.parse_args()
    sys.exit(run(args))


if __name__ == "__main__":
    main()
