"""Worker settings, read from the environment (prefix ``FABLOOP_WORKER_``) at the edge only.

Command-line flags override the environment: the CLI builds a :class:`WorkerSettings` from the keyword
arguments it was given, and pydantic-settings fills the rest from ``FABLOOP_WORKER_*`` variables.
Everything below the CLI receives the frozen settings object, never the environment.
"""

from __future__ import annotations

import os
import socket

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from service.schemas import EvaluatorKind


def default_worker_name() -> str:
    """``<hostname>/<pid>``: unique per process on a lab network."""
    return f"{socket.gethostname()}/{os.getpid()}"


class WorkerSettings(BaseSettings):
    """Configuration of one worker daemon.

    Attributes:
        server_url: Base URL of the fabloop server, e.g. ``http://lab-server:8000`` (``/api/v1`` is added).
        token: Worker API token (sent as ``Authorization: Bearer``; never logged).
        concurrency: Robots tuned in parallel (one thread and one evaluator each).
        evaluator: ``sim`` (PyBullet), ``manual`` (operator at a test stand) or ``command`` (a program).
        command: Program and arguments of the ``command`` evaluator (shell-style quoting).
        command_timeout_s: Longest a ``command`` evaluation may take before it fails, s.
        station: Test stand recorded in real trials' provenance.
        operator: Person recorded in real trials' provenance (manual and command evaluators).
        name: Worker name sent with claims (default ``<hostname>/<pid>``; a slot suffix is added).
        campaign_id: Only claim robots of this campaign.
        once: Tune at most one robot per slot, then exit (also exits when nothing is ready).
        sim_steps: Control steps per simulated episode (default: the simulator's 401).
        episode_s: How long an operator runs the gait on the stand (manual evaluator), s (default: the
            simulator's episode, 20.05 s, so real and simulated distances compare).
        idle_s: Mean wait before asking again when nothing is ready, s (jittered ±50 %).
        backoff_max_s: Cap of the exponential backoff while the server is unreachable, s.
        request_timeout_s: Upper bound of one HTTP request, s (per claim it is also kept below lease/2).
        sync_every: Contextual campaigns: take in sibling robots' new trials every this many trials.
        shutdown_grace_s: On SIGTERM, how long to keep trying to post a finished trial and release, s.
        log_json: Structured logs as one JSON object per line (default: human-readable).
        log_level: ``DEBUG``, ``INFO``, ``WARNING``...
        progress: Live progress line per robot on stderr (only shown on a terminal).
    """

    model_config = SettingsConfigDict(env_prefix="FABLOOP_WORKER_", extra="ignore")

    server_url: str
    token: SecretStr
    concurrency: int = Field(default=1, ge=1, le=64)
    evaluator: EvaluatorKind = "sim"
    command: str | None = None
    command_timeout_s: float = Field(default=600.0, gt=0, le=7 * 86_400)
    station: str | None = Field(default=None, max_length=200)
    operator: str | None = Field(default=None, max_length=200)
    name: str = Field(default_factory=default_worker_name, min_length=1, max_length=180)
    campaign_id: int | None = Field(default=None, ge=1)
    once: bool = False
    sim_steps: int | None = Field(default=None, ge=1, le=100_000)
    episode_s: float | None = Field(default=None, gt=0, le=86_400)
    idle_s: float = Field(default=2.0, gt=0, le=3600)
    backoff_max_s: float = Field(default=30.0, gt=0, le=3600)
    request_timeout_s: float = Field(default=10.0, gt=0, le=600)
    sync_every: int = Field(default=3, ge=1, le=10_000)
    shutdown_grace_s: float = Field(default=15.0, ge=0, le=3600)
    log_json: bool = False
    log_level: str = "INFO"
    progress: bool = True

    @field_validator("server_url")
    @classmethod
    def _http_url(cls, v: str) -> str:
        v = v.strip().rstrip("/")
        if not (v.startswith("http://") or v.startswith("https://")):
            raise ValueError(f"server_url must start with http:// or https://, got {v!r}")
        return v

    @field_validator("token")
    @classmethod
    def _non_empty_token(cls, v: SecretStr) -> SecretStr:
        if not v.get_secret_value().strip():
            raise ValueError("token must not be empty")
        return v

    @field_validator("log_level")
    @classmethod
    def _level(cls, v: str) -> str:
        v = v.upper()
        if v not in {"DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"}:
            raise ValueError(f"log_level must be DEBUG, INFO, WARNING, ERROR or CRITICAL, got {v!r}")
        return v

    @model_validator(mode="after")
    def _consistent(self) -> WorkerSettings:
        if self.evaluator == "command" and not (self.command and self.command.strip()):
            raise ValueError("the command evaluator needs --command 'program args'")
        if self.evaluator == "manual" and self.concurrency != 1:
            raise ValueError("the manual evaluator talks to one operator: use --concurrency 1")
        return self
