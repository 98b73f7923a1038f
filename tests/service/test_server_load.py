"""A real uvicorn server under concurrent load with a tiny connection pool: no deadlock.

Regression test: async code must never wait for a pooled connection on the event
loop (the loop is what returns connections), so token lookups and version-cache
misses go through the threadpool.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx

from service.settings import Settings
from tests.service.conftest import ADMIN, robot_doc, uvicorn_app


def test_concurrent_requests_with_a_small_pool_do_not_deadlock(tmp_path: Path) -> None:
    settings = Settings(
        data_dir=tmp_path,
        bootstrap_token=ADMIN,
        log_level="WARNING",
        db_pool_size=2,
        db_max_overflow=0,
        token_cache_seconds=0.0,
        version_labels_cache_seconds=0.0,
    )
    h = {"Authorization": f"Bearer {ADMIN}"}
    with uvicorn_app(settings) as (base, _):
        r = httpx.post(
            f"{base}/robots", json={"name": "load", "robot": robot_doc()}, headers=h, timeout=30.0
        )
        cid = r.json()["configuration"]["id"]
        vid = httpx.post(
            f"{base}/configurations/{cid}/versions",
            json={"robot": robot_doc()},
            headers=h,
            timeout=30.0,
        ).json()["id"]
        urls = [
            f"{base}/versions/{vid}",
            f"{base}/configurations/{cid}/versions/v1",
            f"{base}/robots",
        ] * 40
        with (
            httpx.Client(timeout=60.0, limits=httpx.Limits(max_connections=32)) as client,
            ThreadPoolExecutor(32) as pool,
        ):
            codes = list(pool.map(lambda u: client.get(u, headers=h).status_code, urls))
        # a deadlock shows as pool timeouts (PARCAL's pool waits 30 s, then errors), not
        # as a wall-clock bound that a loaded host could miss
        assert codes == [200] * len(urls)
