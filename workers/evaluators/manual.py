"""A real test stand run by an operator: the terminal shows the controller, the operator types the distance.

For each trial the operator sees the robot's morphology and the controller parameters with their names,
units and bounds, runs the gait on the stand, measures how far the robot walked along its heading (and,
optionally, how far it drifted sideways), and types the figures. Bad input is re-asked; ``q`` abandons
the trial (the worker then releases the robot). The reward follows the simulator's ``forward`` mode,
``dx - 0.1 |dy|`` (docs/algorithm.md §2), so real and simulated trials are on one scale.
"""

from __future__ import annotations

import getpass
import math
import os
import select
import threading
import time
from typing import IO

from service.schemas import ParamSpec, Provenance
from workers.evaluators.base import TrialAborted, TrialOutcome, TrialSpec

#: Weight of the lateral drift in the reward (the simulator's ``lateral_penalty``).
LATERAL_PENALTY = 0.1
#: Largest distance an operator may type, m (a typo guard, not physics).
MAX_DISTANCE_M = 100.0
QUIT_WORDS = frozenset({"q", "quit", "abort"})


class LineReader:
    """Reads lines from a stream, giving up when ``cancel`` is set (select on the file descriptor).

    Lines are split from raw ``os.read`` chunks so several lines typed (or piped) at once are not hidden
    in a Python buffer that ``select`` cannot see. Streams without a descriptor fall back to ``readline``.
    """

    def __init__(self, stream: IO[str]) -> None:
        self.stream = stream
        self._buffer = b""
        self._eof = False
        try:
            self._fd: int | None = stream.fileno()
        except (AttributeError, OSError, ValueError):
            self._fd = None

    def readline(self, cancel: threading.Event) -> str | None:
        """The next line without its newline, or ``None`` at end of input.

        Raises:
            TrialAborted: ``cancel`` was set while waiting.
        """
        if self._fd is None:
            if cancel.is_set():
                raise TrialAborted("cancelled while waiting for the operator")
            line = self.stream.readline()
            return None if line == "" else line.rstrip("\r\n")
        while b"\n" not in self._buffer and not self._eof:
            if cancel.is_set():
                raise TrialAborted("cancelled while waiting for the operator")
            ready, _, _ = select.select([self._fd], [], [], 0.2)
            if ready:
                chunk = os.read(self._fd, 4096)
                if chunk:
                    self._buffer += chunk
                else:
                    self._eof = True
        if b"\n" in self._buffer:
            raw, self._buffer = self._buffer.split(b"\n", 1)
        elif self._buffer:
            raw, self._buffer = self._buffer, b""
        else:
            return None
        return raw.decode("utf-8", errors="replace").rstrip("\r")


def _fmt(value: float) -> str:
    return f"{value:.4g}"


def _describe(params: tuple[ParamSpec, ...], values: tuple[float, ...]) -> list[str]:
    width = max(len(p.name) for p in params)
    lines = []
    for p, v in zip(params, values, strict=True):
        unit = f" {p.unit}" if p.unit else ""
        lines.append(
            f"    {p.name:<{width}}  {_fmt(v):>10}{unit:<7}  (range {_fmt(p.low)} .. {_fmt(p.high)})"
        )
    return lines


class ManualEvaluator:
    """The operator runs each trial on the stand and types the measured distance.

    Args:
        station: Test-stand name recorded in the provenance.
        operator: Operator name recorded in the provenance (default: the login name).
        stdin: Where the operator types (default ``sys.stdin``).
        stdout: Where the prompts go (default ``sys.stdout``).
    """

    def __init__(
        self,
        *,
        station: str | None = None,
        operator: str | None = None,
        stdin: IO[str] | None = None,
        stdout: IO[str] | None = None,
    ) -> None:
        import sys

        self.station = station or ""
        self.operator = operator or _login_name()
        self._in = LineReader(stdin or sys.stdin)
        self._out = stdout or sys.stdout

    def _say(self, text: str) -> None:
        self._out.write(text + "\n")
        self._out.flush()

    def _ask_number(self, prompt: str, cancel: threading.Event, *, optional: bool) -> float:
        while True:
            self._out.write(prompt)
            self._out.flush()
            line = self._in.readline(cancel)
            if line is None:
                raise TrialAborted("the operator's input ended")
            text = line.strip()
            if text.lower() in QUIT_WORDS:
                raise TrialAborted("the operator abandoned the trial")
            if optional and text == "":
                return 0.0
            try:
                value = float(text.replace(",", "."))
            except ValueError:
                self._say(f"  '{text}' is not a number; type a distance in metres (e.g. 0.42), or q to abort")
                continue
            if not math.isfinite(value) or abs(value) > MAX_DISTANCE_M:
                self._say(
                    f"  {text} is out of range: a distance must be finite and within ±{MAX_DISTANCE_M:g} m"
                )
                continue
            return value

    def evaluate(self, trial: TrialSpec, *, cancel: threading.Event) -> TrialOutcome:
        """Show the trial, wait for the operator's measurement, return the reward.

        Raises:
            TrialAborted: the operator typed ``q``, the input ended, or ``cancel`` was set.
        """
        started = time.monotonic()
        station = f" on stand {self.station}" if self.station else ""
        self._say("")
        self._say(
            f"=== campaign {trial.campaign_id}, robot {trial.robot_id}: trial {trial.index + 1} of "
            f"{trial.n_trials}{station} ==="
        )
        self._say("  Mount the robot with morphology:")
        for line in _describe(trial.morphology_space, trial.morphology):
            self._say(line)
        self._say("  Run the gait with controller:")
        for line in _describe(trial.controller_space, trial.controller):
            self._say(line)
        dx = self._ask_number(
            "  Measured distance along the heading, m (q to abort): ", cancel, optional=False
        )
        dy = self._ask_number("  Lateral drift, m (Enter for 0): ", cancel, optional=True)
        reward = dx - LATERAL_PENALTY * abs(dy)
        self._say(f"  recorded: reward {reward:.4g} m")
        return TrialOutcome(
            reward=reward,
            provenance=Provenance(
                kind="real", station=self.station or None, operator=self.operator[:200] or None
            ),
            metrics={"dx": dx, "dy": dy},
            wall_s=time.monotonic() - started,
        )

    def close(self) -> None:
        """Nothing to free."""


def _login_name() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return "operator"
