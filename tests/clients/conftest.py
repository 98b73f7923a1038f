"""Fixtures shared by the remote-CLI test modules (each defines its own ``server`` and
``ADMIN`` token)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from clients.api.demo import ControllerSimHandle, ServerHandle
from tests.conftest import controller_sim_in_tmp


@pytest.fixture(scope="module")
def sim() -> Iterator[ControllerSimHandle]:
    """The thesis controller simulator, one per test module."""
    yield from controller_sim_in_tmp("pcl-")


@pytest.fixture(scope="module")
def env(server: ServerHandle, request: pytest.FixtureRequest) -> dict[str, str]:
    """The CLI's environment for the module's ``server``, with the module's ADMIN token."""
    return {"PARCAL_URL": server.url, "PARCAL_TOKEN": request.module.ADMIN}
