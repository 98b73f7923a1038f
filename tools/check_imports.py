"""Fail when a module uses another package's private names (``_name``).

A name that starts with one underscore is the business of the package that
defines it; another package that imports it (``from service.jobs.service import
_jsonable``), imports a private module (``from devices.powercube._x import y``)
or reaches into an imported module (``dsvc._claim(...)``) ties itself to
internals that may change without notice. import-linter checks the layers and
cycles (``[tool.importlinter]`` in pyproject.toml); this checks the names.

"Another package" means another *unit*: each top-level package is one unit
(``kinematics``, ``calibration``, ``devices``, ``workers``, ``clients``), except
``service``, where each domain (``service.jobs``, ``service.versions``, ...) and
each top-level module (``service.deps``, ``service.db``) is a unit of its own.
Private names used inside their own unit are fine; dunder names
(``__version__``) are public. Tests are not checked.

Usage: ``python tools/check_imports.py [ROOT]``; prints ``file:line: ...`` per
violation and exits 1 if there is any.
"""

from __future__ import annotations

import ast
import sys
from dataclasses import dataclass
from pathlib import Path

#: The packages checked (the layers of docs/architecture.md).
PACKAGES = ("kinematics", "calibration", "devices", "service", "workers", "clients")
#: Top-level packages whose sub-packages (domains) are separate units.
SPLIT_PACKAGES = frozenset({"service"})


@dataclass(frozen=True, order=True)
class Violation:
    """One use of a private name across units."""

    path: str  # relative to the root
    line: int
    importer: str  # module doing the import
    module: str  # module the name comes from
    name: str  # the private name (or private module part)

    def __str__(self) -> str:
        return (
            f"{self.path}:{self.line}: {self.importer} uses the private name "
            f"{self.name!r} of {self.module}"
        )


def unit_of(module: str) -> str:
    """The unit a dotted module name belongs to (see the module docstring)."""
    parts = module.split(".")
    if parts[0] in SPLIT_PACKAGES and len(parts) > 1:
        return ".".join(parts[:2])
    return parts[0]


def is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def module_name(root: Path, path: Path) -> str:
    rel = path.relative_to(root).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _resolve(importer: str, is_package: bool, level: int, module: str | None) -> str:
    """The absolute module of a (possibly relative) ``from ... import``."""
    if level == 0:
        return module or ""
    base = importer.split(".")
    if not is_package:
        base = base[:-1]
    if level > 1:
        base = base[: len(base) - (level - 1)]
    return ".".join(base + ([module] if module else []))


def _ours(module: str) -> bool:
    return module.split(".")[0] in PACKAGES


def check_file(root: Path, path: Path) -> list[Violation]:
    """The violations in one source file."""
    importer = module_name(root, path)
    is_package = path.name == "__init__.py"
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    rel = str(path.relative_to(root))
    mine = unit_of(importer)
    out: list[Violation] = []
    #: local name -> the module it is bound to (for ``alias._name`` accesses)
    modules: dict[str, str] = {}
    #: foreign modules imported by their full dotted name (``import a.b``)
    dotted: set[str] = set()

    def foreign(module: str) -> bool:
        return _ours(module) and unit_of(module) != mine

    def private_part(module: str) -> str | None:
        return next((p for p in module.split(".") if is_private(p)), None)

    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            src = _resolve(importer, is_package, node.level, node.module)
            if not foreign(src):
                continue
            part = private_part(src)
            if part is not None:
                out.append(Violation(rel, node.lineno, importer, src, part))
                continue
            for alias in node.names:
                if is_private(alias.name):
                    out.append(Violation(rel, node.lineno, importer, src, alias.name))
                elif alias.name != "*":
                    # ``from service.deployments import service as dsvc``: a module binding
                    modules[alias.asname or alias.name] = f"{src}.{alias.name}"
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if not foreign(alias.name):
                    continue
                part = private_part(alias.name)
                if part is not None:
                    out.append(Violation(rel, node.lineno, importer, alias.name, part))
                elif alias.asname:
                    modules[alias.asname] = alias.name
                else:  # ``import calibration.api``: ``calibration.api._x`` is reached by path
                    dotted.add(alias.name)
    # ``dsvc._claim`` / ``ex._load`` / ``calibration.api._x``: a foreign module's private name
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Attribute) and is_private(node.attr)):
            continue
        target = _dotted(node.value)
        if target is None:
            continue
        head, _, rest = target.partition(".")
        if head in modules:
            src = modules[head] + (f".{rest}" if rest else "")
        elif target in dotted:
            src = target
        else:
            continue
        out.append(Violation(rel, node.lineno, importer, src, node.attr))
    return out


def _dotted(node: ast.expr) -> str | None:
    """``a.b.c`` for a chain of names and attributes, else None."""
    parts: list[str] = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if not isinstance(node, ast.Name):
        return None
    return ".".join([node.id, *reversed(parts)])


def find_violations(root: Path) -> list[Violation]:
    """Every private-name use across units in the packages under ``root``, sorted."""
    found: list[Violation] = []
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            found.extend(check_file(root, path))
    return sorted(set(found))


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    root = Path(args[0]) if args else Path(__file__).resolve().parent.parent
    found = find_violations(root)
    for v in found:
        print(v)
    if found:
        print(f"{len(found)} use(s) of another package's private names", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
