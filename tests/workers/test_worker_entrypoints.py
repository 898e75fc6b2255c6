"""The two entry points start, validate their settings and exit with a clear message."""

from __future__ import annotations

import os
import subprocess
import sys

from fabloop.local import THREAD_ENV, fabloop_executable


def _run(argv: list[str], **env: str) -> subprocess.CompletedProcess[str]:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("FABLOOP_WORKER_")}
    return subprocess.run(
        argv, capture_output=True, text=True, timeout=120, env={**clean, **THREAD_ENV, **env}
    )


def test_python_m_workers_rejects_missing_settings() -> None:
    out = _run([sys.executable, "-m", "workers"])
    assert out.returncode == 2
    assert "server_url" in out.stderr and "token" in out.stderr


def test_fabloop_worker_rejects_a_command_evaluator_without_a_command() -> None:
    out = _run(
        [fabloop_executable(), "worker", "--server", "http://127.0.0.1:9", "--evaluator", "command"],
        FABLOOP_WORKER_TOKEN="x",
    )
    assert out.returncode == 2 and "--command" in out.stderr


def test_a_revoked_or_wrong_token_is_fatal_not_a_retry_loop() -> None:
    # A server that answers 401 to everything: the worker must exit 2 at once rather than back off forever.
    import http.server
    import threading

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_POST(self) -> None:
            body = b'{"code": "invalid_token", "message": "unknown token"}'
            self.send_response(401)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args: object) -> None:
            pass

    server = http.server.HTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        out = _run(
            [
                sys.executable,
                "-m",
                "workers",
                "--server",
                f"http://127.0.0.1:{server.server_port}",
                "--log-json",
                "--json",
            ],
            FABLOOP_WORKER_TOKEN="fbl_wrong",
        )
    finally:
        server.shutdown()
    assert out.returncode == 2, out.stderr[-2000:]
    assert '"worker_fatal"' in out.stderr and "unknown token" in out.stderr
    assert "fbl_wrong" not in out.stderr + out.stdout  # the token is never logged
    assert '"exit_code": 2' in out.stdout
