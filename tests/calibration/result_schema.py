"""Check a method's result against the shared ``parcal.result/1`` schema."""

from __future__ import annotations

import json
from typing import Any

import jsonschema
import pytest

from calibration.api import CalibrationResult
from calibration.result import to_result_document
from tests.conftest import SHARED


def schema_checked_document(res: CalibrationResult, method: str) -> dict[str, Any]:
    """``res`` as a short and a full result document, each valid against the shared schema.

    Returns the full document (through JSON). Skips the test when the shared
    formats are not available.
    """
    path = SHARED / "formats" / "result.schema.json"
    if not path.exists():
        pytest.skip("shared formats not available")
    schema = json.loads(path.read_text())
    doc: dict[str, Any] = {}
    for full in (False, True):
        doc = json.loads(json.dumps(to_result_document(res, full=full)))
        jsonschema.validate(doc, schema)
        assert doc["method"] == method
    return doc
