"""Same-host shared memory: named segments in /dev/shm, the Join probe, seqlocked slots.

Why: when a worker and the server share a host (``rlps train``, compose with a
shared IPC namespace or /dev/shm), every byte sent through gRPC is copied by
protobuf framing, HTTP/2, the kernel's socket buffers and back. A segment that
both processes map moves a model with one memcpy on each side; gRPC then only
carries the control message and a ShmRef (the .proto documents the contract).

The server's local-session socket (server/socket_sessions.py) lives there too, named alike.
Segments are plain files in the POSIX shared-memory folder, created 0600 so
only the same user can map them, named ``rlps-<role>-<host>-<pid>-<random>``:
the host and pid let a later process on the same host remove what a killed
one left behind (:func:`sweep`).
"""

from __future__ import annotations

import mmap
import os
import re
import secrets
import socket
import struct
from dataclasses import dataclass

#: The host's POSIX shared-memory folder (a tmpfs); RLPS_SHM_DIR overrides it for tests.
SHM_DIR = os.environ.get("RLPS_SHM_DIR", "/dev/shm")
PREFIX = "rlps-"
#: Bytes before a slot's payload: the seqlock word, padded to a cache line.
SLOT_HEADER = 64
_NAME = re.compile(r"^rlps-[A-Za-z0-9_.-]{1,200}$")
_SEQ = struct.Struct("<Q")


class ShmError(OSError):
    """A segment that cannot be created, opened or used."""


def available() -> bool:
    """Whether this process can create segments at all."""
    return os.path.isdir(SHM_DIR) and os.access(SHM_DIR, os.W_OK)


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9_.]", "_", socket.gethostname())[:40] or "host"


def new_name(role: str) -> str:
    """A fresh ``rlps-<role>-<host>-<pid>-<random>`` name: what :func:`sweep` can clean up."""
    return f"{PREFIX}{role}-{_host()}-{os.getpid()}-{secrets.token_hex(6)}"


def path_of(name: str) -> str:
    """The path of an rlps name in the shared-memory folder (ShmError for anything else)."""
    if not _NAME.match(name):
        raise ShmError(f"not an rlps shared-memory segment name: {name!r}")
    return os.path.join(SHM_DIR, name)


@dataclass
class Segment:
    """One mapped segment."""

    name: str
    map: mmap.mmap
    owner: bool

    @classmethod
    def create(cls, role: str, size: int) -> "Segment":
        name = new_name(role)
        try:
            fd = os.open(path_of(name), os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        except OSError as e:
            raise ShmError(f"cannot create {name}: {e}") from None
        try:
            # Reserve the pages now: a tmpfs that is too small (Docker's default /dev/shm is
            # 64 MB) then fails here, and the caller streams, instead of SIGBUS on a write.
            os.posix_fallocate(fd, 0, max(size, 1))
            mm = mmap.mmap(fd, max(size, 1))
        except OSError as e:
            os.unlink(path_of(name))
            raise ShmError(f"cannot size {name} to {size} bytes: {e}") from None
        finally:
            os.close(fd)
        return cls(name, mm, True)

    @classmethod
    def attach(cls, name: str, writable: bool = False) -> "Segment":
        try:
            fd = os.open(path_of(name), os.O_RDWR if writable else os.O_RDONLY)
        except OSError as e:
            raise ShmError(f"cannot open shared-memory segment {name}: {e.strerror}") from None
        try:
            size = os.fstat(fd).st_size
            if size == 0:
                raise ShmError(f"shared-memory segment {name} is empty")
            mm = mmap.mmap(fd, size, prot=mmap.PROT_READ | (mmap.PROT_WRITE if writable else 0))
        finally:
            os.close(fd)
        return cls(name, mm, False)

    @property
    def size(self) -> int:
        return len(self.map)

    def view(self, offset: int, length: int) -> memoryview:
        if offset < 0 or length < 0 or offset + length > len(self.map):
            raise ShmError(f"range [{offset}, {offset + length}) is outside segment {self.name} "
                           f"of {len(self.map)} bytes")
        return memoryview(self.map)[offset:offset + length]

    def sequence(self, payload_offset: int) -> int:
        return _SEQ.unpack_from(self.map, payload_offset - SLOT_HEADER)[0]

    def set_sequence(self, payload_offset: int, value: int) -> None:
        _SEQ.pack_into(self.map, payload_offset - SLOT_HEADER, value)

    def close(self, unlink: bool | None = None) -> None:
        try:
            self.map.close()
        except BufferError:  # a view is still exported; the mapping goes with the last view
            pass
        if unlink if unlink is not None else self.owner:
            try:
                os.unlink(path_of(self.name))
            except FileNotFoundError:
                pass


class Slot:
    """A released payload in shared memory, guarded by a seqlock.

    The writer makes the sequence odd, writes, then makes it even; a reader
    copies the payload and accepts it only if the sequence it was promised is
    still there afterwards (so a slot can be reused while a slow reader reads).
    """

    def __init__(self, nbytes: int):
        self.segment = Segment.create("srv", SLOT_HEADER + nbytes)
        self.nbytes = nbytes
        self.seq = 0

    @property
    def payload(self) -> memoryview:
        return self.segment.view(SLOT_HEADER, self.nbytes)

    def begin_write(self) -> memoryview:
        self.seq += 1
        self.segment.set_sequence(SLOT_HEADER, self.seq)
        return self.payload

    def end_write(self) -> int:
        self.seq += 1
        self.segment.set_sequence(SLOT_HEADER, self.seq)
        return self.seq

    def close(self) -> None:
        self.segment.close()


class Attached:
    """The segments a process has opened by name, reused across calls (mapping is costly)."""

    def __init__(self, limit: int = 8):
        self._maps: dict[str, Segment] = {}
        self.limit = limit

    def get(self, name: str) -> Segment:
        seg = self._maps.get(name)
        if seg is None:
            if len(self._maps) >= self.limit:
                _, old = self._maps.popitem()
                old.close(unlink=False)
            seg = self._maps[name] = Segment.attach(name)
        return seg

    def forget(self, name: str) -> None:
        seg = self._maps.pop(name, None)
        if seg is not None:
            seg.close(unlink=False)

    def close(self) -> None:
        for seg in self._maps.values():
            seg.close(unlink=False)
        self._maps.clear()


def make_probe() -> tuple[Segment, bytes]:
    """A small segment holding a random token, for JoinRequest.shm_probe."""
    token = secrets.token_bytes(16)
    seg = Segment.create("probe", len(token))
    seg.map[:len(token)] = token
    return seg, token


def check_probe(name: str, token: bytes) -> bool:
    """True when the probe segment `name` holds `token` as seen from this process."""
    if not token:
        return False
    try:
        seg = Segment.attach(name)
    except ShmError:
        return False
    try:
        return seg.size >= len(token) and bytes(seg.map[:len(token)]) == token
    finally:
        seg.close(unlink=False)


def sweep() -> int:
    """Remove segments left by dead rlps processes of this host; returns how many."""
    host, removed = _host(), 0
    try:
        names = os.listdir(SHM_DIR)
    except OSError:
        return 0
    for name in names:
        m = re.match(rf"^rlps-[a-z]+-{re.escape(host)}-(\d+)-[0-9a-f]+$", name)
        if not m or int(m.group(1)) == os.getpid():
            continue
        try:
            os.kill(int(m.group(1)), 0)
        except ProcessLookupError:
            try:
                os.unlink(os.path.join(SHM_DIR, name))
                removed += 1
            except OSError:
                pass
        except PermissionError:
            pass  # alive, another user's
    return removed
