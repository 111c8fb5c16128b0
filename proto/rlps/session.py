"""The client's end of one Session stream (rlps.v1 ParameterServer.Session).

A session is a long-lived bidirectional call: requests go into a queue that
gRPC's sender thread drains, answers are read in order. Each operation waits
for its answers under its own deadline: a watchdog thread cancels the call when
a deadline passes, so a wait at the barrier cannot hang forever, and the
client then opens a new session (pushes are idempotent).

SocketSession is the same protocol on one of the server's plain sockets: its
local Unix socket (LocalSession, JoinResponse.session_socket, same host only)
or its session port (TcpSession, JoinResponse.session_port). The calling
thread writes and reads the socket itself under the operation's deadline, with
no gRPC threads and hand-offs between them (most of a small round's latency),
and a data message's payload goes from the tensors to the socket and from the
socket to the weights without a copy.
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

from rlps.channel import MAX_MESSAGE_BYTES, tune_session_socket
from rlps.errors import RlpsClientError
from rlps.framing import DATA_HEAD_MAX, FRAME, chunk_decoder, data_length, encode_chunk, frame, frame_parts, with_data
from rlps.tuning import CLIENT_READ_AHEAD
from rlps.v1 import parameter_server_pb2 as pb

_END = object()
#: How long one session stream may live; operations have their own, shorter deadlines.
SESSION_LIFETIME = 24 * 3600.0
#: Refusals after which the server closes a socket session, as they end a gRPC Session call
#: with that status: a push cut short or stalled, a wrong token, a frame over the limit.
ENDING_CODES = frozenset(c.value[0] for c in (grpc.StatusCode.CANCELLED, grpc.StatusCode.DEADLINE_EXCEEDED,
                                              grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.RESOURCE_EXHAUSTED))


def status_code(value: int) -> grpc.StatusCode:
    """The StatusCode of a status's number (SessionError.code)."""
    return next((c for c in grpc.StatusCode if c.value[0] == value), grpc.StatusCode.UNKNOWN)


def refusal(err: pb.SessionError) -> RlpsClientError:
    """A refusal the server sent inside a session (SessionError), as the client's error."""
    return RlpsClientError.of(status_code(err.code), err.message, err.reason)


def reason_of(e: grpc.RpcError) -> str:
    """The server's machine-readable reason of a failed call (trailing metadata rlps-reason)."""
    try:
        return dict(e.trailing_metadata() or ()).get("rlps-reason", "")
    except Exception:  # an error raised before the call had metadata
        return ""


def from_rpc(e: grpc.RpcError) -> RlpsClientError:
    """A failed gRPC call as the client's error."""
    return RlpsClientError.of(e.code(), e.details() or "", reason_of(e))


def _expired() -> RlpsClientError:
    """An operation's deadline passed (the watchdog cancelled the stream, or the socket timed out)."""
    return RlpsClientError.of(grpc.StatusCode.DEADLINE_EXCEEDED, "deadline exceeded while waiting on the session")


def _ended() -> RlpsClientError:
    """The server closed the session between answers (e.g. while shutting down)."""
    return RlpsClientError.of(grpc.StatusCode.UNAVAILABLE, "the session stream ended")


def _cancelled() -> RlpsClientError:
    """The client cancelled the session (ParameterServerClient.cancel)."""
    return RlpsClientError.of(grpc.StatusCode.CANCELLED, "the session was cancelled")


class Watchdog:
    """Cancels the armed call (a gRPC Session call, or a socket session, which shuts its
    socket down) when its deadline passes; one thread per client.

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
                    # fired first: the woken reader must see that the deadline, not a cancel, ended it
                    call, self._call, self.fired = self._call, None, True
                    call.cancel()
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
            raise from_rpc(e) from None

    def cancel(self) -> None:
        self._call.cancel()

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._q.put(_END)
            self._call.cancel()


READ_AHEAD = CLIENT_READ_AHEAD


class SocketSession:
    """One session on one of the server's plain sockets, with the interface of Session.

    The calling thread writes and reads the socket itself. The socket blocks; the client's
    watchdog shuts it down when an operation's deadline passes (a blocked read or write
    returns and the operation fails with DEADLINE_EXCEEDED). Per-call socket timeouts would
    cost an ioctl and a poll around every read and write, each a release of the GIL that
    other client threads of the process then wait behind."""

    def __init__(self, sock: socket.socket, token: str | None, watchdog: Watchdog):
        """`sock`: connected, with the connect timeout set; this sends the token frame."""
        self._sock = sock
        try:
            self._sock.sendall(frame((token or "").encode()))
            self._sock.settimeout(None)
        except OSError:
            self._sock.close()
            raise
        self._decode = chunk_decoder(pb.SessionResponse)
        self._ahead = memoryview(bytearray(READ_AHEAD))  # bytes read past the frame asked for
        self._lo = self._hi = 0
        self._watchdog = watchdog
        self._cancelled = False
        self.closed = False

    def arm(self, seconds: float) -> None:
        """Start an operation's deadline: the watchdog shuts the socket down when it passes."""
        self._watchdog.arm(self, seconds)

    def disarm(self) -> None:
        self._watchdog.disarm()
        if self._watchdog.fired:  # it fired as the operation ended: the socket is shut down
            self.close()

    def _broken(self) -> RlpsClientError:
        """The error of a socket that failed: DEADLINE_EXCEEDED when the watchdog shut it down,
        CANCELLED when this client cancelled or closed it (from another thread, say), as a
        cancelled gRPC call; else UNAVAILABLE (retried)."""
        expired, ours = self._watchdog.fired, self._cancelled or self.closed
        self.close()
        return _expired() if expired else _cancelled() if ours else _ended()

    def send(self, *messages) -> None:
        """Frames for the messages; a data chunk (bytes, memoryview) goes out without a copy."""
        self._send_parts(frame_parts(messages))

    def _send_parts(self, parts: list) -> None:
        try:
            while parts:
                sent = self._sock.sendmsg(parts[:512])  # IOV_MAX is 1024 on Linux
                while sent:
                    n = len(parts[0])
                    if sent >= n:
                        sent -= n
                        parts.pop(0)
                    else:
                        parts[0] = memoryview(parts[0])[sent:]
                        sent = 0
        except OSError:
            raise self._broken() from None

    def send_with_data(self, field: str, header: pb.PushHeader, views) -> None:
        """SessionRequest{field: header} with header.data the concatenation of `views`,
        written without copying them (`with_data`)."""
        self._send_parts(with_data(field, header, views))

    def _recv(self, view: memoryview) -> int:
        try:
            k = self._sock.recv_into(view)
        except OSError:
            raise self._broken() from None
        if k == 0:
            raise self._broken()
        return k

    def _read_into(self, view: memoryview) -> None:
        """Exactly len(view) bytes: first what was read ahead, then from the socket. A short read
        fills the read-ahead buffer (an answer's length, header and a small model inline come in
        one recv, not three); a long one goes straight into `view`."""
        n = len(view)
        have = self._hi - self._lo
        if have:
            k = min(n, have)
            view[:k] = self._ahead[self._lo:self._lo + k]
            self._lo += k
            if k == n:
                return
            view, n = view[k:], n - k
        if n >= READ_AHEAD // 2:
            got = 0
            while got < n:
                got += self._recv(view[got:])
            return
        self._lo = self._hi = 0
        while self._hi < n:
            self._hi += self._recv(self._ahead[self._hi:])
        view[:] = self._ahead[:n]
        self._lo = n

    def _read(self, n: int) -> bytearray:
        buf = bytearray(n)
        self._read_into(memoryview(buf))
        return buf

    def _take(self, n: int) -> memoryview | None:
        """The next n bytes as a view of the read-ahead buffer, valid until the next read (no
        copy: an answer of a small model is parsed where it was received); None when n is
        more than the buffer holds."""
        if n > READ_AHEAD:
            return None
        if self._lo == self._hi:
            self._lo = self._hi = 0
        if self._hi - self._lo < n:
            if self._lo + n > READ_AHEAD:  # no room after the unread bytes: move them to the front
                k = self._hi - self._lo
                self._ahead[:k] = self._ahead[self._lo:self._hi]
                self._lo, self._hi = 0, k
            while self._hi - self._lo < n:
                self._hi += self._recv(self._ahead[self._hi:])
        view = self._ahead[self._lo:self._lo + n]
        self._lo += n
        return view

    def _small(self, n: int) -> memoryview:
        """`_take` of a few bytes (always within the read-ahead buffer)."""
        view = self._take(n)
        assert view is not None
        return view

    def _length(self) -> int:
        n, = FRAME.unpack_from(self._small(FRAME.size))
        if n > MAX_MESSAGE_BYTES:
            self.close()
            raise RlpsClientError.of(grpc.StatusCode.RESOURCE_EXHAUSTED, f"a frame of {n} bytes from the server "
                                     f"is over the limit of {MAX_MESSAGE_BYTES}")
        return n

    def _message(self, data):
        """A decoded answer; a refusal that ends the session raises, as the failed gRPC call
        would (its status and rlps-reason), and closes it."""
        msg = self._decode(data)
        if not isinstance(msg, memoryview) and msg.WhichOneof("payload") == "error" and msg.error.code in ENDING_CODES:
            self.close()
            raise refusal(msg.error)
        return msg

    def recv(self):
        """The next answer: a SessionResponse, or a memoryview for a data message."""
        n = self._length()
        view = self._take(n)
        msg = self._message(self._read(n) if view is None else view)
        if view is not None and isinstance(msg, memoryview):
            msg = memoryview(bytes(msg))  # a data message's bytes must outlive the read-ahead buffer
        return msg

    def recv_into(self, dst: memoryview):
        """The next answer; a data message's bytes are read straight into `dst` (no copy) and
        their count returned. Anything else is returned as recv() would."""
        n = self._length()
        head = bytes(self._small(min(n, DATA_HEAD_MAX)))
        parsed = data_length(head)
        if parsed is None or parsed[0] + parsed[1] != n or parsed[0] > len(dst):
            return self._message(head + self._read(n - len(head)))
        size, skip = parsed
        early = len(head) - skip
        dst[:early] = head[skip:]
        self._read_into(dst[early:size])
        return size

    def cancel(self) -> None:
        """From any thread: a blocked recv returns at once (CANCELLED, or DEADLINE_EXCEEDED
        when the watchdog calls this at the deadline)."""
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


class LocalSession(SocketSession):
    """The server's local Unix socket (JoinResponse.session_socket): same host only."""

    def __init__(self, path: str, token: str | None, connect_timeout: float, watchdog: Watchdog):
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.settimeout(connect_timeout)
            sock.connect(path)
            # The token only to a server of our own user: /dev/shm is shared, and another user
            # could bind a name a stopped server left free.
            _, uid, _ = struct.unpack("3i", sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED,
                                                            struct.calcsize("3i")))
            if uid != os.getuid():
                raise OSError(f"{path} belongs to uid {uid}, not to this user ({os.getuid()})")
        except OSError:
            sock.close()
            raise
        super().__init__(sock, token, watchdog)


class TcpSession(SocketSession):
    """The server's session port (JoinResponse.session_port), on the host the channel dials
    (each of its addresses in turn, as gRPC tries them)."""

    def __init__(self, host: str, port: int, token: str | None, connect_timeout: float, watchdog: Watchdog):
        sock = socket.create_connection((host, port), timeout=connect_timeout)
        try:
            tune_session_socket(sock)
        except OSError:
            sock.close()
            raise
        super().__init__(sock, token, watchdog)
