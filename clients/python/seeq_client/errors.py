"""Typed errors for the critic's gRPC status codes. Each carries the server's message verbatim."""

from __future__ import annotations

import grpc


class CriticError(Exception):
    """A call to the critic failed. `code` is the gRPC status code, `message` the server's own text.

    Every status code has its subclass (`InvalidArgumentError`, ...), so a robot can catch exactly the ones it
    handles and let the rest through as CriticError.
    """

    code: grpc.StatusCode = grpc.StatusCode.UNKNOWN

    def __init__(self, message: str, code: grpc.StatusCode | None = None):
        super().__init__(message)
        self.message = message
        if code is not None:
            self.code = code

    def __str__(self) -> str:
        return f"{self.code.name}: {self.message}"


class InvalidArgumentError(CriticError):
    """INVALID_ARGUMENT: the request is malformed; the message names the field and the limit."""

    code = grpc.StatusCode.INVALID_ARGUMENT


class ResourceExhaustedError(CriticError):
    """RESOURCE_EXHAUSTED: the server's queue is full. Back off and try again later."""

    code = grpc.StatusCode.RESOURCE_EXHAUSTED


class DeadlineExceededError(CriticError):
    """DEADLINE_EXCEEDED: the call's deadline passed before the critic answered."""

    code = grpc.StatusCode.DEADLINE_EXCEEDED


class UnauthenticatedError(CriticError):
    """UNAUTHENTICATED: auth is on and no bearer token was sent."""

    code = grpc.StatusCode.UNAUTHENTICATED


class PermissionDeniedError(CriticError):
    """PERMISSION_DENIED: the bearer token is not one of the server's robot tokens."""

    code = grpc.StatusCode.PERMISSION_DENIED


class UnavailableError(CriticError):
    """UNAVAILABLE: the server is unreachable, still loading its model, or draining. Retried with backoff."""

    code = grpc.StatusCode.UNAVAILABLE


class CancelledError(CriticError):
    """CANCELLED: the call was cancelled before the critic answered."""

    code = grpc.StatusCode.CANCELLED


class UnknownError(CriticError):
    """UNKNOWN: the call failed without a status of its own (e.g. an error outside the server's handlers)."""

    code = grpc.StatusCode.UNKNOWN


class NotFoundError(CriticError):
    """NOT_FOUND: what the request names does not exist on the server."""

    code = grpc.StatusCode.NOT_FOUND


class AlreadyExistsError(CriticError):
    """ALREADY_EXISTS: what the request would create exists already."""

    code = grpc.StatusCode.ALREADY_EXISTS


class FailedPreconditionError(CriticError):
    """FAILED_PRECONDITION: the server is not in a state to do this; the message says what is missing."""

    code = grpc.StatusCode.FAILED_PRECONDITION


class AbortedError(CriticError):
    """ABORTED: the operation was abandoned, e.g. by a concurrent one; it may succeed if tried again later."""

    code = grpc.StatusCode.ABORTED


class OutOfRangeError(CriticError):
    """OUT_OF_RANGE: a value is past the end of what the server holds."""

    code = grpc.StatusCode.OUT_OF_RANGE


class UnimplementedError(CriticError):
    """UNIMPLEMENTED: the server does not offer this RPC (an older or newer server than this client)."""

    code = grpc.StatusCode.UNIMPLEMENTED


class InternalError(CriticError):
    """INTERNAL: the server failed on a valid request (a bug); the message is its description."""

    code = grpc.StatusCode.INTERNAL


class DataLossError(CriticError):
    """DATA_LOSS: data was lost or corrupted on the way (e.g. a checkpoint upload)."""

    code = grpc.StatusCode.DATA_LOSS


# Every code but OK, which is never an error.
_BY_CODE: dict[grpc.StatusCode, type[CriticError]] = {
    cls.code: cls
    for cls in (
        CancelledError,
        UnknownError,
        InvalidArgumentError,
        DeadlineExceededError,
        NotFoundError,
        AlreadyExistsError,
        PermissionDeniedError,
        ResourceExhaustedError,
        FailedPreconditionError,
        AbortedError,
        OutOfRangeError,
        UnimplementedError,
        InternalError,
        UnavailableError,
        DataLossError,
        UnauthenticatedError,
    )
}


def from_rpc_error(err: grpc.RpcError) -> CriticError:
    """The typed error for a failed call (a grpc.RpcError that is also a grpc.Call)."""
    code = err.code() if hasattr(err, "code") else grpc.StatusCode.UNKNOWN
    message = (err.details() if hasattr(err, "details") else None) or str(err)
    cls = _BY_CODE.get(code, CriticError)
    return cls(message, code)
