"""Per-robot controller tuning: joins a claim's campaign settings to :class:`optimizer.ControllerSearch`.

The only module of the workers that speaks both the wire contract (``service.schemas``) and the
optimizer's arrays; the spaces and UCB settings come through the contract's one converter
(``service.schemas.optimizer_space`` / ``ucb_settings``, the same the server plans with). A :class:`RobotTuner` is built from a :class:`~service.schemas.ClaimGranted`:

* the robot's already-posted trials (a resume after a crash) are told first and count toward the
  budget ``trials_per_robot``; the next trial index follows the highest posted one, so none repeats;
* contextual campaigns (``hpc-bbo-contextual``) also tell the campaign's other trials with their
  morphologies, at claim and whenever :meth:`RobotTuner.tell_shared` is fed newer ones (siblings
  tuned in parallel); non-contextual campaigns ignore other robots.

Each trial is told once, keyed by its ``trial_id``.
"""

from __future__ import annotations

from collections.abc import Iterable
from uuid import UUID

import numpy as np

from optimizer import ControllerSearch
from service.schemas import ClaimGranted, TrialPhase, TrialPublic, optimizer_space, ucb_settings


class RobotTuner:
    """The controller search of one claimed robot.

    Args:
        claim: The server's grant (robot, campaign settings, posted trials).
        search: An already-built search (tests); by default one is made from the claim.
    """

    def __init__(self, claim: ClaimGranted, *, search: ControllerSearch | None = None) -> None:
        campaign = claim.campaign
        self.claim = claim
        self.robot_id = claim.robot.id
        self.contextual = bool(campaign.contextual)
        self.budget = int(campaign.trials_per_robot)
        self.controller_space = optimizer_space(campaign.controller_space)
        self.morphology_space = optimizer_space(campaign.morphology_space)
        # Seeded by campaign, robot and attempt so a resumed robot never replays its first random draws.
        rng = np.random.default_rng([campaign.seed, claim.robot.id, claim.robot.attempts, len(claim.trials)])
        self.search = search or ControllerSearch(
            controller_space=self.controller_space,
            morphology_space=self.morphology_space,
            morphology=np.asarray(claim.robot.morphology, dtype=float),
            contextual=self.contextual,
            n_init=int(campaign.n_init_controllers),
            ucb=ucb_settings(campaign.ucb),
            rng=rng,
        )
        self._told: set[UUID] = set()
        self._own_indices: set[int] = set()
        self.best_reward: float | None = None
        self.tell_own(claim.trials)

    # ------------------------------------------------------------------------------------------ progress

    @property
    def n_done(self) -> int:
        """Own trials posted (these count toward the budget)."""
        return len(self._own_indices)

    @property
    def remaining(self) -> int:
        """Trials still to run on this robot."""
        return max(0, self.budget - self.n_done)

    @property
    def next_index(self) -> int:
        """Index of the next trial: one past the highest posted (never a repeat)."""
        return max(self._own_indices, default=-1) + 1

    # ------------------------------------------------------------------------------------------ tell/ask

    def tell_own(self, trials: Iterable[TrialPublic]) -> int:
        """Tell this robot's posted trials (ignores ones already told).

        Returns:
            How many were new.
        """
        new = 0
        for t in trials:
            if t.trial_id in self._told:
                continue
            self.search.tell(np.asarray(t.controller, dtype=float), float(t.reward))
            self._told.add(t.trial_id)
            self._own_indices.add(int(t.index))
            if self.best_reward is None or t.reward > self.best_reward:
                self.best_reward = float(t.reward)
            new += 1
        return new

    def tell_shared(self, trials: Iterable[TrialPublic]) -> int:
        """Tell other robots' trials with their morphologies (contextual campaigns only).

        The robot's own trials in ``trials`` are told as own trials instead.

        Returns:
            How many other-robot trials were new.
        """
        new = 0
        for t in trials:
            if t.robot_id == self.robot_id:
                self.tell_own([t])
                continue
            if not self.contextual or t.trial_id in self._told:
                continue
            self.search.tell(
                np.asarray(t.controller, dtype=float),
                float(t.reward),
                morphology=np.asarray(t.morphology, dtype=float),
            )
            self._told.add(t.trial_id)
            new += 1
        return new

    def ask(self) -> tuple[list[float], TrialPhase]:
        """The next controller (physical units, controller-space order) and the phase producing it."""
        phase = TrialPhase.INIT if self.search.in_random_phase() else TrialPhase.BO
        x = self.controller_space.validate(self.search.ask())
        return [float(v) for v in x], phase
