"""``/docs``: the API's Swagger UI, served by this server under the dashboard's Content-Security-Policy.

FastAPI's own page loads Swagger UI from a CDN (a lab network may have no internet) and starts it with
an inline script, which ``script-src 'self'`` forbids. Here the Swagger UI build comes from the
fastapi-offline package's files (a maintained, recent bundle; README.md "Dependencies"), and the page and
its start-up script (``static/api-docs.js``) are ours, so nothing inline runs.
"""

from __future__ import annotations

import functools
from importlib.resources import files

from fastapi import APIRouter, HTTPException, Response
from fastapi.responses import HTMLResponse

from service.dashboard.security import HEADERS

#: Swagger UI's bundle and stylesheet, served under ``/docs/assets/``.
ASSETS = {"swagger-ui-bundle.js": "text/javascript", "swagger-ui.css": "text/css"}
#: The page's CSP: the dashboard's, with ``data:`` images (Swagger UI draws its icons from data URLs).
CSP = HEADERS["Content-Security-Policy"].replace("img-src 'self'", "img-src 'self' data:")

_PAGE = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>fabloop API</title>
<link rel="icon" href="/dashboard/static/favicon.svg">
<link rel="stylesheet" href="/docs/assets/swagger-ui.css">
</head>
<body>
<div id="swagger-ui"></div>
<script src="/docs/assets/swagger-ui-bundle.js"></script>
<script src="/dashboard/static/api-docs.js"></script>
</body>
</html>
"""

router = APIRouter(include_in_schema=False)


def _headers(**extra: str) -> dict[str, str]:
    return {**HEADERS, "Content-Security-Policy": CSP, **extra}


@router.get("/docs")
def docs_page() -> HTMLResponse:
    """The Swagger UI page of ``/openapi.json``."""
    return HTMLResponse(_PAGE, headers=_headers())


@functools.cache
def _asset(name: str) -> bytes:
    return (files("fastapi_offline") / "static" / name).read_bytes()


@router.get("/docs/assets/{name}")
def docs_asset(name: str) -> Response:
    """One of the Swagger UI files (404 for any other name)."""
    media_type = ASSETS.get(name)
    if media_type is None:
        raise HTTPException(status_code=404, detail=f"no docs asset {name!r}")
    return Response(
        _asset(name), media_type=media_type, headers=_headers(**{"Cache-Control": "max-age=86400"})
    )
