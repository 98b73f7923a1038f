"""What the deploy tests need of Docker without a Docker engine.

- :func:`interpolate`: compose's ``${VAR}`` interpolation (``:-``/``-`` defaults,
  ``:?``/``?`` required, ``:+``/``+`` alternatives, ``$$`` escapes), over a loaded file;
- :func:`parse_dockerfile`: the final stage of a Dockerfile (USER, ENV, CMD, ENTRYPOINT,
  WORKDIR) and the directories its RUN steps create, with their owner and whether that
  happened before ``USER``;
- :func:`dockerignored`: whether .dockerignore keeps a path out of the build context.
"""

from __future__ import annotations

import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


class InterpolationError(ValueError):
    """A required variable (``${VAR:?msg}``) is unset or empty."""


_VAR = re.compile(
    r"\$(?:(?P<escaped>\$)|\{(?P<braced>[A-Za-z_][A-Za-z0-9_]*)(?P<op>:?[-?+])?(?P<arg>[^}]*)\}"
    r"|(?P<plain>[A-Za-z_][A-Za-z0-9_]*))"
)


def interpolate_str(text: str, env: dict[str, str]) -> str:
    """One string, as compose interpolates it (no nesting inside defaults)."""

    def sub(m: re.Match[str]) -> str:
        if m.group("escaped"):
            return "$"
        if m.group("plain"):
            return env.get(m.group("plain"), "")
        name, op, arg = m.group("braced"), m.group("op"), m.group("arg")
        value = env.get(name)
        if op is None:
            if arg:
                raise InterpolationError(f"invalid interpolation format: {m.group(0)!r}")
            return value or ""
        unset = value is None or (op.startswith(":") and value == "")
        kind = op[-1]
        if kind == "-":
            return arg if unset else (value or "")
        if kind == "?":
            if unset:
                raise InterpolationError(f"required variable {name} is missing a value: {arg}")
            return value or ""
        return "" if unset else arg  # "+"

    return _VAR.sub(sub, text)


def interpolate(obj: Any, env: dict[str, str]) -> Any:
    """Every string value of a loaded compose file (keys are not interpolated)."""
    if isinstance(obj, str):
        return interpolate_str(obj, env)
    if isinstance(obj, dict):
        return {k: interpolate(v, env) for k, v in obj.items()}
    if isinstance(obj, list):
        return [interpolate(v, env) for v in obj]
    return obj


# ------------------------------------------------------------------ Dockerfile
@dataclass
class MadeDir:
    path: str
    owner: str
    before_user: bool


@dataclass
class Stage:
    base: str
    name: str | None
    instructions: list[tuple[str, str]] = field(default_factory=list)
    user: str = "root"
    env: dict[str, str] = field(default_factory=dict)
    cmd: list[str] | None = None
    entrypoint: list[str] | None = None
    workdir: str = "/"
    dirs: dict[str, MadeDir] = field(default_factory=dict)
    user_seen: bool = False


#: PATH of the official python images, which ENV PATH=...:$PATH extends.
BASE_PATH = "/usr/local/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"


def _logical_lines(text: str) -> list[str]:
    out: list[str] = []
    buf = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not buf and (not line or line.startswith("#")):
            continue
        if buf and line.startswith("#"):
            continue  # a comment inside a continued instruction
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        out.append(buf + line)
        buf = ""
    if buf:
        out.append(buf)
    return out


def _exec_form(arg: str) -> list[str]:
    import json

    arg = arg.strip()
    if arg.startswith("["):
        value = json.loads(arg)
        assert isinstance(value, list)
        return [str(v) for v in value]
    return ["/bin/sh", "-c", arg]


def _expand(value: str, env: dict[str, str]) -> str:
    return re.sub(
        r"\$\{?([A-Za-z_][A-Za-z0-9_]*)\}?",
        lambda m: env.get(m.group(1), BASE_PATH if m.group(1) == "PATH" else ""),
        value,
    )


def _env_pairs(arg: str) -> list[tuple[str, str]]:
    words = shlex.split(arg)
    if words and "=" not in words[0]:  # legacy ENV KEY value
        return [(words[0], " ".join(words[1:]))]
    return [tuple(w.split("=", 1)) for w in words]  # type: ignore[misc]


def _record_run(stage: Stage, command: str) -> None:
    for part in re.split(r"&&|;", command):
        try:
            words = shlex.split(part)
        except ValueError:
            continue
        if not words:
            continue
        tool, args = words[0], words[1:]
        if tool == "install" and "-d" in args:
            owner = "root"
            paths: list[str] = []
            it = iter(args)
            for a in it:
                if a in ("-o", "--owner"):
                    owner = next(it)
                elif a in ("-g", "--group", "-m", "--mode"):
                    next(it)
                elif a.startswith("-"):
                    continue
                else:
                    paths.append(a)
            for p in paths:
                stage.dirs[p] = MadeDir(p, owner, not stage.user_seen)
        elif tool == "mkdir":
            for p in (a for a in args if not a.startswith("-")):
                stage.dirs.setdefault(p, MadeDir(p, stage.user, not stage.user_seen))
        elif tool == "chown":
            rest = [a for a in args if not a.startswith("-")]
            if len(rest) >= 2:
                owner = rest[0].split(":")[0]
                for p in rest[1:]:
                    if p in stage.dirs:
                        stage.dirs[p] = MadeDir(p, owner, not stage.user_seen)
        elif tool == "useradd" and ({"-m", "--create-home"} & set(args)):
            name = args[-1]
            home = f"/home/{name}"
            for i, a in enumerate(args[:-1]):
                if a in ("-d", "--home-dir"):
                    home = args[i + 1]
            stage.dirs[home] = MadeDir(home, name, not stage.user_seen)


def parse_dockerfile(text: str) -> list[Stage]:
    """The stages of a Dockerfile, each with what the deploy tests need of it."""
    stages: list[Stage] = []
    for line in _logical_lines(text):
        word, _, arg = line.partition(" ")
        op = word.upper()
        if op == "FROM":
            parts = arg.split()
            name = parts[2] if len(parts) >= 3 and parts[1].upper() == "AS" else None
            stages.append(Stage(parts[0], name))
            continue
        if not stages:
            continue  # ARG before the first FROM
        st = stages[-1]
        st.instructions.append((op, arg))
        if op == "ENV":
            for k, v in _env_pairs(arg):
                st.env[k] = _expand(v, st.env)
        elif op == "USER":
            st.user = arg.strip()
            st.user_seen = True
        elif op == "CMD":
            st.cmd = _exec_form(arg)
        elif op == "ENTRYPOINT":
            st.entrypoint = _exec_form(arg)
        elif op == "WORKDIR":
            st.workdir = arg.strip()
            st.dirs.setdefault(st.workdir, MadeDir(st.workdir, st.user, not st.user_seen))
        elif op == "RUN":
            _record_run(st, arg)
    return stages


# ---------------------------------------------------------------- .dockerignore
def dockerignore_patterns(text: str) -> list[str]:
    return [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]


def _regex(pattern: str) -> re.Pattern[str]:
    """Docker's pattern syntax (Go filepath.Match plus ``**``): ``*`` stays in one segment."""
    out = ""
    i = 0
    while i < len(pattern):
        c = pattern[i]
        if pattern.startswith("**/", i):
            out += "(?:.*/)?"
            i += 3
            continue
        if pattern.startswith("**", i):
            out += ".*"
            i += 2
            continue
        if c == "*":
            out += "[^/]*"
        elif c == "?":
            out += "[^/]"
        elif c == "[":
            j = pattern.index("]", i)
            out += "[" + pattern[i + 1 : j].replace("!", "^", 1) + "]"
            i = j
        else:
            out += re.escape(c)
        i += 1
    return re.compile(out + r"\Z")


def _match(pattern: str, path: str) -> bool:
    rx = _regex(pattern.strip("/"))
    parts = path.split("/")
    # a pattern matches the path or one of its parent directories (whose contents go too)
    return any(rx.match("/".join(parts[:k])) for k in range(1, len(parts) + 1))


def dockerignored(patterns: list[str], path: str) -> bool:
    """Whether ``path`` (relative to the context) is left out; the last match wins."""
    out = False
    for p in patterns:
        if p.startswith("!"):
            if _match(p[1:], path):
                out = False
        elif _match(p, path):
            out = True
    return out


def read(path: Path) -> str:
    return path.read_text()
