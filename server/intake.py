"""A push's bytes, whatever brought them: received, checked and staged before the fold.

Three sources reach the fold as one thing, a memoryview of the push's payload:

- a stream of data chunks (gRPC, or a socket session), copied into a staging buffer; a
  socket session can read each large chunk straight into that buffer (the stream's
  ``land`` hook), and the copy is then skipped;
- bytes carried inside the push's header (``InlinePayload``), checked where they lie;
- a same-host worker's shared-memory segment, read in place (``segment_of``).

``Staging`` hands out the staging buffers: a few at most, so that a round of any number
of workers holds a bounded amount of memory (the other pushes wait in their transports'
flow-control windows), and never so few that the push whose turn it is has to wait.
Refusals are ``errors.Refused`` with a reason; nothing here touches the round's sums.
"""

from __future__ import annotations

import asyncio
from typing import TYPE_CHECKING, AsyncIterator, Callable

import numpy as np

from rlps import shm
from rlps.server import errors
from rlps.server.numeric import Run, all_finite, as_numeric, checked_norm, plan
from rlps.tuning import NORM_IN_CHECK_BYTES
from rlps.v1 import parameter_server_pb2 as pb
from rlps.wire import CHUNK_LIMIT, Spec, split

if TYPE_CHECKING:
    from rlps.server.round import Arrival, Member


class InlinePayload:
    """The data of a push that carries its bytes in the header (PushHeader.data). A push
    checks and folds them where they are (no staging buffer, no copy: they are in memory
    already); an INITIAL push iterates them like a stream."""

    def __init__(self, payload: bytes, rest: AsyncIterator[bytes]):
        self.payload, self._rest = memoryview(payload), rest

    async def no_chunks(self) -> None:
        async for _ in self._rest:
            raise errors.InvalidUpdate("a push with data in its header carries no data chunks", "invalid")

    async def __aiter__(self) -> AsyncIterator[memoryview]:
        yield self.payload
        await self.no_chunks()


async def receive(specs: list[Spec], data: AsyncIterator[bytes], declared: int,
                  buffer: bytearray | None) -> memoryview:
    """Stream a payload into a staging buffer (its length checked); nothing is folded yet.
    A payload that came inside its header (`InlinePayload`) is checked where it is: no buffer."""
    total = sum(s.nbytes for s in specs)
    if declared and declared != total:
        raise errors.InvalidUpdate(
            f"total_bytes {declared} does not match the tensors' shapes ({total} bytes)", "wrong_length")
    if isinstance(data, InlinePayload):
        payload = data.payload
        _check_chunk(len(payload), 0, total)
        await data.no_chunks()
        _check_whole(len(payload), total, declared)
        return payload
    assert buffer is not None
    view = memoryview(buffer)
    pos = 0
    # A socket session reads each large chunk straight into the buffer (no copy here);
    # whatever arrives after we stop (a refusal, a cancel) goes to memory of its own.
    land = getattr(data, "land", None)
    chunks = data.__aiter__()
    try:
        while True:
            if land is not None:
                land(view[pos:total])
            try:
                chunk = await chunks.__anext__()
            except StopAsyncIteration:
                break
            n = len(chunk)
            _check_chunk(n, pos, total)
            if not (land is not None and _lands_at(chunk, view, pos)):
                view[pos:pos + n] = chunk
            pos += n
    finally:
        if land is not None:
            land(None)
    _check_whole(pos, total, declared)
    return view[:total]


async def expect_no_data(data: AsyncIterator[bytes]) -> None:
    """A push whose bytes are in a shared-memory segment streams none."""
    async for _ in data:
        raise errors.InvalidUpdate("a push that names a shared-memory segment carries no data chunks", "invalid")


def segment_of(member: "Member", header: pb.PushHeader, specs: list[Spec]) -> memoryview:
    """The bytes of a same-host push, read in place from the worker's segment."""
    ref = header.shm
    total = sum(s.nbytes for s in specs)
    if not member.shm:
        raise errors.InvalidUpdate("this worker's Join did not negotiate shared memory", "shm_not_negotiated")
    if ref.length != total or (header.total_bytes and header.total_bytes != total):
        raise errors.InvalidUpdate(
            f"shared-memory push of {ref.length} bytes; the tensors' shapes need {total}", "wrong_length")
    try:
        return member.segments.get(ref.name).view(ref.offset, ref.length)
    except shm.ShmError as e:
        raise errors.StaleVersion(f"shared-memory segment unusable: {e}", "shm_unavailable") from None


def norm_in_check(nbytes: int) -> bool:
    """Whether a push's norm is measured by its check (`checked_norm`) or by its fold
    (rlps.tuning.NORM_IN_CHECK_BYTES says why)."""
    return nbytes < NORM_IN_CHECK_BYTES


def validate(specs: list[Spec], payload: memoryview, runs: list[Run] | None = None) -> float | None:
    """Every value finite, checked run by run on the native dtype (tensor by tensor only
    to name the culprit). `runs`: the fold's plan; then a small push's L2 norm (of its
    PARAMETER values) is measured in the same pass and returned (None: the fold measures
    it, see `norm_in_check`). Without (an INITIAL push) nothing is measured."""
    if runs is not None and norm_in_check(memoryview(payload).nbytes):
        norm = checked_norm(payload, runs)
        if norm is not None:
            return norm
    elif all(all_finite(r.values(payload)) for r in (runs if runs is not None else plan(specs))):
        return None
    values = split(specs, payload)
    bad = next(s for s in specs if not all_finite(as_numeric(values[s.name], s)))
    raise errors.InvalidUpdate(f"tensor {bad.name!r} has non-finite values", "non_finite")


class Staging:
    """The staging buffers of streamed pushes: at most `limit` at once, one model each. The
    last free one is kept for the push whose turn it is (`may_fold`), so the round cannot
    deadlock with every buffer held by pushes that must wait for it."""

    def __init__(self, may_fold: Callable[["Arrival"], bool]):
        self.may_fold = may_fold
        self.limit = 2
        self.used = 0
        self.nbytes = 0
        self._free: list[bytearray] = []
        self._waiting: dict[str, "Arrival"] = {}

    def resize(self, nbytes: int, budget: int) -> None:
        """A new layout: buffers of `nbytes`, as many as fit in `budget` bytes (at least two)."""
        self.nbytes = nbytes
        self._free = []
        self.limit = max(2, budget // max(nbytes, 1))

    async def take(self, arrival: "Arrival") -> bytearray:
        """A buffer for this push, once one may be had."""
        if self._may_take(arrival):
            self.used += 1
        else:
            arrival.stage = asyncio.get_running_loop().create_future()
            self._waiting[arrival.member.worker_id] = arrival
            try:
                await arrival.stage  # grant() counts the buffer for us
            except BaseException:
                if arrival.stage.done() and not arrival.stage.cancelled():  # granted, then cut off
                    self.used -= 1
                    self.grant()
                raise
            finally:
                self._waiting.pop(arrival.member.worker_id, None)
        arrival.staged = True
        return self._free.pop() if self._free else bytearray(self.nbytes)

    def give_back(self, arrival: "Arrival", buffer: bytearray | None) -> None:
        """The push is folded or abandoned: its buffer is free again."""
        if not arrival.staged:
            return
        arrival.staged = False
        self.used -= 1
        if buffer is not None and len(buffer) == self.nbytes:
            self._free.append(buffer)
        self.grant()

    def grant(self) -> None:
        """Hand buffers to the waiting pushes that may have one now, in worker-index order."""
        for a in sorted(self._waiting.values(), key=lambda a: a.member.index):
            if a.stage is not None and not a.stage.done() and self._may_take(a):
                self.used += 1
                a.stage.set_result(None)

    @property
    def waiting(self) -> bool:
        return bool(self._waiting)

    def _may_take(self, arrival: "Arrival") -> bool:
        free = self.limit - self.used
        return free >= 2 or (free >= 1 and self.may_fold(arrival))


def _check_chunk(n: int, pos: int, total: int) -> None:
    """A chunk of n bytes at `pos` of a payload of `total`: within the chunk limit and the payload."""
    if n > CHUNK_LIMIT:
        raise errors.InvalidUpdate(f"chunk of {n} bytes exceeds the {CHUNK_LIMIT}-byte limit", "chunk_too_large")
    if pos + n > total:
        raise errors.InvalidUpdate(f"payload longer than its tensors: more than {total} bytes for the shapes given",
                                   "wrong_length")


def _check_whole(got: int, total: int, declared: int) -> None:
    """The payload's end: `got` bytes of `total` (a stream cut short with a declared length is cut off)."""
    if got != total:
        if declared:
            raise errors.StreamCut(f"stream cut off mid-push after {got} of {total} bytes; nothing was counted")
        raise errors.InvalidUpdate(f"stream ended after {got} of {total} bytes", "wrong_length")


def _lands_at(chunk: object, view: memoryview, pos: int) -> bool:
    """`chunk` is the bytes of `view` at `pos` already (read there by a socket session)."""
    return (isinstance(chunk, memoryview) and chunk.obj is view.obj
            and np.frombuffer(chunk, np.uint8).ctypes.data == np.frombuffer(view, np.uint8).ctypes.data + pos)
