"""The client's end of one Session stream (rlps.v1 ParameterServer.Session).

A session is a long-lived bidirectional call: requests go into a queue that
gRPC's sender thread drains, answers are read in order. Each operation waits
for its answers under its own deadline: a watchdog thread cancels the call when
a deadline passes, so a wait at the barrier cannot hang forever, and the
client then opens a new session (pushes are idempotent).
"""

from __future__ import annotations

import queue
import threading
import time
from typing import Any

import grpc

from rlps.v1 import parameter_server_pb2 as pb
from rlps.wire import chunk_decoder, encode_chunk

_END = object()
#: How long one session stream may live; operations have their own, shorter deadlines.
SESSION_LIFETIME = 24 * 3600.0


class SessionRefused(grpc.RpcError):
    """A refusal the server sent inside the session (SessionError), shaped like a failed call."""

    def __init__(self, err: pb.SessionError):
        super().__init__(err.message)
        self._code = next((c for c in grpc.StatusCode if c.value[0] == err.code), grpc.StatusCode.UNKNOWN)
        self._details, self._reason = err.message, err.reason

    def code(self) -> grpc.StatusCode:
        return self._code

    def details(self) -> str:
        return self._details

    def trailing_metadata(self):
        return (("rlps-reason", self._reason),) if self._reason else ()


class _Expired(grpc.RpcError):
    """An operation's deadline passed (the watchdog cancelled the stream)."""

    def code(self) -> grpc.StatusCode:
        return grpc.StatusCode.DEADLINE_EXCEEDED

    def details(self) -> str:
        return "deadline exceeded while waiting on the session"

    def trailing_metadata(self):
        return ()


class _Ended(grpc.RpcError):
    """The server closed the stream between answers (e.g. while shutting down)."""

    def code(self) -> grpc.StatusCode:
        return grpc.StatusCode.UNAVAILABLE

    def details(self) -> str:
        return "the session stream ended"

    def trailing_metadata(self):
        return ()


class Watchdog:
    """Cancels the armed call when its deadline passes; one thread per client.

    Arming costs a lock and, only when the thread would otherwise wake too late,
    a notify: no thread is created per operation and nothing polls."""

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._call: Any = None
        self._deadline = 0.0
        self._wake_at: float | None = None  # when the thread's current wait ends (None: idle)
        self.fired = False
        self._thread = threading.Thread(target=self._run, name="rlps-session-watchdog", daemon=True)
        self._thread.start()

    def arm(self, call, seconds: float) -> None:
        with self._cv:
            self._call, self._deadline, self.fired = call, time.monotonic() + seconds, False
            if self._wake_at is None or self._wake_at > self._deadline:
                self._cv.notify()

    def disarm(self) -> None:
        with self._cv:
            self._call = None

    def _run(self) -> None:
        with self._cv:
            while True:
                if self._call is None:
                    self._wake_at = None
                    self._cv.wait()
                    continue
                now = time.monotonic()
                if now >= self._deadline:
                    self._call.cancel()
                    self._call, self.fired = None, True
                    continue
                self._wake_at = self._deadline
                self._cv.wait(self._deadline - now)


class Session:
    """One open Session stream."""

    def __init__(self, channel: grpc.Channel, metadata, watchdog: "Watchdog"):
        method = channel.stream_stream("/rlps.v1.ParameterServer/Session", request_serializer=encode_chunk,
                                       response_deserializer=chunk_decoder(pb.SessionResponse))
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._call = method(iter(self._q.get, _END), timeout=SESSION_LIFETIME, metadata=metadata)
        self._watchdog = watchdog
        self.closed = False

    def send(self, *messages) -> None:
        for m in messages:
            self._q.put(m)

    def arm(self, seconds: float) -> None:
        """Start an operation's deadline: every recv until disarm() counts against it."""
        self._watchdog.arm(self._call, seconds)

    def disarm(self) -> None:
        self._watchdog.disarm()

    def recv(self):
        """The next answer: a SessionResponse, or a memoryview for a data message."""
        try:
            return next(self._call)
        except StopIteration:
            self.close()
            raise (_Expired() if self._watchdog.fired else _Ended()) from None
        except grpc.RpcError as e:
            self.close()
            if self._watchdog.fired and e.code() == grpc.StatusCode.CANCELLED:
                raise _Expired() from None
            raise

    def cancel(self) -> None:
        self._call.cancel()

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._q.put(_END)
            self._call.cancel()
