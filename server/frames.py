"""One socket session's connection: length-prefixed frames in, answers out, with few copies.

`FrameReader` reads each large frame straight into a buffer of its own (one copy, the
kernel's) and reads ahead at most READ_AHEAD bytes that nobody asked for, so a push waiting
for staging memory parks about as much here as in a 64 KiB HTTP/2 window, whatever the
number of workers. A data chunk whose payload has a place (`land`) is read straight there.
"""

from __future__ import annotations

import asyncio
import collections
import socket
from typing import Any

import numpy as np

from rlps.channel import tune_session_socket
from rlps.framing import DATA_HEAD_MAX, FRAME, Encoded, data_length, data_prefix, encode_chunk, frame, may_start_data
from rlps.server import errors
from rlps.tuning import SCRATCH_BYTES, SERVER_READ_AHEAD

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
        self.transport: Any = None  # the asyncio transport, from connection_made on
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

    # -------------------------------------------------------------- state, read-only
    @property
    def parked(self) -> bool:
        """A large frame's start waits in the scratch buffer until someone asks for it (the
        socket is not read meanwhile)."""
        return self._deferred

    @property
    def unparsed(self) -> int:
        """Bytes read ahead into the scratch buffer and not yet parsed (at most SCRATCH_BYTES)."""
        return self._hi - self._lo

    @property
    def receiving(self) -> tuple[object | None, int]:
        """The large frame in progress: the object whose memory it is read into (a buffer
        `land` named, or one of its own; None: no frame in progress) and the bytes arrived."""
        return (self._body.obj if self._body is not None else None), self._body_got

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
                    head = data_length(self._scratch[start:start + min(have, DATA_HEAD_MAX)])
                    if head is None and have < DATA_HEAD_MAX and may_start_data(self._scratch[start:start + 1]):
                        if start + DATA_HEAD_MAX > len(self._scratch):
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
                self._body = np.empty(n, np.uint8).data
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
            assert self._body is not None  # borrowed: a frame in progress reads into `dest`
            own = np.empty(len(self._body), np.uint8).data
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
