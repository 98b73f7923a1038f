"""docker-compose.yml: valid against the compose specification, and wired as documented.

There is no Docker engine here, so the file is checked against the compose JSON Schema
that check-jsonschema ships (offline: the schema is inside the package, pinned by
uv.lock), its interpolation by :mod:`tests.deploy.composelib` (and by ``docker compose
config`` where the compose CLI plugin is installed), and its wiring (services, builds,
healthchecks, environment, secrets) against what the parcal commands expect.
test_compose_processes.py runs every parcal service's command as a real process.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from tests.deploy.composelib import InterpolationError, interpolate

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "docker-compose.yml"
CHECK = Path(sys.executable).with_name("check-jsonschema")
SECRETS = {"PARCAL_BOOTSTRAP_TOKEN", "PARCAL_POSTGRES_PASSWORD"}
ENV = {"PARCAL_BOOTSTRAP_TOKEN": "pcl_test-token", "PARCAL_POSTGRES_PASSWORD": "pw0123"}


def load() -> dict[str, Any]:
    doc: dict[str, Any] = yaml.safe_load(COMPOSE.read_text())
    return doc


def parcal_services() -> dict[str, Any]:
    return {k: v for k, v in load()["services"].items() if v.get("command", [""])[0] == "parcal"}


def _offline_env() -> dict[str, str]:
    """The environment with every proxy on a closed port: a download would fail."""
    env = dict(os.environ)
    for k in ("HTTP_PROXY", "HTTPS_PROXY", "http_proxy", "https_proxy", "ALL_PROXY"):
        env[k] = "http://127.0.0.1:9"
    env.pop("NO_PROXY", None)
    env.pop("no_proxy", None)
    return env


def _check(path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(CHECK), "--builtin-schema", "vendor.compose-spec", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
        env=_offline_env(),
    )


def test_valid_against_compose_spec() -> None:
    proc = _check(COMPOSE)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_an_invalid_file_is_rejected(tmp_path: Path) -> None:
    # The validator must be able to fail: a service with a misspelt key is refused.
    bad = tmp_path / "compose.yml"
    bad.write_text("services:\n  api:\n    imagee: parcal\n")
    assert _check(bad).returncode != 0


def test_services_and_healthchecks() -> None:
    services = load()["services"]
    assert set(services) >= {"api", "worker", "beat", "redis", "postgres", "controller-sim"}
    for name in ("api", "worker", "redis", "postgres", "controller-sim"):
        assert "healthcheck" in services[name], name
    env = services["api"]["environment"]
    assert env["PARCAL_DATABASE_URL"].startswith("postgresql+psycopg://")
    assert env["PARCAL_BROKER_URL"].startswith("redis://redis:6379")
    assert services["worker"]["environment"]["PARCAL_BROKER_URL"] == env["PARCAL_BROKER_URL"]
    conditions = {
        name: {dep: c["condition"] for dep, c in svc.get("depends_on", {}).items()}
        for name, svc in services.items()
    }
    assert conditions["api"] == {"postgres": "service_healthy", "redis": "service_healthy"}
    assert conditions["worker"] == {"api": "service_healthy", "controller-sim": "service_healthy"}
    assert conditions["beat"] == {"api": "service_healthy"}


def test_every_parcal_service_builds_the_one_image() -> None:
    services = parcal_services()
    assert set(services) == {"api", "worker", "beat", "controller-sim"}
    images = {name: svc.get("image") for name, svc in services.items()}
    builds = {name: svc.get("build") for name, svc in services.items()}
    assert all(builds.values()), f"services without build: {builds}"
    assert len({str(b) for b in builds.values()}) == 1
    assert len(set(images.values())) == 1, images
    assert builds["api"]["context"] == "." and (ROOT / builds["api"]["dockerfile"]).is_file()


def _strings(obj: Any) -> list[str]:
    if isinstance(obj, str):
        return [obj]
    if isinstance(obj, dict):
        return [s for v in obj.values() for s in _strings(v)]
    if isinstance(obj, list):
        return [s for v in obj for s in _strings(v)]
    return []


def test_no_secret_has_a_default() -> None:
    text = COMPOSE.read_text()
    assert "change-me" not in text
    for name, op in re.findall(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(:?[-?+])?", text):
        if re.search(r"TOKEN|PASSWORD|SECRET", name):
            assert op in (":?",), f"${{{name}}} must be required (:?), not {op or 'optional'}"
    services = load()["services"]
    pg = services["postgres"]["environment"]
    assert pg["POSTGRES_PASSWORD"].startswith("${PARCAL_POSTGRES_PASSWORD:?")
    urls = [
        s["environment"]["PARCAL_DATABASE_URL"]
        for s in parcal_services().values()
        if s.get("environment")
    ]
    assert len(urls) == 3  # api, worker, beat (the simulator has no database)
    for url in urls:
        assert "${PARCAL_POSTGRES_PASSWORD:?" in url, url
    # the admin token is given to the API only (it stores its hash at start)
    holders = {
        n for n, s in services.items() if "PARCAL_BOOTSTRAP_TOKEN" in s.get("environment", {})
    }
    assert holders == {"api"}


@pytest.mark.parametrize("missing", sorted(SECRETS))
def test_interpolation_refuses_without_a_secret(missing: str) -> None:
    env = {k: v for k, v in ENV.items() if k != missing}
    with pytest.raises(InterpolationError, match=missing):
        interpolate(load(), env)
    with pytest.raises(InterpolationError, match=missing):
        interpolate(load(), {**env, missing: ""})  # set but empty counts as missing


def test_interpolated_file() -> None:
    doc = interpolate(load(), ENV)
    api = doc["services"]["api"]
    assert api["environment"]["PARCAL_BOOTSTRAP_TOKEN"] == "pcl_test-token"
    assert api["environment"]["PARCAL_DATABASE_URL"] == (
        "postgresql+psycopg://parcal:pw0123@postgres:5432/parcal"
    )
    assert doc["services"]["postgres"]["environment"]["POSTGRES_PASSWORD"] == "pw0123"
    assert api["ports"] == ["127.0.0.1:8000:8000"] and api["image"] == "parcal:latest"
    # $$ reaches the container's shell as $ (its HOSTNAME, the celery node name)
    assert "celery@$HOSTNAME" in doc["services"]["worker"]["healthcheck"]["test"][1]
    assert not any("${" in s for s in _strings(doc))


def _compose_cli() -> list[str] | None:
    """``docker compose`` (the CLI plugin), else a standalone compose v2, else None."""
    docker = shutil.which("docker")
    if docker:
        probe = subprocess.run([docker, "compose", "version"], capture_output=True, timeout=30)
        if probe.returncode == 0:
            return [docker, "compose"]
    standalone = shutil.which("docker-compose")
    if standalone:
        short = subprocess.run(
            [standalone, "version", "--short"], capture_output=True, text=True, timeout=30
        )
        version = short.stdout.strip().lstrip("v")
        if short.returncode == 0 and version[:1].isdigit() and int(version.split(".")[0]) >= 2:
            return [standalone]  # compose v2 or later (v1 does not know the compose spec)
    return None


@pytest.mark.parametrize("missing", [None, *sorted(SECRETS)])
def test_docker_compose_config(tmp_path: Path, missing: str | None) -> None:
    """``docker compose config`` (no engine needed) refuses to interpolate without a secret."""
    cli = _compose_cli()
    if cli is None:
        pytest.skip("the docker compose CLI plugin is not installed")
    env = {k: v for k, v in os.environ.items() if k not in SECRETS and not k.startswith("COMPOSE")}
    env.update({k: v for k, v in ENV.items() if k != missing})
    proc = subprocess.run(
        [*cli, "-f", str(COMPOSE), "--project-directory", str(tmp_path), "config"],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    if missing is None:
        assert proc.returncode == 0, proc.stderr
        assert "pcl_test-token" in proc.stdout
    else:
        assert proc.returncode != 0 and missing in proc.stderr, proc.stderr


@pytest.mark.parametrize("service", ["api", "worker", "beat", "controller-sim"])
def test_commands_are_real_parcal_commands(service: str) -> None:
    """Each container's command parses with the real CLI (``--help`` appended)."""
    command = load()["services"][service]["command"]
    assert command[0] == "parcal"
    parcal = Path(sys.executable).with_name("parcal")
    proc = subprocess.run(
        [str(parcal), *command[1:], "--help"], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, f"{shlex.join(command)}: {proc.stderr}"
