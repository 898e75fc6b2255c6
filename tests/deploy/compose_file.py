"""Reading docker-compose.yml without Docker: YAML, variable interpolation as Compose does it, commands.

Compose interpolation (compose-spec "Interpolation"): ``$VAR`` / ``${VAR}`` (empty if unset),
``${VAR:-default}`` / ``${VAR-default}``, ``${VAR:?message}`` / ``${VAR?message}`` (an error naming the
message), ``${VAR:+alt}`` / ``${VAR+alt}``, and ``$$`` for a literal ``$``. Enough of it is implemented here
to check that the file fails fast on a missing secret and that the values it produces are valid.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[2]
COMPOSE_FILE = ROOT / "docker-compose.yml"

_VAR = re.compile(r"\$(?:\$|\{(?P<braced>[^}]*)\}|(?P<bare>[A-Za-z_][A-Za-z0-9_]*))")
_BRACED = re.compile(r"^(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:?[-?+])(?P<arg>.*))?$", re.S)


class MissingVariable(Exception):
    """A ``${VAR:?message}`` whose variable is unset (or empty, with the colon)."""


def references(text: str) -> list[tuple[str, str | None, str | None]]:
    """Every ``(name, operator, argument)`` referenced in ``text`` (``$$`` escapes skipped)."""
    out = []
    for m in _VAR.finditer(text):
        if m.group(0) == "$$":
            continue
        if m.group("bare"):
            out.append((m.group("bare"), None, None))
            continue
        b = _BRACED.match(m.group("braced") or "")
        if b is None:
            raise ValueError(f"invalid interpolation {m.group(0)!r}")
        out.append((b.group("name"), b.group("op"), b.group("arg")))
    return out


def interpolate(text: str, env: dict[str, str]) -> str:
    """Substitute variables in ``text`` like Compose; raise :class:`MissingVariable` on ``:?``/``?``."""

    def sub(m: re.Match[str]) -> str:
        if m.group(0) == "$$":
            return "$"
        if m.group("bare"):
            return env.get(m.group("bare"), "")
        b = _BRACED.match(m.group("braced") or "")
        if b is None:
            raise ValueError(f"invalid interpolation {m.group(0)!r}")
        name, op, arg = b.group("name"), b.group("op"), b.group("arg") or ""
        value = env.get(name)
        unset = value is None or (op is not None and op.startswith(":") and value == "")
        if op in (":-", "-"):
            return interpolate(arg, env) if unset else str(value)
        if op in (":?", "?"):
            if unset:
                raise MissingVariable(f"{name}: {arg}")
            return str(value)
        if op in (":+", "+"):
            return "" if unset else interpolate(arg, env)
        return "" if value is None else value

    return _VAR.sub(sub, text)


def _walk(node: Any, fn: Any) -> Any:
    if isinstance(node, dict):
        return {k: _walk(v, fn) for k, v in node.items()}
    if isinstance(node, list):
        return [_walk(v, fn) for v in node]
    if isinstance(node, str):
        return fn(node)
    return node


def raw() -> dict[str, Any]:
    """The YAML document as written (anchors and merge keys resolved by the YAML loader)."""
    return yaml.safe_load(COMPOSE_FILE.read_text())


def load(env: dict[str, str]) -> dict[str, Any]:
    """The document with every string interpolated from ``env`` (Compose's view of it)."""
    return _walk(raw(), lambda s: interpolate(s, env))


def all_strings(node: Any) -> list[str]:
    """Every string value in the document (keys excluded)."""
    out: list[str] = []
    _walk(node, lambda s: out.append(s) or s)
    return out


def environment(service: dict[str, Any]) -> dict[str, str]:
    """A service's ``environment`` as a mapping (Compose accepts a mapping or a ``KEY=VALUE`` list)."""
    env = service.get("environment") or {}
    if isinstance(env, list):
        return dict(item.split("=", 1) if "=" in item else (item, "") for item in env)
    return {str(k): "" if v is None else str(v) for k, v in env.items()}


def command_path(command: list[str]) -> tuple[list[str], list[str]]:
    """Split ``["db", "upgrade", "--x", "1"]`` into the sub-command path and the options named."""
    path: list[str] = []
    for token in command:
        if token.startswith("-"):
            break
        path.append(token)
    options = [t.split("=", 1)[0] for t in command if t.startswith("--")]
    return path, options
