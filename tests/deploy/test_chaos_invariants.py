"""The invariant checker of ``make chaos`` (bench/chaos.py) on hand-made data."""

from __future__ import annotations

from bench.chaos import (
    ActivationRec,
    AuditRec,
    DeploymentRec,
    Fault,
    JobRec,
    Observed,
    ResponseRec,
    VersionRec,
    WriteRec,
    check_activations,
    check_api_agrees,
    check_audit,
    check_deployments,
    check_invariants,
    check_jobs,
    check_responses,
    check_versions,
    expected_active_hash,
)


def _jobs_and_versions() -> tuple[list[JobRec], list[VersionRec]]:
    jobs = [
        JobRec(1, "succeeded", 10, 100),
        JobRec(2, "succeeded", 10, 101),
        JobRec(3, "failed", 10, None),
        JobRec(4, "cancelled", 20, None),
        JobRec(5, "succeeded", 20, 200),
    ]
    versions = [
        VersionRec(100, 10, 1, 1),
        VersionRec(101, 10, 2, 2),
        VersionRec(102, 10, 3, None),  # a manual upload
        VersionRec(200, 20, 1, 5),
    ]
    return jobs, versions


# ------------------------------------------------------------------ jobs
def test_terminal_jobs_pass_and_stuck_ones_are_named() -> None:
    jobs, _ = _jobs_and_versions()
    assert check_jobs(jobs).ok
    r = check_jobs([*jobs, JobRec(6, "running", 10), JobRec(7, "queued", 20)])
    assert not r.ok and r.checked == 7
    assert r.violations == ["job 6: status 'running'", "job 7: status 'queued'"]


# ------------------------------------------------------------------ versions
def test_gapless_versions_tied_to_jobs_or_manual_uploads_pass() -> None:
    jobs, versions = _jobs_and_versions()
    r = check_versions(versions, jobs, {102})
    assert r.ok, r.violations


def test_a_gap_and_a_duplicate_number_are_reported() -> None:
    jobs, versions = _jobs_and_versions()
    gap = [v for v in versions if v.id != 101]
    r = check_versions(gap, [j for j in jobs if j.id != 2], {102})
    assert not r.ok
    assert any("configuration 10: numbers [1, 3] (missing [2]" in v for v in r.violations)
    dup = [*versions, VersionRec(201, 20, 1, None)]
    r = check_versions(dup, jobs, {102, 201})
    assert any("duplicated [1]" in v for v in r.violations)


def test_a_version_without_a_job_must_be_a_known_manual_upload() -> None:
    jobs, versions = _jobs_and_versions()
    r = check_versions(versions, jobs, set())
    assert not r.ok
    assert r.violations == [
        "version 102 (configuration 10 v3): no job and not one of the workload's manual uploads"
    ]


def test_two_versions_of_one_job_and_a_succeeded_job_without_version() -> None:
    jobs, versions = _jobs_and_versions()
    twice = [*versions, VersionRec(103, 10, 4, 1)]
    r = check_versions(twice, jobs, {102})
    assert any("job 1 has 2 versions" in v for v in r.violations)
    assert any("job 1: succeeded with 2 versions" in v for v in r.violations)
    lost = [v for v in versions if v.id != 200]
    r = check_versions(lost, jobs, {102})
    assert "job 5: succeeded with 0 versions" in r.violations


def test_a_version_of_a_failed_job_is_reported() -> None:
    jobs, versions = _jobs_and_versions()
    r = check_versions([*versions, VersionRec(104, 10, 4, 3)], jobs, {102})
    assert "version 104: its job 3 is 'failed', not succeeded" in r.violations


# ------------------------------------------------------------------ deployments
def _deps() -> list[DeploymentRec]:
    return [
        DeploymentRec(1, "deployed", "aa", "aa", 10.0, 11.0),
        DeploymentRec(2, "rejected", "bb", "aa", 20.0, 21.0),
        DeploymentRec(3, "deployed", "cc", "cc", 30.0, 31.0),
        DeploymentRec(4, "failed", "dd", None, 40.0, 45.0),
    ]


def test_the_controller_runs_the_last_verified_deployment() -> None:
    assert check_deployments(_deps(), "cc", "boot", [0.0]).ok
    r = check_deployments(_deps(), "aa", "boot", [0.0])
    assert not r.ok and "expected deployment 3 (the last verified one)" in r.violations[0]


def test_an_unrecorded_active_model_is_a_violation() -> None:
    """A 'failed' deployment whose model is active anyway: the controller runs a model
    nobody recorded as deployed."""
    r = check_deployments(_deps(), "dd", "boot", [0.0])
    assert not r.ok
    assert "deployments with that hash: ['4 (failed)']" in r.violations[0]


def test_after_a_controller_restart_the_boot_model_is_expected() -> None:
    allowed, why = expected_active_hash(_deps(), "boot", [0.0, 35.0])
    assert allowed == {"boot"} and "boot model" in why
    assert check_deployments(_deps(), "boot", "boot", [0.0, 35.0]).ok
    assert not check_deployments(_deps(), "cc", "boot", [0.0, 35.0]).ok
    # a restart during the last verified push: either answer is acceptable
    allowed, _ = expected_active_hash(_deps(), "boot", [0.0, 30.5])
    assert allowed == {"boot", "cc"}
    # a deployment verified after the restart wins
    more = [*_deps(), DeploymentRec(5, "deployed", "ee", "ee", 50.0, 51.0)]
    assert check_deployments(more, "ee", "boot", [0.0, 35.0]).ok


def test_unfinished_and_unverified_deployed_records_are_reported() -> None:
    deps = [*_deps(), DeploymentRec(6, "pushing"), DeploymentRec(7, "deployed", "ff", "aa")]
    r = check_deployments(deps, "ff", "boot", [0.0])
    assert "deployment 6: status 'pushing' after the drain" in r.violations
    assert any(
        "deployment 7: deployed with active hash aa != model hash ff" in v for v in r.violations
    )
    assert not check_deployments(_deps(), None, "boot", [0.0]).ok


# ------------------------------------------------------------------ responses
def test_only_503_with_retry_after_during_an_outage_is_allowed() -> None:
    faults = [Fault("redis_restart", 100.0, 104.0)]
    ok = [
        ResponseRec(50.0, "GET /versions/{id}", 200),
        ResponseRec(102.0, "POST /jobs", 503, True),
        ResponseRec(115.0, "POST /jobs", 503, True),  # within the grace after the outage
        ResponseRec(60.0, "GET /health/ready", 503, False),  # the health check's own answer
    ]
    assert check_responses(ok, faults, grace=15.0).ok
    bad = [
        ResponseRec(102.0, "POST /jobs", 500, False, "r1"),
        ResponseRec(102.5, "POST /jobs", 503, False, "r2"),
        ResponseRec(300.0, "GET /versions/{id}", 503, True, "r3"),
        ResponseRec(301.0, "GET /versions/{id}", 0, False, "r4", "ReadTimeout: timed out"),
        ResponseRec(302.0, "PUT /x", 502, True, "r5"),
    ]
    r = check_responses(bad, faults, grace=15.0)
    assert len(r.violations) == 5, r.violations
    assert "POST /jobs: 500 without Retry-After" in r.violations[0]
    assert "POST /jobs: 503 without Retry-After" in r.violations[1]
    assert "503 outside any outage" in r.violations[2]
    assert "no answer (ReadTimeout: timed out) [rid r4]" in r.violations[3]
    assert "PUT /x: 502 with Retry-After" in r.violations[4]


# ------------------------------------------------------------------ audit
def _audit() -> list[AuditRec]:
    return [
        AuditRec(1, "alias.move", "configurations/1/aliases/candidate", "rid-a"),
        AuditRec(2, "deployment.create", "versions/5", "rid-d", {"deployment_id": 9}),
        AuditRec(3, "deployment.finish", "deployments/9", None),
        AuditRec(4, "tag.add", "versions/5", "rid-t"),
    ]


def _writes() -> list[WriteRec]:
    return [
        WriteRec(1.0, "alias.move", "configurations/1/aliases/candidate", "rid-a"),
        WriteRec(2.0, "deployment.create", "versions/5", "rid-d", 9),
        WriteRec(3.0, "tag.add", "versions/5", "rid-t"),
    ]


def test_every_audited_write_is_found() -> None:
    deps = [DeploymentRec(9, "deployed", "aa", "aa")]
    r = check_audit(_writes(), _audit(), deps, _audit())
    assert r.ok and r.checked == 3, r.violations


def test_missing_audit_records_are_named() -> None:
    writes = [
        *_writes(),
        WriteRec(4.0, "alias.move", "configurations/1/aliases/approved", "rid-x"),
        WriteRec(5.0, "deployment.create", "versions/5", "rid-d", 10),  # wrong deployment
        WriteRec(6.0, "tag.add", "versions/5", "rid-other"),  # other request id
    ]
    r = check_audit(writes, _audit(), [])
    assert r.violations == [
        "alias.move configurations/1/aliases/approved [rid rid-x]: not audited",
        "deployment.create versions/5 (deployment 10) [rid rid-d]: not audited",
        "tag.add versions/5 [rid rid-other]: not audited",
    ]


def test_each_ended_deployment_has_exactly_one_finish_record() -> None:
    deps = [DeploymentRec(9, "deployed"), DeploymentRec(11, "failed"), DeploymentRec(12, "pending")]
    audit = [*_audit(), AuditRec(5, "deployment.finish", "deployments/9", None)]
    r = check_audit([], audit, deps)
    assert r.violations == [
        "deployment 9 (deployed): 2 deployment.finish records",
        "deployment 11 (failed): 0 deployment.finish records",
    ]


def test_the_api_listing_must_equal_the_table() -> None:
    r = check_audit([], _audit(), [DeploymentRec(9, "deployed")], _audit()[:2])
    assert not r.ok and "GET /audit lists 2 records, the table has 4" in r.violations[0]


# ------------------------------------------------------------------ all together
def test_check_invariants_on_a_clean_run() -> None:
    jobs, versions = _jobs_and_versions()
    o = Observed(
        jobs=jobs,
        versions=versions,
        deployments=[DeploymentRec(9, "deployed", "aa", "aa", 10.0, 11.0)],
        audit_db=_audit(),
        audit_api=_audit(),
        responses=[ResponseRec(1.0, "GET /versions/{id}", 200)],
        writes=_writes(),
        manual_version_ids={102},
        controller_hash="aa",
        controller_boot_hash="boot",
        controller_restarts=[0.0],
    )
    results = check_invariants(o)
    assert [r.name for r in results] == [
        "jobs terminal",
        "versions gapless, one per job",
        "deployments ended, controller hash",
        "no 5xx but 503 + Retry-After",
        "audit complete",
    ]
    assert all(r.ok for r in results), [r.violations for r in results]
    o.controller_hash = "boot"
    assert [r.ok for r in check_invariants(o)] == [True, True, False, True, True]


# ------------------------------------------------------------------ activations
def test_every_activation_belongs_to_a_deployed_record_with_its_hash() -> None:
    deps = _deps()
    acts = [ActivationRec(1, "aa", "v1"), ActivationRec(3, "cc", "v3")]
    assert check_activations(acts, deps).ok
    r = check_activations([*acts, ActivationRec(4, "dd"), ActivationRec(77, "zz", "v9")], deps)
    assert r.violations == [
        "deployment 4: the controller activated its model (dd), but it is recorded as 'failed'",
        "controller activated transfer 77 (zz, v9) that no deployment sent",
    ]
    r = check_activations([ActivationRec(1, "xx")], deps)
    assert r.violations == [
        "deployment 1: controller activated xx, the record says aa",
        "deployment 3: recorded as deployed, never activated",
    ]


def test_the_api_must_list_the_same_states_as_the_tables() -> None:
    jobs, _ = _jobs_and_versions()
    api_jobs = {j.id: j.status for j in jobs}
    api_deps = {d.id: d.status for d in _deps()}
    assert check_api_agrees(jobs, _deps(), api_jobs, api_deps).ok
    r = check_api_agrees(jobs, _deps(), {**api_jobs, 3: "running", 99: "queued"}, {1: "deployed"})
    assert r.violations == [
        "job 3: table says 'failed', the API 'running'",
        "job 99: table says None, the API 'queued'",
        "deployment 2: table says 'rejected', the API None",
        "deployment 3: table says 'deployed', the API None",
        "deployment 4: table says 'failed', the API None",
    ]
