"""Assembles a worker from its settings: logging, client, evaluators, display, signals; then runs it.

Shared by ``python -m workers`` and ``fabloop worker``.
"""

from __future__ import annotations

import logging
import sys
from typing import Any

from workers.config import WorkerSettings
from workers.evaluators import CommandEvaluator, ManualEvaluator, TrialEvaluator
from workers.logs import configure_logging, emit
from workers.loop import EvaluatorFactory, Worker
from workers.progress import SlotProgress


class _Stderr:
    """Writes to whatever ``sys.stderr`` is now (rich's live display swaps it while it runs)."""

    def write(self, text: str) -> int:
        return sys.stderr.write(text)

    def flush(self) -> None:
        sys.stderr.flush()


def make_evaluator_factory(settings: WorkerSettings) -> EvaluatorFactory:
    """A factory making one evaluator per slot, of the kind ``settings.evaluator`` names."""
    if settings.evaluator == "sim":
        from workers.evaluators.sim import SimTrialEvaluator

        return lambda: SimTrialEvaluator(n_control_steps=settings.sim_steps)
    if settings.evaluator == "manual":
        return lambda: ManualEvaluator(
            station=settings.station, operator=settings.operator, episode_s=settings.episode_s
        )
    if settings.evaluator == "command":
        assert settings.command is not None
        command = settings.command

        def command_factory() -> TrialEvaluator:
            return CommandEvaluator(
                command,
                timeout_s=settings.command_timeout_s,
                station=settings.station,
                operator=settings.operator,
            )

        return command_factory
    raise ValueError(f"unknown evaluator {settings.evaluator!r}")


def run_daemon(settings: WorkerSettings, *, install_signals: bool = True) -> tuple[int, dict[str, Any]]:
    """Run the worker until it stops.

    Args:
        settings: Worker settings.
        install_signals: Wire SIGTERM/SIGINT to the graceful stop (main thread only).

    Returns:
        ``(exit_code, summary)``: 0 after a normal or signalled stop, 2 after a fatal error (bad token,
        bad settings); the summary counts claims, trials and robot outcomes.
    """
    progress = SlotProgress(
        settings.concurrency, enabled=settings.progress and settings.evaluator != "manual"
    )
    configure_logging(json_lines=settings.log_json, level=settings.log_level, stream=_Stderr())
    from workers.client import ServiceClient

    client = ServiceClient.connect(
        settings.server_url, settings.token.get_secret_value(), timeout_s=settings.request_timeout_s
    )
    worker = Worker(client, settings, make_evaluator_factory(settings), progress=progress)
    if install_signals:
        worker.install_signal_handlers()
    try:
        code = worker.run()
    except Exception as exc:  # the daemon's last line of defence: log, then fail
        logging.getLogger("fabloop.worker").exception("worker_crashed")
        emit(logging.CRITICAL, "worker_crashed", error=repr(exc)[:500])
        code = 2
    finally:
        client.close()
    return code, worker.summary()


def format_summary(summary: dict[str, Any]) -> str:
    """One human-readable line of a worker's summary."""
    robots = summary.get("robots", {})
    parts = ", ".join(f"{k} {v}" for k, v in robots.items() if v) if isinstance(robots, dict) else ""
    line = (
        f"worker stopped: {summary.get('claims', 0)} claims, {summary.get('trials_posted', 0)} trials posted"
    )
    return line + (f" ({parts})" if parts else "")
