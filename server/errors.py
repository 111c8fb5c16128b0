"""Refusals of the transport-free core: a reason and a message, nothing of gRPC.

The core raises these and changes nothing when it does. The servicer maps each
class to a gRPC status code (`rlps.server.messages.STATUS`), sends the reason
as trailing metadata `rlps-reason`, and counts it in
rlps_rejected_requests_total{reason}.
"""

from __future__ import annotations


class Refused(Exception):
    """A request the server will not act on. The model is left as it was."""

    reason: str = "invalid"

    def __init__(self, message: str, reason: str | None = None):
        super().__init__(message)
        if reason is not None:
            self.reason = reason


class InvalidUpdate(Refused):
    """The request itself is malformed (bad shapes, non-finite values, ...)."""


class StaleVersion(Refused):
    """The request is well formed but the run's state does not allow it now."""

    reason = "stale_version"


class LayoutMismatch(Refused):
    """The worker's tensors differ from the run's layout."""

    reason = "layout_mismatch"


class UnknownWorker(Refused):
    """Not a member (the server restarted, or Join was never called)."""

    reason = "unknown_worker"


class StreamCut(Refused):
    """The push's stream ended before all its bytes; nothing was counted."""

    reason = "stream_cut"


class HeaderTimeout(Refused):
    """A push sent no header (or stalled mid-stream) within its timeout."""

    reason = "header_timeout"


class Unauthenticated(Refused):
    """Missing or wrong bearer token."""

    reason = "unauthenticated"


class MessageTooLarge(Refused):
    """A message longer than the server's limit (the local session's frames; gRPC itself
    refuses its oversized messages before rlps sees them)."""

    reason = "message_too_large"
