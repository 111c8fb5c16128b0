"""The client's end of one Session stream (rlps.v1 ParameterServer.Session).

A session is a long-lived bidirectional call: requests go into a queue that
gRPC's sender thread drains, answers are read in order. Each operation waits
for its answers under its own deadline: a watchdog thread cancels the call when
a deadline passes, so a wait at the barrier cannot hang forever, and the
client then opens a new session (pushes are idempotent).

LocalSession is the same protocol on the server's local Unix socket
(JoinResponse.session_socket, same host only): the calling thread writes and
reads the socket itself under the operation's deadline, with no gRPC threads
and hand-offs between them, which is most of a small round's latency.
"""

from __future__ import annotations

import os
import queue
import socket
import struct
import threading
import time
from typing import Any

import grpc

from rlps.channel import MAX_MESSAGE_BYTES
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


class _Failed(grpc.RpcError):
    """A session that ended on the client's side, shaped like a failed call."""

    def __init__(self, code: grpc.StatusCode, details: str, reason: str = ""):
        super().__init__(details)
        self._code, self._details, self._reason = code, details, reason

    def code(self) -> grpc.StatusCode:
        return self._code

    def details(self) -> str:
        return self._details

    def trailing_metadata(self):
        return (("rlps-reason", self._reason),) if self._reason else ()


def _expired() -> _Failed:
    """An operation's deadline passed (the watchdog cancelled the stream, or the socket timed out)."""
    return _Failed(grpc.StatusCode.DEADLINE_EXCEEDED, "deadline exceeded while waiting on the session")


def _ended() -> _Failed:
    """The server closed the session between answers (e.g. while shutting down)."""
    return _Failed(grpc.StatusCode.UNAVAILABLE, "the session stream ended")


def _cancelled() -> _Failed:
    """The client cancelled the session (ParameterServerClient.cancel)."""
    return _Failed(grpc.StatusCode.CANCELLED, "the session was cancelled")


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
            raise (_expired() if self._watchdog.fired else _ended()) from None
        except grpc.RpcError as e:
            self.close()
            if self._watchdog.fired and e.code() == grpc.StatusCode.CANCELLED:
                raise _expired() from None
            raise

    def cancel(self) -> None:
        self._call.cancel()

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._q.put(_END)
            self._call.cancel()


#: A local-session frame's length prefix (the .proto: JoinResponse.session_socket).
FRAME = struct.Struct("<I")
#: Refusals after which the server closes a local session, as they end a gRPC Session call
#: with that status: a push cut short or stalled, a wrong token, a frame over the limit.
ENDING_CODES = frozenset(c.value[0] for c in (grpc.StatusCode.CANCELLED, grpc.StatusCode.DEADLINE_EXCEEDED,
                                              grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.RESOURCE_EXHAUSTED))


def frame(data: bytes) -> bytes:
    return FRAME.pack(len(data)) + data


class LocalSession:
    """One session on the server's local Unix socket, with the interface of Session."""

    def __init__(self, path: str, token: str | None, connect_timeout: float):
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            self._sock.settimeout(connect_timeout)
            self._sock.connect(path)
            # The token only to a server of our own user: /dev/shm is shared, and another user
            # could bind a name a stopped server left free.
            _, uid, _ = struct.unpack("3i", self._sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED,
                                                                 struct.calcsize("3i")))
            if uid != os.getuid():
                raise OSError(f"{path} belongs to uid {uid}, not to this user ({os.getuid()})")
            self._sock.sendall(frame((token or "").encode()))
        except OSError:
            self._sock.close()
            raise
        self._decode = chunk_decoder(pb.SessionResponse)
        self._deadline: float | None = None
        self._cancelled = False
        self.closed = False

    def arm(self, seconds: float) -> None:
        self._deadline = time.monotonic() + seconds

    def disarm(self) -> None:
        self._deadline = None

    def _timeout(self) -> float | None:
        if self._deadline is None:
            return None
        left = self._deadline - time.monotonic()
        if left <= 0:
            self.close()
            raise _expired()
        return left

    def _broken(self) -> grpc.RpcError:
        """The error of a socket that failed: CANCELLED when this client cancelled or closed it
        (from another thread, say), as a cancelled gRPC call; else UNAVAILABLE (retried)."""
        ours = self._cancelled or self.closed
        self.close()
        return _cancelled() if ours else _ended()

    def send(self, *messages) -> None:
        data = b"".join(frame(encode_chunk(m)) for m in messages)
        try:
            self._sock.settimeout(self._timeout())
            self._sock.sendall(data)
        except socket.timeout:
            self.close()
            raise _expired() from None
        except OSError:
            raise self._broken() from None

    def _read(self, n: int) -> bytearray:
        buf = bytearray(n)
        view, got = memoryview(buf), 0
        while got < n:
            try:
                self._sock.settimeout(self._timeout())
                k = self._sock.recv_into(view[got:])
            except socket.timeout:
                self.close()
                raise _expired() from None
            except OSError:
                raise self._broken() from None
            if k == 0:
                raise self._broken()
            got += k
        return buf

    def recv(self):
        """The next answer: a SessionResponse, or a memoryview for a data message. A refusal that
        ends the session raises like the failed gRPC call would (its status and rlps-reason)."""
        n, = FRAME.unpack(self._read(FRAME.size))
        if n > MAX_MESSAGE_BYTES:
            self.close()
            raise _Failed(grpc.StatusCode.RESOURCE_EXHAUSTED, f"a frame of {n} bytes from the server is over the "
                          f"limit of {MAX_MESSAGE_BYTES}")
        msg = self._decode(self._read(n))
        if not isinstance(msg, memoryview) and msg.WhichOneof("payload") == "error" and msg.error.code in ENDING_CODES:
            self.close()
            code = next((c for c in grpc.StatusCode if c.value[0] == msg.error.code), grpc.StatusCode.UNKNOWN)
            raise _Failed(code, msg.error.message, msg.error.reason)
        return msg

    def cancel(self) -> None:
        """From any thread: a blocked recv returns at once (CANCELLED)."""
        self._cancelled = True
        try:
            self._sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            try:
                self._sock.shutdown(socket.SHUT_RDWR)  # wakes a thread blocked in recv (close alone does not)
            except OSError:
                pass
            self._sock.close()
