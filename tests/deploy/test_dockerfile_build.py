"""The Dockerfile's build stage, replayed on this machine (there is no Docker engine).

Its COPY instructions copy from the repository (less what .dockerignore drops) into a
temporary build root, and its RUN commands run there with the stage's ENV, the image
paths (/opt/uv, /opt/parcal, /src, /tmp/dist) mapped into that root and the image's
Python replaced by this one's base interpreter. The result must be a virtualenv with
exactly the locked runtime packages and parcal as a regular (not editable) install that
works from any directory: ``parcal db upgrade`` finds its migrations. This needs the
package index; the test skips when it cannot be reached (unless
PARCAL_REQUIRE_SERVICES=1).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.deploy.composelib import dockerignore_patterns, dockerignored, parse_dockerfile

ROOT = Path(__file__).resolve().parents[2]
BASE_PYTHON = Path(getattr(sys, "_base_executable", sys.executable)).resolve()
NETWORK_ERRORS = (
    "Failed to fetch",
    "dns error",
    "Could not connect",
    "ConnectError",
    "Temporary failure in name resolution",
    "Network is unreachable",
)

pytestmark = [pytest.mark.slow, pytest.mark.extended]


def _copy(src: Path, dest: Path, patterns: list[str]) -> None:
    if src.is_file():
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dest)
        return
    for f in src.rglob("*"):
        rel = f.relative_to(ROOT).as_posix()
        if f.is_file() and not dockerignored(patterns, rel):
            target = dest / f.relative_to(src)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(f, target)


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _locked_names(requirements: str) -> set[str]:
    """Package names of ``uv export`` output whose markers hold here."""
    from packaging.markers import Marker

    out: set[str] = set()
    for line in requirements.splitlines():
        if not line or line[0] in "# ":
            continue
        req, _, marker = line.partition(";")
        if marker.strip() and not Marker(marker.strip()).evaluate():
            continue
        out.add(_norm(re.split(r"[=<>\[ ]", req.strip(), maxsplit=1)[0]))
    return out


def test_build_stage_makes_a_working_virtualenv_from_the_locks(tmp_path: Path) -> None:
    stage = next(s for s in parse_dockerfile((ROOT / "Dockerfile").read_text()) if s.name)
    root = tmp_path / "root"
    paths = {
        "/opt/uv": root / "opt/uv",
        "/opt/parcal": root / "opt/parcal",
        "/tmp/dist": root / "tmp/dist",
        "/src": root / "src",
        "/usr/local/bin/python3": BASE_PYTHON,
    }
    rx = re.compile(r"(?<![\w.-])(" + "|".join(map(re.escape, paths)) + r")(?=/|$|\s)")

    def m(text: str) -> str:
        return rx.sub(lambda g: str(paths[g.group(1)]), text)

    shim = tmp_path / "bin"
    shim.mkdir()
    (shim / "python").symlink_to(BASE_PYTHON)  # the image's `python`
    env = {k: v for k, v in os.environ.items() if not k.startswith(("UV_", "VIRTUAL_ENV"))}
    env.update({k: m(v) for k, v in stage.env.items()})
    env["PATH"] = f"{shim}:{env.get('PATH', '')}"
    env["UV_NO_CACHE"] = "0"  # reuse this machine's uv cache (the image build has none)
    # byte-compiling site-packages is most of the run's CPU and not what is checked here
    env["UV_COMPILE_BYTECODE"] = "0"
    patterns = dockerignore_patterns((ROOT / ".dockerignore").read_text())
    workdir = Path(m(stage.workdir))
    workdir.mkdir(parents=True, exist_ok=True)
    for op, arg in stage.instructions:
        if op == "WORKDIR":
            workdir = Path(m(arg.strip()))
            workdir.mkdir(parents=True, exist_ok=True)
        elif op == "COPY":
            *srcs, dest = arg.split()
            for src in srcs:
                target = workdir / dest if not dest.startswith("/") else Path(m(dest))
                if dest.endswith("/") or len(srcs) > 1:
                    target = target / Path(src).name
                _copy(ROOT / src, target, patterns)
        elif op == "RUN":
            proc = subprocess.run(
                ["/bin/sh", "-c", m(arg)],
                cwd=workdir,
                env=env,
                capture_output=True,
                text=True,
                timeout=900,
            )
            out = proc.stdout + proc.stderr
            if proc.returncode != 0 and any(e in out for e in NETWORK_ERRORS):
                if os.environ.get("PARCAL_REQUIRE_SERVICES") == "1":
                    pytest.fail(f"the package index is unreachable: {out[-2000:]}")
                pytest.skip("the package index is unreachable")
            assert proc.returncode == 0, f"RUN {arg}\n{out[-4000:]}"
    venv = paths["/opt/parcal"]
    py = venv / "bin" / "python"
    site = next((venv / "lib").glob("python3*/site-packages"))
    installed = {_norm(p.name.split("-")[0]) for p in site.glob("*.dist-info")}
    # exactly the locked runtime packages (no dev extra, no build backend, no uv) + parcal
    export = ["export", "--locked", "--no-dev", "--no-emit-project", "--no-hashes"]
    exported = subprocess.run(
        [str(paths["/opt/uv"] / "bin" / "uv"), *export, "--format", "requirements-txt"],
        cwd=paths["/src"],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert exported.returncode == 0, exported.stderr
    assert installed == _locked_names(exported.stdout) | {"parcal"}
    assert not list(site.glob("__editable__*")), "parcal is installed editable"
    assert (site / "migrations" / "versions").is_dir()
    assert (site / "kinematics" / "data" / "thesis_robot.json").is_file()
    # it works from anywhere, on its own files only
    run_env = {"PATH": f"{venv / 'bin'}:/usr/bin:/bin", "PARCAL_DATA_DIR": str(tmp_path / "d")}
    up = subprocess.run(
        [str(venv / "bin" / "parcal"), "db", "upgrade"],
        cwd=tmp_path,
        env=run_env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert up.returncode == 0 and "database at revision" in up.stdout, up.stdout + up.stderr
    where = subprocess.run(
        [str(py), "-c", "import service, kinematics; print(service.__file__)"],
        cwd=tmp_path,
        env=run_env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert where.stdout.strip().startswith(str(site)), where.stdout + where.stderr
