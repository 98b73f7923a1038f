"""The Dockerfile and .dockerignore, read as text (there is no Docker engine here).

- The mount points of the compose volumes exist in the image, owned by the image's user,
  and are made before ``USER``: Docker copies the ownership of an image directory into a
  fresh named volume mounted on it, so the non-root processes can write their volumes
  (the controller simulator creates its socket in /run/parcal).
- Everything is installed from a lock file with hashes: uv from tools/uv.lock, the
  runtime dependencies by ``uv sync --locked``, the build backend from tools/build.lock.
- .dockerignore keeps local state (virtualenvs, data directories, VCS, caches) out of
  the build context but everything the Dockerfile copies in.
"""

from __future__ import annotations

import re
import shlex
import tomllib
from pathlib import Path

import pytest
import yaml

from tests.deploy.composelib import (
    dockerignore_patterns,
    dockerignored,
    parse_dockerfile,
)

ROOT = Path(__file__).resolve().parents[2]
DOCKERFILE = ROOT / "Dockerfile"


def _volume_mounts() -> set[str]:
    """Container paths of the named volumes that parcal services mount."""
    doc = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    out: set[str] = set()
    for svc in doc["services"].values():
        if "build" not in svc:
            continue
        for vol in svc.get("volumes", []):
            source, target = str(vol).split(":")[:2]
            if not source.startswith((".", "/")):
                out.add(target)
    return out


def test_the_image_runs_as_a_non_root_user() -> None:
    st = parse_dockerfile(DOCKERFILE.read_text())[-1]
    assert st.user_seen and st.user not in ("root", "0", "")


@pytest.mark.parametrize("path", ["/data", "/run/parcal"])
def test_volume_mount_points_are_made_for_the_user_before_USER(path: str) -> None:
    st = parse_dockerfile(DOCKERFILE.read_text())[-1]
    assert path in st.dirs, f"the Dockerfile does not create {path}"
    made = st.dirs[path]
    assert made.owner == st.user, f"{path} is owned by {made.owner}, the processes run as {st.user}"
    assert made.before_user, f"{path} is made after USER {st.user} (as that user: it cannot)"


def test_every_volume_of_the_compose_file_has_its_mount_point_in_the_image() -> None:
    st = parse_dockerfile(DOCKERFILE.read_text())[-1]
    mounts = _volume_mounts()
    assert "/run/parcal" in mounts
    for target in mounts:
        assert target in st.dirs and st.dirs[target].owner == st.user, target


def test_the_checker_sees_the_old_dockerfile_fail() -> None:
    """The Dockerfile before issue 11: /data only, /run/parcal never made."""
    old = (
        "FROM python:3.11-slim\n"
        "RUN pip install --no-cache-dir .\n"
        "RUN useradd --create-home parcal && mkdir -p /data && chown parcal /data\n"
        "USER parcal\n"
    )
    st = parse_dockerfile(old)[-1]
    assert st.dirs["/data"].owner == "parcal" and st.dirs["/data"].before_user
    assert "/run/parcal" not in st.dirs


def _runs() -> list[str]:
    out: list[str] = []
    for stage in parse_dockerfile(DOCKERFILE.read_text()):
        out += [arg for op, arg in stage.instructions if op == "RUN"]
    return out


def test_installs_come_from_lock_files_with_hashes() -> None:
    runs = " && ".join(_runs())
    steps = [shlex.split(s) for s in re.split(r"&&|;", runs) if s.strip()]
    pip = [s for s in steps if "pip" in Path(s[0]).name and "install" in s]
    assert pip, "uv is installed with pip from tools/uv.lock"
    for s in pip:
        assert "--require-hashes" in s and "tools/uv.lock" in s, shlex.join(s)
    syncs = [s for s in steps if s[0].endswith("/uv") and "sync" in s]
    assert syncs and all("--locked" in s and "--no-dev" in s for s in syncs)
    builds = [s for s in steps if s[0].endswith("/uv") and "build" in s]
    assert builds and all("--require-hashes" in s and "tools/build.lock" in s for s in builds)
    uv_pip = [s for s in steps if s[0].endswith("/uv") and s[1:2] == ["pip"]]
    for s in uv_pip:  # only parcal's own wheel, without its dependencies (those are locked)
        assert "--no-deps" in s and any(a.startswith("/tmp/dist/parcal-") for a in s)
    for text in ("curl", "wget", "get.astral", "pip install --upgrade"):
        assert text not in runs, text
    assert "uv.lock" in DOCKERFILE.read_text() and "COPY pyproject.toml uv.lock" in (
        DOCKERFILE.read_text()
    )


def test_build_lock_pins_the_build_backend_with_hashes() -> None:
    """tools/build.lock covers pyproject's [build-system] requires, each with a hash."""
    requires = tomllib.loads((ROOT / "pyproject.toml").read_text())["build-system"]["requires"]
    text = (ROOT / "tools" / "build.lock").read_text()
    pinned = dict(re.findall(r"^([A-Za-z0-9_.-]+)==(\S+)", text, re.M))
    for req in requires:
        name = re.split(r"[<>=!~ \[;]", req, maxsplit=1)[0].lower()
        assert name in {k.lower() for k in pinned}, f"{name} is not pinned in tools/build.lock"
    blocks = re.split(r"\n(?=[A-Za-z0-9_.-]+==)", text.split("\n", 2)[2])
    for block in blocks:
        assert "--hash=sha256:" in block, block


def test_dockerignore_keeps_local_state_out_and_the_sources_in() -> None:
    patterns = dockerignore_patterns((ROOT / ".dockerignore").read_text())
    for path in (
        ".venv/bin/python",
        ".tools/bin/uv",
        ".git/HEAD",
        "parcal-data/admin-token",
        "parcal-data/parcal.db",
        "service/__pycache__/app.cpython-311.pyc",
        ".mypy_cache/3.11/x.json",
        ".pytest_cache/v/x",
        ".ruff_cache/x",
        ".hypothesis/examples/x",
        "parcal.egg-info/PKG-INFO",
        ".env",
    ):
        assert dockerignored(patterns, path), path
    copied: list[str] = []
    for stage in parse_dockerfile(DOCKERFILE.read_text()):
        for op, arg in stage.instructions:
            if op == "COPY" and "--from=" not in arg:
                copied += shlex.split(arg)[:-1]
    assert "uv.lock" in copied and "tools/uv.lock" in copied
    for src in copied:
        assert (ROOT / src).exists(), f"COPY {src}: no such file"
        files = [ROOT / src] if (ROOT / src).is_file() else list((ROOT / src).rglob("*"))
        for f in files:
            rel = f.relative_to(ROOT).as_posix()
            if "__pycache__" in rel or not f.is_file():
                continue
            assert not dockerignored(patterns, rel), f"{rel} is copied but .dockerignore drops it"
    # the robots' data files (kinematics/data) are not mistaken for a data directory
    assert not dockerignored(patterns, "kinematics/data/thesis_robot.json")
