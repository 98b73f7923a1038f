"""List the functions longer than 80 lines in the product packages; fail on any not allowed.

Run: ``.venv/bin/python tools/long_functions.py`` (from the repository root;
``--root DIR`` for another tree). Prints ``path:line name length`` for every
function or method (``name`` is its qualified name, e.g. ``Class.method``)
longer than :data:`LIMIT` lines in :data:`PACKAGES`; allowed ones carry their
reason after the row. Exits 1 when one is not in :data:`ALLOWED`, 0 otherwise.

Why: a function that long does several things; naming its steps as functions
says what it does. The only exceptions are numerical kernels that read best as
one sequence of equations (the reason says which).
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

LIMIT = 80
PACKAGES = ("kinematics", "calibration", "devices", "service", "workers", "clients")


# "path::qualified name" -> why it may stay longer than LIMIT lines.
ALLOWED: dict[str, str] = {
    # numerical kernels
    "kinematics/ik.py::_closed_form": "numerical kernel: the Paden-Kahan subproblems 3, 2, 1 "
    "(eqs. 4.36, 4.42-4.55) as one sequence of batched scalar formulas; split, its dozen "
    "intermediate (M, 2) arrays would travel between functions",
    "calibration/linear.py::predict_passive": "numerical kernel: one batched Gauss-Newton "
    "loop (eq. 5.40) whose per-pose bookkeeping (converged, stalled, Jacobians kept from the "
    "last evaluation) is shared by every step of the iteration",
}


def long_functions(root: Path, limit: int = LIMIT) -> Iterator[tuple[str, int, str, int]]:
    """Yield ``(path, line, qualified name, length)`` of each function longer than ``limit``.

    The length counts the lines from ``def`` to the function's last line
    (docstring and comments included: they are part of what a reader holds).
    """
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            rel = path.relative_to(root).as_posix()
            tree = ast.parse(path.read_text(encoding="utf-8"), filename=rel)
            yield from _walk(tree, rel, "", limit)


def _walk(node: ast.AST, rel: str, prefix: str, limit: int) -> Iterator[tuple[str, int, str, int]]:
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            name = f"{prefix}{child.name}"
            if not isinstance(child, ast.ClassDef):
                length = (child.end_lineno or child.lineno) - child.lineno + 1
                if length > limit:
                    yield rel, child.lineno, name, length
            yield from _walk(child, rel, f"{name}.", limit)
        else:
            yield from _walk(child, rel, prefix, limit)


def main(argv: Sequence[str] | None = None) -> int:
    """Print the long functions; return 1 if any is not allowed (see the module docstring)."""
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1])
    args = ap.parse_args(argv)
    bad = 0
    seen: set[str] = set()
    for rel, line, name, length in long_functions(args.root):
        key = f"{rel}::{name}"
        seen.add(key)
        reason = ALLOWED.get(key)
        print(f"{rel}:{line} {name} {length}" + (f"  (allowed: {reason})" if reason else ""))
        bad += reason is None
    for key in sorted(set(ALLOWED) - seen):  # shortened since: the entry can go
        print(f"note: {key} is no longer longer than {LIMIT} lines; remove it from ALLOWED")
    if bad:
        print(f"{bad} function(s) longer than {LIMIT} lines: split them into named steps")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
