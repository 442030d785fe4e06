"""The service's errors, typed so that the REST layer answers each with its status:
:class:`BadRequest` (422), :class:`NotFound` (404), :class:`Conflict` (409), :class:`Busy`
(429), :class:`Unavailable` (503); :class:`InternalError` (500) is a bug's. Each carries a message naming the field, the value and what
is allowed, and any numbers a client may act on (``detail``)."""

from __future__ import annotations

from typing import Any


class LabError(Exception):
    status = 400

    def __init__(self, message: str, **detail: Any):
        super().__init__(message)
        self.detail = {"message": message, **detail}


class BadRequest(LabError):
    status = 422


class NotFound(LabError):
    status = 404


class Conflict(LabError):
    status = 409


class Busy(LabError):
    status = 429


class Unavailable(LabError):
    status = 503


class InternalError(LabError):
    """A fault of the server (a bug), not of the request: 500, with the traceback logged."""

    status = 500


__all__ = ["BadRequest", "Busy", "Conflict", "InternalError", "LabError", "NotFound", "Unavailable"]
