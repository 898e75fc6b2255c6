"""Errors of the dashboard; each maps to an HTTP status like every :class:`~service.errors.FabloopError`."""

from __future__ import annotations

from service.errors import Conflict, FabloopError, InvalidInput, NotFound, Unauthenticated


class SignInRequired(Unauthenticated):
    """A dashboard request without a valid session cookie (pages redirect to the sign-in page)."""

    code = "sign_in_required"


class CsrfFailed(FabloopError):
    """A state-changing dashboard request without this session's CSRF token, or from another origin."""

    status = 403
    code = "csrf_failed"


class ReadOnlySession(FabloopError):
    """A staff action from a session opened read-only."""

    status = 403
    code = "read_only_session"


class GaitNotFound(NotFound):
    """The robot has no gait image."""

    code = "gait_not_found"


class GaitInvalid(InvalidInput):
    """A gait upload that is not a small, well-formed PNG or GIF."""

    code = "gait_invalid"


class CrossEvaluationInvalid(InvalidInput):
    """A cross-evaluation upload whose shape, robots or values do not fit the campaign."""

    code = "cross_evaluation_invalid"


class CrossEvaluationNotFound(NotFound):
    """The campaign has no cross-evaluation yet."""

    code = "cross_evaluation_not_found"


class FormInvalid(InvalidInput):
    """A dashboard form field that cannot be read (e.g. a slot list that is not whole numbers)."""

    code = "form_invalid"


class ActionNotAllowed(Conflict):
    """A staff action that does not apply to the chosen row (e.g. a manual trial on a defective robot)."""

    code = "action_not_allowed"


class ConfirmRequired(Conflict):
    """A staff action that spends a wafer (cancelling it, or recording every slot defective) sent
    without its confirmation; the message says what it would do."""

    code = "confirm_required"
