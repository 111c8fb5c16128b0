"""What a push carries and where a pull lands, for every transport of the client.

A push is a PushHeader (the layout, the worker's reward and loss) and the tensors' bytes in
one of three encodings: a handle to the client's shared-memory segment (same host), the
bytes inside the header (small pushes on a session), or data chunks after it. `encoding`
decides which, in one place; `session_messages` and `unary_messages` write it.

A pull's bytes land in a buffer of an earlier pull that nothing refers to any more (no array
of it is alive: reusing it cannot change weights anyone holds), else in a new one; with
`recycle`, in the older of two kept ones whatever refers to it. From shared memory they are
copied out of the server's slot, or with `zero_copy` viewed in place.
"""

from __future__ import annotations

import logging
import sys
import threading
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

from rlps import shm
from rlps.parallel import copy_bytes
from rlps.v1 import parameter_server_pb2 as pb
from rlps.wire import INLINE_LIMIT, Spec, iter_chunks, split

log = logging.getLogger("rlps.client")
KIND_NAMES = {pb.GRADIENT: "gradient", pb.PARAMETERS: "parameters", pb.INITIAL: "initial"}
_KINDS = {v: k for k, v in KIND_NAMES.items()}


@dataclass
class Weights:
    version: int
    tensors: dict[str, np.ndarray]
    #: For exchange(): how the server acknowledged the push.
    pushed: "PushResult | None" = None
    #: zero_copy: whether the server's slot still holds this version (the seqlock).
    _intact: "Callable[[], bool] | None" = None

    def intact(self) -> bool:
        """Whether `tensors` still hold this version. Always True for copied weights; for
        zero-copy views, False once the server has reused their shared-memory slot: load
        (copy) the views, then check this, and pull again if it is False."""
        return self._intact is None or self._intact()


@dataclass(frozen=True)
class PushResult:
    round: int
    next_version: int
    duplicate: bool

    @staticmethod
    def of(r: pb.PushResponse) -> "PushResult":
        return PushResult(r.round, r.next_version, r.duplicate)


def encoding(header: pb.PushHeader) -> str:
    """How a push's bytes travel: "shm" (a handle in the header), "inline" (inside the header,
    on a session) or "chunks" (data messages after the header)."""
    if header.HasField("shm"):
        return "shm"
    return "inline" if header.total_bytes <= INLINE_LIMIT else "chunks"


def session_messages(sess: Any, field: str, header: pb.PushHeader, views: list[memoryview],
                     chunk_bytes: int) -> None:
    """Send a push on a session (`field`: "push" or "exchange") in its encoding."""
    how = encoding(header)
    if how == "inline" and hasattr(sess, "send_with_data"):
        sess.send_with_data(field, header, views)  # a socket: the bytes go from the tensors to it
        return
    if how == "inline":
        header.data = b"".join(views)
    sess.send(pb.SessionRequest(**{field: header}))
    if how == "chunks":
        sess.send(*iter_chunks(views, chunk_bytes))


def unary_messages(header: pb.PushHeader, views: list[memoryview],
                   chunk_bytes: int) -> Iterator[pb.PushChunk | memoryview | bytes]:
    """A PushGradient call's messages: the header, then the bytes as data chunks (not inline:
    PushGradient reads a header's bytes only from shared memory or chunks)."""
    yield pb.PushChunk(header=header)
    if encoding(header) != "shm":
        yield from iter_chunks(views, chunk_bytes)


#: Buffers a client keeps for reuse: the README's loop holds the last weights during the next
#: exchange, so two serve it without allocating.
KEPT = 3
#: sys.getrefcount of a kept buffer nothing else refers to (the list and the call's argument).
UNREFERENCED = 2


class Payloads:
    """The client's push headers, push segment, pull buffers and attached server slots."""

    def __init__(self, recycle: bool, zero_copy: bool):
        self.recycle, self.zero_copy = recycle, zero_copy
        #: Same-host shared memory negotiated at Join, and still working.
        self.shm_ok = False
        self._layout: tuple | None = None  # (specs, the header template listing them)
        self._pulled_layout: tuple | None = None  # (the tensors field of the last pull, its specs)
        # One push at a time owns the shared-memory push segment, until it is answered.
        self._segment_lock = threading.Lock()
        self._segment_owner = threading.local()
        self._segment: shm.Segment | None = None
        self._attached: shm.Attached | None = None
        self._buffers: list[bytearray] = []
        self._buffers_lock = threading.Lock()  # two pulls of two threads never take one buffer
        #: Buffers the pulls allocated (the others reused a kept one).
        self.allocated = 0

    # ----------------------------------------------------------- push
    def header(self, worker_id: str, version: int, specs: list[Spec], views: list[memoryview], *,
               reward: float, loss: float, num_samples: int, kind: str, env_steps: int,
               metrics: Mapping[str, float] | None = None) -> pb.PushHeader:
        """A push's header; on the same host its bytes go to the push segment (held by this
        thread until release_segment())."""
        header = pb.PushHeader()
        header.CopyFrom(self._layout_header(specs))  # the specs, built once per layout
        header.worker_id, header.version = worker_id, int(version)
        header.reward, header.loss = float(reward), float(loss)
        header.num_samples, header.kind, header.env_steps = int(num_samples), _KINDS[kind], int(env_steps)
        if metrics:  # set on this push's copy only: the cached template never holds metrics
            header.metrics.update({str(k): float(v) for k, v in metrics.items()})
        header.total_bytes = sum(len(v) for v in views)
        if self.shm_ok and self._claim_segment() and self._stage(views):
            assert self._segment is not None
            header.shm.name, header.shm.offset, header.shm.length = self._segment.name, 0, header.total_bytes
        return header

    def _layout_header(self, specs: list[Spec]) -> pb.PushHeader:
        key = tuple(specs)
        if self._layout is None or self._layout[0] != key:
            self._layout = (key, pb.PushHeader(tensors=[s.to_proto() for s in specs]))
        return self._layout[1]

    def _claim_segment(self) -> bool:
        """The push segment for this thread's push; False while another thread's push holds it
        (the server reads the segment before it answers), and that push then streams."""
        if getattr(self._segment_owner, "held", False):
            return True  # a retry of this thread's push
        if self._segment_lock.acquire(blocking=False):
            self._segment_owner.held = True
            return True
        return False

    def release_segment(self) -> None:
        if getattr(self._segment_owner, "held", False):
            self._segment_owner.held = False
            self._segment_lock.release()

    def _stage(self, views: list[memoryview]) -> bool:
        """Copy a push into the push segment (created or grown as needed)."""
        total = sum(len(v) for v in views)
        try:
            if self._segment is None or self._segment.size < total:
                if self._segment is not None:
                    self._segment.close()
                else:
                    shm.sweep()  # what killed workers of this host left behind
                self._segment = shm.Segment.create("cli", total)
            pos = 0
            for v in views:
                copy_bytes(self._segment.view(pos, len(v)), v)
                pos += len(v)
            return True
        except shm.ShmError as e:
            self.shm_off(f"cannot stage a push in shared memory ({e})")
            return False

    def shm_off(self, why: str) -> None:
        if self.shm_ok:
            log.info("%s: streaming from now on", why)
        self.shm_ok = False

    # ----------------------------------------------------------- pull
    def read_shm(self, header: pb.PullHeader) -> Weights | None:
        """The weights in the server's slot a header names; None when the slot was reused while
        we read (or is unreadable): the caller pulls the latest by stream."""
        ref = header.shm
        if self._attached is None:
            self._attached = shm.Attached(limit=4)
        try:
            seg = self._attached.get(ref.name)
            if seg.sequence(ref.offset) != ref.sequence:
                return None
            if self.zero_copy:
                views = split(self.specs_of(header), seg.view(ref.offset, ref.length))
                return Weights(header.version, views, _intact=lambda: seg.sequence(ref.offset) == ref.sequence)
            buf = self.buffer(ref.length)
            copy_bytes(memoryview(buf), seg.view(ref.offset, ref.length))
            if seg.sequence(ref.offset) != ref.sequence:
                return None
        except shm.ShmError as e:
            self.shm_off(f"shared-memory weights unreadable ({e})")
            return None
        return self.weights(header, buf)

    def buffer(self, nbytes: int) -> bytearray:
        """Where a pull lands. A kept buffer that nothing else refers to (every array and view of
        it is gone) is reused: its pages are mapped already, where a new one costs a page fault
        per 4 KiB. Else a new one, kept for later (at most KEPT). With `recycle`, the older of
        two kept ones, whatever still refers to it."""
        with self._buffers_lock:
            self._buffers = [b for b in self._buffers if len(b) == nbytes]
            if self.recycle:
                if len(self._buffers) < 2:
                    self.allocated += 1
                    self._buffers.append(bytearray(nbytes))
                else:
                    self._buffers.append(self._buffers.pop(0))
                return self._buffers[-1]
            for i in range(len(self._buffers)):
                # Referred to by the list and getrefcount's argument only: no array of it is alive.
                if sys.getrefcount(self._buffers[i]) == UNREFERENCED:
                    self._buffers.append(self._buffers.pop(i))
                    return self._buffers[-1]
            fresh = bytearray(nbytes)
            self.allocated += 1
            self._buffers = [*self._buffers[-(KEPT - 1):], fresh]
            return fresh

    def weights(self, header: pb.PullHeader, buf: bytearray | bytes) -> Weights:
        return Weights(header.version, split(self.specs_of(header), buf))

    def specs_of(self, header: pb.PullHeader) -> Sequence[Spec]:
        """The specs a pull's header lists, parsed once per layout: every pull repeats them, and
        comparing the field with the last one costs a fraction of parsing it."""
        last = self._pulled_layout
        if last is not None and last[0] == header.tensors:
            return last[1]
        specs = [Spec.from_proto(t) for t in header.tensors]
        copy = pb.PullHeader()
        copy.tensors.extend(header.tensors)
        self._pulled_layout = (copy.tensors, specs)
        return specs

    def close(self) -> None:
        if self._segment is not None:  # never leave a segment in /dev/shm behind
            self._segment.close()
            self._segment = None
        if self._attached is not None:
            self._attached.close()
            self._attached = None
