"""The Session protocol on a Unix socket: same-host workers skip gRPC on a round's path.

Why: with shared memory a round's messages are small (a push header naming a segment
up, the release's header down), and gRPC's Python stack costs about ten times the CPU
and latency of a framed Unix socket per such message pair (bench/bench_control.py,
docs/benchmarks.md). The messages are the Session stream's own (rlps.wire's codec) and
`ParameterServerServicer.Session` answers them, so the two transports cannot drift
apart: only the framing, the token and the end of a connection live here.

Frame: the length as 4 bytes little-endian, then the bytes. The worker's first frame is
its bearer token (empty without one). A connection that closes is treated like a
cancelled gRPC call: the session's work in progress is cancelled, nothing half-done
counts. The socket is offered in JoinResponse.session_socket to workers whose shared
memory probe succeeded, and is named like a segment so that a later server on the host
can sweep it away if this one is killed.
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
from rlps.server.interceptor import check_token
from rlps.server.metrics import CallMetrics
from rlps.server.servicer import ParameterServerServicer, session_decoder, session_error, status_of
from rlps.session import FRAME, frame
from rlps.v1 import parameter_server_pb2 as pb
from rlps.wire import encode_chunk

log = logging.getLogger(__name__)

class LocalSessions:
    """The server's end: one asyncio Unix-socket server, one Session per connection."""

    def __init__(self, servicer: ParameterServerServicer, calls: CallMetrics, token: str | None,
                 max_frame: int = MAX_MESSAGE_BYTES):
        self.servicer, self.calls, self.max_frame = servicer, calls, max_frame
        self._expected = f"Bearer {token}".encode() if token else None
        self._decode = session_decoder()
        self._server: asyncio.AbstractServer | None = None
        self._tasks: set[asyncio.Task] = set()
        self._stopping = False
        self.path = ""

    async def start(self) -> str:
        """Bind the socket in the shared-memory folder; returns its path ("" if that fails)."""
        path = shm.path_of(shm.new_name("sock"))
        try:
            self._server = await asyncio.start_unix_server(self._connection, path=path)
            os.chmod(path, 0o600)  # like the segments: only the same user
        except OSError as e:
            log.info("no local-session socket (%s): same-host workers use the Session call", e)
            if self._server is not None:
                self._server.close()
                self._server = None
            with contextlib.suppress(OSError):
                os.unlink(path)
            return ""
        self.path = path
        return path

    async def stop(self) -> None:
        """Close the socket and cancel every session, waiting until each has unwound."""
        self._stopping = True
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(OSError):
                os.unlink(self.path)
            while self._tasks:  # a connection accepted meanwhile adds itself, then sees _stopping
                for t in list(self._tasks):
                    t.cancel()
                await asyncio.gather(*self._tasks, return_exceptions=True)
            self._server = None

    async def _read_frame(self, reader: asyncio.StreamReader) -> bytes:
        n, = FRAME.unpack(await reader.readexactly(FRAME.size))
        if n > self.max_frame:
            raise errors.MessageTooLarge(f"a frame of {n} bytes is longer than the limit of {self.max_frame}")
        return await reader.readexactly(n)

    async def _connection(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        self._tasks.add(task)
        t0, code = time.monotonic(), grpc.StatusCode.OK
        try:
            if self._stopping:
                raise asyncio.CancelledError
            token = (await self._read_frame(reader)).decode(errors="replace")
            refusal = check_token(self._expected, f"Bearer {token}" if token else None)
            if refusal is not None:
                raise refusal
            await self._serve(reader, writer)
        except errors.Refused as e:  # what the interceptor turns into a status: a last error frame
            code = status_of(e)
            self.calls.reject(e.reason)
            with contextlib.suppress(ConnectionError):
                writer.write(frame(encode_chunk(session_error(e))))
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            code = grpc.StatusCode.CANCELLED  # the worker went away
        except asyncio.CancelledError:
            code = grpc.StatusCode.CANCELLED
        except Exception:  # a bug: UNKNOWN, as gRPC ends a handler that raised (not retried by clients)
            log.exception("local session failed")
            code = grpc.StatusCode.UNKNOWN
            with contextlib.suppress(ConnectionError):
                writer.write(frame(encode_chunk(pb.SessionResponse(error=pb.SessionError(
                    code=code.value[0], message="internal error in the server's session", reason="internal")))))
                await writer.drain()
        finally:
            self.calls.count("Session", code, t0)
            writer.close()
            self._tasks.discard(task)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """Frames are read into a queue while the session answers them. A closed socket
        cancels the session's operation in progress (a wait at the barrier, say), as gRPC
        cancels a call whose client is gone."""
        # Bounded, so that a push streaming data messages here (a worker whose segment could not
        # be created) waits in the socket's buffers like one waiting in HTTP/2 flow control.
        inbox: asyncio.Queue = asyncio.Queue(maxsize=4)

        async def requests() -> AsyncIterator:
            while True:
                item = await inbox.get()
                if isinstance(item, BaseException):
                    raise item
                yield item

        async def answer() -> None:
            async with contextlib.aclosing(self.servicer.Session(requests(), None)) as answers:
                async for item in answers:  # aclosing: the handler's finally runs even when cancelled here
                    writer.write(frame(encode_chunk(item)))
                    if writer.transport.get_write_buffer_size() > self.max_frame:
                        await writer.drain()  # a worker that stops reading holds at most this much here

        session = asyncio.ensure_future(answer())

        async def pump() -> None:
            try:
                while True:
                    await inbox.put(self._decode(await self._read_frame(reader)))
            except errors.MessageTooLarge as e:
                await inbox.put(e)  # answered with its error frame, then the socket closes
            except (asyncio.IncompleteReadError, ConnectionError):
                session.cancel()

        pumper = asyncio.ensure_future(pump())
        try:
            await session
        finally:
            pumper.cancel()
            session.cancel()
            await asyncio.gather(session, pumper, return_exceptions=True)  # both unwound before we return
