"""HTTP client of the worker protocol (``/api/v1``), coded to the wire contract in ``service.schemas``.

:class:`ServiceClient` wraps an injected :class:`httpx.Client`: production builds one with
:meth:`ServiceClient.connect`; tests pass FastAPI's ``TestClient(app)`` (an ``httpx.Client``) or a client
on an ``httpx.MockTransport``. Each method makes exactly one request; retrying is the caller's choice
(:mod:`workers.retry`), because only requests that carry an idempotency key may be repeated: a claim
with its ``request_id``, a trial with its ``trial_id``, a heartbeat, a complete or a release at the
claim's epoch (docs/reliability.md §1).

Status codes become typed errors, once, here:

====================  ==========================================================================
status                error
====================  ==========================================================================
network error, 5xx    :class:`ServerUnavailable` (also 429, 408): safe to retry idempotent calls
401                   :class:`Unauthorized`
403                   :class:`Forbidden`
404                   :class:`NotFound`
409 of the lease      :class:`LeaseLost` (``stale_epoch``, ``lease_expired``, ``claim_not_active``,
                      ``claim_request_ended``, ``campaign_closed``, or no code): the claim's lease or
                      epoch is gone; stop the robot, send nothing more for it
other 409             :class:`RequestRejected` (a policy such as ``evaluator_not_admitted``, a spent
                      budget, a taken trial index, ``no_physical_trials``, ...): the claim still holds;
                      never retried; the robot is given back (released), not left to lapse
other 4xx             :class:`RequestRejected`: the request itself is wrong; never retried
====================  ==========================================================================
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any
from uuid import UUID

import httpx
from pydantic import ValidationError

from service.schemas import (
    CampaignPublic,
    ClaimComplete,
    ClaimGranted,
    ClaimRelease,
    ClaimRequest,
    EvaluatorKind,
    Heartbeat,
    LeaseStatus,
    TrialPublic,
    TrialReport,
    TrialsPage,
    WafersPublic,
)

API = "/api/v1"
#: 409 codes that say the claim itself is gone (ended, re-claimed at a later epoch, lapsed, or its
#: campaign closed): stop the robot. Every other 409 refuses the request while the claim still holds
#: (a campaign's policy, a spent budget, a taken trial index, a robot with no physical trial to
#: complete), so the worker gives the robot back with a reason instead of letting its lease lapse and
#: burn an attempt. A 409 without a code (an older server) is taken as a lost lease.
_LEASE_409 = frozenset(
    {"stale_epoch", "lease_expired", "claim_not_active", "claim_request_ended", "campaign_closed"}
)


class ClientError(Exception):
    """Base of every error the service client raises.

    Attributes:
        status: HTTP status code (``None`` for a network error).
        code: The server's stable error code (``ErrorBody.code``), if it sent one.
        message: Human-readable message.
    """

    def __init__(self, message: str, *, status: int | None = None, code: str | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message


class ServerUnavailable(ClientError):
    """The server could not be reached, timed out, or answered 5xx/429/408; an idempotent call may be retried.

    Attributes:
        retry_after_s: The server's ``Retry-After`` hint, seconds, if it sent one.
    """

    def __init__(
        self,
        message: str,
        *,
        status: int | None = None,
        code: str | None = None,
        retry_after_s: float | None = None,
    ) -> None:
        super().__init__(message, status=status, code=code)
        self.retry_after_s = retry_after_s


class LeaseLost(ClientError):
    """409: the claim expired, was reaped, was re-claimed (stale epoch) or is closed; stop the robot."""


class Unauthorized(ClientError):
    """401: the token is missing, malformed, expired or revoked."""


class Forbidden(ClientError):
    """403: the token may not do this (wrong role, or another worker's claim)."""


class NotFound(ClientError):
    """404: the claim, campaign or route does not exist."""


class RequestRejected(ClientError):
    """Another 4xx (400, 413, 415, 422...): the request is invalid and must not be retried."""


class ProtocolError(ClientError):
    """A 2xx answer whose body does not match the wire contract."""


def _error_for(response: httpx.Response) -> ClientError:
    """The typed error of a non-2xx response."""
    status = response.status_code
    code: str | None = None
    message = response.reason_phrase or f"HTTP {status}"
    try:
        body = response.json()
        if isinstance(body, dict):
            code = body.get("code") if isinstance(body.get("code"), str) else None
            if isinstance(body.get("message"), str):
                message = body["message"]
            elif body.get("detail") is not None:
                message = str(body["detail"])[:500]
    except ValueError:
        pass
    text = f"{response.request.method} {response.request.url.path} -> {status}: {message}"
    if status >= 500 or status in (408, 429):
        retry_after: float | None = None
        try:
            retry_after = float(response.headers.get("Retry-After", ""))
        except ValueError:
            retry_after = None
        return ServerUnavailable(text, status=status, code=code, retry_after_s=retry_after)
    cls: type[ClientError] = {401: Unauthorized, 403: Forbidden, 404: NotFound, 409: LeaseLost}.get(
        status, RequestRejected
    )
    if status == 409 and code is not None and code not in _LEASE_409:
        cls = RequestRejected
    return cls(text, status=status, code=code)


class ServiceClient:
    """The worker's view of the fabloop REST API.

    Args:
        http: The HTTP client; its ``base_url`` is the server root (``/api/v1`` is added here).
        token: Bearer token to send with every request (omit it if ``http`` already sends one).
        timeout_s: Default per-request timeout, s. Keep it below the lease (see :meth:`with_timeout`).
    """

    def __init__(self, http: httpx.Client, *, token: str | None = None, timeout_s: float = 10.0) -> None:
        self.http = http
        self._headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.timeout_s = float(timeout_s)

    @classmethod
    def connect(cls, server_url: str, token: str, *, timeout_s: float = 10.0) -> ServiceClient:
        """Build a client with its own connection pool to ``server_url``."""
        http = httpx.Client(
            base_url=server_url.rstrip("/"),
            timeout=_timeout(timeout_s),
            headers={"User-Agent": "fabloop-worker"},
            follow_redirects=False,
        )
        return cls(http, token=token, timeout_s=timeout_s)

    def close(self) -> None:
        """Close the underlying connection pool."""
        self.http.close()

    # ------------------------------------------------------------------------------------------- plumbing

    def _request(
        self,
        method: str,
        path: str,
        *,
        json: Any = None,
        params: dict[str, Any] | None = None,
        timeout_s: float | None = None,
    ) -> httpx.Response:
        try:
            response = self.http.request(
                method,
                API + path,
                json=json,
                params=params,
                headers=self._headers,
                timeout=_timeout(timeout_s if timeout_s is not None else self.timeout_s),
            )
        except httpx.TimeoutException as exc:
            raise ServerUnavailable(f"{method} {API}{path}: timed out ({type(exc).__name__})") from exc
        except httpx.TransportError as exc:
            raise ServerUnavailable(f"{method} {API}{path}: {type(exc).__name__}: {exc}") from exc
        if response.status_code >= 300:
            raise _error_for(response)
        return response

    @staticmethod
    def _parse(model: Any, response: httpx.Response) -> Any:
        try:
            return model.model_validate(response.json())
        except (ValueError, ValidationError) as exc:
            raise ProtocolError(
                f"{response.request.method} {response.request.url.path}: answer does not match "
                f"{model.__name__}: {exc}",
                status=response.status_code,
            ) from exc

    @staticmethod
    def _json_or_empty(response: httpx.Response) -> dict[str, Any]:
        if not response.content:
            return {}
        try:
            body = response.json()
        except ValueError:
            return {}
        return body if isinstance(body, dict) else {"body": body}

    # ------------------------------------------------------------------------------------------- protocol

    def claim(
        self,
        *,
        worker_name: str | None = None,
        campaign_id: int | None = None,
        request_id: UUID | None = None,
        evaluator: EvaluatorKind = "sim",
        exclude_robot_ids: list[int] | None = None,
        timeout_s: float | None = None,
    ) -> ClaimGranted | None:
        """``POST /claims``: lease the next ready robot of a campaign that admits ``evaluator``, passing
        over ``exclude_robot_ids`` (robots the operator skipped; sent only when there are some).

        With ``request_id`` the call is idempotent: repeated with the same id after a lost answer, it
        returns the same grant (409 ``claim_request_ended``, a :class:`LeaseLost`, once that claim ended).

        Returns:
            The grant (robot, campaign settings, lease, epoch, posted trials), or ``None`` on 204
            (nothing is ready).

        Raises:
            RequestRejected: also 409 ``evaluator_not_admitted``, ``campaign_id``'s campaign does not
                admit ``evaluator``.
            ServerUnavailable, Unauthorized, Forbidden, ProtocolError.
        """
        body = ClaimRequest(
            worker_name=worker_name,
            campaign_id=campaign_id,
            request_id=request_id,
            evaluator=evaluator,
            exclude_robot_ids=sorted(exclude_robot_ids) if exclude_robot_ids else None,
        ).model_dump(mode="json", exclude_none=True)
        response = self._request("POST", "/claims", json=body, timeout_s=timeout_s)
        if response.status_code == 204 or not response.content:
            return None
        return self._parse(ClaimGranted, response)

    def campaign(self, campaign_id: int, *, timeout_s: float | None = None) -> CampaignPublic:
        """``GET /campaigns/{id}``: the campaign (its name and status, for the operator's terminal).

        Raises:
            NotFound, ServerUnavailable, Unauthorized, Forbidden, ProtocolError.
        """
        response = self._request("GET", f"/campaigns/{campaign_id}", timeout_s=timeout_s)
        return self._parse(CampaignPublic, response)

    def wafers(self, campaign_id: int, *, timeout_s: float | None = None) -> WafersPublic:
        """``GET /campaigns/{id}/wafers``: the campaign's wafers and robots (why nothing is ready).

        Raises:
            NotFound, ServerUnavailable, Unauthorized, Forbidden, ProtocolError.
        """
        response = self._request("GET", f"/campaigns/{campaign_id}/wafers", timeout_s=timeout_s)
        return self._parse(WafersPublic, response)

    def heartbeat(self, claim_id: int, epoch: int, *, timeout_s: float | None = None) -> LeaseStatus:
        """``POST /claims/{id}/heartbeat``: extend the lease.

        Raises:
            LeaseLost: the lease lapsed or the epoch is stale.
            ServerUnavailable, Unauthorized, Forbidden, NotFound, ProtocolError.
        """
        body = Heartbeat(epoch=epoch).model_dump(mode="json")
        response = self._request("POST", f"/claims/{claim_id}/heartbeat", json=body, timeout_s=timeout_s)
        return self._parse(LeaseStatus, response)

    def post_trial(
        self, claim_id: int, report: TrialReport, *, timeout_s: float | None = None
    ) -> TrialPublic:
        """``POST /claims/{id}/trials``: record one trial (idempotent by ``report.trial_id``).

        Re-sending the same report after a lost answer returns the stored row.

        Raises:
            LeaseLost: stale epoch or lapsed lease; nothing was stored.
            RequestRejected: invalid report, or the same ``trial_id`` with a different payload.
            ServerUnavailable, Unauthorized, Forbidden, NotFound, ProtocolError.
        """
        response = self._request(
            "POST", f"/claims/{claim_id}/trials", json=report.model_dump(mode="json"), timeout_s=timeout_s
        )
        return self._parse(TrialPublic, response)

    def complete(self, claim_id: int, epoch: int, *, timeout_s: float | None = None) -> dict[str, Any]:
        """``POST /claims/{id}/complete``: the robot is tuned; its best reward becomes final.

        Idempotent: repeated at the same epoch after a lost answer, it returns the robot as stored.

        Returns:
            The server's answer as a mapping (the robot, typically).

        Raises:
            LeaseLost, ServerUnavailable, Unauthorized, Forbidden, NotFound, RequestRejected.
        """
        body = ClaimComplete(epoch=epoch).model_dump(mode="json")
        return self._json_or_empty(
            self._request("POST", f"/claims/{claim_id}/complete", json=body, timeout_s=timeout_s)
        )

    def release(
        self,
        claim_id: int,
        epoch: int,
        *,
        reason: str = "",
        failed: bool = False,
        evaluation_failed: bool = False,
        timeout_s: float | None = None,
    ) -> dict[str, Any]:
        """``POST /claims/{id}/release``: give the robot back (or mark it broken with ``failed``, or
        count a failed evaluation with ``evaluation_failed``: at the campaign's ``max_failures`` the
        robot needs attention).

        Idempotent: repeated at the same epoch after a lost answer, it returns the robot as stored.

        Raises:
            LeaseLost, ServerUnavailable, Unauthorized, Forbidden, NotFound, RequestRejected.
        """
        body = ClaimRelease(
            epoch=epoch, reason=reason[:4000], failed=failed, evaluation_failed=evaluation_failed
        ).model_dump(mode="json")
        return self._json_or_empty(
            self._request("POST", f"/claims/{claim_id}/release", json=body, timeout_s=timeout_s)
        )

    def campaign_trials(
        self,
        campaign_id: int,
        *,
        after: int | None = None,
        limit: int | None = None,
        timeout_s: float | None = None,
    ) -> TrialsPage:
        """``GET /campaigns/{id}/trials?after=``: one page of the campaign's trials in id order.

        Raises:
            ServerUnavailable, Unauthorized, Forbidden, NotFound, ProtocolError.
        """
        params: dict[str, Any] = {}
        if after is not None:
            params["after"] = after
        if limit is not None:
            params["limit"] = limit
        response = self._request(
            "GET", f"/campaigns/{campaign_id}/trials", params=params, timeout_s=timeout_s
        )
        return self._parse(TrialsPage, response)

    def iter_campaign_trials(
        self,
        campaign_id: int,
        *,
        after: int | None = None,
        limit: int | None = None,
        timeout_s: float | None = None,
    ) -> Iterator[TrialPublic]:
        """Every trial of the campaign with id above ``after``, following ``next_cursor`` page by page."""
        cursor = after
        while True:
            page = self.campaign_trials(campaign_id, after=cursor, limit=limit, timeout_s=timeout_s)
            yield from page.items
            if page.next_cursor is None or not page.items or page.next_cursor == cursor:
                return
            cursor = page.next_cursor


def _timeout(total_s: float) -> httpx.Timeout:
    """A request timeout of ``total_s`` for reads/writes, with a shorter connect timeout."""
    return httpx.Timeout(total_s, connect=min(total_s, 5.0))
