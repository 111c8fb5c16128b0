"""The client's errors: what a worker catches, with no need to import grpc.

Every call the server refused, or that failed, raises ``RlpsClientError``: ``status`` is
the gRPC status's name (``"DEADLINE_EXCEEDED"``), ``code`` the same as a
``grpc.StatusCode`` for callers that use grpc, ``details`` its text and ``reason`` the
server's machine-readable reason (trailing metadata ``rlps-reason``: "stale_version",
"future_version", "not_initialized", "wrong_shape", ...). The conditions a worker handles
have classes of their own:

- ``StalePushError``: the round a push was for has closed (or is not open yet): pull and
  carry on;
- ``DeadlineExceeded``: a call's deadline passed, e.g. a barrier still waiting for others;
  a push may be repeated (the server deduplicates it);
- ``Unavailable``: the server could not be reached, after the client's retries.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import grpc

    from rlps.client import Weights


class RlpsClientError(Exception):
    """A call the server refused or that failed; ``code`` and ``details`` are the gRPC status."""

    def __init__(self, code: "grpc.StatusCode", details: str, reason: str = ""):
        super().__init__(f"{code.name}: {details}")
        self.code, self.details, self.reason = code, details, reason

    @property
    def status(self) -> str:
        """The status's name, e.g. "DEADLINE_EXCEEDED"."""
        return self.code.name

    @classmethod
    def of(cls, code: "grpc.StatusCode", details: str, reason: str = "") -> "RlpsClientError":
        """The error of a status: its own class where it has one."""
        kind: Any = _BY_STATUS.get(code.name, cls) if cls is RlpsClientError else cls
        return kind(code, details, reason)


class StalePushError(RlpsClientError):
    """The round this push was for has closed (or is not open yet): pull and carry on.

    From exchange(), ``weights`` holds the latest released weights, sent with the refusal."""

    weights: "Weights | None" = None


class DeadlineExceeded(RlpsClientError):
    """The call's deadline passed (a barrier that waits for other workers, a slow link)."""


class Unavailable(RlpsClientError):
    """The server could not be reached (not running, wrong address, network down)."""


_BY_STATUS: dict[str, type[RlpsClientError]] = {"DEADLINE_EXCEEDED": DeadlineExceeded, "UNAVAILABLE": Unavailable}
