"""Talking to a running fabloop server from the CLI: the options, the HTTP client, one-line errors.

Every command that calls the server goes through :func:`client` and :func:`answer`: a server that
cannot be reached, a refused token or any error answer (the server's ``{"code", "message"}`` body,
``service.schemas.ErrorBody``) is one line on stderr and a non-zero exit, never a traceback. Exit codes: 1 for
what the server (or the network) said, 2 for input refused here before anything was sent.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Annotated, Any, NoReturn

import typer

JsonOption = Annotated[bool, typer.Option("--json", help="Print one JSON object.")]
ServerOption = Annotated[str, typer.Option("--server", envvar="FABLOOP_SERVER", help="Server URL.")]
TokenOption = Annotated[str | None, typer.Option("--token", envvar="FABLOOP_TOKEN", help="Staff API token.")]
DEFAULT_SERVER = "http://127.0.0.1:8000"

#: What to add to a refusal of the token itself.
_TOKEN_HINTS = {
    401: "check --token or FABLOOP_TOKEN",
    403: "this needs a staff token (fabloop token create --role staff)",
}


def fail(message: str, code: int = 1) -> NoReturn:
    """Print ``message`` as one line on stderr and exit with ``code``."""
    typer.echo(" ".join(str(message).split()), err=True)
    raise typer.Exit(code)


@contextlib.contextmanager
def client(server: str, token: str | None) -> Iterator[Any]:
    """An ``httpx.Client`` on ``server`` with the bearer token; an unreachable server is one line, exit 1."""
    import httpx

    if not token:
        fail("a staff token is needed: --token or FABLOOP_TOKEN", 2)
    try:
        with httpx.Client(base_url=server, headers={"Authorization": f"Bearer {token}"}, timeout=30) as c:
            yield c
    except (httpx.TransportError, httpx.InvalidURL) as exc:
        fail(
            f"cannot reach the fabloop server at {server} ({type(exc).__name__}: {exc}); is "
            "`fabloop serve` running there? (--server or FABLOOP_SERVER)"
        )


def refusal(response: Any) -> str:
    """The one line that says why the server refused ``response`` (its message and code)."""
    status = response.status_code
    try:
        body = response.json()
        line = f"{status} {body['code']}: {body['message']}"
    except (ValueError, KeyError, TypeError):
        line = f"{status}: {response.text[:300] or response.reason_phrase}"
    hint = _TOKEN_HINTS.get(status)
    return f"the server refused: {line}" + (f" ({hint})" if hint else "")


def checked(response: Any) -> Any:
    """``response`` if it is a success; otherwise :func:`refusal` as one line and exit 1."""
    if response.status_code >= 400:
        fail(refusal(response))
    return response


def answer(response: Any) -> Any:
    """The JSON body of a successful answer; an error answer, or one that is not JSON, is one line."""
    checked(response)
    try:
        return response.json()
    except ValueError:
        fail(f"the server at {response.request.url} did not answer JSON; is it a fabloop server?")
