"""What every trial evaluator shares: the trial it is given, the outcome it returns, its errors.

An evaluator turns one (morphology, controller) pair into a reward with its provenance: the simulator
(:mod:`workers.evaluators.sim`), an operator at a real test stand (:mod:`workers.evaluators.manual`) or a
user program driving a real robot (:mod:`workers.evaluators.command`). It extends the sim's
``Evaluator`` seam (``evaluate(morphology, controller)``) with the parameter names and units a human or
a driver program needs, and a ``cancel`` event the worker sets when the lease is lost or it must stop.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from service.schemas import METRICS_MAX, REWARD_BOUND, ParamSpec, Provenance


class TrialAborted(Exception):
    """The trial was abandoned before it produced a reward (operator quit, cancel, shutdown); post nothing."""


class EvaluationFailed(Exception):
    """The evaluation ran but produced no usable reward (program crashed, timed out, printed garbage)."""


class RobotSkipped(TrialAborted):
    """The operator skipped the robot: give it back uncounted and do not take it again this session."""


class RobotReportedBroken(TrialAborted):
    """The operator reports the robot broken: give it back as ``failed`` (no more trials), with ``reason``."""

    def __init__(self, reason: str) -> None:
        super().__init__(f"the operator marked the robot broken: {reason}")
        self.reason = reason


class OperatorQuit(TrialAborted):
    """The operator quit: give the robot back uncounted and stop the worker (no further claim)."""


@runtime_checkable
class StatusDisplay(Protocol):
    """An evaluator that owns a terminal the worker may write its state to (the manual evaluator)."""

    def show_status(self, text: str) -> None:
        """Show ``text`` as the one refreshed status line (e.g. waiting for a robot)."""
        ...

    def show_notice(self, text: str) -> None:
        """Print ``text`` as a line of its own (ends a status line first)."""
        ...


def part_label(
    *, campaign_id: int, campaign_name: str | None, wafer_index: int | None, slot: int | None, robot_id: int
) -> str:
    """What is written on the part: ``hexa-2 · wafer 1 · slot 3`` (ids where an older server sent no name)."""
    campaign = campaign_name or f"campaign {campaign_id}"
    if wafer_index is None or slot is None:
        return f"{campaign} · robot {robot_id}"
    return f"{campaign} · wafer {wafer_index} · slot {slot}"


@dataclass(frozen=True)
class TrialSpec:
    """One trial to run.

    Attributes:
        campaign_id: Campaign of the robot.
        robot_id: Robot being tuned.
        index: 0-based trial index within the robot.
        n_trials: The claim's trial budget (on a campaign with a sim pass, the budget of the claim's
            fidelity: the robot's indices then run past it, its simulated trials first).
        morphology: ``(d_m,)`` physical values, ``morphology_space`` order.
        controller: ``(d_c,)`` physical values, ``controller_space`` order.
        morphology_space: Names, bounds and units of the morphology parameters.
        controller_space: Names, bounds and units of the controller parameters.
        campaign_name: The campaign's name (``None`` from servers that do not send it).
        wafer_index: Index of the robot's wafer in its campaign (``None`` likewise).
        slot: The robot's slot on its wafer (``None`` likewise).
        number: 1-based position of this trial in ``n_trials`` (``None``: ``index + 1``, the same
            without a sim pass).
    """

    campaign_id: int
    robot_id: int
    index: int
    n_trials: int
    morphology: tuple[float, ...]
    controller: tuple[float, ...]
    morphology_space: tuple[ParamSpec, ...]
    controller_space: tuple[ParamSpec, ...]
    campaign_name: str | None = None
    wafer_index: int | None = None
    slot: int | None = None
    number: int | None = None

    @property
    def position(self) -> int:
        """1-based position of this trial in the claim's budget (``trial 3 of 12``)."""
        return self.index + 1 if self.number is None else self.number

    def label(self) -> str:
        """The part as the lab knows it, e.g. ``hexa-2 · wafer 1 · slot 3``."""
        return part_label(
            campaign_id=self.campaign_id,
            campaign_name=self.campaign_name,
            wafer_index=self.wafer_index,
            slot=self.slot,
            robot_id=self.robot_id,
        )

    def named_morphology(self) -> dict[str, float]:
        """``{name: value}`` of the morphology."""
        return {p.name: v for p, v in zip(self.morphology_space, self.morphology, strict=True)}

    def named_controller(self) -> dict[str, float]:
        """``{name: value}`` of the controller."""
        return {p.name: v for p, v in zip(self.controller_space, self.controller, strict=True)}


@dataclass(frozen=True)
class TrialOutcome:
    """The result of one evaluation, ready to post.

    Attributes:
        reward: Finite reward within ``±REWARD_BOUND`` (distance walked, m, for the hexapod).
        provenance: Where the reward came from.
        metrics: Extra finite figures (dx, dy, saturation...), each within ``±REWARD_BOUND``.
        wall_s: Wall-clock time of the evaluation, s.
    """

    reward: float
    provenance: Provenance
    metrics: dict[str, float] = field(default_factory=dict)
    wall_s: float = 0.0

    def __post_init__(self) -> None:
        if (
            isinstance(self.reward, bool)
            or not isinstance(self.reward, int | float)
            or not math.isfinite(self.reward)
        ):
            raise EvaluationFailed(f"reward must be a finite number, got {self.reward!r}")
        if abs(self.reward) > REWARD_BOUND:
            raise EvaluationFailed(
                f"reward {self.reward!r} is outside the accepted range |x| <= {REWARD_BOUND:g}"
            )


class TrialEvaluator(Protocol):
    """Anything that runs a trial. One instance per worker thread (the sim's clients are not shared)."""

    def evaluate(self, trial: TrialSpec, *, cancel: threading.Event) -> TrialOutcome:
        """Run ``trial`` and return its outcome.

        Raises:
            TrialAborted: the trial was abandoned (``cancel`` set, operator quit).
            EvaluationFailed: the evaluation produced no usable reward.
        """
        ...

    def close(self) -> None:
        """Free the evaluator's resources (physics client, subprocess)."""
        ...


def finite_metrics(values: Mapping[str, Any], *, skip: Sequence[str] = ()) -> dict[str, float]:
    """The finite numeric entries of ``values`` within ``±REWARD_BOUND`` (bools as 0/1), at most
    ``METRICS_MAX``, keys ≤ 64 chars."""
    out: dict[str, float] = {}
    for key, value in values.items():
        if key in skip or not isinstance(key, str) or not 1 <= len(key) <= 64:
            continue
        if isinstance(value, bool):
            value = float(value)
        if isinstance(value, int | float) and abs(float(value)) <= REWARD_BOUND:  # NaN compares False
            out[key] = float(value)
        if len(out) >= METRICS_MAX:
            break
    return out
