"""Domain errors of the service. ``main.py`` maps each to its HTTP status once.

Every error carries a stable snake_case ``code`` (the ``ErrorBody.code`` clients switch on), an HTTP
``status`` and a human message. The class docstring says when it is raised.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, ClassVar


class FabloopError(Exception):
    """Base of every error the service turns into a 4xx answer."""

    status: ClassVar[int] = 400
    #: The class's code; an instance may carry a more specific one (``code=``).
    code: str = "bad_request"

    def __init__(self, message: str, *, detail: Any | None = None, code: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.detail = detail
        if code is not None:
            self.code = code


# ----------------------------------------------------------------------------- 401 / 403


class Unauthenticated(FabloopError):
    """No bearer token, a malformed one, an unknown one, a revoked one or an expired one."""

    status = 401
    code = "unauthenticated"


class Forbidden(FabloopError):
    """The token's role may not call this route."""

    status = 403
    code = "forbidden"


class OverrideRequired(FabloopError):
    """An admin acts on a worker's claim without ``X-Fabloop-Override: <reason>``."""

    status = 403
    code = "override_required"


class WorkerNameTaken(FabloopError):
    """A claim under a worker name another live token uses (names are bound to the first token that
    claims with them, until that token is revoked or expires)."""

    status = 403
    code = "worker_name_taken"


class NotClaimOwner(FabloopError):
    """A worker token acts on a claim another token holds."""

    status = 403
    code = "not_claim_owner"


# ----------------------------------------------------------------------------- 404


class NotFound(FabloopError):
    """An id in the path names no row."""

    status = 404
    code = "not_found"


class CampaignNotFound(NotFound):
    """No campaign has this id."""

    code = "campaign_not_found"


class WaferNotFound(NotFound):
    """No wafer has this id."""

    code = "wafer_not_found"


class RobotNotFound(NotFound):
    """No robot has this id."""

    code = "robot_not_found"


class ClaimNotFound(NotFound):
    """No claim has this id."""

    code = "claim_not_found"


class TokenNotFound(NotFound):
    """No API token has this id."""

    code = "token_not_found"


# ----------------------------------------------------------------------------- 409


class Conflict(FabloopError):
    """The request is well formed but clashes with the current state."""

    status = 409
    code = "conflict"


class InvalidTransition(Conflict):
    """A lifecycle arrow that does not start at the entity's current state (e.g. ordering a fabricated wafer)."""

    code = "invalid_transition"


@contextmanager
def lab_named(entity: str, label: str) -> Iterator[None]:
    """Inside the block, an :class:`InvalidTransition` about ``entity`` (a row's ``"wafer 12"``) names it
    by the lab's ``label`` instead (``"wafer 2 of 'hexa-2'"``), so staff read the names they use."""
    try:
        yield
    except InvalidTransition as exc:
        if not exc.message.startswith(entity + " "):
            raise
        raise InvalidTransition(
            label + exc.message[len(entity) :], detail=exc.detail, code=exc.code
        ) from None


class CampaignClosed(Conflict):
    """A change to a campaign that is complete or cancelled."""

    code = "campaign_closed"


class ClaimNotActive(Conflict):
    """A write on a claim that was completed, released or reaped."""

    code = "claim_not_active"


class ClaimRequestEnded(Conflict):
    """A repeated ``POST /claims`` whose claim has since ended (its lease lapsed, or it was completed or
    released): the worker sends a new request id to claim again."""

    code = "claim_request_ended"


class EvaluatorNotAdmitted(Conflict):
    """A claim of a campaign, or a trial, from an evaluator kind the campaign does not admit (a sim
    worker on a physical campaign, a simulated trial on a physical robot, or the other way round)."""

    code = "evaluator_not_admitted"


class StaleEpoch(Conflict):
    """A write whose fencing epoch is not the claim's epoch."""

    code = "stale_epoch"


class LeaseExpired(Conflict):
    """A write on a claim whose lease has lapsed (the reaper will re-queue the robot)."""

    code = "lease_expired"


class IdempotencyConflict(Conflict):
    """A trial post reuses a ``trial_id`` with a different payload."""

    code = "idempotency_conflict"


class TrialIndexTaken(Conflict):
    """A trial post with a new ``trial_id`` but an index this robot already has."""

    code = "trial_index_taken"


class TrialIndexOutOfBudget(Conflict):
    """A worker's trial post at an index at or past the campaign's ``trials_per_robot`` (plus its
    ``sim_trials_per_robot`` when it has a sim pass).

    Staff manual trials (``POST /robots/{id}/trials``) are not bounded: they take the robot's next index,
    so a stand run after the budget is spent is stored beyond it.
    """

    code = "trial_index_out_of_budget"


class TrialBudgetSpent(Conflict):
    """A worker's trial post on a campaign with a sim pass when the robot already has its budget of
    trials of that fidelity: ``sim_trials_per_robot`` simulated trials (code ``sim_budget_spent``) or
    ``trials_per_robot`` physical ones (code ``physical_budget_spent``). Nothing is written."""

    code = "trial_budget_spent"


class NoTrials(Conflict):
    """Completing a claim whose robot has no trial (release it instead)."""

    code = "no_trials"


class NoPhysicalTrials(NoTrials):
    """Completing a claim whose robot has trials, but none physical, in a campaign whose results use
    physical trials only (``results_fidelity = physical``): a simulated pass alone gives it no best."""

    code = "no_physical_trials"


class RobotNotTestable(Conflict):
    """A manual trial for a robot that was never fabricated or came out defective."""

    code = "robot_not_testable"


# ----------------------------------------------------------------------------- 422


class InvalidInput(FabloopError):
    """Input that passes the schema but not the domain rules (e.g. a controller outside its space)."""

    status = 422
    code = "invalid_input"


class ControllerOutOfSpace(InvalidInput):
    """A controller with the wrong length or a value outside the campaign's controller space."""

    code = "controller_out_of_space"


class SlotOutOfRange(InvalidInput):
    """A defective slot that is not a slot of the wafer."""

    code = "slot_out_of_range"


class ImportInvalid(InvalidInput):
    """A campaign import document that is not a fabloop export or is inconsistent."""

    code = "import_invalid"


# ----------------------------------------------------------------------------- 503


class ProposalFailed(FabloopError):
    """The optimizer could not propose the next wafer (the campaign stays as it was; retried by the reaper)."""

    status = 503
    code = "proposal_failed"


# ----------------------------------------------------------------------------- 429


class ClaimCapReached(FabloopError):
    """A worker token already holds its ``max_active_claims`` active claims; retry after ``retry_after_s``."""

    status = 429
    code = "claim_cap_reached"
    retry_after_s: int = 5


class _RetryLater(FabloopError):
    """A 429 whose ``Retry-After`` (whole seconds, at least 1) is computed per request."""

    status = 429

    def __init__(self, message: str, *, retry_after_s: int, detail: Any | None = None) -> None:
        super().__init__(message, detail=detail)
        self.retry_after_s = max(1, int(retry_after_s))


class RateLimited(_RetryLater):
    """A token sent requests faster than the server's per-token rate (``service.ratelimit``)."""

    code = "rate_limited"


class ClaimThrottled(_RetryLater):
    """A token that abandoned many claims lately (released without a trial, or let lapse) claims again
    before its growing wait is over, or while it still holds a claim (``service.claims``)."""

    code = "claim_throttled"
