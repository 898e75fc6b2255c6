"""Per-robot controller tuning: joins a claim's campaign settings to :class:`optimizer.ControllerSearch`.

The only module of the workers that speaks both the wire contract (``service.schemas``) and the
optimizer's arrays; the spaces and UCB settings come through the contract's one converter
(``service.schemas.optimizer_space`` / ``ucb_settings``, the same the server plans with). A :class:`RobotTuner` is built from a :class:`~service.schemas.ClaimGranted`:

* the robot's already-posted trials (a resume after a crash) are told first and count toward the
  budget ``trials_per_robot``; the next trial index follows the highest posted one, so none repeats;
  on a campaign with a sim pass (``sim_trials_per_robot > 0``) a sim-pass claim runs the robot's
  simulated budget and the stand's claim its physical one, each counting its own fidelity's trials
  (``service.schemas.trial_budget``, the rule the server checks posts with);
* contextual campaigns (``hpc-bbo-contextual``) also tell the campaign's other trials with their
  morphologies, at claim and whenever :meth:`RobotTuner.tell_shared` is fed newer ones (siblings
  tuned in parallel); non-contextual campaigns ignore other robots.

Each trial is told once, keyed by its ``trial_id``.

Fidelity (issue 15, docs/algorithm.md §9 "In the workers"). A campaign may hold simulated and physical
trials. :func:`trial_fidelity` reads each trial's fidelity, ``"simulated"`` or ``"physical"``: its
``fidelity`` field when the server sends one, else its provenance kind (``sim`` → simulated, ``real``
→ physical; an evaluator kind, ``sim``, ``manual`` or ``command``, is read as the provenance it
produces, ``service.schemas.PROVENANCE_OF``). The tuner's *target* is the fidelity its worker measures
at (:func:`evaluator_fidelity`: ``sim`` → simulated, ``manual`` / ``command`` → physical), and
:func:`search_fidelity` says how the search sees each trial. ``ControllerSearch`` always proposes for
its ``"physical"`` fidelity and uses ``"simulated"`` trials as a prior, so:

* a physical worker (the stand's) tells physical trials as ``"physical"`` and simulated ones as
  ``"simulated"``: each robot starts from what the simulation knows and is tuned on the stand;
* a simulated worker tells simulated trials as ``"physical"`` (its target, the fidelity it proposes
  for) and leaves physical trials out: a simulation pass is the stand's prior, not the other way
  round, and stays reproducible whatever the stand measured meanwhile.

A campaign with one fidelity therefore tells the search exactly what it did before (every trial as
the default, physical, fidelity; no simulated trial). Trials left out still count toward the robot's
budget and index when they are its own. A trial whose fidelity cannot be read (an unknown ``fidelity``
or provenance kind, say from a newer server) is skipped with a warning rather than guessed: told at
the wrong fidelity it would bias the model, and raising would give the robot back only for the next
worker to fail on it too. A ``command`` driver may report simulated provenance (a driver wrapping a
simulator, ``examples/drive_robot.py --stand sim``): when a trial the worker itself posted is not of
its target fidelity, :meth:`RobotTuner.tell_posted` moves the target to it and rebuilds the search
from every trial told, so the robot is tuned at the fidelity it is actually measured at.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from typing import Any
from uuid import UUID

import numpy as np

from optimizer import ControllerSearch
from service.schemas import (
    FIDELITY_OF,
    PROVENANCE_OF,
    ClaimGranted,
    Fidelity,
    TrialPhase,
    TrialPublic,
    optimizer_space,
    trial_budget,
    ucb_settings,
)
from workers.logs import emit

_FIDELITIES: dict[str, Fidelity] = {"simulated": "simulated", "physical": "physical"}


class UnknownFidelity(ValueError):
    """A trial's fidelity cannot be read: an unknown ``fidelity`` value or provenance kind."""


def evaluator_fidelity(kind: str) -> Fidelity:
    """The fidelity an evaluator kind measures at: ``sim`` → simulated, ``manual`` / ``command`` → physical.

    Raises:
        UnknownFidelity: ``kind`` is no evaluator kind.
    """
    if kind not in PROVENANCE_OF:
        raise UnknownFidelity(f"unknown evaluator kind {kind!r}; known: {', '.join(PROVENANCE_OF)}")
    return FIDELITY_OF[PROVENANCE_OF[kind]]


def trial_fidelity(trial: TrialPublic) -> Fidelity:
    """A trial's fidelity: its ``fidelity`` field when the server sent one, else its provenance kind.

    The provenance kinds are ``sim`` (simulated) and ``real`` (physical); an evaluator kind (``manual``,
    ``command``) is read as the provenance it produces. A provenance without a kind is ``sim``, as the
    service reads it (``service.schemas.Provenance``'s default).

    Raises:
        UnknownFidelity: the ``fidelity`` field or the provenance kind is none of these.
    """
    value = getattr(trial, "fidelity", None)  # absent from servers (and schemas) older than issue 15
    if value is not None:
        name = str(getattr(value, "value", value))  # a plain string or a StrEnum member
        if name in _FIDELITIES:
            return _FIDELITIES[name]
        raise UnknownFidelity(
            f"trial {trial.trial_id} has fidelity {name!r:.80}; a worker knows 'simulated' and 'physical'"
        )
    kind = trial.provenance.get("kind", "sim")
    fidelity = FIDELITY_OF.get(PROVENANCE_OF.get(kind, kind)) if isinstance(kind, str) else None
    if fidelity is None:
        raise UnknownFidelity(
            f"trial {trial.trial_id} has provenance kind {kind!r:.80}; a worker knows 'sim' and 'real'"
        )
    return fidelity


def search_fidelity(fidelity: Fidelity, target: Fidelity) -> Fidelity | None:
    """How a search targeting ``target`` is told a trial of ``fidelity`` (``None``: not told).

    The search proposes for its ``"physical"`` fidelity: the target's trials are ``"physical"`` to it;
    with a physical target, simulated trials are ``"simulated"`` (the prior); with a simulated target,
    physical trials are left out.
    """
    if fidelity == target:
        return "physical"
    return "simulated" if target == "physical" else None


class RobotTuner:
    """The controller search of one claimed robot.

    Args:
        claim: The server's grant (robot, campaign settings, posted trials).
        target: The fidelity the worker measures at (:func:`evaluator_fidelity` of its evaluator; the
            worker loop always passes it). ``None``: fidelity-blind, every trial told at the search's
            default (physical) fidelity, as before issue 15 (callers that tune without an evaluator).
        search: An already-built search (tests); by default one is made from the claim. The target of
            an injected search is fixed (:meth:`tell_posted` cannot rebuild it).
    """

    def __init__(
        self, claim: ClaimGranted, *, target: Fidelity | None = None, search: ControllerSearch | None = None
    ) -> None:
        campaign = claim.campaign
        self.claim = claim
        self.robot_id = claim.robot.id
        self.contextual = bool(campaign.contextual)
        #: The claim runs the robot's sim pass (``ClaimGranted.sim_pass``; False from older servers).
        self.sim_pass = bool(getattr(claim, "sim_pass", False))
        # The budget this claim runs and the fidelity of the own trials counted toward it (``None``:
        # every trial), the server's rule (``service.schemas.trial_budget``).
        budget, counted = trial_budget(
            int(campaign.trials_per_robot),
            int(getattr(campaign, "sim_trials_per_robot", 0)),
            "simulated" if self.sim_pass else "physical",
        )
        self.budget = budget
        self._counted: Fidelity | None = counted
        self.controller_space = optimizer_space(campaign.controller_space)
        self.morphology_space = optimizer_space(campaign.morphology_space)
        #: The fidelity the search proposes for (see the module docstring); ``None``: fidelity-blind.
        self.target: Fidelity | None = target
        # Seeded by campaign, robot and attempt so a resumed robot never replays its first random draws.
        self._rng = np.random.default_rng(
            [campaign.seed, claim.robot.id, claim.robot.attempts, len(claim.trials)]
        )
        self._rebuildable = search is None
        self.search = search or self._new_search()
        self._told: set[UUID] = set()
        self._own_indices: set[int] = set()
        #: Indices of the own trials that count toward :attr:`budget`.
        self._counted_indices: set[int] = set()
        #: Every trial taken in, in order, and whether it is the robot's own (to rebuild the search).
        self._history: list[tuple[TrialPublic, bool]] = []
        #: Trials left out of the search: of the other fidelity (simulated target), or unreadable.
        self.n_left_out = 0
        #: The best own trial of the target fidelity.
        self.best_reward: float | None = None
        self.tell_own(claim.trials)

    def _new_search(self) -> ControllerSearch:
        campaign = self.claim.campaign
        return ControllerSearch(
            controller_space=self.controller_space,
            morphology_space=self.morphology_space,
            morphology=np.asarray(self.claim.robot.morphology, dtype=float),
            contextual=self.contextual,
            n_init=int(campaign.n_init_controllers),
            ucb=ucb_settings(campaign.ucb),
            rng=self._rng,
        )

    # ------------------------------------------------------------------------------------------ progress

    @property
    def n_done(self) -> int:
        """Own trials posted that count toward the budget: every one, or on a campaign with a sim pass
        those of the claim's fidelity (simulated on a sim-pass claim, physical on the stand's)."""
        return len(self._counted_indices)

    @property
    def remaining(self) -> int:
        """Trials still to run on this robot."""
        return max(0, self.budget - self.n_done)

    @property
    def next_index(self) -> int:
        """Index of the next trial: one past the highest posted (never a repeat)."""
        return max(self._own_indices, default=-1) + 1

    @property
    def correlation(self) -> float | None:
        """The search's learned sim-to-physical correlation (``None`` without a cross-fidelity model)."""
        value = getattr(self.search, "correlation", None)
        return None if value is None else float(value)

    # ------------------------------------------------------------------------------------------ tell/ask

    def _feed(self, trial: TrialPublic, *, own: bool) -> bool:
        """Tell the search one trial at the fidelity it sees it at; whether it was told."""
        fidelity: Fidelity | None = "physical"
        if self.target is not None:
            try:
                fidelity = search_fidelity(trial_fidelity(trial), self.target)
            except UnknownFidelity as exc:
                emit(logging.WARNING, "trial_fidelity_unknown", robot_id=self.robot_id, error=str(exc)[:300])
                fidelity = None
        if fidelity is None:
            self.n_left_out += 1
            return False
        # The target's trials are told as before issue 15 (no fidelity argument: physical by default).
        kwargs: dict[str, Any] = {} if own else {"morphology": np.asarray(trial.morphology, dtype=float)}
        if fidelity == "simulated":
            kwargs["fidelity"] = "simulated"
        self.search.tell(np.asarray(trial.controller, dtype=float), float(trial.reward), **kwargs)
        if own and fidelity == "physical" and (self.best_reward is None or trial.reward > self.best_reward):
            self.best_reward = float(trial.reward)
        return True

    def _counts(self, trial: TrialPublic) -> bool:
        """Whether an own trial counts toward :attr:`budget` (one whose fidelity cannot be read does
        not, on a campaign with a sim pass)."""
        if self._counted is None:
            return True
        try:
            return trial_fidelity(trial) == self._counted
        except UnknownFidelity:
            return False

    def tell_own(self, trials: Iterable[TrialPublic]) -> int:
        """Tell this robot's posted trials (ignores ones already told).

        Every new one counts toward the budget; the search is told it at its fidelity (see the module
        docstring), or not at all.

        Returns:
            How many were new.
        """
        new = 0
        for t in trials:
            if t.trial_id in self._told:
                continue
            self._told.add(t.trial_id)
            self._own_indices.add(int(t.index))
            if self._counts(t):
                self._counted_indices.add(int(t.index))
            self._history.append((t, True))
            self._feed(t, own=True)
            new += 1
        return new

    def tell_posted(self, trial: TrialPublic) -> int:
        """Tell a trial this worker's evaluator just produced (the server's stored copy).

        Its fidelity is what the worker measures at: when it is not the target (a ``command`` driver
        that wraps a simulator reports ``sim``), the target moves to it and the search is rebuilt from
        every trial taken in, in order, on the same random stream (a built-in search with a target
        only).

        Returns:
            1 if the trial was new, else 0.
        """
        try:
            fidelity: Fidelity | None = trial_fidelity(trial)
        except UnknownFidelity:
            fidelity = None  # _feed warns
        if (
            fidelity is not None
            and self.target is not None
            and fidelity != self.target
            and self._rebuildable
            and trial.trial_id not in self._told
        ):
            emit(
                logging.WARNING,
                "fidelity_target_moved",
                robot_id=self.robot_id,
                trial_id=str(trial.trial_id),
                was=self.target,
                now=fidelity,
            )
            self.target = fidelity
            self.search = self._new_search()
            self.best_reward = None
            self.n_left_out = 0
            for t, own in self._history:
                self._feed(t, own=own)
        return self.tell_own([trial])

    def tell_shared(self, trials: Iterable[TrialPublic]) -> int:
        """Tell other robots' trials with their morphologies (contextual campaigns only).

        The robot's own trials in ``trials`` are told as own trials instead.

        Returns:
            How many other-robot trials were new and told to the search (not left out).
        """
        new = 0
        for t in trials:
            if t.robot_id == self.robot_id:
                self.tell_own([t])
                continue
            if not self.contextual or t.trial_id in self._told:
                continue
            self._told.add(t.trial_id)
            self._history.append((t, False))
            new += self._feed(t, own=False)
        return new

    def ask(self) -> tuple[list[float], TrialPhase]:
        """The next controller (physical units, controller-space order) and the phase producing it."""
        phase = TrialPhase.INIT if self.search.in_random_phase() else TrialPhase.BO
        x = self.controller_space.validate(self.search.ask())
        return [float(v) for v in x], phase
