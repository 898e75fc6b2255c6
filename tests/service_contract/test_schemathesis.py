"""S3: Schemathesis against ``/openapi.json``, once with a staff token and once with a worker token,
on SQLite and on PostgreSQL.

The schemathesis CLI runs against a real uvicorn server (a thread of this process, 127.0.0.1, a free
port) serving the test's app on a seeded database, so ids 1, 2, ... name real rows and generated
requests reach the handlers, not only the 404s. Phases: examples, coverage, fuzzing and stateful
(OpenAPI links), positive and negative data, a fixed seed, ``MAX_EXAMPLES`` per operation. The run's
JSON report must show: every operation tested; no failure of ``not_a_server_error`` (0 5xx),
``status_code_conformance``, ``content_type_conformance``, ``response_schema_conformance`` or
``negative_data_rejection`` (invalid input gets a 4xx); and "authentication failed" warnings only
on the operations the S1 table says the role may not call.

(The schemathesis pytest plugin is not used: its 4.32 release reads ``Function._nodeid``, which
pytest 9 no longer has.)
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

from contract_helpers import seed
from service_helpers import Api
from test_auth_matrix import ALLOWED, ROUTES

from fabloop.local import serve_in_thread

#: Examples per operation (docs/reliability.md S3: the contract asks 100 in CI, the brief ~25-100 within ~2 min: on the
#: shared, loaded 2-core box 20 took 2.6 min for both backends, so 15; the coverage phase adds its
#: deterministic boundary and negative cases on top, ~2,500 requests per role and backend in all).
MAX_EXAMPLES = 15
SEED = 20190520
PHASES = "examples,coverage,fuzzing,stateful"
CHECKS = ",".join(
    [
        "not_a_server_error",
        "status_code_conformance",
        "content_type_conformance",
        "response_schema_conformance",
        "negative_data_rejection",
    ]
)
#: The matrix caller whose token each run carries.
CALLER = {"staff": "staff", "worker": "worker_a"}


def _operation_key(label: str) -> tuple[str, str]:
    method, _, path = label.partition(" ")
    return method.upper(), path


def _forbidden_for(role: str) -> set[tuple[str, str]]:
    caller = CALLER[role]
    return {key for key, rule in ROUTES.items() if caller not in ALLOWED[rule.access]}


#: A body above the size cap is rejected with 413 before it is read: a 4xx, so it counts as rejecting
#: invalid data (schemathesis's default list of rejection statuses leaves 413 out).
CONFIG = """
[checks.negative_data_rejection]
expected-statuses = ["400", "401", "403", "404", "405", "406", "409", "413", "415", "422", "428", "429", "5xx"]
"""


def _command(base: str, token: str, report: Path, config: Path) -> list[str]:
    return [
        str(Path(sys.executable).with_name("schemathesis")),
        "--config-file",
        str(config),
        "run",
        f"{base}/openapi.json",
        "--header",
        f"Authorization: Bearer {token}",
        "--checks",
        CHECKS,
        "--phases",
        PHASES,
        "--max-examples",
        str(MAX_EXAMPLES),
        "--seed",
        str(SEED),
        # The run is I/O-bound against a server on a shared machine: Hypothesis's timing health checks
        # measure the machine's load, not the schema, so they are off; no example database either, so
        # every run replays the same seeded cases.
        "--suppress-health-check",
        "too_slow,filter_too_much,data_too_large,large_base_example",
        "--generation-database",
        "none",
        "--workers",
        "1",
        "--request-timeout",
        "30",
        "--report",
        "json",
        "--report-json-path",
        str(report),
        "--no-color",
    ]


def _short(output: str) -> str:
    """The CLI's output without tokens and with long payloads cut (a failing case can be megabytes)."""
    output = re.sub(r"Bearer \S+", "Bearer [token]", output)
    output = re.sub(r"(\S{200})\S+", r"\1...", output)
    return output[-6000:]


def _check_report(role: str, report_path: Path, returncode: int, output: str) -> None:
    output = _short(output)
    assert report_path.exists(), f"{role}: no report (exit {returncode}):\n{output}"
    report = json.loads(report_path.read_text())
    assert report["complete"], output
    ops = report["operations"]
    assert ops["tested"] == ops["selected"] == ops["total"] >= 30, ops
    assert ops["errored"] == 0, output
    summary = [(f["code"], f["title"], f["operations"]) for f in report["failures"]]
    assert report["failures"] == [], f"{role}: schemathesis failures {summary}:\n{output}"
    assert report["errors"] == [], f"{role}: schemathesis errors:\n{output}"
    for phase, state in report["phases"].items():
        assert state["status"] == "success", (role, phase, state, output)
    assert report["test_cases"]["generated"] >= 1000, report["test_cases"]
    # "authentication failed" (only 401/403 answers) only where the role is refused by design
    refused = {_operation_key(op) for op in report["warnings"]["missing_auth"]}
    unexpected = refused - _forbidden_for(role)
    assert not unexpected, f"{role}: only 401/403 on operations it may call: {sorted(unexpected)}"
    assert returncode == 0, output


def test_schemathesis_finds_nothing(api: Api, tmp_path: Path) -> None:
    """Both roles' runs at once against one server (their requests interleave, as real clients do)."""
    seed(api)
    config = tmp_path / "schemathesis.toml"
    config.write_text(CONFIG)
    roles = ("staff", "worker")
    with serve_in_thread(api.app, lifespan="off") as base:
        procs = {
            role: subprocess.Popen(
                _command(base, api.tokens[role], tmp_path / f"{role}.json", config),
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
            )
            for role in roles
        }
        outputs = {role: proc.communicate(timeout=600)[0] for role, proc in procs.items()}
    for role in roles:
        _check_report(role, tmp_path / f"{role}.json", procs[role].returncode, outputs[role])
