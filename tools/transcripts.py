"""Regenerate the command transcripts in the docs from real runs of ``parcal``.

A transcript is a fenced block between two markers in a docs page::

    <!-- transcript: offline (tools/transcripts.py) -->
    ```console
    $ parcal calibrate robot.json sim/session.json --method nonlinear ...
    ...
    ```
    <!-- /transcript -->

Each transcript (``TRANSCRIPTS``) runs its commands for real, each in a fresh
temporary directory (the robot file copied in as ``robot.json``; a server
started with ``parcal serve`` on a free port for the remote one, shown as port
8000), and writes what they printed, stderr before stdout (the progress bars
come before a command's last line), with ``[exit N]`` after a command that did
not succeed.

Usage::

    python tools/transcripts.py                # rewrite every transcript in docs/
    python tools/transcripts.py offline demo   # only these
    python tools/transcripts.py --check        # exit 1 if the docs differ (diff on stdout)

The comparison (``--check``, tests/clients/test_cli_transcripts.py) is made up
to what changes from run to run: times, hashes, tokens, temporary paths, ports
and round-off-level numbers (:func:`normalise`).
"""

from __future__ import annotations

import argparse
import difflib
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from clients.api.demo import stop_process

ROOT = Path(__file__).resolve().parents[1]
PARCAL = Path(sys.executable).with_name("parcal")
ROBOT = ROOT / "kinematics" / "data" / "thesis_robot.json"
TOKEN = "pcl_transcript-admin-token-0123456789abcdef"
#: The port shown in the remote transcript in place of the free port it used.
SHOWN_PORT = 8000


@dataclass
class Step:
    """One command of a transcript: ``args`` after ``parcal``; ``stderr``: show it too."""

    args: list[str]
    stderr: bool = True
    shown: str = ""  # the command line as shown, if not ``parcal ARGS``

    def line(self) -> str:
        return self.shown or "parcal " + " ".join(self.args)


@dataclass
class Session:
    """Where a transcript runs: its folder, environment and what it has printed so far."""

    cwd: Path
    env: dict[str, str]
    out: list[str] = field(default_factory=list)
    port: int | None = None

    def run(self, step: Step, timeout: float = 1800.0) -> None:
        """Run ``step``, appending the command and what it printed to the transcript."""
        proc = subprocess.run(
            [str(PARCAL), *step.args],
            cwd=self.cwd,
            env=self.env,
            capture_output=True,
            text=True,
            timeout=timeout,
        )
        self.out.append(f"$ {step.line()}")
        shown = (proc.stderr if step.stderr else "") + proc.stdout
        self.out.extend(line.rstrip() for line in shown.rstrip("\n").splitlines())
        if proc.returncode != 0:
            self.out.append(f"[exit {proc.returncode}]")
        self.out.append("")

    def sh(self, command: str) -> None:
        """Run ``parcal COMMAND`` (words split at spaces)."""
        self.run(Step(command.split(" ")))

    def text(self) -> str:
        """The transcript so far (the folder shown as ``$PWD``, the port as 8000)."""
        body = "\n".join(self.out).rstrip("\n") + "\n"
        body = body.replace(str(self.cwd), "$PWD")
        if self.port is not None:
            body = re.sub(rf"(?<![\w.]){self.port}(?![\w.])", str(SHOWN_PORT), body)
        return body


@contextmanager
def session(extra_env: dict[str, str] | None = None) -> Iterator[Session]:
    """A fresh folder with ``robot.json`` and a plain environment (no colours, 100 columns)."""
    with tempfile.TemporaryDirectory(prefix="parcal-transcript-") as tmp:
        cwd = Path(tmp)
        shutil.copy(ROBOT, cwd / "robot.json")
        env = {k: v for k, v in os.environ.items() if not k.startswith("PARCAL_")}
        env.update({"COLUMNS": "100", "NO_COLOR": "1", "TERM": "dumb", **(extra_env or {})})
        yield Session(cwd, env)


# -------------------------------------------------------------- transcripts
def offline() -> str:
    """Offline calibration: simulate, calibrate (the before/after table), identifiability,
    and the errors of a session with too few poses and of a broken file."""
    with session() as s:
        for args in (
            "simulate robot.json --out sim --poses 30 --validation-poses 10",
            "calibrate robot.json sim/session.json --method nonlinear "
            "--validate sim/validation.json --out result.json",
            "identifiability robot.json sim/session.json",
            "simulate robot.json --out two --poses 2",
            "calibrate robot.json two/session.json --method nonlinear --out r.json",
        ):
            s.sh(args)
        (s.cwd / "broken.json").write_text('{"format": "parcal.robot/1",\n "name": "cell-3')
        s.run(Step(["robot", "validate", "broken.json"]))
        (s.cwd / "bare.json").write_text('{"format": "parcal.robot/1"}\n')
        s.run(Step(["robot", "validate", "bare.json"]))
        return s.text()


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _wait_for(proc: subprocess.Popen[str], needle: str, seconds: float) -> list[str]:
    """The lines ``proc`` printed up to the one containing ``needle``."""
    assert proc.stdout is not None
    lines: list[str] = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line and proc.poll() is not None:
            raise RuntimeError("parcal serve exited:\n" + "".join(lines))
        lines.append(line)
        if needle in line:
            return lines
    raise RuntimeError(f"parcal serve: no {needle!r} after {seconds} s")


@contextmanager
def served(s: Session) -> Iterator[list[str]]:
    """``parcal serve --with-controller-sim`` in ``s``'s folder on a free port (its first
    lines are yielded); stopped with SIGTERM at the end."""
    s.port = _free_port()
    cmd = [str(PARCAL), "serve", "--port", str(s.port), "--with-controller-sim"]
    proc = subprocess.Popen(
        cmd, cwd=s.cwd, env=s.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    try:
        yield _wait_for(proc, "API on", 300.0)
    finally:
        stop_process(proc, 30.0)


def remote() -> str:
    """A server session: serve, health, create a robot, upload sessions, a job followed to
    its end, a deployment, and the refusals of a second server and of bad requests."""
    with session() as s:
        s.sh("simulate robot.json --out sim --poses 30 --validation-poses 10")
        s.sh("simulate robot.json --out two --poses 2")
        (s.cwd / "poses.csv").write_text("q1_1,q1_2,q1_3\n0.1,0.2,0.3\n")
        with served(s) as first:
            # the simulator child's own ready line races with its parent's: left out
            lines = [ln.rstrip() for ln in first if not ln.startswith("parcal controller-sim")]
            s.out += ["$ parcal serve --with-controller-sim &", *lines]
            token = (s.cwd / "parcal-data" / "admin-token").read_text().strip()
            s.env.update({"PARCAL_URL": f"http://127.0.0.1:{s.port}", "PARCAL_TOKEN": token})
            s.out += ["$ export PARCAL_TOKEN=$(cat parcal-data/admin-token)", ""]
            for args in _remote_steps():
                s.sh(args)
            s.run(Step(["serve", "--port", str(s.port)], shown="parcal serve"))
        return s.text()


def _remote_steps() -> list[str]:
    return [
        "health",
        "robots create cell-3 --robot robot.json",
        "sessions upload 1 sim/session.json --device AT960",
        "sessions upload 1 sim/validation.json --device AT960",
        "jobs submit 1 -s 1 --validate 2 --method nonlinear --wait",
        "deploy push 1 --wait",
        "sessions upload 1 two/session.json",
        "jobs submit 1 -s 3 --method nonlinear",
        "sessions upload 1 poses.csv",
    ]


def demo() -> str:
    """``parcal demo`` (its stdout: the log lines of the in-process server go to stderr)."""
    env = {"PARCAL_DEPLOY_DEADLINE_S": "120", "PARCAL_COLLECT_DEADLINE_S": "600"}
    with session(env) as s:
        s.run(Step(["demo"], stderr=False))
        return s.text()


#: name -> (docs page, generator)
TRANSCRIPTS: dict[str, tuple[str, Callable[[], str]]] = {
    "offline": ("docs/cli.md", offline),
    "remote": ("docs/cli.md", remote),
    "demo": ("docs/workflow.md", demo),
}


# --------------------------------------------------------------- the docs
def _block(name: str) -> re.Pattern[str]:
    return re.compile(
        rf"(<!-- transcript: {re.escape(name)} \(tools/transcripts\.py\) -->\n```console\n)"
        r"(.*?)(```\n<!-- /transcript -->)",
        re.S,
    )


def in_docs(name: str) -> str:
    """The transcript ``name`` as the docs have it now."""
    page, _ = TRANSCRIPTS[name]
    m = _block(name).search((ROOT / page).read_text())
    if m is None:
        raise KeyError(f"{page}: no transcript block {name!r}")
    return m.group(2)


def write(name: str, text: str) -> None:
    """Put ``text`` into the docs as transcript ``name``."""
    page, _ = TRANSCRIPTS[name]
    path = ROOT / page
    doc = path.read_text()
    if _block(name).search(doc) is None:
        raise KeyError(f"{page}: no transcript block {name!r}")
    path.write_text(_block(name).sub(lambda m: m.group(1) + text + m.group(3), doc))


_NORMAL = (
    (r"pcl_[\w-]+", "<token>"),
    (r"\bdemo-cell-\d+", "demo-cell-<n>"),
    (r"\b[0-9a-f]{12,64}\b", "<hash>"),
    (r"/tmp/[\w./-]+", "<tmp>"),
    (r"127\.0\.0\.1:\d+", "127.0.0.1:<port>"),
    (r"\d{4}-\d\d-\d\dT[\d:.]+(Z|[+-]\d\d:\d\d)?", "<time>"),
    (r"\b\d+:\d\d:\d\d\b", "<elapsed>"),
    # round-off: its digits differ from run to run, and so does the padding of a
    # right-aligned table cell holding it
    (r" *-?\d+(\.\d+)?e-(0[7-9]|[1-9]\d)\b", " <round-off>"),
    # a full bar: how many iterations a noise-free calibration takes to reach round-off
    (r"\b(\d+)/\1\b", "<n>/<n>"),
    (r"\b\d+(\.\d+)?(e[-+]?\d+)? (s|ms)\b", r"<t> \3"),
)


def normalise(text: str) -> str:
    """``text`` without what changes from run to run: tokens, hashes, temporary paths,
    ports, clock times, elapsed and measured times, numbers at round-off level (and how
    many iterations it took to reach it)."""
    for pattern, repl in _NORMAL:
        text = re.sub(pattern, repl, text)
    return text


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("names", nargs="*", help=f"of {', '.join(TRANSCRIPTS)} (default: all)")
    ap.add_argument("--check", action="store_true", help="compare with the docs, write nothing")
    args = ap.parse_args(argv)
    unknown = [n for n in args.names if n not in TRANSCRIPTS]
    if unknown:
        ap.error(f"unknown transcript {', '.join(unknown)}; known: {', '.join(TRANSCRIPTS)}")
    bad = 0
    for name in args.names or list(TRANSCRIPTS):
        text = TRANSCRIPTS[name][1]()
        if not args.check:
            write(name, text)
            print(f"{TRANSCRIPTS[name][0]}: transcript {name} rewritten")
            continue
        old, new = normalise(in_docs(name)), normalise(text)
        if old != new:
            bad = 1
            sys.stdout.writelines(
                difflib.unified_diff(
                    old.splitlines(True), new.splitlines(True), f"{name} (docs)", f"{name} (run)"
                )
            )
    return bad


if __name__ == "__main__":
    sys.exit(main())
