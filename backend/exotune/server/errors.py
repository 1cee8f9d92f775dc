"""Errors that carry their HTTP status; services raise them, one handler renders them."""

from __future__ import annotations


class AppError(Exception):
    """A failure a client can understand: a message and an HTTP status code."""

    status_code = 400

    def __init__(self, message: str, *, status_code: int | None = None) -> None:
        super().__init__(message)
        self.message = message
        if status_code is not None:
            self.status_code = status_code


class NotFoundError(AppError):
    """The addressed object does not exist (or the caller may not know it does)."""

    status_code = 404


class ConflictError(AppError):
    """The request conflicts with what is stored."""

    status_code = 409


class NotReadyError(AppError):
    """The server cannot serve yet (database unreachable, schema not current)."""

    status_code = 503
