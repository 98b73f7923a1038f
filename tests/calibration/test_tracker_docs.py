"""Every example file of docs/tracker-import.md reads, with the command written on its
first line, to the same three tool poses."""

from __future__ import annotations

import datetime as dt
import json
import re
import shlex
from pathlib import Path
from typing import Any

import numpy as np

from calibration.tracker import TrackerFormat, match_poses, parse_tracker

DOC = Path(__file__).resolve().parents[2] / "docs" / "tracker-import.md"
_KW = {
    "--format": "orientation",
    "--units": "units",
    "--angles": "angles",
    "--euler": "euler",
    "--match": "match",
    "--decimal": "decimal",
}


def _examples() -> list[tuple[list[str], str]]:
    blocks = re.findall(
        r"```text\n(# parcal tracker import FILE[^\n]*)\n(.*?)```", DOC.read_text(), re.S
    )
    return [(shlex.split(head[2:])[4:], body) for head, body in blocks]


def _format(args: list[str]) -> tuple[TrackerFormat, dict[str, Any]]:
    kw: dict[str, Any] = {}
    cols: dict[str, tuple[str, ...]] = {}
    rest: dict[str, Any] = {}
    for opt, val in zip(args[::2], args[1::2], strict=True):
        if opt in _KW:
            kw[_KW[opt]] = val
        elif opt == "--index-base":
            kw["index_base"] = int(val)
        elif opt == "--column":
            role, _, names = val.partition("=")
            cols[role] = tuple(names.split(","))
        elif opt == "--markers":
            kw["markers"] = np.array(json.loads(val), dtype=float)
        else:
            rest[opt] = val
    return TrackerFormat(columns=cols, **kw), rest


def test_every_example_gives_the_same_poses() -> None:
    examples = _examples()
    assert len(examples) == 10
    ref = None
    pose_times = np.array(
        [dt.datetime(2026, 12, 1, 9, 30, s, tzinfo=dt.UTC).timestamp() for s in (0, 3, 6)]
    )
    for args, body in examples:
        fmt, rest = _format(args)
        data = parse_tracker(body, fmt)
        m = match_poses(
            data,
            3,
            fmt.match,
            pose_times=pose_times if fmt.match == "time" else None,
            pose_time_kind="iso",
            time_tolerance=float(rest.get("--time-tolerance", 0.05)),
        )
        T = np.full((3, 4, 4), np.nan)
        T[m.pose] = m.T_tracker_tool
        if ref is None:
            ref = T
            assert np.all(np.isfinite(ref))
            continue
        ok = ~np.isnan(T[:, 0, 0])
        assert ok.sum() >= 2, args
        np.testing.assert_allclose(T[ok, :3, 3], ref[ok, :3, 3], atol=2e-3, err_msg=str(args))
        np.testing.assert_allclose(T[ok, :3, :3], ref[ok, :3, :3], atol=2e-5, err_msg=str(args))
        if fmt.match == "order":
            assert m.missing.tolist() == [1]
        if fmt.match == "time":
            assert m.unused_lines.size == 1


def test_the_tsv_example_has_tabs() -> None:
    text = DOC.read_text()
    assert "Point\tX [m]\tY [m]\tZ [m]\tQ1\tQ2\tQ3\tQ0\tRMS [mm]" in text
