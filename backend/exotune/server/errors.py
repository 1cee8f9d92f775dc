"""Errors that carry their HTTP status; services raise them, one handler renders them."""

from __future__ import annotations


class AppError(Exception):
    """A failure a client can understand: a message and an HTTP status code.

    ``keep_writes`` marks the rare error whose writes are the point of the request
    (a failed login records the failure and its audit entry); the session dependency
    commits those and rolls back every other error.
    """

    status_code = 400
    keep_writes = False

    def __init__(
        self,
        message: str,
        *,
        status_code: int | None = None,
        headers: dict[str, str] | None = None,
        keep_writes: bool | None = None,
    ) -> None:
        super().__init__(message)
        self.message = message
        self.headers = headers
        if status_code is not None:
            self.status_code = status_code
        if keep_writes is not None:
            self.keep_writes = keep_writes


class InvalidInputError(AppError):
    """The request is well-formed but its values are not acceptable."""

    status_code = 422


class AuthenticationError(AppError):
    """No valid credentials: log in (again)."""

    status_code = 401

    def __init__(self, message: str, *, keep_writes: bool | None = None) -> None:
        super().__init__(message, headers={"WWW-Authenticate": "Bearer"}, keep_writes=keep_writes)


class ForbiddenError(AppError):
    """Authenticated, but not allowed to do this."""

    status_code = 403


class NotFoundError(AppError):
    """The addressed object does not exist (or the caller may not know it does)."""

    status_code = 404


class ConflictError(AppError):
    """The request conflicts with what is stored."""

    status_code = 409


class RateLimitedError(AppError):
    """Too many attempts; ``retry_after_s`` says when to try again."""

    status_code = 429

    def __init__(self, message: str, *, retry_after_s: int, keep_writes: bool = False) -> None:
        super().__init__(
            message, headers={"Retry-After": str(retry_after_s)}, keep_writes=keep_writes
        )
        self.retry_after_s = retry_after_s
