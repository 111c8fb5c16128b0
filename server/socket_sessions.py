"""The Session protocol on plain sockets: workers skip gRPC on a round's path.

Why: gRPC's Python stack costs about ten times the CPU and latency of a framed
socket per small message pair (bench/bench_control.py), and it moves payload at a
fraction of what loopback TCP does (bench/bench_server.py; docs/benchmarks.md).
The messages are the Session stream's own (rlps.framing's codec) and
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

One connection's frames are read by `server/frames.FrameReader`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import time
from typing import AsyncIterator

import grpc

from rlps import shm
from rlps.channel import MAX_MESSAGE_BYTES
from rlps.server import errors
from rlps.server.frames import FrameReader, Landed
from rlps.server.interceptor import check_token
from rlps.server.messages import session_decoder, session_error, status_of
from rlps.server.metrics import CallMetrics
from rlps.server.servicer import ParameterServerServicer
from rlps.tuning import SERVER_READ_AHEAD
from rlps.v1 import parameter_server_pb2 as pb

log = logging.getLogger(__name__)

READ_AHEAD = SERVER_READ_AHEAD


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
