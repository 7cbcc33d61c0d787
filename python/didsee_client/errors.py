"""Exceptions: one class per daemon status, all under DidseeError."""

from .protocol import STATUS_NAMES


class DidseeError(Exception):
    """Base class of every didsee client error."""


class DaemonUnavailable(DidseeError):
    """No daemon serves the service name, or the one that did has gone."""


class DaemonTimeout(DidseeError):
    """The daemon did not answer within the timeout."""


class AnswerReleased(DidseeError):
    """An array of a `Completed` was asked for after `release()`."""


class TooManyAnswersHeld(DidseeError):
    """The client holds as many answers in shared memory as iceoryx2 lends it; release some."""


class RequestRejected(DidseeError):
    """The daemon answered with an error status; `status` and `message` say why."""

    status = -1

    def __init__(self, message: str, status: int | None = None):
        super().__init__(message)
        if status is not None:
            self.status = status
        self.message = message


def _rejected_class(name: str, code: int) -> type:
    return type(name, (RequestRejected,), {"status": code, "__doc__": f"Status {code} ({name})."})


REJECTIONS = {
    code: _rejected_class(name, code) for code, name in STATUS_NAMES.items() if code != 0
}
VersionMismatch = REJECTIONS[1]
UnknownKind = REJECTIONS[2]
InvalidDimensions = REJECTIONS[3]
InvalidEncoding = REJECTIONS[4]
PayloadSizeMismatch = REJECTIONS[5]
InvalidIntrinsics = REJECTIONS[6]
InvalidDepthRange = REJECTIONS[7]
InvalidDepthScale = REJECTIONS[8]
InvalidFlags = REJECTIONS[9]
BackendError = REJECTIONS[10]
Busy = REJECTIONS[11]
OverMemoryBudget = REJECTIONS[12]


def rejection(status: int, message: str) -> RequestRejected:
    """The exception of `status`. Its text is the daemon's message alone: a traceback already
    shows the class name (`InvalidIntrinsics: fx: 0 must be ...`)."""
    cls = REJECTIONS.get(status, RequestRejected)
    if cls is RequestRejected:
        message = f"status {status}: {message}"
    return cls(message, status)
