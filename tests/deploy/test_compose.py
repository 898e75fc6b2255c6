"""docker-compose.yml and the Dockerfile, checked without a Docker engine.

The file must parse; every ``fabloop`` command it (and the runbook) names must exist with the options it
passes; every ``FABLOOP_*`` variable it sets must be a real setting of the process that reads it; the
required secrets must fail fast (``${VAR:?message}``) and, once given, produce valid settings.
"""

from __future__ import annotations

import functools
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from compose_file import (
    COMPOSE_FILE,
    ROOT,
    MissingVariable,
    all_strings,
    command_path,
    environment,
    interpolate,
    load,
    raw,
    references,
)

from service.config import Settings
from workers.config import WorkerSettings

FABLOOP = str(Path(sys.executable).parent / "fabloop")
SECRETS = {"POSTGRES_PASSWORD": "s3cret-pw", "FABLOOP_WORKER_TOKEN": "fbl_" + "x" * 43}
#: Services built from our image (their command is a ``fabloop`` sub-command: ENTRYPOINT ["fabloop"]).
FABLOOP_SERVICES = ("migrate", "api", "worker")
RUNBOOK = ROOT / "docs" / "runbook.md"
README = ROOT / "README.md"


@functools.cache
def fabloop_help(*path: str) -> tuple[int, str]:
    """``fabloop <path> --help``: exit status and output."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "COLUMNS": "200", "TERM": "dumb", "NO_COLOR": "1"}
    out = subprocess.run([FABLOOP, *path, "--help"], capture_output=True, text=True, timeout=120, env=env)
    return out.returncode, out.stdout + out.stderr


def _compose() -> dict:
    return load(SECRETS)


def test_file_parses_and_has_the_services() -> None:
    doc = raw()
    assert isinstance(doc, dict)
    assert set(doc["services"]) >= {"db", "migrate", "api", "worker"}
    for name in FABLOOP_SERVICES:
        svc = doc["services"][name]
        assert svc.get("image") or svc.get("build"), f"{name} names no image"
        assert isinstance(svc["command"], list), f"{name}: use the exec form for the command"


def test_postgres_has_a_pg_isready_health_check_and_a_volume() -> None:
    db = _compose()["services"]["db"]
    test = db["healthcheck"]["test"]
    assert "pg_isready" in " ".join(test)
    assert db["volumes"], "the database needs a volume to survive a container restart"
    assert set(environment(db)) >= {"POSTGRES_PASSWORD", "POSTGRES_USER", "POSTGRES_DB"}


def test_migration_runs_once_before_the_replicas() -> None:
    services = _compose()["services"]
    migrate, api = services["migrate"], services["api"]
    assert migrate["command"][:2] == ["db", "upgrade"]
    assert migrate.get("restart") == "no"
    assert migrate["depends_on"]["db"]["condition"] == "service_healthy"
    assert api["depends_on"]["migrate"]["condition"] == "service_completed_successfully"
    assert api["depends_on"]["db"]["condition"] == "service_healthy"
    assert "--no-migrate" in api["command"], "replicas must not migrate on start (`migrate` did, once)"


def test_two_api_replicas_on_one_database_and_scalable_workers() -> None:
    services = _compose()["services"]
    api, worker = services["api"], services["worker"]
    assert int(api["deploy"]["replicas"]) >= 2
    assert (
        environment(api)["FABLOOP_DATABASE_URL"] == environment(services["migrate"])["FABLOOP_DATABASE_URL"]
    )
    assert "postgresql" in environment(api)["FABLOOP_DATABASE_URL"]
    # `--scale worker=N` needs no fixed container name and no fixed host port.
    for svc in (api, worker):
        assert "container_name" not in svc
    assert "ports" not in worker
    for port in api.get("ports", []):
        host = str(port).rsplit(":", 1)[0]
        assert "-" in host or not host, f"a fixed host port {port!r} cannot be shared by replicas"
    assert worker["depends_on"]["api"]["condition"] == "service_healthy"
    assert environment(worker)["FABLOOP_WORKER_SERVER_URL"].startswith("http://api:")


def test_every_command_named_exists_with_its_options() -> None:
    services = _compose()["services"]
    checked = []
    for name in FABLOOP_SERVICES:
        path, options = command_path(services[name]["command"])
        code, text = fabloop_help(*path)
        assert code == 0, f"`fabloop {' '.join(path)} --help` exited {code}:\n{text[-1500:]}"
        for option in options:
            assert option in text, f"service {name}: `fabloop {' '.join(path)}` has no option {option}"
        checked.append(path)
    assert ["serve"] in checked and ["worker"] in checked and ["db", "upgrade"] in checked


def _documented_runs() -> list[tuple[str, list[str]]]:
    """``docker compose run --rm <service> <args>`` lines in the compose file and the runbook."""
    texts = [COMPOSE_FILE.read_text()] + ([RUNBOOK.read_text()] if RUNBOOK.exists() else [])
    out = []
    for text in texts:
        for m in re.finditer(r"docker compose run --rm (\w+) ([^\n`#|&;]+)", text):
            out.append((m.group(1), shlex.split(m.group(2))))
    return out


def test_documented_bootstrap_commands_exist() -> None:
    runs = _documented_runs()
    assert any(svc == "api" and args[:2] == ["token", "create"] and "--role" in args for svc, args in runs), (
        "document how to bootstrap tokens: docker compose run --rm api token create --role worker"
    )
    for service, args in runs:
        assert service in FABLOOP_SERVICES, f"`docker compose run {service}` is not one of our services"
        path, options = command_path(args)
        code, text = fabloop_help(*path)
        assert code == 0, f"`fabloop {' '.join(path)} --help` exited {code}:\n{text[-1500:]}"
        for option in options:
            assert option in text, f"`fabloop {' '.join(path)}` has no option {option}"


def test_every_fabloop_variable_is_a_real_setting() -> None:
    server_fields = set(Settings.model_fields)
    worker_fields = set(WorkerSettings.model_fields)
    services = raw()["services"]
    seen = 0
    for name in FABLOOP_SERVICES:
        for key in environment(services[name]):
            if not key.startswith("FABLOOP_"):
                assert key.endswith("_NUM_THREADS"), f"{name}: unexpected variable {key}"
                continue
            seen += 1
            if name == "worker":
                assert key.startswith("FABLOOP_WORKER_"), f"worker: {key} is not a worker setting"
                assert key.removeprefix("FABLOOP_WORKER_").lower() in worker_fields, (
                    f"worker: no setting {key}"
                )
            else:
                assert key.removeprefix("FABLOOP_").lower() in server_fields, f"{name}: no setting {key}"
    assert seen >= 5


def test_required_secrets_fail_fast() -> None:
    text = COMPOSE_FILE.read_text()
    refs = references(text)
    for secret in SECRETS:
        ops = [op for name, op, _ in refs if name == secret]
        assert ops, f"{secret} is not used"
        assert all(op == ":?" for op in ops), (
            f"every use of {secret} must be ${{{secret}:?message}}, got {ops}"
        )
    for secret in SECRETS:
        env = {k: v for k, v in SECRETS.items() if k != secret}
        with pytest.raises(MissingVariable, match=secret):
            load(env)
        with pytest.raises(MissingVariable, match=secret):
            load({**env, secret: ""})  # `:?` also refuses an empty value


def test_interpolated_values_are_valid_settings() -> None:
    services = _compose()["services"]
    for name in ("migrate", "api"):
        fabloop_env = {
            k.removeprefix("FABLOOP_").lower(): v
            for k, v in environment(services[name]).items()
            if k.startswith("FABLOOP_")
        }
        settings = Settings(**fabloop_env)
        assert settings.url == "postgresql+psycopg://fabloop:s3cret-pw@db:5432/fabloop"
        assert settings.reaper_enabled
    worker_env = {
        k.removeprefix("FABLOOP_WORKER_").lower(): v
        for k, v in environment(services["worker"]).items()
        if k.startswith("FABLOOP_WORKER_")
    }
    settings = WorkerSettings(**worker_env)
    assert settings.token.get_secret_value() == SECRETS["FABLOOP_WORKER_TOKEN"]
    assert settings.server_url == "http://api:8000"
    # Nothing is left uninterpolated and the healthcheck's $$ escapes became single dollars.
    doc = _compose()
    shell_evaluated = doc["services"]["db"].pop("healthcheck")["test"]
    assert not any("${" in s for s in all_strings(doc))
    assert "$${POSTGRES_USER}" in COMPOSE_FILE.read_text()
    assert "${POSTGRES_USER}" in " ".join(shell_evaluated)


def test_interpolation_helper_follows_compose_semantics() -> None:
    env = {"A": "1", "E": ""}
    assert interpolate("${A} $A ${B:-x} ${E:-d} ${E-d} ${A:+y} $$A", env) == "1 1 x d  y $A"
    with pytest.raises(MissingVariable, match="B: need B"):
        interpolate("${B:?need B}", env)
    assert interpolate("${E?fine}", env) == ""


def test_dockerfile_builds_every_package_and_runs_fabloop() -> None:
    text = (ROOT / "Dockerfile").read_text()
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    packages = [p.rstrip("*") for p in project["tool"]["setuptools"]["packages"]["find"]["include"]]
    for package in packages:
        assert re.search(rf"^COPY {package} ", text, re.M), f"the Dockerfile does not copy {package}/"
    assert re.search(r"^COPY pyproject\.toml README\.md", text, re.M), "pyproject's readme must be copied"
    assert 'ENTRYPOINT ["fabloop"]' in text
    assert re.search(r"^USER (?!root)\S+", text, re.M), "the image must not run as root"


def _runbook_fabloop_commands(doc: Path = RUNBOOK) -> list[list[str]]:
    """Every ``fabloop …`` command line in a document's shell blocks (continuations joined)."""
    text = doc.read_text()
    blocks = re.findall(r"```bash\n(.*?)```", text, re.S)
    out = []
    for block in blocks:
        for line in block.replace("\\\n", " ").splitlines():
            lex = shlex.shlex(line, posix=True, punctuation_chars=True)
            lex.whitespace_split = True
            tokens = list(lex)  # comments dropped, quotes honoured, operators split off
            parts: list[list[str]] = [[]]
            for token in tokens:
                if token in ("&&", "||", ";", "|", "&", ">", ">>", "<"):
                    parts.append([])
                else:
                    parts[-1].append(token)
            for words in parts:
                while words and re.match(r"^[A-Z_]+=", words[0]):
                    words.pop(0)  # VAR=value prefixes
                if words and words[0] == "fabloop":
                    out.append(words[1:])
    return out


@pytest.mark.parametrize("doc", [RUNBOOK, README], ids=["runbook", "readme"])
def test_documented_commands_exist_with_their_options(doc: Path) -> None:
    commands = _runbook_fabloop_commands(doc)
    assert len(commands) >= 10
    for args in commands:
        path, options = command_path(args)
        code, text = fabloop_help(*path)
        assert code == 0, f"{doc.name}: `fabloop {' '.join(path)} --help` exited {code}:\n{text[-1500:]}"
        for option in options:
            assert option in text, f"{doc.name}: `fabloop {' '.join(path)}` has no option {option}"
