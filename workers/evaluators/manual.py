"""A real test stand run by an operator: the terminal shows the part and the gait, the operator types
the distance, checks the reward and sends it.

For each trial the terminal shows the part's label (campaign name, wafer index, slot: what is written
on the part), its morphology and the controller with names, units and bounds, how long to run the gait
(the simulator's episode by default, so real and simulated distances compare) and what to measure: the
distance along the heading and the sideways drift, in metres. The reward follows the simulator's
``forward`` mode, ``dx - 0.1 |dy|`` (docs/algorithm.md §2), so real and simulated trials are on one scale.

Every entry is checked twice before anything is sent: the operator confirms the reward it gives (or
re-types), then the trial is *kept in the terminal, unsent*, while the robot goes back to its start mark:
Enter sends it, ``u`` undoes it (nothing was sent). At the measurement prompts the operator may also
``s`` skip the robot (given back uncounted; this worker does not take it again this session), ``b`` mark
it broken (given back as ``failed``, with a reason), ``f`` report a failed run (counted against the
campaign's failure budget) or ``q`` quit (the robot is given back and the worker stops). Bad input is
re-asked. A lost lease or a forced stop interrupts any prompt (:class:`LineReader`).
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
from workers.evaluators.base import (
    EvaluationFailed,
    OperatorQuit,
    RobotReportedBroken,
    RobotSkipped,
    TrialAborted,
    TrialOutcome,
    TrialSpec,
)

#: Weight of the lateral drift in the reward (the simulator's ``lateral_penalty``).
LATERAL_PENALTY = 0.1
#: Largest distance an operator may type, m (a typo guard, not physics).
MAX_DISTANCE_M = 100.0
QUIT_WORDS = frozenset({"q", "quit", "abort", "exit"})
SKIP_WORDS = frozenset({"s", "skip"})
BROKEN_WORDS = frozenset({"b", "broken"})
FAILED_WORDS = frozenset({"f", "fail", "failed"})
HELP_WORDS = frozenset({"?", "h", "help"})
YES_WORDS = frozenset({"", "y", "yes"})
COMMANDS = (
    "  commands: s skip this robot (back to the queue, not counted) · b mark it broken · "
    "f failed run (counts a failure) · q quit · ? help"
)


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
                try:
                    chunk = os.read(self._fd, 4096)
                except OSError:  # a pty whose other end closed
                    chunk = b""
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


def _in_other_units(p: ParamSpec, value: float) -> str:
    """The value in the unit a stand is set in, where it differs: Hz for rad/s, degrees for rad."""
    if p.unit == "rad/s":
        return f"= {_fmt(value / (2 * math.pi))} Hz"
    if p.unit == "rad":
        return f"= {math.degrees(value):.1f}°"
    return ""


def _describe(params: tuple[ParamSpec, ...], values: tuple[float, ...]) -> list[str]:
    width = max(len(p.name) for p in params)
    unit_width = max(len(p.unit) for p in params)
    other = [_in_other_units(p, v) for p, v in zip(params, values, strict=True)]
    other_width = max(len(o) for o in other)
    lines = []
    for p, v, o in zip(params, values, other, strict=True):
        lines.append(
            f"    {p.name:<{width}}  {_fmt(v):>10} {p.unit:<{unit_width}}  {o:<{other_width}}  "
            f"(range {_fmt(p.low)} .. {_fmt(p.high)})".rstrip()
        )
    return lines


def _sim_episode_s() -> float:
    """The simulator's recorded episode, s (401 control steps of 50 ms)."""
    from sim.config import SimConfig

    return SimConfig().episode_s


class ManualEvaluator:
    """The operator runs each trial on the stand, types the measured distances and confirms them.

    It also owns the operator's terminal for the worker (:class:`~workers.evaluators.base.StatusDisplay`):
    a waiting line while no robot is ready, and a line per event (sent, skipped, broken...).

    Args:
        station: Test-stand name recorded in the provenance.
        operator: Operator name recorded in the provenance (default: the login name).
        stdin: Where the operator types (default ``sys.stdin``).
        stdout: Where the prompts go (default ``sys.stdout``).
        episode_s: How long to run the gait, s (default: the simulator's episode, 20.05 s).
    """

    def __init__(
        self,
        *,
        station: str | None = None,
        operator: str | None = None,
        stdin: IO[str] | None = None,
        stdout: IO[str] | None = None,
        episode_s: float | None = None,
    ) -> None:
        import sys

        self.station = station or ""
        self.operator = operator or _login_name()
        self.episode_s = float(episode_s) if episode_s is not None else _sim_episode_s()
        self._in = LineReader(stdin or sys.stdin)
        self._out = stdout or sys.stdout
        try:
            self._tty = self._out.isatty()
        except (AttributeError, ValueError, OSError):
            self._tty = False
        self._status_on_screen = False
        self._last_status = ""
        self._lock = threading.Lock()

    # ------------------------------------------------------------------------------------ the terminal

    def _write(self, text: str) -> None:
        with self._lock:
            if self._status_on_screen:
                self._out.write("\r\x1b[K")  # the waiting line gives way
                self._status_on_screen = False
            self._last_status = ""
            self._out.write(text)
            self._out.flush()

    def _say(self, text: str) -> None:
        self._write(text + "\n")

    def show_status(self, text: str) -> None:
        """One refreshed line on a terminal (``text · checked HH:MM:SS``); elsewhere printed once per change."""
        stamped = f"{text} · checked {time.strftime('%H:%M:%S')}"
        with self._lock:
            if self._tty:
                self._out.write("\r\x1b[K" + stamped)
                self._status_on_screen = True
            elif text != self._last_status:
                self._out.write(stamped + "\n")
            self._last_status = text
            self._out.flush()

    def show_notice(self, text: str) -> None:
        """A line of its own (a waiting line on screen gives way first)."""
        self._say(text)

    # ------------------------------------------------------------------------------------ the prompts

    def _ask(self, prompt: str, cancel: threading.Event) -> str:
        self._write(prompt)
        line = self._in.readline(cancel)
        if line is None:
            raise OperatorQuit("the operator's input ended")
        return line.strip()

    def _command(self, word: str, trial: TrialSpec, cancel: threading.Event) -> None:
        """Act on an operator command; returns only for help or a command not confirmed.

        Raises:
            OperatorQuit, RobotSkipped, RobotReportedBroken, EvaluationFailed.
        """
        label = trial.label()
        if word in QUIT_WORDS:
            raise OperatorQuit("the operator quit; the trial is abandoned")
        if word in SKIP_WORDS:
            raise RobotSkipped("the operator skipped the robot")
        if word in HELP_WORDS:
            self._say(COMMANDS)
            return
        if word in BROKEN_WORDS:
            reason = self._ask(f"  Why is {label} broken? (a few words; Enter alone to go back): ", cancel)
            if not reason:
                return
            if self._yes(
                f"  Mark {label} broken: no more trials on it, its trials are kept. Sure? [y/N]: ", cancel
            ):
                raise RobotReportedBroken(reason)
            self._say("  not marked broken")
            return
        if word in FAILED_WORDS:
            reason = self._ask("  What went wrong with this run? (Enter for no details): ", cancel)
            question = (
                f"  Record a failed run of {label} (it counts against the campaign's failure budget)? [y/N]: "
            )
            if self._yes(question, cancel):
                raise EvaluationFailed(f"the operator reported a failed run: {reason or 'no details'}")
            self._say("  no failure recorded")
            return

    def _yes(self, prompt: str, cancel: threading.Event) -> bool:
        """A yes/no question whose default is no."""
        while True:
            answer = self._ask(prompt, cancel).lower()
            if answer in ("y", "yes"):
                return True
            if answer in ("", "n", "no"):
                return False
            self._say("  type y or n")

    def _ask_number(self, prompt: str, trial: TrialSpec, cancel: threading.Event, *, optional: bool) -> float:
        while True:
            text = self._ask(prompt, cancel)
            word = text.lower()
            if word in QUIT_WORDS | SKIP_WORDS | BROKEN_WORDS | FAILED_WORDS | HELP_WORDS:
                self._command(word, trial, cancel)
                continue
            if optional and text == "":
                return 0.0
            try:
                value = float(text.replace(",", "."))
            except ValueError:
                self._say(
                    f"  '{text}' is not a number; type a distance in metres (e.g. 0.42), or ? for the commands"
                )
                continue
            if not math.isfinite(value) or abs(value) > MAX_DISTANCE_M:
                self._say(
                    f"  {text} is out of range: a distance must be finite and within ±{MAX_DISTANCE_M:g} m"
                )
                continue
            return value

    def _confirm(
        self, reward: float, dx: float, dy: float, trial: TrialSpec, cancel: threading.Event
    ) -> bool:
        """Show the reward the figures give; True to keep them, False to re-type."""
        self._say(
            f"  → reward {_fmt(reward)} m  (forward {_fmt(dx)} m − {LATERAL_PENALTY:g} × |drift {_fmt(dy)} m|)"
        )
        while True:
            answer = self._ask("  Record this? [Enter/y = yes · r = re-type]: ", cancel).lower()
            if answer in YES_WORDS:
                return True
            if answer in ("r", "n", "no", "redo"):
                return False
            if answer in QUIT_WORDS | SKIP_WORDS | BROKEN_WORDS | FAILED_WORDS | HELP_WORDS:
                self._command(answer, trial, cancel)
                continue
            self._say("  type Enter (or y) to record, r to re-type")

    def _hold(self, trial: TrialSpec, reward: float, cancel: threading.Event) -> bool:
        """The trial is kept here, unsent, until the operator goes on; True to send, False to undo."""
        n = trial.position
        then = "send it and finish this robot" if n == trial.n_trials else f"send it and show trial {n + 1}"
        self._say(
            f"  Trial {n} (reward {_fmt(reward)} m) is kept here, NOT sent yet. Put the robot back on its "
            "start mark."
        )
        while True:
            answer = self._ask(f"  [Enter = {then} · u = undo trial {n}]: ", cancel).lower()
            if answer in YES_WORDS:
                return True
            if answer in ("u", "undo"):
                self._say(f"  undone: trial {n}'s figures are discarded (nothing was sent); type them again")
                return False
            self._say(
                "  type Enter to send, or u to undo (skip, broken and quit are offered at the next measurement)"
            )

    # ------------------------------------------------------------------------------------ a trial

    def _header(self, trial: TrialSpec) -> None:
        station = f" on stand {self.station}" if self.station else ""
        label = trial.label()
        self._say("")
        self._say(f"=== {label}: trial {trial.position} of {trial.n_trials}{station} ===")
        self._say(f"  (robot id {trial.robot_id}, campaign id {trial.campaign_id})")
        self._say(f"  Mount the part labelled  {label}  (morphology, ratio = × the nominal leg length):")
        for line in _describe(trial.morphology_space, trial.morphology):
            self._say(line)
        self._say("  Set the controller:")
        for line in _describe(trial.controller_space, trial.controller):
            self._say(line)
        self._say(
            f"  Run the gait for {_fmt(self.episode_s)} s from the start mark, facing the heading. Then measure:"
        )
        self._say("    forward: distance walked along the heading, m (negative if it went backwards)")
        self._say("    drift:   sideways distance from the heading line, m (either side)")
        self._say(COMMANDS)

    def evaluate(self, trial: TrialSpec, *, cancel: threading.Event) -> TrialOutcome:
        """Show the trial, take the operator's measurement, confirm it, hold it until sent; return it.

        Raises:
            OperatorQuit: ``q``, or the input ended.
            RobotSkipped: ``s``.
            RobotReportedBroken: ``b``, with the reason, confirmed.
            EvaluationFailed: ``f``, confirmed (a failed run).
            TrialAborted: ``cancel`` was set (lease lost, forced stop): nothing is sent.
        """
        started = time.monotonic()
        self._header(trial)
        try:
            while True:
                dx = self._ask_number(
                    "  Forward distance along the heading, m: ", trial, cancel, optional=False
                )
                dy = self._ask_number("  Sideways drift, m (Enter for 0): ", trial, cancel, optional=True)
                reward = dx - LATERAL_PENALTY * abs(dy)
                if not self._confirm(reward, dx, dy, trial, cancel):
                    self._say("  type the figures again")
                    continue
                if self._hold(trial, reward, cancel):
                    break
        except (OperatorQuit, RobotSkipped, RobotReportedBroken, EvaluationFailed):
            raise
        except TrialAborted:
            if cancel.is_set():
                self._say("")
                self._say(
                    "  ! interrupted: the lease on this robot was lost or the worker is stopping; "
                    "this trial was NOT sent"
                )
            raise
        return TrialOutcome(
            reward=reward,
            provenance=Provenance(
                kind="real", station=self.station or None, operator=self.operator[:200] or None
            ),
            metrics={"dx": dx, "dy": dy, "episode_s": self.episode_s},
            wall_s=time.monotonic() - started,
        )

    def close(self) -> None:
        """Nothing to free."""


def _login_name() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return "operator"
