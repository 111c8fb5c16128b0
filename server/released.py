"""Released versions: the bytes every pull of a version reads, written once per version.

A release copies the live tensors once into a slot; every pull of that version
then streams slices of the same buffer (or, on the same host, the worker copies
it straight out of shared memory). Slots are reused instead of allocated per
version, because a fresh buffer costs a page fault per 4 KiB. A slot is reused only when no streaming pull holds it;
shared-memory readers hold nothing and are protected by the slot's seqlock.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Sequence

from rlps import shm
from rlps.parallel import copy_bytes
from rlps.v1 import parameter_server_pb2 as pb
from rlps.wire import Spec

log = logging.getLogger("rlps.server")


class _Buffer:
    """One slot: a shared-memory segment (same-host pulls) or a plain bytearray."""

    def __init__(self, nbytes: int, use_shm: bool):
        self.shm: shm.Slot | None = None
        if use_shm:
            try:
                self.shm = shm.Slot(nbytes)
            except shm.ShmError as e:
                log.warning("shared memory unavailable for released weights (%s): streaming only", e)
        self._bytes = None if self.shm else bytearray(nbytes)
        self.holds = 0

    def begin(self) -> memoryview:
        return self.shm.begin_write() if self.shm else memoryview(self._plain())

    def end(self) -> int:
        return self.shm.end_write() if self.shm else 0

    @property
    def view(self) -> memoryview:
        return self.shm.payload if self.shm else memoryview(self._plain())

    def _plain(self) -> bytearray:
        assert self._bytes is not None  # a slot without shared memory has its bytes
        return self._bytes

    def close(self) -> None:
        if self.shm:
            self.shm.close()


@dataclass
class Released:
    """One released version, as a pull sees it."""

    version: int
    specs: list[Spec]
    view: memoryview
    buffer: _Buffer | None = None
    sequence: int = 0
    _protos: list | None = None
    _inline: bytes | None = None
    #: Serialized answers for this version, by (mode, wrapping): the same for every worker.
    encoded: dict = field(default_factory=dict)

    def tensor_protos(self) -> list[pb.TensorSpec]:
        """The specs as messages, built once per version."""
        if self._protos is None:
            self._protos = [s.to_proto() for s in self.specs]
        return self._protos

    def inline(self) -> bytes:
        """The payload as bytes for PullHeader.data, copied once per version."""
        if self._inline is None:
            self._inline = bytes(self.view)
        return self._inline

    def shm_ref(self) -> pb.ShmRef | None:
        """Where a same-host worker reads this version, if it lives in shared memory."""
        if self.buffer is None or self.buffer.shm is None:
            return None
        return pb.ShmRef(name=self.buffer.shm.segment.name, offset=shm.SLOT_HEADER, length=len(self.view),
                         sequence=self.sequence)

    def hold(self) -> None:
        if self.buffer is not None:
            self.buffer.holds += 1

    def drop(self) -> None:
        if self.buffer is not None:
            self.buffer.holds -= 1


class ReleasedStore:
    """The slots versions are released into (normally two, alternating)."""

    def __init__(self, use_shm: bool):
        self.use_shm = use_shm
        self._buffers: list[_Buffer] = []
        self._nbytes = -1
        self.current: Released | None = None

    def write(self, version: int, specs: Sequence[Spec], parts: Sequence[memoryview]) -> Released:
        """Copy `parts` (the tensors' bytes in spec order) into a free slot and make it current."""
        nbytes = sum(len(p) for p in parts)
        if nbytes != self._nbytes:
            self.close()
            self._nbytes = nbytes
        current = self.current.buffer if self.current else None
        buf = next((b for b in self._buffers if b is not current and b.holds == 0), None)
        if buf is None:
            buf = _Buffer(nbytes, self.use_shm)
            self._buffers.append(buf)
        dst = buf.begin()
        pos = 0
        for p in parts:
            copy_bytes(dst[pos:pos + len(p)], p)
            pos += len(p)
        self.current = Released(version, list(specs), buf.view, buf, buf.end())
        return self.current

    def close(self) -> None:
        for b in self._buffers:
            b.close()
        self._buffers = []
        self.current = None
