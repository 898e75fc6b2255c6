"""Documents a command downloads (an order sheet, a campaign export): to a file, a folder, or stdout."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import typer

from fabloop.cli.remote import fail


def write_out(content: bytes, out: str | None, default_name: str, what: str) -> None:
    """Write ``content`` to ``out``: a file, a folder (``default_name`` in it), ``-`` for stdout, or
    ``default_name`` in the working directory when ``out`` is not given."""
    if out == "-":
        typer.echo(content.decode("utf-8"), nl=not content.endswith(b"\n"))
        return
    path = Path(out) if out else Path(default_name)
    if path.is_dir():
        path = path / default_name
    try:
        path.write_bytes(content)
    except OSError as exc:
        fail(f"cannot write the {what} to {path}: {exc.strerror or exc}", 1)
    typer.echo(f"wrote the {what} to {path} ({len(content)} bytes)")


def suggested_name(response: Any, fallback: str) -> str:
    """The file name the server suggests (``Content-Disposition``), if it is a plain one, else ``fallback``."""
    found = re.search(r'filename="?([^";]+)"?', response.headers.get("content-disposition", ""))
    name = found.group(1).strip() if found else ""
    return name if re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]{0,120}", name) else fallback
