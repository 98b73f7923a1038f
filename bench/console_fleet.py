"""The operator console with a real fleet (issue 13, item 5): server time of every page,
against a plain FastAPI JSON route for the same data, and the version page's time to
interactive in headless Chromium.

The database holds 200 robots (each with its configuration), 2,000 model versions (ten
per configuration, each the parent of the next), one version calibrated from sessions
of 2,000 poses in all (1,600 calibration + 400 held out, simulated on the thesis robot
with the Table 6.1-6.2 errors), a 'deployed' alias per configuration, 400 deployments
on 20 controllers, 30 workflows, 50 schedules and 20 drift flags.

Server time: the app in this process (Starlette's TestClient: no network, no separate
server), ``REPEAT`` requests per page after ``WARM`` warm-ups, p50 and p95 of the time
from the ASGI call to the response's last byte (:class:`ServerTimer`: the app with all
its middleware, without the test client's own thread hops). Peers: for each page the
API's own JSON route for the same record or list (``GET /robots``,
``GET /versions/{id}``, ...): competent FastAPI routes with the same authentication;
the fleet overview has no API route, so the bench adds a plain one (``/bench/fleet``:
the robots page with each robot's current configuration and deployed version, by the
obvious ORM queries). The ratio is console / peer.

Time to interactive: Chromium loads the version page of the 2,000-pose version and
``static/version.js`` marks ``parcal:residuals-drawn`` once the residual plots are drawn;
the mark's ``startTime`` is measured from the navigation start (performance API), over
``TTI_RUNS`` loads after one of another version (the first counted load computes the
2,000 poses' residuals, the others find them cached).

Run: ``python bench/console_fleet.py [--postgres URL] [--repeat N] [--no-browser]
[--no-sqlite] [--json FILE]``;
``--postgres`` (default ``postgresql+psycopg://postgres@127.0.0.1:5432/test``, skipped if
unreachable) creates a scratch database ``parcal_bench_console_<random>`` and drops it.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from fastapi import Query  # noqa: E402
from sqlalchemy import select  # noqa: E402

from service.deps import DbSession, Viewer  # noqa: E402  (the plain route's annotations)
from service.robots.models import Configuration, RobotRecord  # noqa: E402
from service.versions.models import Alias, ModelVersion  # noqa: E402

ADMIN = "pcl_bench-console-admin-token-0123456789"
N_ROBOTS = 200
VERSIONS_PER_CONFIG = 10  # 200 x 10 = 2,000 versions
BIG_POSES = (1600, 400)  # the big version's calibration and held-out poses
REPEAT = 40
WARM = 3
TTI_RUNS = 5
PG_DEFAULT = "postgresql+psycopg://postgres@127.0.0.1:5432/test"


# ---------------------------------------------------------------- the fleet


def _metrics(mean_mm: float) -> dict[str, Any]:
    stat = {"mean": mean_mm, "max": 2 * mean_mm, "rms": 1.2 * mean_mm}
    return {
        "calibration": {"after": {"leg_end_distance_error_mm": stat}},
        "validation": {"after": {"leg_end_distance_error_mm": stat}},
    }


def _big_sessions(client: Any, config_id: int) -> tuple[int, int, Any, Any]:
    """The 2,000 poses (two sessions) stored through the API; (ids, nominal, the big
    version's calibration: what the job runner stores, per-parameter uncertainty included)."""
    from calibration import simulation as sim
    from kinematics.examples import thesis_robot

    nominal = thesis_robot()
    true = sim.make_true_robot(nominal, sim.thesis_true_errors())
    noise = sim.NoiseModel(passive=sim.Noise("gauss", 1e-3), actuated=sim.Noise("gauss", 1e-3))
    from calibration.api import calibrate
    from calibration.metrics import evaluate_before_after
    from service.common.jsonutil import jsonable
    from service.jobs.runner import uncertainty

    ids, sessions = [], []
    for n, seed in zip(BIG_POSES, (1, 2), strict=True):
        sessions.append(sim.simulate_session(true, n, seed, noise=noise))
        r = client.post(f"/configurations/{config_id}/sessions", json=sessions[-1].to_dict(nominal))
        assert r.status_code == 201, r.text
        ids.append(r.json()["id"])
    result = calibrate(nominal, [sessions[0]], "nonlinear")
    unc = uncertainty(nominal, [sessions[0]], "nonlinear", {}, result)
    result.diagnostics = jsonable({**result.diagnostics, "uncertainty": unc})
    result.identified = jsonable(result.identified)
    result.metrics = {
        **(jsonable(result.metrics) or {}),
        "validation": jsonable(evaluate_before_after(nominal, result.robot, [sessions[1]])),
    }
    return ids[0], ids[1], nominal, result


def seed(app: Any, client: Any) -> dict[str, Any]:
    """Fill the database (see the module docstring); the ids the pages are asked for."""
    from kinematics.examples import thesis_robot_document
    from service.deployments.models import Deployment
    from service.jobs.models import Job
    from service.schedules.models import DriftFlag
    from service.versions.service import create_version
    from service.workflows import engine

    doc = thesis_robot_document()
    configs, robots = [], []
    for i in range(N_ROBOTS):
        body = {"name": f"cell-{i:03d}", "robot": doc, "label": "as built"}
        r = client.post("/robots", json=body)
        assert r.status_code == 201, r.text
        robots.append(r.json()["id"])
        configs.append(r.json()["configuration"]["id"])
    s1, s2, nominal, big_result = _big_sessions(client, configs[0])
    db = app.state.db
    versions: dict[int, list[int]] = {}
    with db.transaction() as s:
        for k, cid in enumerate(configs):
            parent = None
            for j in range(VERSIONS_PER_CONFIG):
                big = k == 0 and j == VERSIONS_PER_CONFIG - 1
                v = create_version(
                    s,
                    cid,
                    big_result.robot if big else nominal,
                    method="nonlinear",
                    parent_version_id=parent,
                    session_ids=[s1] if big else [],
                    validation_session_ids=[s2] if big else [],
                    metrics=big_result.metrics if big else _metrics(0.5 + 0.01 * j + 0.001 * k),
                    diagnostics=big_result.diagnostics if big else None,
                    identified=big_result.identified if big else None,
                )
                parent = v.id
                versions.setdefault(cid, []).append(v.id)
        job = Job(configuration_id=configs[0], method="nonlinear", session_ids_json=f"[{s1}]")
        s.add(job)
        s.flush()
        job_id = job.id
    for cid in configs:
        r = client.put(
            f"/configurations/{cid}/aliases/deployed",
            json={"version_id": versions[cid][-2]},
            headers={"If-None-Match": "*"},
        )
        assert r.status_code == 201, r.text
    controllers = [f"hub:///run/parcal/cell{c:02d}.sock" for c in range(20)]
    from service.db import utcnow

    with db.transaction() as s:
        for n in range(400):
            vid = versions[configs[n % len(configs)]][-2]
            h = f"{n:064x}"
            s.add(
                Deployment(
                    version_id=vid,
                    controller=controllers[n % 20],
                    status="deployed" if n % 7 else "rejected",
                    attempts=1,
                    started_at=utcnow(),
                    finished_at=utcnow(),
                    model_hash=h,
                    active_hash=h,
                    version_label="v9",
                )
            )
        for k in range(20):
            cid = configs[k]
            s.add(
                DriftFlag(
                    configuration_id=cid,
                    version_id=versions[cid][-1],
                    deployed_version_id=versions[cid][-2],
                    max_translation_mm=0.4,
                    max_rotation_rad=0.001,
                    n_poses=20,
                    detail="tool moved",
                )
            )
    from service.auth.models import Role
    from service.auth.service import Principal

    wf_ids = []
    with db.transaction() as s:
        for k in range(30):
            params = {
                "robot_id": robots[k],
                "assembly": doc,
                "label": "rebuilt",
                "approval": "manual",
                "controller": controllers[k % 20],
                "tracker": "simulated:thesis",
            }
            wf = engine.create(s, params, Principal(1, "admin", Role.admin))
            wf.status, wf.error = "failed", "collect: the gateway did not answer"  # history
            wf_ids.append(wf.id)
    for k in range(50):
        r = client.post(
            f"/configurations/{configs[k]}/schedules",
            json={
                "name": f"nightly-{k}",
                "interval_seconds": 86400,
                "method": "nonlinear",
                "start_at": "2027-01-04T02:00:00Z",  # nothing falls due during the bench
            },
        )
        assert r.status_code == 201, r.text
    return {
        "robot": robots[-1],
        "config": configs[0],
        "config_last": configs[-1],
        "session": s1,
        "big_version": versions[configs[0]][-1],
        "last_version": versions[configs[-1]][-1],
        "job": job_id,
        "controller": controllers[3],
        "workflow": wf_ids[-1],
    }


# ---------------------------------------------------------------- the plain peer


def add_plain_fleet(app: Any) -> None:
    """``GET /bench/fleet?after=``: what a competent FastAPI user would write for the fleet
    overview's data: 50 robots, each with its current configuration and deployed
    version, as JSON (ORM queries, bearer token checked like every API route)."""

    @app.get("/bench/fleet")
    def plain_fleet(db: DbSession, who: Viewer, after: int = Query(0)) -> list[dict[str, Any]]:
        robots = db.scalars(
            select(RobotRecord).where(RobotRecord.id > after).order_by(RobotRecord.id).limit(50)
        ).all()
        out = []
        for r in robots:
            cfg = db.scalars(
                select(Configuration)
                .where(Configuration.robot_id == r.id)
                .order_by(Configuration.valid_from.desc(), Configuration.id.desc())
                .limit(1)
            ).first()
            deployed = None
            if cfg is not None:
                deployed = db.execute(
                    select(ModelVersion.id, ModelVersion.number, ModelVersion.metrics_json)
                    .join(Alias, Alias.version_id == ModelVersion.id)
                    .where(Alias.configuration_id == cfg.id, Alias.name == "deployed")
                ).first()
            out.append(
                {
                    "id": r.id,
                    "name": r.name,
                    "configuration": cfg.id if cfg else None,
                    "label": cfg.label if cfg else None,
                    "deployed": deployed.number if deployed else None,
                    "metrics": json.loads(deployed.metrics_json) if deployed else None,
                }
            )
        return out


# ---------------------------------------------------------------- measuring


class ServerTimer:
    """ASGI wrapper around the app: the server time of the last HTTP request (s), from the
    call to the last body message sent (what the app and its middleware spend; the
    client's thread hops are left out), and the CPU time the process spent meanwhile
    (``last_cpu``, s: all threads; the client only waits), which a loaded host inflates
    far less than the wall time."""

    def __init__(self, app: Any) -> None:
        self.app, self.last, self.last_cpu = app, 0.0, 0.0

    def __getattr__(self, name: str) -> Any:  # app.state etc. for TestClient's lifespan
        return getattr(self.app, name)

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0, c0 = time.perf_counter(), time.process_time()

        async def timed_send(message: Any) -> None:
            await send(message)
            if message["type"] == "http.response.body" and not message.get("more_body"):
                self.last = time.perf_counter() - t0
                self.last_cpu = time.process_time() - c0

        await self.app(scope, receive, timed_send)


def _time(
    client: Any, url: str, headers: dict[str, str] | None = None
) -> tuple[list[float], list[float]]:
    """Server and CPU times (ms, :class:`ServerTimer`) of ``REPEAT`` GETs of ``url`` after
    ``WARM`` warm-ups (each must answer 200)."""
    timer: ServerTimer = client.app
    wall, cpu = [], []
    for k in range(WARM + REPEAT):
        r = client.get(url, headers=headers or {})
        assert r.status_code == 200, (url, r.status_code, r.text[:300])
        if k >= WARM:
            wall.append(timer.last * 1000)
            cpu.append(timer.last_cpu * 1000)
    return wall, cpu


def _p(xs: list[float], q: float) -> float:
    return statistics.quantiles(xs, n=100, method="inclusive")[int(q) - 1]


def pages(ids: dict[str, Any]) -> list[tuple[str, str, str | None]]:
    """(what, console URL, the peer's URL or None) of every console page measured."""
    return [
        ("fleet overview", "/", "/bench/fleet"),
        ("fleet, name search", "/?q=cell-1", None),
        ("robots list", "/console/robots", "/robots?limit=50"),
        ("robot", f"/console/robots/{ids['robot']}", f"/robots/{ids['robot']}"),
        (
            "configuration (10 versions, 2 sessions)",
            f"/console/configurations/{ids['config']}",
            f"/configurations/{ids['config']}",
        ),
        (
            "session (1,600 poses)",
            f"/console/sessions/{ids['session']}",
            f"/sessions/{ids['session']}/document",
        ),
        (
            "version (2,000 poses)",
            f"/console/versions/{ids['big_version']}",
            f"/versions/{ids['big_version']}",
        ),
        (
            "version residuals.json (2,000 poses, cached)",
            f"/console/versions/{ids['big_version']}/residuals.json",
            None,
        ),
        (
            "version (2,000th)",
            f"/console/versions/{ids['last_version']}",
            f"/versions/{ids['last_version']}",
        ),
        ("job", f"/console/jobs/{ids['job']}", f"/jobs/{ids['job']}"),
        ("deployments (20 controllers)", "/console/deployments", "/deployments?limit=100"),
        (
            "deployments of one controller",
            f"/console/deployments?controller={ids['controller']}",
            None,
        ),
        ("workflows", "/console/workflows", "/workflows?limit=25"),
        (
            "workflow",
            f"/console/workflows/{ids['workflow']}",
            f"/workflows/{ids['workflow']}",
        ),
        ("schedules", "/console/schedules", f"/configurations/{ids['config']}/schedules"),
        (
            "accuracy.json (10 versions)",
            f"/console/schedules/accuracy.json?configuration_id={ids['config']}",
            None,
        ),
        # the first page measured again last: what the database did right after the bulk
        # inserts (autovacuum, statistics) no longer weighs on it
        ("fleet overview (again, last)", "/", "/bench/fleet"),
    ]


def sign_in(client: Any) -> None:
    """Sign the TestClient in through the console's form (cookies kept)."""
    client.get("/console/sign-in")
    r = client.post(
        "/console/sign-in",
        data={"token": ADMIN, "csrf_token": client.cookies["parcal_signin"], "next": "/"},
        follow_redirects=False,
    )
    assert r.status_code == 303, r.text


def measure(client: Any, ids: dict[str, Any]) -> list[dict[str, Any]]:
    auth = {"Authorization": f"Bearer {ADMIN}"}
    r = client.get(f"/console/versions/{ids['big_version']}/residuals.json")
    assert r.status_code == 200, r.text
    first_ms = client.app.last * 1000
    for _, url, peer in pages(ids):  # one pass over everything first: imports, caches, plans
        for u, h in ((url, {}), (peer, auth)):
            if u is not None:
                assert client.get(u, headers=h).status_code == 200, u
    gc.collect()
    rows = []
    for what, url, peer in pages(ids):
        xs, cs = _time(client, url)
        row: dict[str, Any] = {"page": what, "url": url, "p50": _p(xs, 50), "p95": _p(xs, 95)}
        row.update(cpu_p50=_p(cs, 50), cpu_p95=_p(cs, 95))
        if peer is not None:
            ys, ds = _time(client, peer, auth)
            row.update(peer=peer, peer_p50=_p(ys, 50), peer_p95=_p(ys, 95))
            row.update(peer_cpu_p50=_p(ds, 50), peer_cpu_p95=_p(ds, 95))
        if "residuals" in url:
            row["first"] = first_ms
        rows.append(row)
        print(_line(row), flush=True)
    return rows


def _line(r: dict[str, Any]) -> str:
    s = f"{r['page']:<46} p50 {r['p50']:6.1f} p95 {r['p95']:6.1f} cpu {r['cpu_p50']:5.1f} ms"
    if "peer" in r:
        s += f" | peer {r['peer_p50']:6.1f} / {r['peer_p95']:6.1f} cpu {r['peer_cpu_p50']:5.1f}"
        s += f" ratio {r['p50'] / r['peer_p50']:.2f} (cpu {r['cpu_p50'] / r['peer_cpu_p50']:.2f})"
    return s


def time_to_interactive(url: str, version_id: int, warm_id: int) -> list[float]:
    """Navigation start -> residual plots drawn (ms) of the version page, ``TTI_RUNS`` loads
    in headless Chromium (a fresh sign-in first, then the page of version ``warm_id``, not
    counted, so that the first counted load pays for the residuals and nothing else)."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support.ui import WebDriverWait

    opts = webdriver.ChromeOptions()
    opts.binary_location = "/usr/bin/chromium"
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu"):
        opts.add_argument(arg)
    opts.add_argument("--window-size=1280,900")
    driver = webdriver.Chrome(options=opts, service=Service("/usr/bin/chromedriver"))
    out = []
    try:
        driver.get(url + "/console/sign-in")
        driver.switch_to.active_element.send_keys(ADMIN + Keys.ENTER)
        WebDriverWait(driver, 60).until(lambda d: "/console/sign-in" not in d.current_url)
        mark = "return performance.getEntriesByName('parcal:residuals-drawn')"
        driver.get(f"{url}/console/versions/{warm_id}")  # templates compiled, imports done
        WebDriverWait(driver, 60).until(lambda d: d.execute_script(mark))
        for _ in range(TTI_RUNS):
            driver.get(f"{url}/console/versions/{version_id}")
            WebDriverWait(driver, 60).until(lambda d: d.execute_script(mark))
            out.append(float(driver.execute_script(mark + "[0].startTime")))
    finally:
        driver.quit()
    return out


@contextlib.contextmanager
def scratch_postgres(url: str) -> Iterator[str | None]:
    """A new PostgreSQL database for the bench (dropped at the end); None if unreachable."""
    from sqlalchemy.exc import OperationalError

    from service.db import scratch_database

    stack = contextlib.ExitStack()
    try:  # only the creation may find the server unreachable; the bench's errors propagate
        scratch = stack.enter_context(scratch_database(url, "parcal_bench_console"))
    except OperationalError as exc:
        print(f"PostgreSQL not reachable ({str(exc).splitlines()[0]}): skipped")
        yield None
        return
    with stack:
        yield scratch


def run(database_url: str | None, browser: bool) -> dict[str, Any]:
    """Seed a fresh database (SQLite in a temporary folder unless ``database_url``), time
    every page, and (``browser``) the version page's time to interactive."""
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.db import upgrade
    from service.settings import Settings

    with tempfile.TemporaryDirectory(prefix="parcal-bench-console-") as d:
        settings = Settings(
            data_dir=Path(d),
            bootstrap_token=ADMIN,
            log_level="WARNING",
            database_url=database_url,
        )
        upgrade(settings)
        app = create_app(settings)
        add_plain_fleet(app)
        with TestClient(app, headers={"Authorization": f"Bearer {ADMIN}"}) as seeder:
            t0 = time.perf_counter()
            ids = seed(app, seeder)
            print(f"seeded in {time.perf_counter() - t0:.0f} s: {ids}", flush=True)
        with TestClient(ServerTimer(app)) as client:
            sign_in(client)
            rows = measure(client, ids)
        tti: list[float] = []
        if browser:
            from clients.api.demo import start_server

            app.state.db.dispose()
            srv = start_server(Path(d), token=ADMIN) if database_url is None else None
            if srv is not None:
                try:
                    tti = time_to_interactive(srv.url, ids["big_version"], ids["last_version"])
                finally:
                    srv.stop()
        return {"rows": rows, "tti_ms": tti}


def main() -> None:
    global REPEAT, N_ROBOTS, VERSIONS_PER_CONFIG, BIG_POSES
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--postgres", default=PG_DEFAULT, help="admin URL ('' to skip)")
    ap.add_argument("--repeat", type=int, default=REPEAT)
    ap.add_argument("--no-browser", action="store_true")
    ap.add_argument("--no-sqlite", action="store_true", help="PostgreSQL only")
    ap.add_argument("--json", type=Path, help="write the numbers here")
    ap.add_argument("--smoke", action="store_true", help="a tiny fleet, to try the script")
    a = ap.parse_args()
    REPEAT = a.repeat
    if a.smoke:
        N_ROBOTS, VERSIONS_PER_CONFIG, BIG_POSES, REPEAT = 60, 2, (60, 20), 5
    results: dict[str, Any] = {}
    if not a.no_sqlite:
        print("== SQLite")
        results["sqlite"] = run(None, not a.no_browser)
        tti = results["sqlite"]["tti_ms"]
        if tti:
            print(f"version page time to interactive: {', '.join(f'{x:.0f}' for x in tti)} ms")
    if a.postgres:
        with scratch_postgres(a.postgres) as url:
            if url is not None:
                print("== PostgreSQL")
                results["postgresql"] = run(url, False)
    if a.json:
        a.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
