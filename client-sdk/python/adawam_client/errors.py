"""Typed exceptions that mirror AdaWAM Serve's statuses (docs/api.md)."""

from typing import Optional


class AdaWamError(Exception):
    """Any error from the server or from reaching it."""

    status: Optional[int] = None

    def __init__(self, message: str, status: Optional[int] = None):
        super().__init__(message)
        self.message = message
        self.status = status


class InvalidArgument(AdaWamError):
    """400/415: the request is malformed; the message names the field."""


class NotFound(AdaWamError):
    """404: unknown, closed or expired session."""


class Busy(AdaWamError):
    """409: a step is already in flight for this session."""


class Conflict(AdaWamError):
    """409 ABORTED: another replica changed the session while this step ran
    (shared session store). The step was not applied; resending is safe."""


class PayloadTooLarge(AdaWamError):
    """413: the body is over the server's limit."""


class ResourceExhausted(AdaWamError):
    """429: the queue is full or the session limit is reached."""

    def __init__(self, message: str, status: Optional[int] = None, retry_after: Optional[float] = None):
        super().__init__(message, status)
        self.retry_after = retry_after


class Unavailable(AdaWamError):
    """503: the server is draining for shutdown."""


class DeadlineExceeded(AdaWamError):
    """504: the request's deadline passed."""


class ServerError(AdaWamError):
    """500 or any other unexpected status."""


class Unauthenticated(AdaWamError):
    """401: no API key, or one the server does not know."""


class StepMismatch(AdaWamError):
    """409 STEP_MISMATCH: the step the request named is neither the session's
    next step nor the one just applied (the message says where it is)."""


class ConnectError(AdaWamError):
    """The server could not be reached (nothing was sent)."""


_BY_STATUS = {
    400: InvalidArgument,
    401: Unauthenticated,
    404: NotFound,
    409: Busy,
    413: PayloadTooLarge,
    415: InvalidArgument,
    503: Unavailable,
    504: DeadlineExceeded,
}


def from_response(status: int, body: str, retry_after: Optional[str]) -> AdaWamError:
    import json

    try:
        message = json.loads(body)["error"]["message"]
    except (ValueError, KeyError, TypeError):
        message = body
    if status == 409:
        try:
            code = json.loads(body)["error"]["code"]
        except (ValueError, KeyError, TypeError):
            code = None
        if code == "ABORTED":
            return Conflict(message, status)
        if code == "STEP_MISMATCH":
            return StepMismatch(message, status)
    if status == 429:
        return ResourceExhausted(message, status, float(retry_after) if retry_after else None)
    return _BY_STATUS.get(status, ServerError)(message, status)
