"""A user program as the evaluator: the hook for a real robot's driver (or any external simulator).

The program is started once per trial. It reads one JSON object on stdin::

    {"morphology": {"leg_scale_front": 1.0, ...}, "controller": {"cpg_freq": 20.0, ...},
     "trial": {"campaign_id": 1, "robot_id": 7, "index": 3, "n_trials": 30}}

and prints the reward on stdout, either as a bare number or as a JSON object
``{"reward": 0.42, "dx": 0.43, ...}`` whose other numeric entries become the trial's metrics (an optional
``"provenance"`` object overrides the default ``{"kind": "real", "station": ...}``). If the output is
not a single value, the last non-empty line is used. A non-zero exit, a timeout or unreadable output
fails the trial (:class:`EvaluationFailed`); the worker then releases the robot.
"""

from __future__ import annotations

import json
import math
import os
import shlex
import signal
import subprocess
import threading
import time
from typing import Any

from pydantic import ValidationError

from service.schemas import Provenance
from workers.evaluators.base import EvaluationFailed, TrialAborted, TrialOutcome, TrialSpec, finite_metrics

#: Most stdout/stderr kept in an error message, characters.
_TAIL = 300


def parse_reward_output(stdout: str) -> tuple[float, dict[str, Any]]:
    """The reward and the rest of the JSON object printed by a command.

    Args:
        stdout: What the program printed.

    Returns:
        ``(reward, extra)``: ``extra`` is the JSON object minus ``reward`` (empty for a bare number).

    Raises:
        EvaluationFailed: nothing, or nothing that is a finite reward, was printed.
    """
    text = stdout.strip()
    if not text:
        raise EvaluationFailed('the command printed nothing; expected a number or {"reward": x}')
    candidates = [text]
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if len(lines) > 1:
        candidates.append(lines[-1])
    for candidate in candidates:
        try:
            value = json.loads(candidate)
        except ValueError:
            continue
        extra: dict[str, Any] = {}
        if isinstance(value, dict):
            extra = {k: v for k, v in value.items() if k != "reward"}
            value = value.get("reward")
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise EvaluationFailed(f"the command's reward is not a finite number: {candidate[:_TAIL]!r}")
        return float(value), extra
    raise EvaluationFailed(f"the command's output is not a number or a JSON object: {text[-_TAIL:]!r}")


class CommandEvaluator:
    """Runs ``command`` once per trial, parameters as JSON on stdin, reward from stdout.

    Args:
        command: Program and arguments, shell-style quoted (no shell is used).
        timeout_s: Longest a trial may take; the program's process group is killed after it.
        station: Test stand recorded in the provenance.
        operator: Person recorded in the provenance.
    """

    def __init__(
        self,
        command: str,
        *,
        timeout_s: float = 600.0,
        station: str | None = None,
        operator: str | None = None,
    ) -> None:
        self.argv = shlex.split(command)
        if not self.argv:
            raise ValueError("the command evaluator needs a program to run")
        self.timeout_s = float(timeout_s)
        self.station = station
        self.operator = operator

    def _payload(self, trial: TrialSpec) -> str:
        return json.dumps(
            {
                "morphology": trial.named_morphology(),
                "controller": trial.named_controller(),
                "trial": {
                    "campaign_id": trial.campaign_id,
                    "robot_id": trial.robot_id,
                    "index": trial.index,
                    "n_trials": trial.n_trials,
                    "number": trial.position,
                },
            }
        )

    def evaluate(self, trial: TrialSpec, *, cancel: threading.Event) -> TrialOutcome:
        """Run the program on ``trial``.

        Raises:
            EvaluationFailed: non-zero exit, timeout, or output without a finite reward.
            TrialAborted: ``cancel`` was set while the program ran (it is killed).
        """
        if cancel.is_set():
            raise TrialAborted("cancelled before the command started")
        started = time.monotonic()
        try:
            proc = subprocess.Popen(
                self.argv,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                start_new_session=True,
            )
        except OSError as exc:
            raise EvaluationFailed(f"cannot start {self.argv[0]!r}: {exc}") from exc
        payload: str | None = self._payload(trial)
        try:
            while True:
                try:
                    stdout, stderr = proc.communicate(input=payload, timeout=0.1)
                    break
                except subprocess.TimeoutExpired:
                    payload = None  # sent with the first call
                    if cancel.is_set():
                        _kill_group(proc)
                        raise TrialAborted("cancelled while the command ran; it was killed") from None
                    if time.monotonic() - started > self.timeout_s:
                        _kill_group(proc)
                        raise EvaluationFailed(
                            f"the command ran longer than {self.timeout_s:g} s; killed"
                        ) from None
        except BaseException:
            _kill_group(proc)
            raise
        wall_s = time.monotonic() - started
        if proc.returncode != 0:
            raise EvaluationFailed(
                f"the command exited with status {proc.returncode}: {(stderr or stdout or '').strip()[-_TAIL:]!r}"
            )
        reward, extra = parse_reward_output(stdout)
        provenance = Provenance(kind="real", station=self.station, operator=self.operator)
        if isinstance(extra.get("provenance"), dict):
            try:
                provenance = Provenance.model_validate(extra["provenance"])
            except ValidationError as exc:
                raise EvaluationFailed(f"the command's provenance is invalid: {exc}") from exc
        return TrialOutcome(
            reward=reward, provenance=provenance, metrics=finite_metrics(extra), wall_s=wall_s
        )

    def close(self) -> None:
        """Nothing to free (each trial's process is gone when it returns)."""


def _kill_group(proc: subprocess.Popen[str]) -> None:
    """SIGKILL the program and everything it started, then reap it."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            proc.kill()
    try:
        proc.communicate(timeout=5)
    except (subprocess.TimeoutExpired, ValueError, OSError):
        pass
