"""The learned correlation of a mixed-fidelity campaign's simulated and physical rewards, for the
dashboard (issue 15; docs/algorithm.md §9).

``rho`` is the correlation parameter of :class:`optimizer.CrossFidelityGP`, the model the stand's
controller search uses (``ControllerSearch.correlation``), fitted here on the campaign's trials: inputs
are (morphology, controller) in the unit cube of the campaign's two spaces, each trial at its fidelity
(``schemas.FIDELITY_OF``). A robot's search sees its own trials and its neighbours'; the campaign's
figure pools every robot, so it says how far the simulation ranks controllers and morphologies as the
stand does.

It is a display figure, kept cheap: below :data:`MIN_PER_FIDELITY` trials of either fidelity the page
says "not enough data"; the fit sees the newest :data:`MAX_PER_FIDELITY` trials of each fidelity; it
runs in the background thread of a :class:`~service.dashboard.gp_slices.ModelCache`, keyed by the
campaign's count of trials of each fidelity (in steps of :data:`REFIT_EVERY`, so a busy campaign is
refitted every few trials, not on each), warm-started from the campaign's previous fit, and a request
waits at most ``wait_s`` for it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from optimizer import CrossFidelityGP, Space
from optimizer.fidelity import CrossFidelityHyperparameters
from service.dashboard.gp_slices import ModelCache
from service.models import ControllerTrial, Robot
from service.schemas import FIDELITY_OF

#: Fewest trials of each fidelity before the correlation is shown.
MIN_PER_FIDELITY = 5
#: The newest trials of each fidelity the fit sees (a fit of 60 + 60 takes about a second).
MAX_PER_FIDELITY = 60
#: The fit is redone when a fidelity's count of trials crosses a multiple of this.
REFIT_EVERY = 5
#: The fidelity code of each provenance kind (``optimizer.fidelity``: 0 simulated, 1 physical).
_CODE = {kind: (0 if fidelity == "simulated" else 1) for kind, fidelity in FIDELITY_OF.items()}


def not_enough(n_simulated: int, n_physical: int) -> dict[str, Any] | None:
    """The page's answer below :data:`MIN_PER_FIDELITY` trials of either fidelity (else ``None``)."""
    if n_simulated >= MIN_PER_FIDELITY and n_physical >= MIN_PER_FIDELITY:
        return None
    return {
        "available": False,
        "fresh": True,
        "n_simulated": n_simulated,
        "n_physical": n_physical,
        "reason": (
            f"not enough data: learned once the campaign has {MIN_PER_FIDELITY} simulated and "
            f"{MIN_PER_FIDELITY} physical trials ({n_simulated} and {n_physical} so far)"
        ),
    }


def compute_correlation(
    space: Sequence[dict[str, Any]], X: Any, s: Any, y: Any, *, warm_start: Any = None
) -> tuple[dict[str, Any], CrossFidelityHyperparameters | None]:
    """Fit :class:`optimizer.CrossFidelityGP` and read its ``rho``.

    Args:
        space: The parameter dicts of the morphology space followed by the controller space's.
        X: ``(n, d)`` (morphology, controller) of each trial, physical units.
        s: ``(n,)`` fidelity codes (0 simulated, 1 physical).
        y: ``(n,)`` rewards.
        warm_start: The campaign's previous hyperparameters (used when of the same dimension).

    Returns:
        ``({"available", "rho", "n_simulated", "n_physical"}, hyperparameters)``.
    """
    box = Space.from_dicts(list(space))
    U = np.atleast_2d(box.to_unit(np.asarray(X, dtype=float))).reshape(-1, box.dim)
    fid = np.asarray(s, dtype=int)
    start = warm_start if isinstance(warm_start, CrossFidelityHyperparameters) else None
    gp = CrossFidelityGP(start if start is not None and start.dim == box.dim else None)
    gp.fit(U, fid, np.asarray(y, dtype=float), rng=np.random.default_rng(0))
    result = {
        "available": True,
        "rho": float(gp.correlation),
        "n_simulated": int(np.sum(fid == 0)),
        "n_physical": int(np.sum(fid == 1)),
    }
    return result, gp.hyperparameters


class CorrelationCache(ModelCache):
    """The learned correlation per campaign state (:func:`compute_correlation` in the background)."""

    def __init__(self, size: int = 64) -> None:
        super().__init__(size, name="fidelity-correlation")

    def lookup(
        self,
        session: Session,
        campaign_id: int,
        space: Sequence[dict[str, Any]],
        *,
        n_simulated: int,
        n_physical: int,
        wait_s: float = 0.0,
    ) -> dict[str, Any]:
        """The campaign's learned correlation at these trial counts (reads the trials only to fit).

        Returns:
            :func:`not_enough`'s answer, or a :func:`compute_correlation` result with ``state`` and
            ``fresh`` (``pending`` while a new fit runs: the previous figure is shown meanwhile).
        """
        short = not_enough(n_simulated, n_physical)
        if short is not None:
            return short
        key = f"rho:{campaign_id}:{n_simulated // REFIT_EVERY}:{n_physical // REFIT_EVERY}"
        done = self.stored(key)
        if done is not None:
            return done
        X, s, y = _training_set(session, campaign_id)
        columns = list(space)

        def compute(warm: Any) -> tuple[dict[str, Any], Any]:
            return compute_correlation(columns, X, s, y, warm_start=warm)

        return self.lookup_fit(campaign_id, key, compute, wait_s=wait_s)


def _training_set(session: Session, campaign_id: int) -> tuple[list[list[float]], list[int], list[float]]:
    """(morphology + controller, fidelity code, reward) of the newest trials of each fidelity."""
    X: list[list[float]] = []
    s: list[int] = []
    y: list[float] = []
    for kind, code in _CODE.items():
        rows = session.execute(
            select(Robot.morphology, ControllerTrial.controller, ControllerTrial.reward)
            .join(Robot, Robot.id == ControllerTrial.robot_id)
            .where(ControllerTrial.campaign_id == campaign_id, ControllerTrial.provenance_kind == kind)
            .order_by(ControllerTrial.id.desc())
            .limit(MAX_PER_FIDELITY)
        ).all()
        for morphology, controller, reward in rows:
            X.append([float(v) for v in morphology] + [float(v) for v in controller])
            s.append(code)
            y.append(float(reward))
    return X, s, y


#: The process-wide cache.
CORRELATIONS = CorrelationCache()
