"""Request and response examples for the OpenAPI document (built from the section 6.1 robot)."""

from __future__ import annotations

from functools import lru_cache
from typing import Any


@lru_cache(maxsize=1)
def robot_doc() -> dict[str, Any]:
    from kinematics.examples import thesis_robot_document

    return thesis_robot_document()


def session_doc() -> dict[str, Any]:
    return {
        "format": "parcal.session/1",
        "kind": "self-calibration",
        "robot": robot_doc().get("name", "thesis-6.1-rrrs"),
        "units": {"length": "mm", "angle": "rad"},
        "joint_values": [[[0.1, 0.2, -0.3], [0.0, 0.1, 0.2], [-0.1, 0.3, 0.1]]],
    }


def ex(summary: str, value: Any) -> dict[str, Any]:
    return {"summary": summary, "value": value}


ROBOT_OUT = {
    "id": 1,
    "name": "cell-3",
    "description": "",
    "current_configuration_id": 1,
    "created_at": "2026-12-14T04:51:18.418116+00:00",
    "updated_at": "2026-12-14T04:51:18.418123+00:00",
    "etag": '"r1.1"',
}
CONFIG_OUT = {
    "id": 1,
    "robot_id": 1,
    "label": "as built",
    "source_kind": "dyad-model",
    "valid_from": "2026-12-01T08:00:00+00:00",
    "created_at": "2026-12-14T04:51:18+00:00",
    "n_legs": 3,
    "n_joints": 9,
    "content_hash": "63d42f2b...",
    "immutable": True,
    "references": {"sessions": 2, "versions": 1, "jobs": 1},
    "etag": '"c1.1"',
    "robot": {"format": "parcal.robot/1", "name": "thesis-6.1-rrrs", "legs": ["..."]},
}
SESSION_OUT = {
    "id": 1,
    "configuration_id": 1,
    "robot_id": 1,
    "kind": "self-calibration",
    "n_poses": 40,
    "provenance": {
        "device": "encoders",
        "operator": "jdoe",
        "measured_at": "2026-12-01T09:30:00+00:00",
        "notes": "",
    },
    "content_hash": "84bf046c...",
    "created_at": "2026-12-14T04:51:18+00:00",
}
JOB_OUT = {
    "id": 1,
    "configuration_id": 1,
    "method": "nonlinear",
    "options": {},
    "session_ids": [1],
    "validation_session_ids": [2],
    "base_version_id": None,
    "status": "succeeded",
    "cancel_requested": False,
    "attempt": 1,
    "progress": {
        "iteration": 6,
        "metric": "mean_leg_end_distance_error_mm",
        "value": 0.0021,
        "url": "/jobs/1/progress",
    },
    "timings": {
        "queued_s": 0.4,
        "load_s": 0.01,
        "calibrate_s": 0.9,
        "identification_s": 0.85,
        "store_s": 0.01,
        "total_s": 0.93,
    },
    "error": None,
    "result_version_id": 3,
    "result_version": "v3",
    "created_at": "2026-12-14T04:51:18+00:00",
    "started_at": "2026-12-14T04:51:19+00:00",
    "finished_at": "2026-12-14T04:51:20+00:00",
    "heartbeat_at": "2026-12-14T04:51:20+00:00",
    "lease_owner": None,
    "lease_expires_at": None,
}
VERSION_OUT = {
    "id": 3,
    "configuration_id": 1,
    "number": 3,
    "label": "v3",
    "content_hash": "9b1c...",
    "created_at": "2026-12-14T04:51:20+00:00",
    "created_by": 2,
    "note": "",
    "aliases": ["candidate"],
    "tags": ["lab-ok"],
    "lineage": {
        "parent_version_id": None,
        "job_id": 1,
        "session_ids": [1],
        "validation_session_ids": [2],
        "method": "nonlinear",
        "options": {},
        "parcal_version": "0.1.0",
    },
    "metrics": {
        "calibration": {
            "before": {"mean_leg_end_distance_error_mm": 39.2},
            "after": {"mean_leg_end_distance_error_mm": 0.0021},
        },
        "validation": {"before": {}, "after": {}},
    },
    "diagnostics": {"rank": 39},
    "identified": {},
    "robot": {"format": "parcal.robot/1", "name": "thesis-6.1-rrrs", "legs": ["..."]},
}
ALIAS_OUT = {
    "configuration_id": 1,
    "name": "deployed",
    "version_id": 3,
    "version": "v3",
    "number": 3,
    "updated_at": "2026-12-14T04:51:26+00:00",
    "updated_by": 3,
    "etag": '"a1.2"',
}
DIFF_OUT = {
    "a": {"id": 1, "configuration_id": 1, "version": "v1"},
    "b": {"id": 3, "configuration_id": 1, "version": "v3"},
    "identical": False,
    "legs": [
        {
            "leg": 0,
            "name": "leg1",
            "leg_end_change": [0.25, 0.0, 0.0],
            "leg_end_change_mm": 0.25,
            "dyads": [
                {
                    "dyad": 0,
                    "T0_change": [0.5, -0.2, 0.1, 0.001, -0.002, 0.003],
                    "translation_mm": 0.548,
                    "rotation_rad": 0.0037,
                    "twist_change": [0, 0, 0, 0, 0, 0],
                }
            ],
        }
    ],
    "T_world_base_change": [0, 0, 0, 0, 0, 0],
    "T_platform_tool_change": [2, 2, 2, 0.03, 0.03, 0.03],
    "platform_points_change": [[0, 0, 0]],
    "leg_end_distances_change": [0.1, -0.05, 0.02],
    "metrics": {
        "calibration.after.mean_leg_end_distance_error_mm": {
            "a": 39.2,
            "b": 0.0021,
            "delta": -39.1979,
        }
    },
}


#: The example of each response model (by its OpenAPI component name): the app's OpenAPI
#: document shows it on every success response of that model.
RESPONSE_EXAMPLES: dict[str, Any] = {
    "RobotOut": ROBOT_OUT,
    "RobotCreated": ROBOT_OUT,
    "ConfigurationOut": CONFIG_OUT,
    "SessionOut": SESSION_OUT,
    "JobOut": JOB_OUT,
    "VersionOut": VERSION_OUT,
    "AliasOut": ALIAS_OUT,
    "VersionDiff": DIFF_OUT,
}
#: Examples of a model for one status code: (component name, status) -> example.
STATUS_EXAMPLES: dict[tuple[str, str], Any] = {
    ("JobOut", "202"): {
        **JOB_OUT,
        "status": "queued",
        "attempt": 0,
        "progress": {"iteration": None, "metric": None, "value": None, "url": "/jobs/1/progress"},
        "timings": {},
        "result_version_id": None,
        "result_version": None,
        "started_at": None,
        "finished_at": None,
        "heartbeat_at": None,
    },
}
