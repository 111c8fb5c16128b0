"""Refusals of the transport-free core, each with the gRPC status it maps to.

The core raises these; the servicer turns them into a status code and message
and counts them in rlps_rejected_requests_total{reason}.
"""

from __future__ import annotations

import grpc


class Refused(Exception):
    """A request the server will not act on. The model is left as it was."""

    code: grpc.StatusCode = grpc.StatusCode.INVALID_ARGUMENT
    reason: str = "invalid"

    def __init__(self, message: str, reason: str | None = None):
        super().__init__(message)
        if reason is not None:
            self.reason = reason


class InvalidUpdate(Refused):
    code = grpc.StatusCode.INVALID_ARGUMENT
    reason = "invalid"


class StaleVersion(Refused):
    code = grpc.StatusCode.FAILED_PRECONDITION
    reason = "stale_version"


class LayoutMismatch(Refused):
    code = grpc.StatusCode.FAILED_PRECONDITION
    reason = "layout_mismatch"


class UnknownWorker(Refused):
    code = grpc.StatusCode.NOT_FOUND
    reason = "unknown_worker"


class StreamCut(Refused):
    code = grpc.StatusCode.CANCELLED
    reason = "stream_cut"


class HeaderTimeout(Refused):
    code = grpc.StatusCode.DEADLINE_EXCEEDED
    reason = "header_timeout"


class Unauthenticated(Refused):
    code = grpc.StatusCode.UNAUTHENTICATED
    reason = "unauthenticated"
