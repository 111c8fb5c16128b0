"""The Session protocol on plain sockets: workers skip gRPC on a round's path.

Why: gRPC's Python stack costs about ten times the CPU and latency of a framed
socket per small message pair (bench/bench_control.py), and it moves payload at a
fraction of what loopback TCP does (bench/bench_server.py; docs/benchmarks.md).
The messages are the Session stream's own (rlps.wire's codec) and
`ParameterServerServicer.Session` answers them, so the transports cannot drift
apart: only the framing, the token and the end of a connection live here.

Two listeners, one protocol:
* a Unix socket in /dev/shm for same-host workers whose shared-memory probe
  succeeded (JoinResponse.session_socket), named like a segment so that a later
  server on the host can sweep it away if this one is killed;
* a TCP port for the others (JoinResponse.session_port; only without TLS, since
  the frames are plaintext like the insecure gRPC port's).

Frame: the length as 4 bytes little-endian, then the bytes. The worker's first
frame is its bearer token (empty without one). A connection that closes is
treated like a cancelled gRPC call: the session's work in progress is
cancelled, nothing half-done counts.

`FrameReader` reads each large frame straight into a buffer of its own (one copy,
the kernel's) and reads ahead at most READ_AHEAD bytes that nobody asked for,
so a push waiting for staging memory parks about as much here as in a 64 KiB
HTTP/2 window, whatever the number of workers.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import os
import socket
import time
from typing import AsyncIterator

import grpc
import numpy as np

from rlps import shm
from rlps.channel import MAX_MESSAGE_BYTES, tune_session_socket
from rlps.server import errors
from rlps.server.interceptor import check_token
from rlps.server.metrics import CallMetrics
from rlps.server.servicer import ParameterServerServicer, session_decoder, session_error, status_of
from rlps.session import FRAME, data_prefix, frame
from rlps.tuning import SCRATCH_BYTES, SERVER_READ_AHEAD
from rlps.v1 import parameter_server_pb2 as pb
from rlps.wire import Encoded, data_length, encode_chunk

log = logging.getLogger(__name__)

READ_AHEAD = SERVER_READ_AHEAD


class Landed:
    """A data chunk's payload read straight into the buffer `land` named (or, if that was
    withdrawn while it arrived, into memory of its own): the frame is decoded already."""

    __slots__ = ("view",)

    def __init__(self, view: memoryview):
        self.view = view

    def __len__(self) -> int:
        return self.view.nbytes


class FrameReader(asyncio.BufferedProtocol):
    """Length-prefixed frames of one connection, read without copies beyond the kernel's,
    plus the write side's flow control (pause_writing/resume_writing)."""

    def __init__(self, max_frame: int, on_connect):
        self.max_frame, self._on_connect = max_frame, on_connect
        self.transport: asyncio.Transport | None = None
        self._scratch = bytearray(SCRATCH_BYTES)
        self._lo = self._hi = 0  # unparsed bytes of the scratch buffer
        self._body: memoryview | None = None  # a large frame in progress, and how much of it arrived
        self._body_got = 0
        self._payload = False  # the large frame in progress is a data chunk's payload only (Landed)
        self._borrowed = False  # ... and it is being read into the buffer `land` named
        self._dest: memoryview | None = None  # where the next large data chunk goes (land)
        self._deferred = False  # a large frame's start waits in the scratch buffer until it is asked for
        self._frames: collections.deque = collections.deque()
        self._queued = 0
        self._waiter: asyncio.Future | None = None
        self._paused = False
        self._end: BaseException | None = None  # why no more frames will come
        self._writable = asyncio.Event()
        self._writable.set()
        self.lost = asyncio.Event()

    # -------------------------------------------------------------- protocol
    def connection_made(self, transport) -> None:
        self.transport = transport
        sock = transport.get_extra_info("socket")
        if sock is not None and sock.family in (socket.AF_INET, socket.AF_INET6):
            tune_session_socket(sock)  # no Nagle delay, keepalive
        # Pause as soon as anything waits in the transport's buffer: the next data chunk then goes
        # to an empty buffer, which hands it to the socket directly (a non-empty one copies it).
        transport.set_write_buffer_limits(high=0)
        self._on_connect(self)

    def get_buffer(self, sizehint: int) -> memoryview:
        if self._body is not None:
            return self._body[self._body_got:]  # exactly the rest of this frame
        if self._hi == len(self._scratch):
            self._compact()
        return memoryview(self._scratch)[self._hi:]

    def buffer_updated(self, nbytes: int) -> None:
        if self._body is not None:
            self._body_got += nbytes
            if self._body_got == len(self._body):
                body, self._body = self._body, None
                self._deliver(Landed(body) if self._payload else body)
                self._payload = self._borrowed = False
        else:
            self._hi += nbytes
            self._parse()
        self._pause_if_ahead()

    def eof_received(self) -> bool:
        return False  # close; connection_lost follows

    def connection_lost(self, exc: Exception | None) -> None:
        self._finish(ConnectionError(f"the worker closed the session ({exc or 'EOF'})"))
        self._writable.set()
        self.lost.set()

    def pause_writing(self) -> None:
        self._writable.clear()

    def resume_writing(self) -> None:
        self._writable.set()

    # ---------------------------------------------------------------- frames
    def _compact(self) -> None:
        n = self._hi - self._lo
        self._scratch[:n] = self._scratch[self._lo:self._hi]
        self._lo, self._hi = 0, n

    def _parse(self) -> None:
        while self._end is None:
            avail = self._hi - self._lo
            if avail < FRAME.size:
                break
            n, = FRAME.unpack_from(self._scratch, self._lo)
            if n > self.max_frame:
                self._finish(errors.MessageTooLarge(f"a frame of {n} bytes is longer than the limit of "
                                                    f"{self.max_frame}"))
                self.transport.pause_reading()
                return
            start = self._lo + FRAME.size
            if avail - FRAME.size >= n:
                self._deliver(bytes(self._scratch[start:start + n]))
                self._lo = start + n
            elif FRAME.size + n > len(self._scratch):  # a large frame: read the rest straight into its buffer
                if not self._asked():
                    # Nobody reads yet (a push waiting for staging memory): its buffer is not
                    # allocated, so each such push parks at most the scratch buffer here.
                    self._deferred = True
                    return
                self._deferred = False
                have = avail - FRAME.size
                if self._dest is not None:
                    head = data_length(self._scratch[start:start + min(have, 11)])
                    if head is None and have < 11 and self._scratch[start:start + 1] in (b"", b"\x12"):
                        if start + 11 > len(self._scratch):
                            self._compact()
                        break  # maybe a data chunk whose header is not all here yet: read on
                    if head is not None and head[0] + head[1] == n and head[0] <= len(self._dest):
                        # A data chunk the session has a place for: its payload goes there.
                        body, self._dest = self._dest[:head[0]], None
                        body[:have - head[1]] = self._scratch[start + head[1]:self._hi]
                        self._body, self._body_got = body, have - head[1]
                        self._payload = self._borrowed = True
                        self._lo = self._hi = 0
                        return
                # Not zeroed (bytearray would be): recv overwrites it. Large blocks come back from
                # malloc's free lists once one was freed, so a push's frames reuse warm pages.
                self._body = memoryview(np.empty(n, np.uint8))
                self._body[:have] = self._scratch[start:self._hi]
                self._body_got = have
                self._lo = self._hi = 0
                return
            else:  # a small frame cut short: make room for it
                if start + n > len(self._scratch):
                    self._compact()
                break
        if self._lo == self._hi:
            self._lo = self._hi = 0

    def land(self, dest: memoryview | None) -> None:
        """Read the next large data chunk's payload straight into `dest` (if it fits) and
        deliver it as `Landed`. None withdraws it: a payload still arriving in the old place
        moves to memory of its own (the owner may reuse the buffer at once)."""
        if dest is None and self._borrowed:
            own = memoryview(np.empty(len(self._body), np.uint8))
            own[:self._body_got] = self._body[:self._body_got]
            self._body, self._borrowed = own, False
        self._dest = dest

    def _deliver(self, data) -> None:
        self._frames.append(data)
        self._queued += len(data)
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)

    def _finish(self, why: BaseException) -> None:
        if self._end is None:
            self._end = why
        if self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)

    def _asked(self) -> bool:
        """The session waits for a frame now."""
        return self._waiter is not None and not self._waiter.done()

    def _pause_if_ahead(self) -> None:
        ahead = self._queued + (self._body_got if self._body is not None else 0)
        if not self._paused and (self._deferred or (not self._asked() and ahead >= READ_AHEAD)):
            self._paused = True
            self.transport.pause_reading()

    def _resume(self) -> None:
        """Read on, unless a large frame waits to be asked for: its first bytes may fill the
        scratch buffer, and a read into a full buffer would be a fatal error of the transport."""
        if self._paused and self._end is None and not self._deferred:
            self._paused = False
            self.transport.resume_reading()

    async def read(self):
        """The next frame's bytes; the reason the connection ended once its frames are read."""
        while not self._frames:
            if self._end is not None:
                raise self._end
            self._waiter = asyncio.get_running_loop().create_future()
            if self._deferred:
                self._parse()  # the large frame is asked for: its buffer now, then read on
            self._resume()
            try:
                await self._waiter
            finally:
                self._waiter = None
        data = self._frames.popleft()
        self._queued -= len(data)
        if self._queued < READ_AHEAD:
            self._resume()
        return data

    # ----------------------------------------------------------------- write
    def writable_now(self) -> bool:
        """An answer written now goes to the socket at once: the worker is there and reads."""
        return self._writable.is_set() and not self.lost.is_set()

    def write_now(self, item) -> None:
        """One answer as a frame, without waiting (write() waits for the socket after it). A
        frame that fails halfway would leave the stream unreadable: the connection is dropped
        (the worker's retry opens a new one)."""
        try:
            if isinstance(item, memoryview):
                self.transport.write(data_prefix(len(item)))
                self.transport.write(item)
            elif type(item) is Encoded:
                if item.framed is None:
                    item.framed = frame(item.data)
                self.transport.write(item.framed)
            else:
                self.transport.write(frame(encode_chunk(item)))
        except BaseException:
            self.transport.abort()
            raise

    async def write(self, item) -> None:
        """One Session answer as a frame; a data chunk's bytes are handed to the socket as they
        are (what it cannot take at once is buffered, so the slot may be reused after)."""
        if self._end is not None and self.lost.is_set():
            raise ConnectionError("the worker closed the session")
        self.write_now(item)
        if not self._writable.is_set():
            await self._writable.wait()  # a worker that stops reading holds at most one frame here
            if self.lost.is_set():
                raise ConnectionError("the worker closed the session")


class SocketSessions:
    """The server's end: a Unix-socket and a TCP listener, one Session per connection."""

    def __init__(self, servicer: ParameterServerServicer, calls: CallMetrics, token: str | None,
                 max_frame: int = MAX_MESSAGE_BYTES, handshake_timeout: float = 30.0):
        """`handshake_timeout`: seconds a new connection may take to send its token frame (the
        server's --header-timeout), so that connections that never speak do not pile up."""
        self.servicer, self.calls, self.max_frame = servicer, calls, max_frame
        self.handshake_timeout = handshake_timeout
        self._expected = f"Bearer {token}".encode() if token else None
        self._decode = session_decoder()
        self._servers: list[asyncio.AbstractServer] = []
        self._tasks: set[asyncio.Task] = set()
        #: The open connections (one session each).
        self.connections: set[FrameReader] = set()
        self._stopping = False
        self.path = ""
        self.port = 0

    def _factory(self) -> FrameReader:
        return FrameReader(self.max_frame, self._connected)

    async def start_unix(self) -> str:
        """Bind the socket in the shared-memory folder; returns its path ("" if that fails)."""
        path = shm.path_of(shm.new_name("sock"))
        loop = asyncio.get_running_loop()
        server = None
        try:
            server = await loop.create_unix_server(self._factory, path=path)
            os.chmod(path, 0o600)  # like the segments: only the same user
        except OSError as e:
            log.info("no local-session socket (%s): same-host workers use the Session call", e)
            if server is not None:
                server.close()
            with contextlib.suppress(OSError):
                os.unlink(path)
            return ""
        self._servers.append(server)
        self.path = path
        return path

    async def start_tcp(self, host: str, port: int) -> int:
        """Listen on `host`:`port` (0: any free port); returns the port (0 if that fails)."""
        loop = asyncio.get_running_loop()
        bind = host.strip("[]") or None
        try:
            server = await loop.create_server(self._factory, host=bind, port=port, reuse_address=True)
            ports = {s.getsockname()[1] for s in server.sockets}
            if len(ports) > 1:  # a name with several addresses, each given its own free port: one for all
                server.close()
                server = await loop.create_server(self._factory, host=bind, port=min(ports), reuse_address=True)
        except OSError as e:
            if port:  # a port the operator named must be there, like the gRPC port
                raise OSError(f"could not bind the session port {host}:{port}: {e}") from e
            log.warning("no TCP session port (%s: %s): workers use the Session call", host, e)
            return 0
        self._servers.append(server)
        self.port = server.sockets[0].getsockname()[1]
        return self.port

    async def stop(self) -> None:
        """Close the listeners and cancel every session, waiting until each has unwound."""
        self._stopping = True
        for server in self._servers:
            server.close()
        if self.path:
            with contextlib.suppress(OSError):
                os.unlink(self.path)
        while self._tasks:  # a connection accepted meanwhile adds itself, then sees _stopping
            for t in list(self._tasks):
                t.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
        self._servers = []

    def _connected(self, conn: FrameReader) -> None:
        self.connections.add(conn)
        task = asyncio.ensure_future(self._connection(conn))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _connection(self, conn: FrameReader) -> None:
        t0, code = time.monotonic(), grpc.StatusCode.OK
        try:
            if self._stopping:
                raise asyncio.CancelledError
            try:
                token = bytes(await asyncio.wait_for(conn.read(), self.handshake_timeout)).decode(errors="replace")
            except asyncio.TimeoutError:
                raise errors.HeaderTimeout(f"no token frame within {self.handshake_timeout:g} s") from None
            refusal = check_token(self._expected, f"Bearer {token}" if token else None)
            if refusal is not None:
                raise refusal
            await self._serve(conn)
        except errors.Refused as e:  # what the interceptor turns into a status: a last error frame
            code = status_of(e)
            self.calls.reject(e.reason)
            with contextlib.suppress(ConnectionError):
                await conn.write(session_error(e))
        except ConnectionError:
            code = grpc.StatusCode.CANCELLED  # the worker went away
        except asyncio.CancelledError:
            code = grpc.StatusCode.CANCELLED
        except Exception:  # a bug: UNKNOWN, as gRPC ends a handler that raised (not retried by clients)
            log.exception("socket session failed")
            code = grpc.StatusCode.UNKNOWN
            with contextlib.suppress(ConnectionError):
                await conn.write(pb.SessionResponse(error=pb.SessionError(
                    code=code.value[0], message="internal error in the server's session", reason="internal")))
        finally:
            self.calls.count("Session", code, t0)
            self.connections.discard(conn)
            conn.transport.close()

    async def _serve(self, conn: FrameReader) -> None:
        """The session answers the frames in order. A closed socket cancels the session's
        operation in progress (a wait at the barrier, say), as gRPC cancels a call whose
        client is gone."""

        async def requests() -> AsyncIterator:
            while True:
                item = await conn.read()  # a frame over the limit raises MessageTooLarge
                yield item.view if type(item) is Landed else self._decode(item)

        async def answer() -> None:
            async with contextlib.aclosing(self.servicer.Session(requests(), None, direct=conn)) as answers:
                async for item in answers:  # aclosing: the handler's finally runs even when cancelled here
                    await conn.write(item)

        session = asyncio.ensure_future(answer())
        lost = asyncio.ensure_future(conn.lost.wait())
        try:
            await asyncio.wait((session, lost), return_when=asyncio.FIRST_COMPLETED)
            if not session.done():
                session.cancel()
                raise ConnectionError("the worker closed the session")
            await session
        finally:
            lost.cancel()
            session.cancel()
            await asyncio.gather(session, lost, return_exceptions=True)  # both unwound before we return
