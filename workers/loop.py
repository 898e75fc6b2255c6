"""The worker loop: claim a robot → tune it trial by trial → complete → claim the next.

One :class:`Worker` runs ``concurrency`` slots, each a thread with its own evaluator (PyBullet clients are
not shared). A slot claims (``204`` → idle wait with jitter), then a :class:`RobotRun` tunes the robot:

1. start the :class:`~workers.lease.Heartbeater` (every ``heartbeat_s`` = lease / 3);
2. build the :class:`~workers.controller_search.RobotTuner`: the robot's posted trials are told first and
   count toward the budget; contextual campaigns also tell the campaign's earlier trials; the search
   targets the fidelity the slot's evaluator measures at (``sim``: simulated, ``manual`` / ``command``:
   physical, or what a ``command`` driver's posted trials turned out to be; see
   :mod:`workers.controller_search`) and sees the other fidelity's trials accordingly;
3. for each remaining trial: make sure the lease is valid (renewed recently, else a synchronous
   heartbeat) *before* starting the experiment → ask → evaluate → post (client-made ``trial_id``; the
   same payload is retried on network errors/5xx with capped exponential backoff and jitter; a 409 is
   never retried) → tell; contextual campaigns take in siblings' new trials every ``sync_every`` trials;
4. ``complete``. On a campaign with a sim pass, a sim worker's claim is the robot's sim pass
   (``ClaimGranted.sim_pass``): it runs ``sim_trials_per_robot`` simulated trials, and its complete
   gives the robot back for the stand (a success, :attr:`RobotOutcome.COMPLETED`).

A 409 on a heartbeat or a post means the lease is lost: the robot stops at once (nothing more is
posted) and the slot goes back to claiming. A first SIGTERM/SIGINT lets the current trial finish and be
posted, then releases the claim; a second one (or ``shutdown_grace_s`` later) abandons the trial
unposted. A trial the server acknowledged is never lost: it is in the DB and a re-claim resumes after it.
"""

from __future__ import annotations

import logging
import random
import signal
import threading
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, TypeVar

from service.schemas import ClaimGranted, TrialPublic, TrialReport
from workers.client import (
    ClientError,
    Forbidden,
    LeaseLost,
    NotFound,
    ProtocolError,
    RequestRejected,
    ServerUnavailable,
    ServiceClient,
    Unauthorized,
)
from workers.config import WorkerSettings
from workers.controller_search import Fidelity, RobotTuner, evaluator_fidelity
from workers.evaluators import (
    EvaluationFailed,
    OperatorQuit,
    RobotReportedBroken,
    RobotSkipped,
    StatusDisplay,
    TrialAborted,
    TrialEvaluator,
    TrialSpec,
)
from workers.evaluators.base import part_label
from workers.lease import Heartbeater, Lease
from workers.logs import emit
from workers.progress import SlotProgress
from workers.retry import call_with_retry

T = TypeVar("T")

EvaluatorFactory = Callable[[], TrialEvaluator]

#: Exit codes of :meth:`Worker.run`.
EXIT_OK = 0
EXIT_FATAL = 2


class RobotOutcome(StrEnum):
    """How a :class:`RobotRun` ended."""

    #: Every trial posted and ``complete`` acknowledged.
    COMPLETED = "completed"
    #: Given back to the server (shutdown, aborted trial, the operator quit).
    RELEASED = "released"
    #: The operator skipped it: given back uncounted; this worker passes over it for the session.
    SKIPPED = "skipped"
    #: The operator marked it broken: released as ``failed`` (the server's ``RobotStatus.FAILED``).
    MARKED_BROKEN = "marked_broken"
    #: Given back after an evaluation failure: the robot is ready again at once, its attempt refunded
    #: (not the server's ``RobotStatus.FAILED``, a robot given up).
    EVALUATION_FAILED = "evaluation_failed"
    #: The lease was lost (409); the robot stopped without further writes.
    LEASE_LOST = "lease_lost"
    #: The worker stopped with the claim still held (e.g. server down during shutdown); the reaper frees it.
    ABANDONED = "abandoned"


class StopSignal:
    """Graceful then forced shutdown, shared by every slot.

    The first :meth:`request` sets :attr:`graceful` (finish and post the current trial, release, exit);
    a second one, or ``grace_s`` later, sets :attr:`abort` (abandon the current trial unposted) and fires
    every subscribed event (evaluator cancels, retry waits).

    Args:
        grace_s: Seconds after the first request before it escalates to an abort.
    """

    def __init__(self, grace_s: float = 15.0) -> None:
        self.graceful = threading.Event()
        self.abort = threading.Event()
        self.grace_s = grace_s
        self._lock = threading.Lock()
        self._subscribers: set[threading.Event] = set()
        self._timer: threading.Timer | None = None

    def request(self, reason: str = "") -> None:
        """Ask the worker to stop (call twice to abandon the current trials)."""
        if self.graceful.is_set():
            self.force(reason or "second stop request")
            return
        emit(logging.WARNING, "stop_requested", reason=reason, mode="graceful", grace_s=self.grace_s)
        self.graceful.set()
        self._timer = threading.Timer(self.grace_s, self.force, args=("shutdown grace period over",))
        self._timer.daemon = True
        self._timer.start()

    def force(self, reason: str = "") -> None:
        """Abandon the current trials now."""
        with self._lock:
            if self.abort.is_set():
                return
            self.graceful.set()
            self.abort.set()
            subscribers = list(self._subscribers)
        emit(logging.WARNING, "stop_requested", reason=reason, mode="abort")
        for event in subscribers:
            event.set()

    def subscribe(self, event: threading.Event) -> None:
        """Set ``event`` on abort (at once if already aborting)."""
        with self._lock:
            self._subscribers.add(event)
            aborting = self.abort.is_set()
        if aborting:
            event.set()

    def unsubscribe(self, event: threading.Event) -> None:
        """Stop tracking ``event``."""
        with self._lock:
            self._subscribers.discard(event)

    def cancel_timer(self) -> None:
        """Stop the escalation timer (the worker exited)."""
        if self._timer is not None:
            self._timer.cancel()


@dataclass
class SlotStats:
    """What one slot did (returned by :meth:`Worker.run` for tests and the CLI's ``--json``)."""

    robots: dict[str, int] = field(default_factory=lambda: {o.value: 0 for o in RobotOutcome})
    trials_posted: int = 0
    claims: int = 0


class RobotRun:
    """Tunes one claimed robot to the end of its budget (or until stopped / the lease is lost).

    Args:
        client: The service client.
        claim: The server's grant.
        evaluator: This slot's evaluator.
        settings: Worker settings.
        stop: The worker's stop signal.
        worker_name: Name of this slot (for logs).
        progress: Live display.
        slot: Slot number (for the display).
        stats: Counters to update.
        target: The fidelity the search targets (default: the evaluator kind's,
            :func:`~workers.controller_search.evaluator_fidelity`); after :meth:`run`, :attr:`target` is
            the one the robot was tuned at.
    """

    def __init__(
        self,
        *,
        client: ServiceClient,
        claim: ClaimGranted,
        evaluator: TrialEvaluator,
        settings: WorkerSettings,
        stop: StopSignal,
        worker_name: str,
        progress: SlotProgress,
        slot: int,
        stats: SlotStats,
        target: Fidelity | None = None,
    ) -> None:
        self.client = client
        self.claim = claim
        self.evaluator = evaluator
        self.settings = settings
        self.stop = stop
        self.worker_name = worker_name
        self.progress = progress
        self.slot = slot
        self.stats = stats
        self.target: Fidelity = target or evaluator_fidelity(settings.evaluator)
        self.cancel = threading.Event()
        self.lease = Lease(
            claim_id=claim.claim_id,
            epoch=claim.epoch,
            lease_s=claim.lease_s,
            heartbeat_s=claim.heartbeat_s,
            cancel=self.cancel,
        )
        # Requests of this claim must answer well inside the lease.
        self.timeout_s = max(0.5, min(settings.request_timeout_s, claim.lease_s / 2))
        self._cursor: int | None = None
        #: The operator's terminal, if the evaluator has one.
        self.display = evaluator if isinstance(evaluator, StatusDisplay) else None
        #: The robot as the server answered the release (status, failures), if it did.
        self.released: dict[str, Any] = {}
        self.label = part_label(
            campaign_id=claim.campaign.id,
            campaign_name=claim.campaign_name,
            wafer_index=claim.wafer_index,
            slot=claim.robot.slot,
            robot_id=claim.robot.id,
        )

    # ------------------------------------------------------------------------------------------ helpers

    def _fields(self) -> dict[str, object]:
        c = self.claim
        return {
            "worker": self.worker_name,
            "claim_id": c.claim_id,
            "epoch": c.epoch,
            "robot_id": c.robot.id,
            "campaign_id": c.campaign.id,
        }

    def _retry(self, fn: Callable[[], T], what: str, *, deadline_s: float | None = None) -> T:
        return call_with_retry(
            fn,
            what=what,
            backoff_max_s=self.settings.backoff_max_s,
            interrupt=self.cancel,
            deadline_s=deadline_s,
            extra=self._fields(),
        )

    def _ensure_lease(self, heartbeater: Heartbeater) -> None:
        """Confirm the lease before an experiment starts (a synchronous heartbeat unless just renewed).

        Raises:
            LeaseLost: the lease is gone.
            ServerUnavailable: interrupted while the server was down.
        """
        if self.lease.lost.is_set():
            raise LeaseLost(self.lease.lost_reason)
        if self.lease.fresh():
            return
        self._retry(heartbeater.beat, "heartbeat")

    def _sync_shared(self, tuner: RobotTuner) -> int:
        """Tell the campaign's trials posted since the cursor (contextual campaigns)."""
        if not tuner.contextual:
            return 0
        campaign_id = self.claim.campaign.id

        def fetch() -> list[TrialPublic]:
            return list(
                self.client.iter_campaign_trials(campaign_id, after=self._cursor, timeout_s=self.timeout_s)
            )

        items = self._retry(fetch, "campaign_trials")
        if items:
            self._cursor = max(t.id for t in items)
        new = tuner.tell_shared(items)
        if new:
            emit(logging.INFO, "shared_trials", **self._fields(), new=new, cursor=self._cursor)
        return new

    @staticmethod
    def _model_fields(tuner: RobotTuner) -> dict[str, object]:
        """Model diagnostics for a log line: the learned sim-to-physical ``correlation`` and the
        simulated trials the search holds, when it has a cross-fidelity model (else nothing)."""
        rho = tuner.correlation
        if rho is None:
            return {}
        return {"correlation": round(rho, 4), "n_simulated": int(getattr(tuner.search, "n_simulated", 0))}

    def _notice(self, text: str) -> None:
        if self.display is not None:
            self.display.show_notice(text)

    def _show(self, tuner: RobotTuner | None, status: str) -> None:
        if tuner is None:
            self.progress.update(self.slot, status=status)
        else:
            self.progress.update(
                self.slot, status=status, done=tuner.n_done, total=tuner.budget, best=tuner.best_reward
            )

    def _release(self, reason: str, *, evaluation_failed: bool = False, failed: bool = False) -> RobotOutcome:
        """Give the robot back (ready again; with ``evaluation_failed`` one failure is counted against
        the campaign's ``max_failures``; with ``failed`` it is broken, no more trials); returns RELEASED,
        LEASE_LOST, or ABANDONED if the server could not be told.

        Retried for at most ``shutdown_grace_s`` (2 s when aborting); after that the reaper frees the robot
        once its lease lapses.
        """
        self.lease.closing.set()
        deadline_s = (
            min(2.0, self.settings.shutdown_grace_s)
            if self.stop.abort.is_set()
            else self.settings.shutdown_grace_s
        )
        try:
            self.released = call_with_retry(
                lambda: self.client.release(
                    self.claim.claim_id,
                    self.claim.epoch,
                    reason=reason[:1000],
                    failed=failed,
                    evaluation_failed=evaluation_failed,
                    timeout_s=self.timeout_s,
                ),
                what="release",
                backoff_max_s=self.settings.backoff_max_s,
                deadline_s=deadline_s,
                extra=self._fields(),
            )
        except LeaseLost:
            emit(logging.WARNING, "release_refused", **self._fields(), reason="lease already lost")
            return RobotOutcome.LEASE_LOST
        except ClientError as exc:
            emit(logging.ERROR, "release_failed", **self._fields(), error=str(exc)[:300])
            return RobotOutcome.ABANDONED
        emit(
            logging.INFO,
            "released",
            **self._fields(),
            reason=reason[:300],
            failed=failed,
            evaluation_failed=evaluation_failed,
        )
        return RobotOutcome.RELEASED

    # ------------------------------------------------------------------------------------------ the run

    def run(self) -> RobotOutcome:
        """Tune the robot; never raises for protocol or evaluation errors (they end the run)."""
        self.stop.subscribe(self.cancel)
        heartbeater = Heartbeater(
            self.client, self.lease, timeout_s=min(self.timeout_s, self.lease.heartbeat_s)
        )
        heartbeater.start()
        tuner: RobotTuner | None = None
        try:
            tuner = RobotTuner(self.claim, target=self.target)
            emit(
                logging.INFO,
                "claimed",
                **self._fields(),
                lease_s=self.claim.lease_s,
                heartbeat_s=self.claim.heartbeat_s,
                contextual=tuner.contextual,
                fidelity=tuner.target,
                posted=tuner.n_done,
                budget=tuner.budget,
                attempts=self.claim.robot.attempts,
            )
            self._notice(f"claimed {self.label}: {tuner.n_done} of {tuner.budget} trials already posted")
            self._sync_shared(tuner)
            since_sync = 0
            while tuner.remaining > 0:
                if self.stop.graceful.is_set():
                    return self._release("worker shutting down")
                self._ensure_lease(heartbeater)
                self._show(tuner, f"robot {self.claim.robot.id} ")
                self._one_trial(tuner)
                since_sync += 1
                if since_sync >= self.settings.sync_every and tuner.remaining > 0:
                    self._sync_shared(tuner)
                    since_sync = 0
            self.lease.closing.set()
            self._retry(
                lambda: self.client.complete(self.claim.claim_id, self.claim.epoch, timeout_s=self.timeout_s),
                "complete",
            )
            emit(
                logging.INFO,
                "completed",
                **self._fields(),
                trials=tuner.n_done,
                best_reward=tuner.best_reward,
                sim_pass=tuner.sim_pass,
                **self._model_fields(tuner),
            )
            best = "-" if tuner.best_reward is None else f"{tuner.best_reward:.4g} m"
            if tuner.sim_pass:
                # The server gave the robot back for the stand (docs/runbook.md): a success, not a loss.
                self._notice(f"{self.label} sim pass done: {tuner.n_done} simulated trials, best {best}")
            else:
                self._notice(f"{self.label} done: {tuner.n_done} trials, best {best}")
            return RobotOutcome.COMPLETED
        except LeaseLost as exc:
            self.lease.lose(str(exc))
            self._notice(f"the lease on {self.label} was lost ({exc}); nothing more is sent for it")
            return RobotOutcome.LEASE_LOST
        except (OperatorQuit, RobotSkipped, RobotReportedBroken) as exc:
            if self.lease.lost.is_set():
                return RobotOutcome.LEASE_LOST
            return self._operator_ended(exc)
        except TrialAborted as exc:
            if self.lease.lost.is_set():
                return RobotOutcome.LEASE_LOST
            emit(logging.WARNING, "trial_abandoned", **self._fields(), reason=str(exc)[:300])
            return self._release(f"trial abandoned: {exc}")
        except EvaluationFailed as exc:
            if self.lease.lost.is_set():
                return RobotOutcome.LEASE_LOST
            emit(logging.ERROR, "evaluation_failed", **self._fields(), error=str(exc)[:500])
            released = self._release(f"evaluation failed: {exc}", evaluation_failed=True)
            if released is RobotOutcome.RELEASED:
                failures = self.released.get("failures", "?")
                status = self.released.get("status", "?")
                self._notice(f"failed run recorded for {self.label}: failures {failures}, robot now {status}")
            return RobotOutcome.EVALUATION_FAILED if released is RobotOutcome.RELEASED else released
        except ServerUnavailable as exc:
            # Only raised when a retry loop was interrupted (abort or lease lost).
            if self.lease.lost.is_set():
                return RobotOutcome.LEASE_LOST
            emit(logging.WARNING, "robot_abandoned", **self._fields(), error=str(exc)[:300])
            return self._release("worker stopping while the server was unreachable")
        except (Unauthorized, Forbidden, NotFound, RequestRejected, ProtocolError) as exc:
            emit(logging.ERROR, "robot_error", **self._fields(), error=str(exc)[:500])
            if isinstance(exc, Unauthorized | Forbidden | NotFound):
                self.lease.lose(str(exc))
                return RobotOutcome.LEASE_LOST
            return self._release(f"worker error: {exc}")
        except (
            Exception
        ) as exc:  # a bug in the tuner or evaluator: give the robot back, keep the daemon alive
            logging.getLogger("fabloop.worker").exception("robot_crashed", extra={"fields": self._fields()})
            return self._release(f"worker error: {type(exc).__name__}: {exc}")
        finally:
            if tuner is not None and tuner.target is not None:
                self.target = tuner.target
            heartbeater.stop()
            self.stop.unsubscribe(self.cancel)
            self._show(None, "idle")

    def _operator_ended(self, exc: TrialAborted) -> RobotOutcome:
        """Give the robot back as the operator said: skipped, broken, or quitting (then stop the worker)."""
        emit(logging.WARNING, "operator_ended_robot", **self._fields(), reason=str(exc)[:300])
        if isinstance(exc, RobotReportedBroken):
            released = self._release(f"marked broken by the operator: {exc.reason}", failed=True)
            if released is RobotOutcome.RELEASED:
                status = self.released.get("status", "?")
                self._notice(f"{self.label} marked broken (robot now {status}): {exc.reason}")
                return RobotOutcome.MARKED_BROKEN
            return released
        if isinstance(exc, RobotSkipped):
            released = self._release("skipped by the operator")
            if released is RobotOutcome.RELEASED:
                self._notice(
                    f"skipped {self.label}: back in the queue, not counted; this worker will not take it "
                    "again this session"
                )
                return RobotOutcome.SKIPPED
            return released
        released = self._release(f"the operator quit: {exc}")
        self._notice(f"gave {self.label} back (not counted); the worker stops")
        self.stop.request("the operator quit")
        return released

    def _one_trial(self, tuner: RobotTuner) -> None:
        """Ask → evaluate → post → tell one trial.

        Raises:
            LeaseLost: the lease was lost during the trial (it is not posted).
            TrialAborted, EvaluationFailed: from the evaluator.
            ServerUnavailable: the post was interrupted.
        """
        claim = self.claim
        controller, phase = tuner.ask()
        index = tuner.next_index
        spec = TrialSpec(
            campaign_id=claim.campaign.id,
            robot_id=claim.robot.id,
            index=index,
            n_trials=tuner.budget,
            morphology=tuple(claim.robot.morphology),
            controller=tuple(controller),
            morphology_space=tuple(claim.campaign.morphology_space),
            controller_space=tuple(claim.campaign.controller_space),
            campaign_name=claim.campaign_name,
            wafer_index=claim.wafer_index,
            slot=claim.robot.slot,
            number=tuner.n_done + 1,
        )
        # After a graceful stop request the trial in progress still finishes; only an abort cancels it.
        outcome = self.evaluator.evaluate(spec, cancel=self.cancel)
        if self.lease.lost.is_set():
            raise LeaseLost(self.lease.lost_reason or "lease lost during the trial")
        report = TrialReport(
            epoch=claim.epoch,
            trial_id=uuid.uuid4(),
            index=index,
            controller=controller,
            reward=outcome.reward,
            phase=phase,
            provenance=outcome.provenance,
            metrics=outcome.metrics,
            wall_s=round(outcome.wall_s, 6),
        )
        fields = {**self._fields(), "trial_id": str(report.trial_id), "index": index}
        emit(logging.INFO, "trial_posting", **fields, reward=outcome.reward)
        try:
            stored = self._retry(
                lambda: self.client.post_trial(claim.claim_id, report, timeout_s=self.timeout_s), "post_trial"
            )
        except LeaseLost as exc:
            emit(logging.WARNING, "trial_rejected", **fields, status=exc.status, error=str(exc)[:300])
            raise
        self.stats.trials_posted += 1
        tuner.tell_posted(stored)
        self._show(tuner, f"robot {claim.robot.id} ")
        best = "-" if tuner.best_reward is None else f"{tuner.best_reward:.4g} m"
        self._notice(
            f"  sent: trial {tuner.n_done} of {tuner.budget} of {self.label}, reward {outcome.reward:.4g} m "
            f"(best so far {best})"
        )
        emit(
            logging.INFO,
            "trial_posted",
            **fields,
            reward=outcome.reward,
            phase=phase.value,
            server_id=getattr(stored, "id", None),
            n_done=tuner.n_done,
            budget=tuner.budget,
            best_reward=tuner.best_reward,
            wall_s=round(outcome.wall_s, 3),
            **self._model_fields(tuner),
        )


class Worker:
    """The daemon: ``settings.concurrency`` slots of claim → tune → complete.

    Args:
        client: The service client (shared by the slots; httpx clients are thread-safe).
        settings: Worker settings.
        evaluator_factory: Makes one evaluator per slot (called in the slot's thread).
        stop: Stop signal (a new one by default; :meth:`install_signal_handlers` wires it to SIGTERM/SIGINT).
        progress: Live display (off by default).
    """

    def __init__(
        self,
        client: ServiceClient,
        settings: WorkerSettings,
        evaluator_factory: EvaluatorFactory,
        *,
        stop: StopSignal | None = None,
        progress: SlotProgress | None = None,
    ) -> None:
        self.client = client
        self.settings = settings
        self.evaluator_factory = evaluator_factory
        self.stop = stop or StopSignal(settings.shutdown_grace_s)
        self.progress = progress or SlotProgress(settings.concurrency, enabled=False)
        self.stats = [SlotStats() for _ in range(settings.concurrency)]
        self.exit_code = EXIT_OK
        self._lock = threading.Lock()
        #: Robots an operator skipped, per slot: not claimed again this session.
        self.skipped: list[set[int]] = [set() for _ in range(settings.concurrency)]
        #: False once the server refused ``exclude_robot_ids`` (an older server): skip on this side.
        self._server_excludes = True
        self._campaign_name: str | None = None
        #: The operators' terminals of the slots (told when the worker is asked to stop).
        self._displays: list[StatusDisplay] = []
        #: The fidelity each slot's last robot was tuned at (a ``command`` driver may turn out to
        #: simulate): its next robot starts there.
        self._targets: list[Fidelity | None] = [None] * settings.concurrency

    def slot_name(self, slot: int) -> str:
        """Worker name of ``slot`` as sent with claims."""
        return self.settings.name if self.settings.concurrency == 1 else f"{self.settings.name}/{slot}"

    def install_signal_handlers(self) -> None:
        """SIGTERM and SIGINT request a graceful stop (twice: abandon the current trials)."""

        def handler(signum: int, _frame: object) -> None:
            self.request_stop(signal.Signals(signum).name)

        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)

    def request_stop(self, reason: str) -> None:
        """A stop request (a signal): graceful the first time, then abandon; an operator is told which."""
        forcing = self.stop.graceful.is_set()
        self.stop.request(reason)
        if forcing:
            text = "\n! stopping now: a trial in progress is abandoned, nothing more is sent"
        else:
            text = (
                f"\n! stopping ({reason}): finish and send the trial in progress within "
                f"{self.stop.grace_s:g} s to keep it, or press Ctrl-C again to abandon it"
            )
        for display in list(self._displays):
            display.show_notice(text)

    def _fatal(self, slot: int, exc: Exception) -> None:
        emit(logging.ERROR, "worker_fatal", worker=self.slot_name(slot), error=str(exc)[:500])
        with self._lock:
            self.exit_code = EXIT_FATAL
        self.stop.force(f"fatal: {type(exc).__name__}")

    def _idle(self, base_s: float) -> None:
        self.stop.graceful.wait(random.uniform(0.5, 1.5) * base_s)

    def _claim(self, slot: int) -> ClaimGranted | None:
        request_id = (
            uuid.uuid4()
        )  # one id for this claim and all its retries: a lost answer claims nothing new

        def claim() -> ClaimGranted | None:
            exclude = sorted(self.skipped[slot]) if self._server_excludes else []
            try:
                return self.client.claim(
                    worker_name=self.slot_name(slot),
                    campaign_id=self.settings.campaign_id,
                    request_id=request_id,
                    evaluator=self.settings.evaluator,
                    exclude_robot_ids=exclude,
                    timeout_s=self.settings.request_timeout_s,
                )
            except RequestRejected as exc:
                if not exclude or exc.status != 422:
                    raise
                emit(
                    logging.WARNING,
                    "claim_exclude_refused",
                    worker=self.slot_name(slot),
                    error=str(exc)[:300],
                )
                self._server_excludes = False  # an older server: pass over skipped robots here instead
                return claim()

        return call_with_retry(
            claim,
            what="claim",
            backoff_max_s=self.settings.backoff_max_s,
            interrupt=self.stop.graceful,
            extra={"worker": self.slot_name(slot)},
        )

    def _display(self, evaluator: TrialEvaluator) -> StatusDisplay | None:
        return evaluator if isinstance(evaluator, StatusDisplay) else None

    def _show_waiting(self, slot: int, display: StatusDisplay) -> None:
        """The operator's waiting line: which campaign, which evaluator, skipped robots."""
        campaign_id = self.settings.campaign_id
        if campaign_id is None:
            what = f"any campaign that admits {self.settings.evaluator} trials"
        else:
            state = ""
            try:
                campaign = self.client.campaign(campaign_id, timeout_s=self.settings.request_timeout_s)
                self._campaign_name = campaign.name
                if campaign.status != "active":
                    state = f", which is {campaign.status}"
                else:
                    state = self._wafer_state(campaign_id)
            except ClientError:
                pass  # best effort: the line still says what the worker waits for
            what = f"campaign {self._campaign_name or campaign_id} ({self.settings.evaluator}){state}"
        skipped = len(self.skipped[slot])
        passed = f" · {skipped} skipped robot{'s' if skipped != 1 else ''} passed over" if skipped else ""
        display.show_status(f"waiting for a robot of {what}…{passed} · Ctrl-C to quit")

    def _wafer_state(self, campaign_id: int) -> str:
        """Why nothing is ready, from the campaign's newest wafer (``"; wafer 1 ordered, not fabricated"``).

        Raises:
            ClientError: the wafers could not be read.
        """
        wafers = self.client.wafers(campaign_id, timeout_s=self.settings.request_timeout_s).items
        if not wafers:
            return ""
        wafer = max(wafers, key=lambda w: w.index)
        waiting = {
            "proposed": "proposed, not ordered yet",
            "ordered": "ordered, not fabricated yet",
            "complete": "complete, the next one not proposed yet",
            "cancelled": "cancelled",
        }
        if wafer.status in waiting:
            return f"; wafer {wafer.index} {waiting[wafer.status]}"
        counts: dict[str, int] = {}
        for robot in wafer.robots:
            counts[robot.status.replace("_", " ")] = counts.get(robot.status.replace("_", " "), 0) + 1
        return f"; wafer {wafer.index}: " + ", ".join(f"{n} {status}" for status, n in sorted(counts.items()))

    def _pass_over(self, slot: int, claim: ClaimGranted) -> None:
        """Give back a skipped robot an older server granted anyway (it could not exclude it)."""
        try:
            self.client.release(
                claim.claim_id,
                claim.epoch,
                reason="skipped by the operator earlier in this session",
                timeout_s=self.settings.request_timeout_s,
            )
        except ClientError as exc:
            emit(logging.WARNING, "release_failed", worker=self.slot_name(slot), error=str(exc)[:300])

    def run_slot(self, slot: int) -> None:
        """Body of one slot's thread."""
        stats = self.stats[slot]
        try:
            evaluator = self.evaluator_factory()
        except Exception as exc:
            self._fatal(slot, exc)
            return
        failures_in_a_row = 0
        display = self._display(evaluator)
        if display is not None:
            self._displays.append(display)
        try:
            while not self.stop.graceful.is_set():
                try:
                    claim = self._claim(slot)
                except ServerUnavailable:
                    break  # interrupted by the stop signal
                except LeaseLost as exc:
                    # A retried claim whose first answer was lost, and its lease lapsed meanwhile: the
                    # reaper re-queues that robot; claim again with a new request id.
                    emit(
                        logging.WARNING,
                        "claim_request_ended",
                        worker=self.slot_name(slot),
                        error=str(exc)[:300],
                    )
                    continue
                except (Unauthorized, Forbidden, RequestRejected, NotFound, ProtocolError) as exc:
                    self._fatal(slot, exc)
                    break
                if claim is not None and claim.robot.id in self.skipped[slot]:
                    self._pass_over(slot, claim)
                    claim = None
                if claim is None:
                    emit(logging.DEBUG, "idle", worker=self.slot_name(slot))
                    if self.settings.once:
                        break
                    if display is not None:
                        self._show_waiting(slot, display)
                    self._idle(self.settings.idle_s)
                    continue
                stats.claims += 1
                run = RobotRun(
                    client=self.client,
                    claim=claim,
                    evaluator=evaluator,
                    settings=self.settings,
                    stop=self.stop,
                    worker_name=self.slot_name(slot),
                    progress=self.progress,
                    slot=slot,
                    stats=stats,
                    target=self._targets[slot],
                )
                outcome = run.run()
                self._targets[slot] = run.target
                stats.robots[outcome.value] += 1
                if outcome is RobotOutcome.SKIPPED:
                    self.skipped[slot].add(claim.robot.id)
                if self.settings.once:
                    break
                failures_in_a_row = failures_in_a_row + 1 if outcome is RobotOutcome.EVALUATION_FAILED else 0
                if failures_in_a_row:
                    # The evaluator keeps failing (a driver, a stand): wait longer each time, up to the
                    # backoff cap, rather than spin; the server offers other robots first meanwhile.
                    wait_s = min(
                        self.settings.idle_s * 2 ** (failures_in_a_row - 1), self.settings.backoff_max_s
                    )
                    emit(
                        logging.WARNING,
                        "backing_off",
                        worker=self.slot_name(slot),
                        failures_in_a_row=failures_in_a_row,
                        wait_s=round(wait_s, 3),
                    )
                    self.stop.graceful.wait(wait_s)
                elif outcome is RobotOutcome.RELEASED:
                    self._idle(self.settings.idle_s)  # do not hot-loop on a robot handed back
                elif outcome is RobotOutcome.SKIPPED and not self._server_excludes:
                    self._idle(self.settings.idle_s)
        finally:
            try:
                evaluator.close()
            except Exception as exc:
                emit(
                    logging.WARNING,
                    "evaluator_close_failed",
                    worker=self.slot_name(slot),
                    error=repr(exc)[:300],
                )

    def run(self) -> int:
        """Run every slot until they finish (``once``) or the stop signal; returns the exit code."""
        emit(
            logging.INFO,
            "worker_started",
            worker=self.settings.name,
            server=self.settings.server_url,
            concurrency=self.settings.concurrency,
            evaluator=self.settings.evaluator,
        )
        threads = [
            threading.Thread(target=self.run_slot, args=(slot,), name=f"slot-{slot}", daemon=True)
            for slot in range(self.settings.concurrency)
        ]
        self.progress.start()
        try:
            for t in threads:
                t.start()
            while any(t.is_alive() for t in threads):
                for t in threads:
                    t.join(timeout=0.2)  # short joins keep the main thread responsive to signals
        finally:
            self.progress.stop()
            self.stop.cancel_timer()
        total = {o.value: sum(s.robots[o.value] for s in self.stats) for o in RobotOutcome}
        emit(
            logging.INFO,
            "worker_stopped",
            worker=self.settings.name,
            exit_code=self.exit_code,
            trials_posted=sum(s.trials_posted for s in self.stats),
            robots=total,
        )
        return self.exit_code

    def summary(self) -> dict[str, object]:
        """Counts of what the worker did (JSON-ready)."""
        return {
            "claims": sum(s.claims for s in self.stats),
            "trials_posted": sum(s.trials_posted for s in self.stats),
            "robots": {o.value: sum(s.robots[o.value] for s in self.stats) for o in RobotOutcome},
            "exit_code": self.exit_code,
        }
