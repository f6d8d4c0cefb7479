"""Typed errors for the critic's gRPC status codes. Each carries the server's message verbatim."""

from __future__ import annotations

import grpc


class CriticError(Exception):
    """A call to the critic failed. `code` is the gRPC status code, `message` the server's own text.

    Subclasses name the codes a robot is expected to handle; any other code raises CriticError itself.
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


_BY_CODE: dict[grpc.StatusCode, type[CriticError]] = {
    cls.code: cls
    for cls in (
        InvalidArgumentError,
        ResourceExhaustedError,
        DeadlineExceededError,
        UnauthenticatedError,
        PermissionDeniedError,
        UnavailableError,
    )
}


def from_rpc_error(err: grpc.RpcError) -> CriticError:
    """The typed error for a failed call (a grpc.RpcError that is also a grpc.Call)."""
    code = err.code() if hasattr(err, "code") else grpc.StatusCode.UNKNOWN
    message = (err.details() if hasattr(err, "details") else None) or str(err)
    cls = _BY_CODE.get(code, CriticError)
    return cls(message, code)
